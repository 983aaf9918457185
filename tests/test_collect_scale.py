"""Collection at scale: chunks of one compiled program, episodes that depend only on
(seed, split, index), resuming after Ctrl-C / SIGTERM / kill -9, corrupt chunks redone,
shards read like the merged file, impossible recipes refused before compiling.

The collector runs on the step-rule point maze of test_collect (no contact solver), so
each program compiles in seconds; the chunking and the keys are what is tested here, and
test_sharding's 4-device run checks the real physics over several devices. The 4-device
side here runs this file as a script in a subprocess (XLA_FLAGS must be set before jax
starts), as does the collection that is killed.
"""

import dataclasses
import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import jax
import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from test_collect import _StepRuleEnv  # noqa: E402

from mjx_gcrl import chunkstore, collect, collect_run, data, datafiles, runner, sharding  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NAME = 'pointmaze-tiny-navigate'
STEM = NAME + '-v0'
N, CHUNK = 10, 4  # 10 + 1 validation episodes x 201 steps: 3 chunks, the last one 1 episode short
STEPS = 201
QUIET = dict(log=lambda *_: None)


def _step_rule_env(monkeypatch):
    monkeypatch.setattr(collect_run, 'make_env', lambda cfg: _StepRuleEnv(cfg))


def _card(out_dir):
    with open(os.path.join(out_dir, f'{STEM}.card.json')) as f:
        return json.load(f)


def _sha(card, split=''):
    files = card['files']
    return (files.get(f'{STEM}{split}.npz') or files[f'{STEM}{split}{datafiles.INDEX_SUFFIX}'])['sha256']


@pytest.fixture(scope='module')
def reference(tmp_path_factory):
    """The uninterrupted collection of N episodes in chunks of CHUNK, with its trace count
    and progress bar output."""
    out = str(tmp_path_factory.mktemp('reference'))
    mp = pytest.MonkeyPatch()
    traces = []
    real = collect.make_collect_episodes

    def counting(env, recipe, expert=None):
        episodes = real(env, recipe, expert)

        def traced(keys):
            traces.append(keys.shape)  # runs once per trace of the chunk program
            return episodes(keys)
        return traced
    mp.setattr(collect, 'make_collect_episodes', counting)
    _step_rule_env(mp)
    import io
    err = io.StringIO()
    mp.setattr(sys, 'stderr', err)
    try:
        card = collect_run.write_dataset(NAME, out, num_episodes=N, chunk_episodes=CHUNK, progress=True, **QUIET)
    finally:
        mp.undo()
    return dict(dir=out, card=card, traces=traces, progress=err.getvalue())


def test_chunks_reuse_one_program_and_the_card_records_them(reference):
    card = reference['card']
    assert reference['traces'] == [(CHUNK, 2)], 'three chunks (the last with the validation episode) trace one program'
    ch = card['chunking']
    assert (ch['chunk_episodes'], ch['num_chunks'], ch['collected_chunks'], ch['given']) == (CHUNK, 3, 3, True)
    assert card['keys'] == collect.KEYS and card['output'] == 'npz'
    train = datafiles.load_npz(os.path.join(reference['dir'], f'{STEM}.npz'))
    val = datafiles.load_npz(os.path.join(reference['dir'], f'{STEM}-val.npz'))
    assert train['terminals'].sum() == N and val['terminals'].sum() == 1 and len(train['terminals']) == N * STEPS
    assert _sha(card) == datafiles.checksum(train) and _sha(card, '-val') == datafiles.checksum(val)
    assert sorted(os.listdir(reference['dir'])) == sorted([f'{STEM}.npz', f'{STEM}-val.npz', f'{STEM}.card.json'])
    bar = reference['progress']  # tqdm's bar: episodes done of all, the rate, the ETA
    assert '11/11' in bar and 'transitions/s' in bar and '<' in bar, bar[-300:]
    ogbench_utils = pytest.importorskip('ogbench.utils')
    ds = ogbench_utils.load_dataset(os.path.join(reference['dir'], f'{STEM}.npz'))
    assert ds['observations'].shape == (N * (STEPS - 1), 2)


def test_episodes_depend_only_on_seed_split_and_index(reference, monkeypatch):
    """The N-episode dataset is the first N episodes of a 10N one, whose chunks hold other
    episodes (the validation ones start in chunk 25, not 2); the validation episodes are
    their own stream, not the training episodes of another seed. (Another chunk size over
    other devices: test_device_count_does_not_change_the_episodes.)"""
    env = _StepRuleEnv(collect.EnvConfig(maze='tiny'))
    recipe = collect.load_recipe(NAME)
    train, val = collect.collect(recipe, env, num_episodes=10 * N, val_episodes=N, chunk_episodes=CHUNK)
    ref_train = datafiles.load_npz(os.path.join(reference['dir'], f'{STEM}.npz'))
    ref_val = datafiles.load_npz(os.path.join(reference['dir'], f'{STEM}-val.npz'))
    for k in ref_train:
        np.testing.assert_array_equal(train[k][:N * STEPS], ref_train[k], err_msg=k)
        np.testing.assert_array_equal(val[k][:STEPS], ref_val[k], err_msg=k)
    obs = train['observations'].reshape(10 * N, STEPS, 2)
    vobs = val['observations'].reshape(N, STEPS, 2)
    assert len({o.tobytes() for o in obs[:, :5]}) == 10 * N  # every episode its own
    # the validation stream: not any training episode of this seed, nor of the next ones
    other = collect.collect(recipe, env, num_episodes=N + 2, seed=1, chunk_episodes=CHUNK)['observations'].reshape(N + 2, STEPS, 2)
    firsts = {o.tobytes() for o in np.concatenate([obs, other])[:, :5]}
    assert not firsts & {o.tobytes() for o in vobs[:, :5]}


_KILL_SCRIPT_ARGS = ['--dataset', NAME, '--num-episodes', str(N), '--chunk-episodes', str(CHUNK), '--no-progress']


def _cli():
    spec = importlib.util.spec_from_file_location('_cli_collect', os.path.join(ROOT, 'collect.py'))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_kill_9_then_resume_gives_the_checksums_of_an_uninterrupted_run(reference, tmp_path, monkeypatch, capsys):
    out = tmp_path / 'out'
    partial = chunkstore.partial_dir(out, STEM)
    env = dict(os.environ, JAX_PLATFORMS='cpu', PYTHONPATH=ROOT)
    proc = subprocess.Popen([sys.executable, __file__, 'collect', '0.5'] + _KILL_SCRIPT_ARGS + ['--out-dir', str(out)],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + 120
    while not (partial / 'chunk-00001.sha256').exists():
        assert proc.poll() is None, proc.stdout.read()[-3000:]
        assert time.time() < deadline, 'the subprocess wrote no second chunk in 120 s'
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    assert not (out / f'{STEM}.npz').exists() and (partial / 'chunk-00000.npz').exists()

    _step_rule_env(monkeypatch)
    _cli().main(['--resume', str(out / NAME), '--no-progress'])
    said = capsys.readouterr().out
    assert 'resuming' in said and '2 of 3 chunks done' in said, said
    card = _card(out)
    assert card['chunking']['collected_chunks'] == 1
    assert _sha(card) == _sha(reference['card']) and _sha(card, '-val') == _sha(reference['card'], '-val')
    assert not partial.exists()


def _interrupted(out, monkeypatch, after: int):
    """A collection stopped by SIGTERM right after its chunk `after` is on disk."""
    real_put = chunkstore.ChunkStore.put

    def put(self, c, arrays):
        digest = real_put(self, c, arrays)
        if c == after:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1)  # the handler raises here
        return digest
    monkeypatch.setattr(chunkstore.ChunkStore, 'put', put)
    said = []
    with pytest.raises(KeyboardInterrupt):
        collect_run.write_dataset(NAME, str(out), num_episodes=N, chunk_episodes=CHUNK, log=said.append)
    monkeypatch.setattr(chunkstore.ChunkStore, 'put', real_put)
    assert any(f'{after + 1} of 3 chunks are on disk' in s and '--resume' in s for s in said), said
    return chunkstore.partial_dir(out, STEM)


def test_corrupt_truncated_or_unfinished_chunks_are_redone(reference, tmp_path, monkeypatch):
    _step_rule_env(monkeypatch)
    partial = _interrupted(tmp_path, monkeypatch, after=2)
    assert len(list(partial.glob('chunk-*.sha256'))) == 3 and not (tmp_path / f'{STEM}.npz').exists()
    blob = (partial / 'chunk-00000.npz').read_bytes()
    (partial / 'chunk-00000.npz').write_bytes(blob[:len(blob) // 2])   # truncated
    arrays = datafiles.load_npz(partial / 'chunk-00001.npz')
    arrays['actions'][7, 0] += 0.25                                     # other contents: still loads
    datafiles.save_npz(partial / 'chunk-00001.npz', arrays)
    (partial / '.chunk-00002.npz.0123.tmp').write_bytes(b'half')       # a write killed midway
    said = []
    card = collect_run.write_dataset(NAME, str(tmp_path), num_episodes=N, log=said.append)  # resumes by default
    assert any('chunk-00000.npz: unreadable' in s for s in said), said
    assert any('chunk-00001.npz: checksum mismatch' in s for s in said), said
    assert card['chunking']['collected_chunks'] == 2 and card['chunking']['adopted']
    assert _sha(card) == _sha(reference['card']) and _sha(card, '-val') == _sha(reference['card'], '-val')


def test_a_partial_of_other_settings_is_refused(tmp_path, monkeypatch):
    _step_rule_env(monkeypatch)
    partial = _interrupted(tmp_path, monkeypatch, after=0)
    for kwargs, field in ((dict(num_episodes=N + 1), 'num_episodes'), (dict(num_episodes=N, seed=3), 'seed'),
                          (dict(num_episodes=N, chunk_episodes=CHUNK + 1), 'chunk_episodes')):
        with pytest.raises(chunkstore.PartialMismatch, match=f'{field}: .* there, .* asked.*--resume.*--fresh'):
            collect_run.write_dataset(NAME, str(tmp_path), **kwargs, **QUIET)
    recipe = dataclasses.replace(collect.load_recipe(NAME), noise=0.25)
    with pytest.raises(chunkstore.PartialMismatch, match=r'recipe\.noise: 0\.5 there, 0\.25 asked'):
        collect_run.write_dataset(NAME, str(tmp_path), num_episodes=N, recipe=recipe, **QUIET)
    assert sorted(p.name for p in partial.glob('chunk-*')) == ['chunk-00000.npz', 'chunk-00000.sha256']


def test_shards_load_like_the_merged_file(reference, tmp_path, monkeypatch):
    _step_rule_env(monkeypatch)
    card = collect_run.write_dataset(NAME, str(tmp_path), num_episodes=N, chunk_episodes=CHUNK, output='shards', **QUIET)
    index = tmp_path / f'{STEM}{datafiles.INDEX_SUFFIX}'
    shards = card['files'][index.name]['shards']
    # whole chunks 0 and 1 are shards as they are; chunk 2 holds the last 2 training episodes
    assert [s['episodes'] for s in shards] == [4, 4, 2] and sum(s['rows'] for s in shards) == N * STEPS
    assert _sha(card) == _sha(reference['card']) and _sha(card, '-val') == _sha(reference['card'], '-val')
    assert collect_run.dataset_path(str(tmp_path), NAME) == index and not (tmp_path / f'{STEM}.npz').exists()
    ref = data.load_dataset(os.path.join(reference['dir'], f'{STEM}.npz'))
    got = data.load_dataset(index)
    for k in ('observations', 'next_observations', 'actions', 'terminals', 'traj_end'):
        np.testing.assert_array_equal(getattr(got, k), getattr(ref, k), err_msg=k)
    assert datafiles.dataset_size(index) == datafiles.dataset_size(os.path.join(reference['dir'], f'{STEM}.npz'))

    _cli().main(['--merge', str(tmp_path / NAME)])  # the one-line merge
    for split in ('', '-val'):
        merged = datafiles.load_npz(tmp_path / f'{STEM}{split}.npz')
        assert datafiles.checksum(merged) == _sha(reference['card'], split)
    ogbench_utils = pytest.importorskip('ogbench.utils')
    ds = ogbench_utils.load_dataset(str(tmp_path / f'{STEM}.npz'))
    assert ds['observations'].shape == (N * (STEPS - 1), 2)

    shard = tmp_path / shards[1]['file']
    arrays = datafiles.load_npz(shard)
    arrays['actions'][3, 0] += 0.5
    datafiles.save_npz(shard, arrays)
    with pytest.raises(data.DatasetError, match='do not match the checksum'):
        data.load_dataset(index)
    with pytest.raises(data.DatasetError, match='a shard changed'):
        datafiles.merge_shards(index, tmp_path / 'merged.npz')


def test_an_npz_splits_into_shards_that_load_like_it(reference, tmp_path):
    for split in ('', '-val'):
        shutil.copy(os.path.join(reference['dir'], f'{STEM}{split}.npz'), tmp_path)
    _cli().main(['--shard', str(tmp_path / NAME), '--shard-episodes', '3'])
    index = tmp_path / f'{STEM}{datafiles.INDEX_SUFFIX}'
    shards = datafiles.read_index(index)['shards']
    assert [s['episodes'] for s in shards] == [3, 3, 3, 1] and [s['rows'] for s in shards] == [603, 603, 603, 201]
    assert [s['file'] for s in shards][0] == f'{STEM}.shards/train-00000.npz'
    assert [s['file'] for s in datafiles.read_index(tmp_path / f'{STEM}-val{datafiles.INDEX_SUFFIX}')['shards']] == [
        f'{STEM}.shards/val-00000.npz']
    ref = data.load_dataset(os.path.join(reference['dir'], f'{STEM}.npz'))
    got = data.load_dataset(index)
    for k in ('observations', 'next_observations', 'actions', 'terminals', 'traj_end'):
        np.testing.assert_array_equal(getattr(got, k), getattr(ref, k), err_msg=k)
    merged = datafiles.merge_shards(index, tmp_path / 'back.npz')  # and back, bit for bit
    assert datafiles.checksum(datafiles.load_npz(merged)) == _sha(reference['card'])
    with pytest.raises(ValueError, match='at least 1'):
        datafiles.split_npz(tmp_path / f'{STEM}.npz', 0)
    with pytest.raises(SystemExit, match='no .*pointmaze-giant-navigate-v0.npz'):
        _cli().main(['--shard', str(tmp_path / 'pointmaze-giant-navigate')])


@pytest.mark.parametrize('change, pattern', [
    (dict(num_episodes=0), r'num_episodes = 0: must be an integer in \[1, '),
    (dict(num_episodes=-5), r'num_episodes = -5'),
    (dict(num_episodes=2.5), r'num_episodes = 2.5: must be an integer'),
    (dict(episode_steps=1), r'episode_steps = 1: must be an integer in \[2, '),
    (dict(noise=-0.1), r'noise = -0.1: .* in \[0, 10\]'),
    (dict(noise=11.0), r'noise = 11.0'),
    (dict(noise=float('nan')), r'noise = nan'),
    (dict(noise='0.5'), r"noise = '0.5'"),
    (dict(kind='wander'), r"unknown dataset kind 'wander'; one of navigate, stitch, explore"),
    (dict(maze='huge'), r"unknown maze 'huge'; one of .*medium"),
    (dict(body='snake'), r"unknown body 'snake'; one of point, ant, humanoid"),
    (dict(seed=-1), r'seed = -1'),
    (dict(colour='red'), r"unknown recipe fields \['colour'\]"),
    ('top', r"unknown card keys \['size'\]; known: \['description', 'recipe'\]"),
])
def test_impossible_cards_are_refused_before_compiling(tmp_path, monkeypatch, change, pattern):
    def no(*a, **k):
        raise AssertionError('built or compiled something before refusing')
    monkeypatch.setattr(collect_run, 'make_env', no)
    monkeypatch.setattr(collect.jax, 'jit', no)
    with open(os.path.join(collect.DATASETS_DIR, f'{NAME}.json')) as f:
        card = json.load(f)
    if change == 'top':
        card['size'] = 10
    else:
        card['recipe'].update(change)
    (tmp_path / 'cards').mkdir()
    with open(tmp_path / 'cards' / 'mine.json', 'w') as f:
        json.dump(card, f)
    with pytest.raises(ValueError, match=pattern):
        collect.load_recipe('mine', str(tmp_path / 'cards'))
    if change != 'top' and 'colour' not in change:  # the same values asked through write_dataset / the CLI
        recipe = dataclasses.replace(collect.load_recipe(NAME), **change)
        with pytest.raises(ValueError, match=pattern):
            collect_run.write_dataset(NAME, str(tmp_path), recipe=recipe, **QUIET)
    assert not (tmp_path / f'{STEM}.partial').exists()


def test_cli_refuses_a_bad_size_with_the_reason(monkeypatch):
    monkeypatch.setattr(collect_run, 'make_env', lambda cfg: pytest.fail('built an env'))
    with pytest.raises(SystemExit) as e:
        _cli().main(['--dataset', NAME, '--num-episodes', '0'])
    assert str(e.value.code).startswith('error: num_episodes = 0: must be an integer in [1, ')


def test_chunk_size_formula():
    """plan_chunks' figures by hand for the point (2-d obs and action, qpos, qvel: 32 B a
    step), balanced chunks, the 2 GiB cap, and the refusals."""
    env = _StepRuleEnv(collect.EnvConfig(maze='tiny'))
    recipe = collect.Recipe(maze='tiny', episode_steps=1001)
    state = jax.eval_shape(lambda k: env.reset_to(k, np.zeros(2), np.zeros(2)), jax.random.PRNGKey(0))
    state_bytes = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(state))
    episode = 2 * 1001 * 32 + 32 * state_bytes
    gib = 2 ** 30
    p = collect_run.plan_chunks(env, recipe, 11000, devices=1, device_bytes=4 * gib)
    assert (p.row_bytes, p.state_bytes, p.episode_bytes) == (32, state_bytes, episode)
    assert p.max_chunk == 2 * gib // episode
    k = -(-11000 // p.max_chunk)
    assert p.num_chunks == k and p.chunk_episodes == -(-11000 // k) and p.chunk_episodes * k - 11000 < k
    p4 = collect_run.plan_chunks(env, recipe, 11000, devices=4, device_bytes=4 * gib)
    assert p4.max_chunk == 4 * (2 * gib // episode) and p4.chunk_episodes % 4 == 0
    big = collect_run.plan_chunks(env, recipe, 10 ** 6, devices=8, device_bytes=80 * gib)
    assert big.max_chunk == 2 ** 31 // (1001 * 32) // 8 * 8  # the 2 GiB cap, not the memory
    small = collect_run.plan_chunks(env, recipe, 100, devices=1, device_bytes=4 * gib)
    assert (small.chunk_episodes, small.num_chunks) == (100, 1)
    # the episode length's limit: a device just too small for one 1001-step episode holds 1000 steps
    tight = 2 * episode - 1
    with pytest.raises(ValueError, match=r'episode_steps = 1001: one episode takes .* at most 1000 steps fit'):
        collect_run.plan_chunks(env, recipe, 100, device_bytes=tight)
    assert collect_run.plan_chunks(env, dataclasses.replace(recipe, episode_steps=1000), 100, device_bytes=tight).max_chunk == 1
    with pytest.raises(ValueError, match=rf'chunk_episodes = 20000: 20000 episodes per device .* at most {4 * gib // episode} fit'):
        collect_run.plan_chunks(env, recipe, 11000, chunk_episodes=20000, device_bytes=4 * gib)
    assert collect_run.plan_chunks(env, recipe, 11000, chunk_episodes=4 * gib // episode, device_bytes=4 * gib).given
    with pytest.raises(ValueError, match='chunk_episodes = 0'):
        collect_run.plan_chunks(env, recipe, 11000, chunk_episodes=0, device_bytes=4 * gib)


def test_a_dataset_that_does_not_fit_the_device_is_refused_before_any_work(reference, monkeypatch):
    """32 B per point transition (2 x 2-d obs, 2-d action, float32 terminal, int32 end), 272
    per ant one; a device too small for the N x 200 transitions is refused with the figures,
    before the dataset is read or anything is built."""
    assert data.bytes_per_transition(2, 2) == 4 * (2 + 2 + 2) + 8 == 32
    assert data.bytes_per_transition(29, 8) == 4 * (29 + 29 + 8) + 8 == 272
    path = os.path.join(reference['dir'], f'{STEM}.npz')
    assert datafiles.dataset_size(path) == dict(rows=N * STEPS, transitions=N * (STEPS - 1), obs_dim=2, act_dim=2)
    fits = int(np.ceil(N * (STEPS - 1) * 32 / data.DATASET_DEVICE_FRACTION))
    monkeypatch.setattr(sharding, 'device_memory', lambda device=None: fits)
    runner.check_dataset_fits(path, **QUIET)
    monkeypatch.setattr(sharding, 'device_memory', lambda device=None: fits - 64)
    monkeypatch.setattr(data, 'load_dataset', lambda *a: pytest.fail('read the dataset'))
    monkeypatch.setattr(runner, 'trainer_for', lambda *a: pytest.fail('built a trainer'))
    from mjx_gcrl.config import TrainConfig
    cfg = TrainConfig(env=NAME, dataset_dir=reference['dir'], run_dir=str(reference['dir'] + '-run'), progress=False)
    with pytest.raises(data.DatasetError, match=rf'{N * (STEPS - 1):,} transitions x 32 B .* at most '
                                                rf'{N * (STEPS - 1) - 2:,} transitions fit'):
        runner.train_run(cfg, **QUIET)


def test_device_count_does_not_change_the_episodes(reference, tmp_path):
    """Chunks of 8 split over 3 of 4 CPU devices (padded to 9) write the files of one device's chunks of 4."""
    env = dict(os.environ, XLA_FLAGS='--xla_force_host_platform_device_count=4', JAX_PLATFORMS='cpu', PYTHONPATH=ROOT)
    out = tmp_path / 'four'
    proc = subprocess.run([sys.executable, __file__, 'devices', str(out)], env=env, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    seen = json.loads(proc.stdout.strip().splitlines()[-1])
    assert seen['devices'] == 4 and seen['split'] == [[3, 3]]  # each chunk's arrays sat on 3 devices, 3 episodes each
    card = _card(out)
    assert (card['chunking']['chunk_episodes'], card['chunking']['devices']) == (8, 3)
    assert _sha(card) == _sha(reference['card']) and _sha(card, '-val') == _sha(reference['card'], '-val')


def _script_main(argv):
    """Subprocess side: 'collect SLEEP ARGS...' runs collect.py's main on the step-rule env,
    sleeping SLEEP s after each chunk is written; 'devices OUT' collects over 3 of 4 devices."""
    jax.config.update('jax_compilation_cache_dir', os.environ.get('MJX_GCRL_TEST_CACHE') or os.path.join(
        __import__('tempfile').gettempdir(), 'mjx_gcrl_jax_cache'))
    jax.config.update('jax_persistent_cache_min_compile_time_secs', 1.0)
    jax.config.update('jax_persistent_cache_min_entry_size_bytes', 0)
    collect_run.make_env = lambda cfg: _StepRuleEnv(cfg)
    if argv[0] == 'collect':
        real_put, pause = chunkstore.ChunkStore.put, float(argv[1])

        def put(self, c, arrays):
            digest = real_put(self, c, arrays)
            time.sleep(pause)
            return digest
        chunkstore.ChunkStore.put = put
        _cli().main(argv[2:])
        return
    split = []
    real_to_host = collect.sharding.to_host

    def spy(tree):
        leaf = jax.tree.leaves(tree)[0]
        split.append([len(leaf.sharding.device_set), leaf.addressable_shards[0].data.shape[0]])
        return real_to_host(tree)
    collect.sharding.to_host = spy
    collect_run.write_dataset(NAME, argv[1], num_episodes=N, chunk_episodes=8, devices=3, **QUIET)
    print(json.dumps(dict(devices=jax.device_count(), split=sorted(map(list, {tuple(s) for s in split})))))


if __name__ == '__main__':
    _script_main(sys.argv[1:])
