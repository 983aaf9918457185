"""Dataset generation: OGBench file layout, the collector's rules, and the CLI."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_gcrl import collect, data
from mjx_gcrl.env import mazes


def test_files_cards_and_ogbench_loader(tiny_dataset_dir):
    stem = os.path.join(tiny_dataset_dir, 'pointmaze-tiny-navigate-v0')
    raw = data.load_npz(stem + '.npz')
    val = data.load_npz(stem + '-val.npz')
    assert raw['observations'].shape == (40 * 201, 2) and val['observations'].shape == (4 * 201, 2)
    assert raw['observations'].dtype == np.float32 and raw['terminals'].dtype == bool
    assert raw['terminals'].sum() == 40 and raw['terminals'][200] and not raw['terminals'][199]
    card = json.load(open(stem + '.card.json'))
    assert card['files']['pointmaze-tiny-navigate-v0.npz']['sha256'] == collect.checksum(raw)
    assert card['recipe']['kind'] == 'navigate' and card['recipe']['noise'] == 0.5
    assert card['solver'] == dict(iterations=4, ls_iterations=3)  # the point's MJX budget (env.MazeEnv)
    ogbench_utils = pytest.importorskip('ogbench.utils')
    ds = ogbench_utils.load_dataset(stem + '.npz', add_info=True)
    assert ds['observations'].shape == (40 * 200, 2) and ds['next_observations'].shape == (40 * 200, 2)
    np.testing.assert_array_equal(ds['qpos'], ds['observations'])  # point obs = qpos, the state before the step


def test_collector_follows_the_oracle_with_noise(tiny_dataset_dir):
    raw = data.load_npz(os.path.join(tiny_dataset_dir, 'pointmaze-tiny-navigate-v0.npz'))
    obs, act = raw['observations'], raw['actions']
    assert np.abs(act).max() <= 1.0
    # step rule away from walls: next obs = obs + 0.2 * action
    nxt = np.roll(obs, -1, axis=0)
    same_ep = ~raw['terminals']
    moved = np.linalg.norm(nxt - obs - 0.2 * act, axis=1)
    assert np.median(moved[same_ep]) < 1e-5
    maze = mazes.load_maze('tiny')
    # the free cells are visited, and the goals make episodes move a lot (not random walks)
    cells = np.asarray(mazes.cell_of(mazes.tables(maze), jnp.asarray(obs)))
    assert (cells >= 0).all() and len(np.unique(cells)) == maze.num_free
    disp = np.linalg.norm(obs.reshape(40, 201, 2)[:, -1] - obs.reshape(40, 201, 2)[:, 0], axis=1)
    assert np.mean(np.abs(act).sum(1) > 0.5) > 0.9 and disp.mean() > 2.0


def test_stitch_goals_are_four_bfs_steps_away():
    maze = mazes.load_maze('medium')
    t = mazes.tables(maze)
    recipe = collect.Recipe(maze='medium', kind='stitch')
    starts = jnp.arange(maze.num_free)
    goals = jax.vmap(lambda k, s: collect._goal_cell(k, recipe, t, s))(jax.random.split(jax.random.PRNGKey(0), maze.num_free), starts)
    d = maze.dist[np.arange(maze.num_free), np.asarray(goals)]
    has4 = (maze.dist == 4).any(1)
    assert (d[has4] == 4).all() and (np.asarray(goals)[~has4] == np.arange(maze.num_free)[~has4]).all()
    nav = jax.vmap(lambda k: collect._goal_cell(k, collect.Recipe(), t, 0))(jax.random.split(jax.random.PRNGKey(1), 500))
    assert maze.vertex[np.asarray(nav)].all() and len(np.unique(np.asarray(nav))) == maze.vertex.sum()


def test_every_pointmaze_dataset_has_a_card():
    names = collect.dataset_names()
    for m in ['medium', 'large', 'giant', 'teleport']:
        for kind in ['navigate', 'stitch']:
            r = collect.load_recipe(f'pointmaze-{m}-{kind}-v0')
            assert r.maze == m and r.kind == kind and r.noise == 0.5
            assert f'pointmaze-{m}-{kind}' in names
    assert collect.load_recipe('pointmaze-giant-navigate').episode_steps == 2001
    assert collect.load_recipe('pointmaze-giant-stitch').num_episodes == 5000


def test_unknown_dataset_lists_valid_ones():
    with pytest.raises(ValueError, match='available: .*pointmaze-medium-navigate'):
        collect.load_recipe('pointmaze-huge-navigate')


def test_every_antmaze_dataset_has_a_card():
    expected = {'navigate': (1000, 1001, 0.2), 'stitch': (5000, 201, 0.2), 'explore': (10000, 501, 1.0)}
    for m in ['medium', 'large', 'giant', 'teleport']:
        for kind in ['navigate', 'stitch', 'explore']:
            if m == 'giant' and kind == 'explore':
                with pytest.raises(ValueError, match='unknown dataset'):
                    collect.load_recipe('antmaze-giant-explore')
                continue
            r = collect.load_recipe(f'antmaze-{m}-{kind}-v0')
            n, t, noise = (500, 2001, 0.2) if (m, kind) == ('giant', 'navigate') else expected[kind]
            assert (r.body, r.maze, r.kind, r.num_episodes, r.episode_steps, r.noise) == ('ant', m, kind, n, t, noise)


def test_tiny_antmaze_dataset_round_trips_and_the_expert_moves(tmp_path):
    """The ant collector with the shipped expert in the loop (noise 0.2): OGBench's layout and
    loader, obs = concat(qpos, qvel) of the state before the step, and the expert walks."""
    import dataclasses

    from mjx_gcrl.expert import policy as expert_policy
    if not os.path.isfile(expert_policy.ASSET_PATH):
        pytest.skip('no shipped ant expert')
    recipe = dataclasses.replace(collect.load_recipe('antmaze-tiny-navigate'), episode_steps=61)
    card = collect.write_dataset('antmaze-tiny-navigate', str(tmp_path), num_episodes=8, recipe=recipe,
                                 log=lambda *_: None)
    with open(os.path.join(str(tmp_path), 'antmaze-tiny-navigate-v0.card.json')) as f:
        assert json.load(f)['solver'] == card['solver'] == dict(iterations=8, ls_iterations=4)
    stem = os.path.join(str(tmp_path), 'antmaze-tiny-navigate-v0')
    raw = data.load_npz(stem + '.npz')
    assert raw['observations'].shape == (8 * 61, 29) and raw['actions'].shape == (8 * 61, 8)
    assert raw['qpos'].shape == (8 * 61, 15) and raw['qvel'].shape == (8 * 61, 14)
    np.testing.assert_array_equal(raw['observations'], np.concatenate([raw['qpos'], raw['qvel']], 1))
    assert np.abs(raw['actions']).max() <= 1.0 and raw['terminals'].sum() == 8
    assert card['files']['antmaze-tiny-navigate-v0-val.npz']['episodes'] == 1
    ogbench_utils = pytest.importorskip('ogbench.utils')
    ds = ogbench_utils.load_dataset(stem + '.npz', add_info=True)
    assert ds['observations'].shape == (8 * 60, 29) and ds['next_observations'].shape == (8 * 60, 29)
    xy = raw['observations'][:, :2].reshape(8, 61, 2)
    z = raw['qpos'][:, 2].reshape(8, 61)
    path = np.linalg.norm(np.diff(xy, axis=1), axis=2).sum(1)  # metres walked per episode in 60 steps
    assert np.median(path) > 1.0, path  # zero actions move ~0; the expert walks ~1.5 m/s x 3 s
    assert (z[:, -1] > 0.25).mean() >= 0.75, z[:, -1]  # upright
