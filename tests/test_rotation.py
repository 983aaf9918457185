"""Training on a sharded dataset's shards in rotation (--shard-rotation): every group in
order at its update counts, one group equal to the whole dataset on the device, resume
mid-group equal to an uninterrupted run, padding never sampled, bad settings refused
before anything compiles.

The shards are the tiny maze's 40 episodes cut into files by hand (datafiles' index
format), 15 + 15 + 10 episodes: the last group is padded to the others' size."""

import dataclasses
import json
import os
import shutil
import signal

import jax
import numpy as np
import orbax.checkpoint as ocp
import pytest

from conftest import cheap_evaluation
from mjx_gcrl import config, data, datafiles, rotation, runner, sharding
from mjx_gcrl.config import TrainConfig
from mjx_gcrl.trainer import trainer_for

STEM = 'pointmaze-tiny-navigate-v0'
EPISODES = (15, 15, 10)
QUIET = dict(log=lambda *_: None)
CFG = dict(env='pointmaze-tiny-navigate', agent='gcivl', seeds=2, batch_size=64, hidden_dims=(32, 32),
           eval_episodes=2, eval_episode_length=30, progress=False, train_steps=80, log_interval=10,
           eval_interval=40)


def _write_shards(arrays: dict, out_dir: str, shard_episodes: int) -> list:
    """`arrays` as the shards `datafiles.split_npz` makes (`shard_episodes` episodes each) in
    out_dir, the .npz itself removed. Returns each shard's transitions (data.transitions_from_arrays)."""
    npz = os.path.join(out_dir, f'{STEM}.npz')
    datafiles.save_npz(npz, arrays)
    index = datafiles.split_npz(npz, shard_episodes)
    os.remove(npz)
    return [data.transitions_from_arrays(datafiles.load_shard(s)) for s in datafiles.read_index(index)['shards']]


@pytest.fixture(scope='module')
def sharded(tiny_dataset_dir, tmp_path_factory):
    """'three': the 40 episodes as shards of EPISODES; 'one': the first 15 as one shard, and
    'npz' those 15 as one .npz (every padded group, the one shard and the .npz hold 15 x 200
    transitions, so the training programs are the same shapes and compile once)."""
    arrays = datafiles.load_npz(os.path.join(tiny_dataset_dir, f'{STEM}.npz'))
    rows = np.flatnonzero(arrays['terminals'])[EPISODES[0] - 1] + 1
    first = {k: v[:rows] for k, v in arrays.items()}
    out = {}
    for name, part in (('three', arrays), ('one', first)):
        d = str(tmp_path_factory.mktemp(name))
        out[name] = dict(dir=d, parts=_write_shards(part, d, EPISODES[0]))
    assert [len(p['observations']) for p in out['three']['parts']] == [15 * 200, 15 * 200, 10 * 200]
    out['npz'] = dict(dir=str(tmp_path_factory.mktemp('npz')))
    datafiles.save_npz(os.path.join(out['npz']['dir'], f'{STEM}.npz'), first)
    return out


def _params(run_dir: str, step: int):
    m = ocp.CheckpointManager(os.path.join(run_dir, 'checkpoints'), item_handlers=ocp.StandardCheckpointHandler())
    return jax.tree.leaves(m.restore(step, args=ocp.args.StandardRestore())['agent']['params'])


def _read(d, f):
    with open(os.path.join(d, f)) as fh:
        return fh.read()


def _spy_calls(monkeypatch, cfg, obs_dim=2, act_dim=2):
    """Records (update count, group) of every call of the run's rotation program, the group
    found from the dataset it was handed, and the ShardRotations made."""
    tr = trainer_for(cfg, obs_dim, act_dim)
    real, calls = tr.run_rotation, []

    def spy(states, ds):
        calls.append((int(states.step[0]), ds))
        return real(states, ds)
    monkeypatch.setattr(tr, 'run_rotation', spy)
    made = []

    class Recorded(rotation.ShardRotation):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            made.append(self)
    monkeypatch.setattr(rotation, 'ShardRotation', Recorded)
    return calls, made


def _group_of(ds, parts) -> int:
    """Which shard the device dataset `ds` holds (its valid rows equal to that shard's
    transitions, its padding rows the padding's)."""
    n = int(ds.valid)
    got = {k: np.asarray(getattr(ds, k)) for k in ('observations', 'actions', 'traj_end', 'terminals')}
    assert got['observations'].shape[0] == max(len(p['terminals']) for p in parts)
    assert (got['traj_end'][n:] == np.arange(n, len(got['traj_end']))).all() and (got['terminals'][n:] == 1).all()
    hits = [g for g, p in enumerate(parts) if len(p['terminals']) == n
            and all(np.array_equal(got[k][:n], p[k]) for k in got)]
    assert len(hits) == 1, hits
    return hits[0]


@pytest.fixture(scope='module')
def full_run(sharded, tmp_path_factory):
    """80 updates, 20 per shard (a chunk is 10), uninterrupted, with every call recorded."""
    cfg = TrainConfig(**CFG, shard_rotation=20, dataset_dir=sharded['three']['dir'])
    run_dir = str(tmp_path_factory.mktemp('full'))
    with cheap_evaluation(), pytest.MonkeyPatch.context() as mp:
        calls, made = _spy_calls(mp, cfg)
        res = runner.train_run(dataclasses.replace(cfg, run_dir=run_dir), **QUIET)
    return dict(cfg=cfg, dir=run_dir, res=res, calls=[(s, _group_of(ds, sharded['three']['parts'])) for s, ds in calls],
                loads=made[0].loads)


def test_rotation_visits_every_shard_in_order(full_run):
    assert full_run['calls'] == [(0, 0), (10, 0), (20, 1), (30, 1), (40, 2), (50, 2), (60, 0), (70, 0)]
    # each visit copies its group once, while the group before trains; none after the run's last switch
    assert full_run['loads'] == [0, 1, 2, 0]
    assert full_run['res']['step'] == 80 and all(0 < x < 1 for x in full_run['res']['per_seed'])


def test_resume_mid_group_equals_the_uninterrupted_run(full_run, sharded, tmp_path, monkeypatch):
    """SIGTERM while the chunk of updates 30-40 runs: the state after 30 (group 1, 10
    updates into its 20) is checkpointed with that position; the resumed run continues on
    group 1 at update 30 and ends with the uninterrupted run's numbers and parameters."""
    cfg = full_run['cfg']
    real_wait, waits = runner.wait_ready, []

    def wait_then_signal(tree, poll_s=0.01):
        waits.append(1)
        if len(waits) == 4:  # the fourth chunk is in flight
            os.kill(os.getpid(), signal.SIGTERM)
        return real_wait(tree, poll_s)
    cut = str(tmp_path / 'cut')
    with cheap_evaluation():
        monkeypatch.setattr(runner, 'wait_ready', wait_then_signal)
        with pytest.raises(KeyboardInterrupt):
            runner.train_run(dataclasses.replace(cfg, run_dir=cut), **QUIET)
        monkeypatch.setattr(runner, 'wait_ready', real_wait)
        from mjx_gcrl.checkpoint import Checkpoints
        ckpt = Checkpoints(os.path.join(cut, 'checkpoints'))
        assert ckpt.latest_step() == 30
        saved = ckpt.metadata(30)['rotation']
        ckpt.close()
        assert (saved['group'], saved['into'], saved['groups'], saved['updates']) == (1, 10, 3, 20)
        calls, _ = _spy_calls(monkeypatch, cfg)
        resumed = runner.train_run(TrainConfig(resume=cut, progress=False), **QUIET)
        from mjx_gcrl.evaluate_run import evaluate_run  # eval.py's restore, templated on one group
        assert evaluate_run(cut)['per_seed'] == full_run['res']['per_seed']
    assert [(s, _group_of(ds, sharded['three']['parts'])) for s, ds in calls] == full_run['calls'][3:]
    assert resumed['per_seed'] == full_run['res']['per_seed']
    for f in ('metrics.csv', 'eval.csv'):
        assert _read(cut, f) == _read(full_run['dir'], f)
    for a, b in zip(_params(cut, 80), _params(full_run['dir'], 80)):
        np.testing.assert_array_equal(a, b)


def test_a_refused_resume_closes_its_checkpoint_manager(full_run, sharded, tmp_path, opened_checkpoints):
    """A resume refused after the run's checkpoint manager is open (its checkpoint's rotation
    position is another dataset's: the run's config now names the one-shard copy) closes
    that manager on the way out, so its threads do not outlive the refusal."""
    moved = tmp_path / 'moved'
    shutil.copytree(full_run['dir'], moved)
    saved = json.loads((moved / 'config.json').read_text())
    saved['train']['dataset_dir'] = sharded['one']['dir']
    (moved / 'config.json').write_text(json.dumps(saved))
    with pytest.raises(ValueError, match=r'another rotation \(.*groups: 3 there, 1 here'):
        runner.train_run(TrainConfig(resume=str(moved), progress=False), **QUIET)
    assert len(opened_checkpoints) == 1 and opened_checkpoints[0].closed


def test_one_shard_rotation_equals_the_plain_run(sharded, tmp_path):
    """One shard in rotation gives the parameters of the plain run on the same episodes as
    one .npz, and its metrics: 10 updates per shard in chunks of 20, two calls a chunk
    whose metrics are averaged."""
    base = dict(CFG, train_steps=40, log_interval=20, eval_interval=40)
    with cheap_evaluation():
        plain = runner.train_run(TrainConfig(**base, dataset_dir=sharded['npz']['dir'], run_dir=str(tmp_path / 'plain')),
                                 **QUIET)
        rot = runner.train_run(TrainConfig(**base, dataset_dir=sharded['one']['dir'], shard_rotation=10,
                                           run_dir=str(tmp_path / 'rot')), **QUIET)
    for a, b in zip(_params(str(tmp_path / 'plain'), 40), _params(str(tmp_path / 'rot'), 40)):
        np.testing.assert_array_equal(a, b)
    assert rot['per_seed'] == plain['per_seed']
    got, want = (np.loadtxt(tmp_path / d / 'metrics.csv', delimiter=',', skiprows=1) for d in ('rot', 'plain'))
    assert got.shape == want.shape == (4, len(_read(str(tmp_path / 'rot'), 'metrics.csv').split('\n')[0].split(',')))
    np.testing.assert_allclose(got, want, rtol=1e-5)


def test_padded_groups_are_never_sampled_and_goals_stay_in_their_trajectory(sharded):
    """The sampler on the smallest shard padded to the largest: row indices and random goals
    below `valid`, trajectory goals (value, actor, and HIQL's low- and high-level ones) in
    the trajectory of their row; with half the goals random, as the stitch datasets draw."""
    parts = sharded['three']['parts']
    t = data.pad_transitions(parts[2], max(len(p['terminals']) for p in parts))
    ds = data.Dataset(**{k: jax.numpy.asarray(v) for k, v in t.items()})
    n = int(ds.valid)
    assert n == 10 * 200 < ds.size == 15 * 200
    cfg = data.SamplerConfig(actor_p_trajgoal=0.5, actor_p_randomgoal=0.5)
    ix = jax.device_get(jax.jit(jax.vmap(lambda k: data.sample_idxs(k, ds, 512, cfg)))(
        jax.random.split(jax.random.PRNGKey(0), 16)))
    end = t['traj_end'][ix['idxs']]
    assert (ix['idxs'] < n).all() and ix['idxs'].max() >= n - 100  # the whole valid range, no more
    start = end - 199  # every tiny episode is 200 transitions
    for k in ('value_goals', 'actor_goals', 'high_actor_goals'):
        assert (ix[k] >= 0).all() and (ix[k] < n).all(), k
    for k in ('low_actor_goals', 'high_actor_targets'):
        assert ((ix[k] >= ix['idxs']) & (ix[k] <= end)).all(), k
    in_traj = (ix['actor_goals'] >= start) & (ix['actor_goals'] <= end)
    assert 0.4 < in_traj.mean() < 0.7  # half trajectory goals, half random (a few land in the own trajectory)


def _index(sharded, name='three'):
    return os.path.join(sharded[name]['dir'], STEM + datafiles.INDEX_SUFFIX)


@pytest.mark.parametrize('over, pattern', [
    (dict(shard_rotation=15), r'shard_rotation \(15 updates per shard group\) and the updates per compiled chunk, '
                              r'min\(log_interval, eval_interval, train_steps\) = 10, must divide one another.*'
                              r'--shard-rotation 20 or 10, or a --log-interval that divides 15'),
    (dict(shard_rotation=0), r"shard_rotation must be a number of updates >= 1, 'auto' or None, got 0"),
    (dict(shard_rotation=20, shard_group=0), r'shard_group must be >= 1'),
    (dict(shard_group=2), r'shard_group \(2\) .*--shard-rotation, which is off'),
])
def test_bad_rotation_settings_are_refused(over, pattern):
    with pytest.raises(ValueError, match=pattern):
        config.check(TrainConfig(**dict(CFG, **over)))


def test_rotation_presets():
    assert config.rotation_updates(TrainConfig(**CFG, shard_rotation='auto')) == 1000
    assert config.rotation_updates(TrainConfig(**CFG)) is None
    assert config.ROTATION_PRESET['humanoid'] == 4000
    # 1000 updates per group within the default chunks of 5000: five calls of 1000
    cfg = TrainConfig(shard_rotation='auto')
    assert config.check(cfg) and (config.chunk_steps(cfg), config.rotation_call_steps(cfg)) == (5000, 1000)
    assert config.from_json(config.to_json(cfg)).shard_rotation == 'auto'


def test_rotation_is_refused_before_anything_is_loaded_or_compiled(sharded, tiny_dataset_dir, tmp_path, monkeypatch):
    """A single .npz in rotation; resident groups that do not fit (the whole dataset need
    not); a whole dataset that does not fit is told of rotation; a checkpoint of another
    rotation."""
    monkeypatch.setattr(data, 'load_dataset', lambda *a: pytest.fail('read the dataset'))
    monkeypatch.setattr(runner, 'trainer_for', lambda *a: pytest.fail('built a trainer'))
    monkeypatch.setattr(rotation.ShardRotation, '_load', lambda *a: pytest.fail('loaded a group'))
    run = lambda d, **k: runner.train_run(TrainConfig(**CFG, dataset_dir=d, run_dir=str(tmp_path / 'run'), **k), **QUIET)  # noqa: E731
    with pytest.raises(data.DatasetError, match=r'--shard-rotation trains on the shards of a sharded dataset, and '
                                                r'.*\.npz is a single \.npz\. Write it as shards .*--output shards'):
        run(tiny_dataset_dir, shard_rotation=20)
    groups = 2 * 15 * 200 * 32  # bytes of the two resident groups, the largest group's size each
    monkeypatch.setattr(sharding, 'device_memory', lambda device=None: int(groups / data.DATASET_DEVICE_FRACTION) - 64)
    with pytest.raises(data.DatasetError, match=r'under --shard-rotation does not fit on the device: 2 x 3,000 '
                                                r'transitions x 32 B .*--shard-group, now 1'):
        run(sharded['three']['dir'], shard_rotation=20)
    monkeypatch.setattr(sharding, 'device_memory', lambda device=None: int(groups / data.DATASET_DEVICE_FRACTION) + 64)
    plan = rotation.make_plan(_index(sharded), TrainConfig(**CFG, shard_rotation=20))
    runner.check_dataset_fits(_index(sharded), plan=plan, **QUIET)  # 8,000 transitions would not fit; 6,000 do
    with pytest.raises(data.DatasetError, match=r'8,000 transitions x 32 B .*--shard-rotation auto'):
        runner.check_dataset_fits(_index(sharded), **QUIET)
    # a checkpoint's position is checked against the schedule and the dataset
    assert plan.resume(plan.metadata(plan.position(50)), 50) == rotation.Position(2, 10)
    other = plan.metadata(plan.position(50))
    other['rotation'].update(groups=4, sha256='0' * 64)
    with pytest.raises(ValueError, match=r'another rotation \(groups: 4 there, 3 here; sha256: .*changed since'):
        plan.resume(other, 50)
    with pytest.raises(ValueError, match='no shard rotation position'):
        plan.resume({}, 50)
    # a truncated last shard, or one whose rows differ from its index, is found at the start
    bad = tmp_path / 'bad'
    shutil.copytree(sharded['three']['dir'], bad)
    last = bad / f'{STEM}.shards' / 'train-00002.npz'
    last.write_bytes(last.read_bytes()[:1000])
    with pytest.raises(data.DatasetError, match=r'train-00002\.npz.* cannot be read .*truncated'):
        run(str(bad), shard_rotation=20)
    first = bad / f'{STEM}.shards' / 'train-00000.npz'
    shutil.copy(bad / f'{STEM}.shards' / 'train-00001.npz', last)
    arrays = datafiles.load_npz(first)
    datafiles.save_npz(first, {k: v[:201] for k, v in arrays.items()})
    with pytest.raises(data.DatasetError, match=r"train-00000\.npz.*'actions' is \(201, 2\), its index says "
                                                r"\(3015, 2\)\. Regenerate it with `python collect.py --dataset "
                                                r"pointmaze-tiny-navigate-v0`"):
        run(str(bad), shard_rotation=20)


def test_geometry_spans_every_group(sharded, monkeypatch):
    """A speed profile's wall-distance range is the whole dataset's, read group by group
    (a resumed run's template reads one group: the checkpoint holds the range)."""
    from mjx_gcrl.trainer import Trainer
    cfg = TrainConfig(**dict(CFG, agent='pi-gcivl'), eikonal_speed='linear', shard_rotation=20,
                      dataset_dir=sharded['three']['dir'])
    tr = Trainer(cfg)
    plan = rotation.make_plan(_index(sharded), cfg)
    rot = rotation.ShardRotation(plan, tr, cfg.train_steps, 0, plan.position(0), **QUIET)
    try:
        got = rot.geometry()
        read, real = [], plan.host_group
        monkeypatch.setattr(rotation.Plan, 'host_group', lambda self, g, verify=True: read.append(g) or real(g, verify))
        rot.geometry(template=True)
    finally:
        rot.close()
    want = tr.geometry(data.load_dataset(_index(sharded)))
    assert (float(got.d_min), float(got.d_max)) == (float(want.d_min), float(want.d_max))
    assert read == [0]
