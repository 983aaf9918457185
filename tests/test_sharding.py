"""Sharded runs give the numbers of unsharded ones, and really are split over devices.

XLA_FLAGS must be set before jax starts, and the test workers have already started it with
one CPU device, so the 4-device side runs this file as a script in a subprocess: it
computes the same programs on a mesh of 4 and a mesh of 1, and prints what the tests
compare. The config-level checks run in the worker.
"""

import dataclasses
import json
import os
import subprocess
import sys
import time
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from mjx_gcrl import config, sharding
from mjx_gcrl.config import TrainConfig

SMALL = dict(env='pointmaze-tiny-navigate', agent='gcivl', seeds=4, train_steps=10, log_interval=10,
             eval_interval=10, batch_size=64, hidden_dims=(16,), eval_episodes=2, eval_episode_length=20,
             progress=False)
N_DEV = 4


def _max_diff(a, b):
    return max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def _split(tree):
    """(device counts, rows per shard) over the leaves of a tree of global arrays."""
    leaves = jax.tree.leaves(tree)
    return (sorted({len(x.sharding.device_set) for x in leaves}),
            sorted({x.addressable_shards[0].data.shape[0] for x in leaves}))


@struct.dataclass
class _StubState:
    obs: jax.Array
    goal_obs: jax.Array
    t: jax.Array
    done: jax.Array


class _PointStub:
    """Stands in for MazeEnv in the evaluation checks: a point that moves 0.2 a per step and
    succeeds within 0.5 of its goal. Placement does not depend on the physics, and every
    program holding the MJX step costs about a minute of CPU compile (collection below
    keeps the real env)."""

    def __init__(self, episode_length: int = 20):
        self.cfg = types.SimpleNamespace(episode_length=episode_length)
        self.num_tasks = 5
        self.starts = jnp.zeros((5, 2))
        self.goals = jnp.asarray([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0], [0.0, -1.0], [4.0, 4.0]])

    def reset(self, key, task):
        obs = self.starts[task] + 0.1 * jax.random.normal(key, (2,))
        return _StubState(obs=obs, goal_obs=self.goals[task], t=jnp.zeros((), jnp.int32), done=jnp.zeros((), bool))

    def step(self, state, action):
        obs = state.obs + 0.2 * jnp.clip(action, -1, 1)
        return state.replace(obs=obs, t=state.t + 1, done=jnp.linalg.norm(obs - state.goal_obs) < 0.5)


def _compiled(fn, *args):
    """(compiled program, its per-device flops): one compile serves the call and the cost."""
    compiled = jax.jit(fn).lower(*args).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return compiled, float(cost['flops'])


def _four_devices(dataset_dir: str) -> dict:
    """Runs in the subprocess with 4 host devices."""

    from mjx_gcrl import collect, data, datafiles, evaluate
    from mjx_gcrl.env import EnvConfig, PointMazeEnv
    from mjx_gcrl.trainer import Trainer, eval_keys, seed_keys

    assert jax.device_count() == N_DEV, jax.devices()
    out, t0 = {'seconds': {}}, time.perf_counter()
    cfg = TrainConfig(dataset_dir=dataset_dir, devices=N_DEV, **SMALL)
    ds = data.load_dataset(os.path.join(dataset_dir, 'pointmaze-tiny-navigate-v0.npz'))

    # trainer: 4 seeds on 4 devices vs on 1
    res = {}
    for n in (N_DEV, 1):
        tr = Trainer(dataclasses.replace(cfg, devices=n))
        keys, dsn = tr.place(seed_keys(cfg), ds)
        states = tr.init(keys, None)
        chunk = tr.run_chunk.lower(states, dsn).compile()
        res[n] = (tr, keys, dsn) + chunk(states, dsn) + (chunk.as_text(),)
    (tr4, k4, d4, s4, m4, hlo), (tr1, k1, _, s1, m1, _) = res[N_DEV], res[1]
    out['mesh_sizes'] = [tr4.mesh.size, tr1.mesh.size]
    out['state_split'], out['metrics_split'] = _split(s4), _split(m4)
    out['dataset_split'] = _split(d4)
    out['params_diff'] = _max_diff(s4.agent.params, s1.agent.params)
    out['metrics_diff'] = _max_diff(m4, m1)
    out['chunk_collectives'] = sorted({op for op in ('all-reduce', 'all-gather', 'all-to-all', 'collective-permute')
                                       if op + '(' in hlo or op + '-start(' in hlo})

    out['seconds']['trainer'] = round(time.perf_counter() - t0)
    # the trainer's evaluation (vmapped over seeds) of the same states on both meshes
    stub = _PointStub()
    for tr in (tr4, tr1):
        tr._eval = evaluate.make_evaluate(stub, cfg.eval_episodes)
    ev4 = tr4.evaluate(sharding.put_spread(sharding.to_host(s1), tr4.mesh), eval_keys(k4, 10))
    ev1 = tr1.evaluate(s1, eval_keys(k1, 10))
    out['eval_split'] = _split(ev4)
    out['eval_diff'] = _max_diff(ev4, ev1)

    # the evaluator of one policy: 5 tasks x 3 episodes = 15, padded to 16 over 4 devices
    def toward_goal(obs, goal, key):
        return (goal - obs) / (jnp.linalg.norm(goal - obs) + 1e-6)
    key = jax.random.PRNGKey(3)
    one = {}
    for n in (N_DEV, 1):
        ev = evaluate.make_evaluate(stub, 3, mesh=sharding.make_mesh(n))
        compiled, flops = _compiled(lambda k, ev=ev: ev(toward_goal, k), key)
        one[n] = jax.device_get(compiled(key)), flops
    out['policy_eval'] = [one[n][0]['per_task'].tolist() for n in (N_DEV, 1)]
    out['policy_eval_diff'] = _max_diff(one[N_DEV][0], one[1][0])
    out['policy_eval_flops'] = [one[n][1] for n in (N_DEV, 1)]

    out['seconds']['evaluation'] = round(time.perf_counter() - t0) - out['seconds']['trainer']
    # collection in MJX: the fixture's 40 + 4 episodes again, over 3 of the 4 devices (padded
    # to 45), against the files the 1-device test worker wrote; to_host sees the split arrays
    seen = []
    real_to_host = collect.sharding.to_host
    def spy(tree):
        seen.append(_split(tree))
        return real_to_host(tree)
    collect.sharding.to_host = spy
    recipe = collect.load_recipe('pointmaze-tiny-navigate')
    train, val = collect.collect(recipe, PointMazeEnv(EnvConfig(body='point', maze='tiny')), 40, val_episodes=4,
                                 mesh=sharding.make_mesh(3))
    collect.sharding.to_host = real_to_host
    stem = os.path.join(dataset_dir, 'pointmaze-tiny-navigate-v0')
    ref_train, ref_val = datafiles.load_npz(stem + '.npz'), datafiles.load_npz(stem + '-val.npz')
    out['collect_split'] = seen
    out['collect_shapes'] = [list(train['observations'].shape), list(val['observations'].shape)]
    out['collect_diff'] = max(_max_diff([got[k] for k in sorted(ref)], [ref[k] for k in sorted(ref)])
                              for got, ref in ((train, ref_train), (val, ref_val)))
    out['seconds']['total'] = round(time.perf_counter() - t0)
    return out


def test_four_devices_give_the_numbers_of_one(tiny_dataset_dir, tmp_path):
    """One test, so that pytest-xdist runs the subprocess once (a module fixture would run
    once per worker)."""
    path = tmp_path / 'out.json'
    env = dict(os.environ, XLA_FLAGS=f'--xla_force_host_platform_device_count={N_DEV}', JAX_PLATFORMS='cpu',
               PYTHONPATH=os.pathsep.join([os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                           os.environ.get('PYTHONPATH', '')]))
    proc = subprocess.run([sys.executable, __file__, tiny_dataset_dir, str(path)], env=env, capture_output=True,
                          text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    four = json.loads(path.read_text())
    print('4-device subprocess seconds:', four['seconds'])

    # trainer: 4 seeds, one per device, each trained without communication; dataset copied whole
    assert four['mesh_sizes'] == [N_DEV, 1]
    assert four['state_split'] == [[N_DEV], [1]] and four['metrics_split'] == [[N_DEV], [1]]
    assert four['dataset_split'][0] == [N_DEV] and four['dataset_split'][1] != [1]
    assert four['chunk_collectives'] == [], 'each device trains its own seeds: no communication'
    assert four['params_diff'] < 1e-5 and four['metrics_diff'] < 1e-4, four

    # evaluation: the trainer's (split by seed) and the one-policy evaluator's (split by episode)
    assert four['eval_split'] == [[N_DEV], [1]]
    assert four['eval_diff'] == 0.0
    per_task4, per_task1 = four['policy_eval']
    assert per_task4 == per_task1 and four['policy_eval_diff'] == 0.0
    assert per_task4 == [1.0, 1.0, 1.0, 1.0, 0.0]  # 4 goals in reach within 20 steps, one not: results mean something
    f4, f1 = four['policy_eval_flops']  # per device: 4 of 16 padded episodes vs 15
    assert f4 < 0.4 * f1, (f4, f1)

    # collection: 44 episodes padded to 45 over 3 of the 4 devices, equal to the worker's files
    assert four['collect_split'] == [[[3], [15]]]
    assert four['collect_shapes'] == [[40 * 201, 2], [4 * 201, 2]]
    assert four['collect_diff'] < 1e-5, four  # float rounding of a different per-device batch


def test_devices_are_checked_before_compiling(monkeypatch):
    monkeypatch.setattr(sharding.jax, 'device_count', lambda: 4)
    assert sharding.mesh_size(0) == 4 and sharding.mesh_size(0, seeds=8) == 4
    assert sharding.mesh_size(0, seeds=6) == 3 and sharding.mesh_size(0, seeds=1) == 1  # 0: the most that divide
    assert sharding.mesh_size(2, seeds=6) == 2
    with pytest.raises(ValueError, match=r'seeds \(3\) must be a multiple of devices \(2\).*--seeds 4'):
        config.check(TrainConfig(seeds=3, devices=2))
    with pytest.raises(ValueError, match='devices=5 but only 4 device'):
        config.check(TrainConfig(seeds=5, devices=5))
    with pytest.raises(ValueError, match='devices must be >= 0'):
        config.check(TrainConfig(devices=-1))


if __name__ == '__main__':
    os.environ.setdefault('JAX_PLATFORMS', 'cpu')
    _cache = os.environ.get('MJX_GCRL_TEST_CACHE') or os.path.join(__import__('tempfile').gettempdir(),
                                                                     'mjx_gcrl_jax_cache')
    jax.config.update('jax_compilation_cache_dir', _cache)
    jax.config.update('jax_persistent_cache_min_compile_time_secs', 1.0)
    jax.config.update('jax_persistent_cache_min_entry_size_bytes', 0)
    result = _four_devices(sys.argv[1])
    with open(sys.argv[2], 'w') as f:
        json.dump(result, f)
