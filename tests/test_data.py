"""mjx_gcrl.data: validated .npz IO, the Dataset pytree against OGBench, and the goal sampler."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_gcrl import data, datafiles
from mjx_gcrl.data import DatasetError, SamplerConfig

BATCH = 100_000


def raw_episodes(lengths, obs_dim=3, act_dim=2, seed=0):
    """Stored steps of episodes of the given lengths, OGBench layout, random contents."""
    rng = np.random.default_rng(seed)
    n = int(sum(lengths))
    terminals = np.zeros(n, bool)
    terminals[np.cumsum(lengths) - 1] = True
    return {
        'observations': rng.normal(size=(n, obs_dim)).astype(np.float32),
        'actions': rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32),
        'terminals': terminals,
        'qpos': rng.normal(size=(n, 2)).astype(np.float32),
        'qvel': rng.normal(size=(n, 2)).astype(np.float32),
    }


def assert_arrays_equal(a, b):
    assert sorted(a) == sorted(b)
    for k in a:
        assert a[k].dtype == b[k].dtype, k
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


# ---------------------------------------------------------------------------------------
# IO


def test_save_load_round_trip(tmp_path):
    arrays = raw_episodes([5, 2, 7])
    arrays['button_states'] = np.zeros((14, 1), np.int32)  # extra keys pass through
    path = tmp_path / 'a' / 'b' / 'pointmaze-medium-navigate-v0.npz'  # parents get created
    datafiles.save_npz(path, arrays)
    assert_arrays_equal(datafiles.load_npz(path), arrays)
    assert os.listdir(path.parent) == [path.name]


def test_save_writes_exact_name_and_compressed(tmp_path):
    arrays = raw_episodes([4, 4])
    path = tmp_path / 'no_suffix'
    datafiles.save_npz(path, arrays, compress=True)
    assert os.listdir(tmp_path) == ['no_suffix']  # np.savez(name) would have added '.npz'
    assert_arrays_equal(datafiles.load_npz(path), arrays)


def test_overwrite_leaves_no_temp_files(tmp_path):
    path = tmp_path / 'd.npz'
    datafiles.save_npz(path, raw_episodes([3, 3], seed=0))
    new = raw_episodes([4, 2, 2], seed=1)
    datafiles.save_npz(path, new)
    assert_arrays_equal(datafiles.load_npz(path), new)
    assert os.listdir(tmp_path) == ['d.npz']


def test_failing_write_keeps_old_file(tmp_path, monkeypatch):
    path = tmp_path / 'd.npz'
    old = raw_episodes([3, 5])
    datafiles.save_npz(path, old)

    def half_write(f, **arrays):
        f.write(b'PK\x03\x04 half an archive')
        raise RuntimeError('disk full')

    monkeypatch.setattr(np, 'savez', half_write)
    with pytest.raises(RuntimeError, match='disk full'):
        datafiles.save_npz(path, raw_episodes([6, 6]))
    assert_arrays_equal(datafiles.load_npz(path), old)
    assert os.listdir(tmp_path) == ['d.npz']


def test_atomic_file_writes_or_leaves_the_old_file(tmp_path):
    path = tmp_path / 'f.txt'
    with datafiles.atomic_file(path, 'w') as f:
        f.write('first\n')
    assert path.read_text() == 'first\n'
    datafiles.atomic_write(path, b'second\n')
    assert path.read_bytes() == b'second\n'
    with pytest.raises(RuntimeError, match='disk full'):
        with datafiles.atomic_file(path) as f:
            f.write(b'half a file')
            f.flush()
            raise RuntimeError('disk full')
    assert path.read_bytes() == b'second\n'
    assert os.listdir(tmp_path) == ['f.txt']


def test_save_validates_by_default(tmp_path):
    bad = raw_episodes([3, 3])
    bad['terminals'][-1] = False
    with pytest.raises(DatasetError, match='last'):
        datafiles.save_npz(tmp_path / 'd.npz', bad)
    assert os.listdir(tmp_path) == []
    datafiles.save_npz(tmp_path / 'd.npz', bad, check=False)  # still writable on purpose
    assert os.listdir(tmp_path) == ['d.npz']


def test_missing_file_names_collect_command(tmp_path):
    with pytest.raises(DatasetError) as e:
        datafiles.load_npz(tmp_path / 'antmaze-large-navigate-v0-val.npz')
    msg = str(e.value)
    assert 'does not exist' in msg and 'antmaze-large-navigate-v0-val.npz' in msg
    assert 'python collect.py --dataset antmaze-large-navigate-v0`' in msg


def test_truncated_file(tmp_path):
    path = tmp_path / 'd.npz'
    datafiles.save_npz(path, raw_episodes([50, 50]))
    blob = path.read_bytes()
    path.write_bytes(blob[: len(blob) // 2])
    with pytest.raises(DatasetError, match='cannot read') as e:
        datafiles.load_npz(path)
    assert 'collect.py --dataset d`' in str(e.value)


def test_not_an_archive(tmp_path):
    path = tmp_path / 'd.npz'
    path.write_bytes(b'this is not a zip file at all')
    with pytest.raises(DatasetError, match='cannot read'):
        datafiles.load_npz(path)
    np.save(tmp_path / 'x.npy', np.zeros(3))
    with pytest.raises(DatasetError, match='single .npy'):
        datafiles.load_npz(tmp_path / 'x.npy')


def _nan_obs(a):
    a['observations'][[3, 7], 1] = np.nan


def _inf_qvel(a):
    a['qvel'][0, 0] = np.inf


def _drop_actions(a):
    del a['actions']


def _last_not_terminal(a):
    a['terminals'][-1] = False


def _one_step_episode(a):
    a['terminals'][4] = True  # episode rows 0..4, then a 1-step episode at row 5 (ends at 5)
    a['terminals'][5] = True


def _terminal_two(a):
    t = a['terminals'].astype(np.int64)
    t[2] = 2
    a['terminals'] = t


def _int_obs(a):
    a['observations'] = a['observations'].astype(np.int32)


def _str_terminals(a):
    a['terminals'] = a['terminals'].astype(str)


def _short_actions(a):
    a['actions'] = a['actions'][:-1]


def _flat_obs(a):
    a['observations'] = a['observations'][:, 0]


def _empty(a):
    for k in list(a):
        a[k] = a[k][:0]


MALFORMED = {
    'nan': (_nan_obs, r"'observations' has non-finite values .* in 2 of 12 rows \(first: row 3\)"),
    'inf_qvel': (_inf_qvel, r"'qvel' has non-finite values .* in 1 of"),
    'missing_key': (_drop_actions, r"missing key\(s\) \['actions'\]"),
    'last_not_terminal': (_last_not_terminal, r"last 'terminals' entry \(row 11\) is not True"),
    'one_step_episode': (_one_step_episode, r'1 episode\(s\) have fewer than 2 steps .*rows 5..5'),
    'terminal_not_01': (_terminal_two, r"'terminals' must be bool or 0/1.*row 2 = 2"),
    'int_observations': (_int_obs, r"'observations' has dtype int32; expected a floating"),
    'str_terminals': (_str_terminals, r"'terminals' has dtype <U5; expected bool"),
    'mismatched_length': (_short_actions, r'mismatched lengths .*\'actions\': 11'),
    'wrong_ndim': (_flat_obs, r"'observations' has shape \(12,\) \(1-d\); expected 2-d"),
    'empty': (_empty, r'no rows'),
}


@pytest.mark.parametrize('name', sorted(MALFORMED))
def test_malformed_file_raises_with_reason(tmp_path, name):
    corrupt, pattern = MALFORMED[name]
    arrays = raw_episodes([6, 6])
    corrupt(arrays)
    with pytest.raises(DatasetError, match=pattern):
        datafiles.validate(arrays)
    path = tmp_path / 'pointmaze-x.npz'
    datafiles.save_npz(path, arrays, check=False)
    with pytest.raises(DatasetError, match=pattern) as e:
        datafiles.load_npz(path)
    assert 'pointmaze-x.npz' in str(e.value) and 'collect.py --dataset pointmaze-x`' in str(e.value)
    with pytest.raises(DatasetError, match=pattern):
        data.dataset_from_arrays(arrays)


def test_terminals_as_numbers_are_accepted():
    arrays = raw_episodes([4, 3])
    for dtype in (np.float32, np.int8):
        a = dict(arrays, terminals=arrays['terminals'].astype(dtype))
        datafiles.validate(a)
        ds = data.dataset_from_arrays(a)
        np.testing.assert_array_equal(ds.terminals, [0, 0, 1, 0, 1])


# ---------------------------------------------------------------------------------------
# Dataset vs OGBench


@pytest.mark.parametrize('terminal_dtype', [bool, np.float32])
def test_dataset_matches_ogbench(tmp_path, terminal_dtype):
    import ogbench.utils

    arrays = raw_episodes([5, 2, 9, 3, 30], seed=3)
    arrays['terminals'] = arrays['terminals'].astype(terminal_dtype)
    path = tmp_path / 'synthetic.npz'
    datafiles.save_npz(path, arrays)
    ref = ogbench.utils.load_dataset(str(path), compact_dataset=False)
    ds = data.load_dataset(path)
    assert isinstance(ds.observations, jax.Array)
    for k in ('observations', 'next_observations', 'actions', 'terminals'):
        got = np.asarray(getattr(ds, k))
        assert got.dtype == ref[k].dtype, k
        np.testing.assert_array_equal(got, ref[k], err_msg=k)
    assert ds.size == 49 - 5
    # Trajectory ends by brute force: scan forward to the next terminal.
    t = ref['terminals']
    brute = [next(j for j in range(i, len(t)) if t[j]) for i in range(len(t))]
    assert ds.traj_end.dtype == jnp.int32
    np.testing.assert_array_equal(ds.traj_end, brute)


def test_dataset_is_a_pytree():
    ds = data.dataset_from_arrays(raw_episodes([4, 4]))
    leaves = jax.tree_util.tree_leaves(ds)
    assert len(leaves) == 5
    doubled = jax.tree_util.tree_map(lambda x: x * 2, ds)
    np.testing.assert_array_equal(doubled.traj_end, 2 * np.asarray(ds.traj_end))


# ---------------------------------------------------------------------------------------
# Sampler

LENGTHS = [2, 3, 26, 27, 60] + [101] * 40 + [3001, 3001]


def index_dataset(lengths):
    """Observations = transition index, so sampled goals reveal their indices."""
    ds = data.dataset_from_arrays(raw_episodes(lengths, obs_dim=1, act_dim=1))
    ar = jnp.arange(ds.size, dtype=jnp.float32)[:, None]
    return ds.replace(observations=ar, next_observations=ar + 0.5, actions=-ar)


@pytest.fixture(scope='module')
def index_ds():
    return index_dataset(LENGTHS)


@pytest.fixture(scope='module')
def jit_sample():
    return jax.jit(data.sample, static_argnames=('batch_size', 'cfg'))


def idx_of(x):
    return np.asarray(x[..., 0]).astype(np.int64)


@pytest.fixture(scope='module')
def default_batch(index_ds, jit_sample):
    return jit_sample(jax.random.key(0), index_ds, BATCH, SamplerConfig())


def test_batch_shapes_and_pairing(index_ds, default_batch):
    b = default_batch
    assert set(b) == {'observations', 'next_observations', 'actions', 'value_goals', 'rewards',
                      'masks', 'actor_goals', 'low_actor_goals', 'high_actor_goals',
                      'high_actor_targets'}
    for k, v in b.items():
        assert v.shape[0] == BATCH, k
    idxs = idx_of(b['observations'])
    assert idxs.min() >= 0 and idxs.max() < index_ds.size
    np.testing.assert_array_equal(b['next_observations'], b['observations'] + 0.5)
    np.testing.assert_array_equal(b['actions'], -b['observations'])
    # Uniform over [0, M): every quarter of the index range gets about a quarter.
    counts = np.bincount(idxs * 4 // index_ds.size, minlength=4) / BATCH
    np.testing.assert_allclose(counts, 0.25, atol=0.01)


def test_value_goal_fractions(jit_sample):
    # Many short-ish trajectories, so random goals rarely land in the own trajectory's future
    # and few indices are trajectory ends: the raw fractions are then close to 0.2/0.5/0.3.
    ds = index_dataset([201] * 100)
    end = np.asarray(ds.traj_end)
    m = ds.size
    b = jit_sample(jax.random.key(9), ds, BATCH, SamplerConfig())
    idxs = idx_of(b['observations'])
    goals = idx_of(b['value_goals'])
    e = end[idxs]
    cur = goals == idxs
    future = (goals > idxs) & (goals <= e)
    other = ~cur & ~future
    # Exact expectations: a future draw at a trajectory's last transition is the current one,
    # and a random draw lands in the own trajectory's [idx, end] with prob (end - idx + 1)/M.
    at_end = idxs == e
    exp_cur = np.mean(0.2 + 0.5 * at_end + 0.3 / m)
    exp_future = np.mean(0.5 * ~at_end + 0.3 * (e - idxs) / m)
    exp_other = np.mean(0.3 * (1 - (e - idxs + 1) / m))
    assert abs(cur.mean() - exp_cur) < 0.007, (cur.mean(), exp_cur)
    assert abs(future.mean() - exp_future) < 0.007, (future.mean(), exp_future)
    assert abs(other.mean() - exp_other) < 0.007, (other.mean(), exp_other)
    # The corrections are small, so this is also 0.2 / 0.5 / 0.3 within tolerance.
    np.testing.assert_allclose([cur.mean(), future.mean(), other.mean()], [0.2, 0.5, 0.3],
                               atol=0.01)


def _goal_fractions(idxs, goals, end, m, p_cur, p_traj):
    """Observed and exact expected fractions of goals that are the current index, a future
    index of the own trajectory, or another index, for OGBench's goal rule (current with
    p_cur; else a uniform future index with p_traj / (1 - p_cur), else a uniform index)."""
    e = end[idxs]
    at_end = idxs == e
    q = p_traj / (1 - p_cur + 1e-6)
    seen = [np.mean(goals == idxs), np.mean((goals > idxs) & (goals <= e)), np.mean((goals < idxs) | (goals > e))]
    want = [np.mean(p_cur + (1 - p_cur) * (q * at_end + (1 - q) / m)),
            np.mean((1 - p_cur) * (q * ~at_end + (1 - q) * (e - idxs) / m)),
            np.mean((1 - p_cur) * (1 - q) * (1 - (e - idxs + 1) / m))]
    return np.array(seen), np.array(want)


@pytest.mark.parametrize('env,probs', [('pointmaze-medium-navigate', (0.0, 1.0, 0.0)),
                                       ('pointmaze-medium-stitch', (0.0, 0.5, 0.5)),
                                       ('antmaze-medium-explore', (0.0, 0.0, 1.0))])
def test_actor_goal_fractions_of_each_preset(jit_sample, env, probs):
    """The actor goals and the high-level actor goals of each dataset kind's preset
    (navigate: the own trajectory's future; stitch: half future, half random; explore:
    random), within 0.007 (over 4 standard errors at 100k samples) of their exact
    probabilities; a random high-level goal's target is the low-level goal."""
    from mjx_gcrl import config
    from mjx_gcrl.config import TrainConfig
    cfg = config.presets(TrainConfig(env=env, agent='hiql'))[1]
    assert (cfg.actor_p_curgoal, cfg.actor_p_trajgoal, cfg.actor_p_randomgoal) == probs
    assert not cfg.actor_geom_sample and cfg.subgoal_steps == 25
    ds = index_dataset([201] * 100)
    end, m = np.asarray(ds.traj_end), ds.size
    b = jit_sample(jax.random.key(11), ds, BATCH, cfg)
    idxs = idx_of(b['observations'])
    p_cur, p_traj, p_rand = probs
    for key, (pc, pt) in (('actor_goals', (p_cur, p_traj)), ('high_actor_goals', (0.0, 1 - p_rand))):
        seen, want = _goal_fractions(idxs, idx_of(b[key]), end, m, pc, pt)
        np.testing.assert_allclose(seen, want, atol=0.007, err_msg=key)
        # the corrections are small: also the nominal current / future / other split
        np.testing.assert_allclose(seen, [pc, pt, 1 - pc - pt], atol=0.015, err_msg=key)
    hg, ht, low = idx_of(b['high_actor_goals']), idx_of(b['high_actor_targets']), idx_of(b['low_actor_goals'])
    np.testing.assert_array_equal(low, np.minimum(idxs + 25, end[idxs]))
    elsewhere = (hg < idxs) | (hg > end[idxs])  # only a random high-level goal lands there
    assert elsewhere.any() == (p_rand > 0)
    np.testing.assert_array_equal(ht[elsewhere], low[elsewhere])


def test_rewards_and_masks(index_ds, default_batch, jit_sample):
    b = default_batch
    success = (idx_of(b['value_goals']) == idx_of(b['observations'])).astype(np.float32)
    np.testing.assert_array_equal(b['rewards'], success - 1.0)
    np.testing.assert_array_equal(b['masks'], 1.0 - success)
    assert b['rewards'].dtype == jnp.float32 and b['masks'].dtype == jnp.float32
    b = jit_sample(jax.random.key(0), index_ds, 1000, SamplerConfig(gc_negative=False))
    success = (idx_of(b['value_goals']) == idx_of(b['observations'])).astype(np.float32)
    assert 0 < success.sum() < 1000
    np.testing.assert_array_equal(b['rewards'], success)
    np.testing.assert_array_equal(b['masks'], 1.0 - success)


def test_geometric_offsets_direct():
    k = np.asarray(data.geometric_offsets(jax.random.key(1), (BATCH,), 0.99))
    assert k.dtype == np.int32 and k.min() == 1
    assert abs(k.mean() - 100.0) < 2.0          # mean 1/p, sd ~ 100, se ~ 0.3
    assert abs((k == 1).mean() - 0.01) < 0.002  # P(K = 1) = p
    assert abs((k > 100).mean() - 0.99 ** 100) < 0.01  # P(K > k) = discount ** k
    # Tiny 1 - discount: capped, not wrapped around to negative int32.
    big = np.asarray(data.geometric_offsets(jax.random.key(2), (1000,), 1 - 1e-9))
    assert big.min() >= 1


def test_geometric_value_goals(index_ds, jit_sample):
    cfg = SamplerConfig(value_p_curgoal=0.0, value_p_trajgoal=1.0, value_p_randomgoal=0.0,
                        actor_geom_sample=True)
    b = jit_sample(jax.random.key(3), index_ds, BATCH, cfg)
    end = np.asarray(index_ds.traj_end)
    idxs = idx_of(b['observations'])
    goals = idx_of(b['value_goals'])
    e = end[idxs]
    inside = (goals >= np.minimum(idxs + 1, e)) & (goals <= e)
    # Only OGBench's 1e-6 slack in p_traj / (1 - p_cur + 1e-6) can pick a random goal.
    assert (~inside).mean() < 1e-4
    assert (goals[inside] <= e[inside]).all() and (end[goals[inside]] == e[inside]).all()
    # Where the end is far (P(K > 2000) ~ 2e-9), no clipping: offset mean is 1 / (1 - 0.99).
    far = inside & (e - idxs > 2000)
    assert far.sum() > 10_000
    off = goals[far] - idxs[far]
    assert off.min() >= 1
    assert abs(off.mean() - 100.0) < 4.0, off.mean()
    # Where the end is near, the offset is clipped to it: many goals exactly at the end.
    near = inside & (e - idxs < 10) & (e > idxs)
    assert (goals[near] == e[near]).mean() > 0.8
    # Geometric actor goals and high-level goals stay in the trajectory too.
    lo = np.minimum(idxs + 1, e)
    actor = idx_of(b['actor_goals'])
    assert ((actor >= lo) & (actor <= e)).mean() > 1 - 1e-4
    high = idx_of(b['high_actor_goals'])
    assert ((high >= lo) & (high <= e)).all()
    far = e - idxs > 2000
    assert abs((high[far] - idxs[far]).mean() - 100.0) < 4.0


def test_uniform_future_goals(index_ds, jit_sample):
    """Default actor goals: uniform over (idx, end] of the own trajectory."""
    b = jit_sample(jax.random.key(4), index_ds, BATCH, SamplerConfig())
    end = np.asarray(index_ds.traj_end)
    idxs = idx_of(b['observations'])
    goals = idx_of(b['actor_goals'])
    e = end[idxs]
    lo = np.minimum(idxs + 1, e)
    inside = (goals >= lo) & (goals <= e)
    assert (~inside).mean() < 1e-4
    span = e - lo
    long = inside & (span >= 50)
    rel = (goals[long] - lo[long]) / span[long]
    assert abs(rel.mean() - 0.5) < 0.01 and abs(np.median(rel) - 0.5) < 0.02
    assert abs((rel < 0.25).mean() - 0.25) < 0.02


def test_future_idxs_never_leave_trajectory(index_ds):
    end = index_ds.traj_end
    idxs = jnp.arange(index_ds.size)
    final = end[idxs]
    future = jax.jit(data.future_idxs, static_argnames=('geom', 'discount'))
    for geom in (True, False):
        g = np.asarray(future(jax.random.key(int(geom)), idxs, final, geom, 0.9))
        assert (g >= np.minimum(idxs + 1, final)).all() and (g <= final).all()
        assert (g > np.minimum(idxs + 1, final)).any()  # not stuck at the lower bound


def test_low_and_high_actor_goals(index_ds, default_batch, jit_sample):
    end = np.asarray(index_ds.traj_end)
    b = default_batch
    idxs = idx_of(b['observations'])
    e = end[idxs]
    np.testing.assert_array_equal(idx_of(b['low_actor_goals']), np.minimum(idxs + 25, e))
    hg = idx_of(b['high_actor_goals'])
    ht = idx_of(b['high_actor_targets'])
    # actor_p_randomgoal = 0: every high goal is a future state of the own trajectory.
    assert ((hg >= np.minimum(idxs + 1, e)) & (hg <= e)).all()
    np.testing.assert_array_equal(ht, np.minimum(idxs + 25, hg))
    assert (ht <= hg).all() and (ht >= idxs).all()
    assert (ht < hg).any() and (ht == hg).any()  # both clipped and unclipped targets occur

    cfg = SamplerConfig(subgoal_steps=10, actor_p_trajgoal=0.0, actor_p_randomgoal=1.0)
    b = jit_sample(jax.random.key(6), index_ds, BATCH, cfg)
    idxs = idx_of(b['observations'])
    e = end[idxs]
    hg = idx_of(b['high_actor_goals'])
    np.testing.assert_array_equal(idx_of(b['low_actor_goals']), np.minimum(idxs + 10, e))
    np.testing.assert_array_equal(idx_of(b['high_actor_targets']), np.minimum(idxs + 10, e))
    assert (end[hg] != e).mean() > 0.3  # random high goals land in other trajectories
    ag = idx_of(b['actor_goals'])
    assert (end[ag] != e).mean() > 0.3


def test_jit_vmap_deterministic(index_ds, jit_sample):
    cfg = SamplerConfig()
    keys = jax.random.split(jax.random.key(7), 4)
    run = jax.jit(jax.vmap(lambda k, ds: data.sample(k, ds, 256, cfg), in_axes=(0, None)))
    out = run(keys, index_ds)
    assert out['observations'].shape == (4, 256, 1)
    again = run(keys, index_ds)
    # Each vmapped row is the same as sampling that key alone.
    alone = jit_sample(keys[2], index_ds, 256, cfg)
    for k in out:
        np.testing.assert_array_equal(out[k], again[k])
        np.testing.assert_array_equal(out[k][2], alone[k])
    assert not np.array_equal(out['observations'][0], out['observations'][1])


def test_dataset_is_an_argument_not_a_constant(index_ds, jit_sample):
    """Same shapes, other contents: the jitted sampler reads the Dataset passed in."""
    a = index_ds
    b = a.replace(observations=a.observations + 100.0)
    key = jax.random.key(8)
    ba = jit_sample(key, a, 256, SamplerConfig())
    bb = jit_sample(key, b, 256, SamplerConfig())
    np.testing.assert_allclose(bb['observations'], ba['observations'] + 100.0)
    np.testing.assert_allclose(bb['value_goals'], ba['value_goals'] + 100.0)


@pytest.mark.parametrize('kwargs, pattern', [
    (dict(value_p_curgoal=0.3), r'value goal probabilities .* sum to 1.1'),
    (dict(actor_p_trajgoal=0.5), r'actor goal probabilities .* sum to 0.5'),
    (dict(value_p_curgoal=-0.1, value_p_trajgoal=1.1, value_p_randomgoal=0.0),
     r'value_p_curgoal = -0.1 is not a probability'),
    (dict(discount=1.0), r'discount = 1.0 must lie in \(0, 1\)'),
    (dict(discount=0.0), r'discount'),
    (dict(subgoal_steps=0), r'subgoal_steps = 0'),
])
def test_sampler_config_check(kwargs, pattern, index_ds):
    cfg = SamplerConfig(**kwargs)
    with pytest.raises(ValueError, match=pattern):
        cfg.check()
    with pytest.raises(ValueError, match=pattern):
        data.sample(jax.random.key(0), index_ds, 8, cfg)


def test_sampler_config_check_accepts_valid():
    assert SamplerConfig().check() == SamplerConfig()
    SamplerConfig(value_p_curgoal=0.1, value_p_trajgoal=0.6, value_p_randomgoal=0.3).check()
    SamplerConfig(actor_p_curgoal=1 / 3, actor_p_trajgoal=1 / 3, actor_p_randomgoal=1 / 3).check()
