"""Dataset statistics (mjx_gcrl.datastats): hand-computed values on a two-episode file, and
the two-file comparison: halves of one collection are not told apart, a changed one is."""

import os

import numpy as np
import pytest

from mjx_gcrl import datafiles, datastats


def _save(path, obs, act, term):
    datafiles.save_npz(path, dict(observations=np.asarray(obs, np.float32), actions=np.asarray(act, np.float32),
                                  terminals=np.asarray(term, bool)))
    return str(path)


def test_statistics_by_hand(tmp_path):
    # tiny maze, free cells 0..7 at (0,0) (4,0) (8,0) (0,4) (8,4) (0,8) (4,8) (8,8); cell of xy: floor((v + 6) / 4)
    obs = [[0, 0], [0, 1], [0, 2],          # episode 1: cells 0, 0, 3 (y=2 is row 2); steps 1, 1
           [8, 8], [8, 8.5], [7, 8]]        # episode 2: cell 7 throughout; steps 0.5, sqrt(1.25)
    act = [[1, 0], [0.5, 0], [0, 0], [0, -1], [-1, 1], [0.2, 0.2]]
    path = _save(tmp_path / 'pointmaze-tiny-navigate-v0.npz', obs, act, [0, 0, 1, 0, 0, 1])
    s = datastats.dataset_stats(path)
    assert s.maze == 'tiny' and s.episodes == 2 and list(s.lengths) == [3, 3]
    p = s.per_episode
    # the step from (0, 2) to (8, 8) crosses an episode boundary and is in neither episode
    np.testing.assert_allclose(p['step'], [1.0, (0.5 + np.sqrt(1.25)) / 2])
    np.testing.assert_allclose(p['path'], [2.0, 0.5 + np.sqrt(1.25)])
    np.testing.assert_allclose(p['net'], [2.0, 1.0])
    np.testing.assert_allclose(p['action_norm'], [0.5, (1 + np.sqrt(2) + np.sqrt(0.08)) / 3], rtol=1e-6)
    np.testing.assert_allclose(p['clipped'], [1 / 6, 3 / 6])
    np.testing.assert_array_equal(p['cells'], [2, 1])
    np.testing.assert_array_equal(p['jumps'], [0, 1])  # the step of length sqrt(1.25) > 1
    np.testing.assert_array_equal(s.occupancy, [[2, 0, 0, 1, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0, 0, 3]])
    assert s.cells_visited == 3
    # starts in cells 0 and 7 of 8: TV from uniform = 0.5 * (2 * (1/2 - 1/8) + 6 * 1/8)
    assert s.start_tv_from_uniform == pytest.approx(0.75)


def _halves(tiny_dataset_dir, tmp_path):
    raw = datafiles.load_npz(os.path.join(tiny_dataset_dir, 'pointmaze-tiny-navigate-v0.npz'))
    n = len(raw['terminals']) // 2            # 40 episodes of 201 rows: 20 and 20
    a = {k: v[:n] for k, v in raw.items()}
    b = {k: v[n:] for k, v in raw.items()}
    return a, b


def test_halves_of_one_collection_look_alike_and_a_changed_one_does_not(tiny_dataset_dir, tmp_path):
    a, b = _halves(tiny_dataset_dir, tmp_path)
    pa = _save(tmp_path / 'a' / 'pointmaze-tiny-navigate-v0.npz', a['observations'], a['actions'], a['terminals'])
    pb = _save(tmp_path / 'b' / 'pointmaze-tiny-navigate-v0.npz', b['observations'], b['actions'], b['terminals'])
    same = datastats.compare(datastats.dataset_stats(pa), datastats.dataset_stats(pb), permutations=400)
    # Episode-level permutations: two halves of one collection are within the null (permuting
    # single steps instead gives p ~ 0 here, since a step's neighbours share its cell).
    assert same.occupancy_p > 0.05, same.occupancy_p
    assert all(abs(z) < 3.5 for z in same.z.values()), same.z
    assert same.occupancy_tv > 0  # two different sets of episodes

    # The second half with its actions halved and the first 60 steps of each episode parked
    # in the corner cell (0, 0): a different action scale and a different occupancy.
    obs = b['observations'].copy().reshape(20, 201, 2)
    obs[:, :60] = 0.0
    pc = _save(tmp_path / 'c' / 'pointmaze-tiny-navigate-v0.npz', obs.reshape(-1, 2), 0.5 * b['actions'],
               b['terminals'])
    diff = datastats.compare(datastats.dataset_stats(pa), datastats.dataset_stats(pc), permutations=400)
    assert diff.occupancy_p < 0.01 and diff.occupancy_tv > 2 * diff.null_tv
    assert diff.z['action_norm'] > 10

    table = datastats.stats_table([diff.a, diff.b], diff)
    assert 'p = 0.002' in table and table.count('\n') == 2 + 4 + len(datastats.EPISODE_STATS) + 1


def test_cli_and_clear_errors(tiny_dataset_dir, tmp_path, capsys):
    path = os.path.join(tiny_dataset_dir, 'pointmaze-tiny-navigate-v0.npz')
    out = tmp_path / 'stats.md'
    datastats.main([path, path, '--permutations', '20', '--out', str(out)])
    printed = capsys.readouterr().out
    assert out.read_text() == printed and 'TV 0.0000' in printed and 'z = +0.00' in printed

    odd = tmp_path / 'mine.npz'
    datafiles.save_npz(odd, datafiles.load_npz(path))
    with pytest.raises(SystemExit, match='cannot tell its maze.*--maze'):
        datastats.main([str(odd)])
    datastats.main([str(odd), '--maze', 'tiny'])       # named: fine
    with pytest.raises(ValueError, match='tiny maze dataset.*medium'):
        datastats.compare(datastats.dataset_stats(path), datastats.dataset_stats(str(odd), 'medium'))
    with pytest.raises(SystemExit, match='does not exist'):
        datastats.main([str(tmp_path / 'pointmaze-tiny-navigate-v0.npz')])
    with pytest.raises(SystemExit):
        datastats.main([path, path, path])
