"""The HLO accounting behind bench/profile_train.py, on hand-written HLO, and bench config specs."""

import numpy as np

from bench.common import hlo_index

MODULE = '''HloModule m

%cond_known (p: (s32[], f32[4])) -> pred[] {
  %p = (s32[], f32[4]) parameter(0)
  ROOT %c = pred[] fusion(%p), kind=kLoop, calls=%f0
}

%body_known (p: (s32[], f32[4])) -> (s32[], f32[4]) {
  %p = (s32[], f32[4]) parameter(0)
  ROOT %k = (s32[], f32[4]) fusion(%p), kind=kLoop, calls=%f1
}

%cond_data (p: (s32[], f32[4])) -> pred[] {
  %p = (s32[], f32[4]) parameter(0)
  ROOT %c = pred[] fusion(%p), kind=kLoop, calls=%f2
}

%body_data (p: (s32[], f32[4])) -> (s32[], f32[4]) {
  %p = (s32[], f32[4]) parameter(0)
  %a = f32[4]{0} fusion(%p), kind=kLoop, calls=%f3
  %w = (s32[], f32[4]) while(%p), condition=%cond_known, body=%body_known, backend_config={"known_trip_count":{"n":"3"}}
  ROOT %b = (s32[], f32[4]) custom-call(%w, %a), custom_call_target="gemm"
}

ENTRY %main (x: (s32[], f32[4])) -> (s32[], f32[4]) {
  %x = (s32[], f32[4]) parameter(0)
  %input_add_reduce_fusion.8 = f32[4]{0} fusion(%x), kind=kInput, calls=%f4
  %w2 = (s32[], f32[4]) while(%x), condition=%cond_data, body=%body_data
  ROOT %out = (s32[], f32[4]) copy(%w2)
}
'''


def test_kernel_names():
    index = hlo_index(MODULE)
    # a GPU trace names the kernel of fusion instruction `x.8` as `x_8`
    assert index['input_add_reduce_fusion_8'] is index['input_add_reduce_fusion.8']


def test_train_config_specs():
    """bench --configs specs: each option sets its field, a spec without a fold option gets
    TrainConfig's default fold (not the previous spec's), and a bad spec is refused."""
    import pytest

    from bench.common import op_scope, train_config
    from mjx_gcrl.config import TrainConfig
    base = TrainConfig()
    a = train_config(base, 'bfloat16:8:foldout:xla')
    assert (a.dtype, a.seeds, a.fold_norm, a.frozen_kernel) == ('bfloat16', 8, 'output', 'xla')
    b = train_config(a, 'float32:2:unfold')
    assert (b.dtype, b.seeds, b.fold_norm, b.frozen_kernel) == ('float32', 2, 'none', TrainConfig.frozen_kernel)
    assert train_config(b, 'bfloat16:8').fold_norm == TrainConfig.fold_norm == 'weights'
    for bad in ('bfloat16:8:fold:foldout', 'bfloat16:8:fast', 'bfloat16:8:flat', 'bfloat16:8:compute'):
        with pytest.raises(SystemExit):
            train_config(base, bad)
    # jax 0.10 wraps the scanned update in closed_call, jax 0.11 in eval_jaxpr
    for wrapper in ('closed_call', 'eval_jaxpr'):
        assert op_scope(f'jit(_run_chunk)/vmap()/while/body/{wrapper}/transpose(jvp(GCActor))/MLP_0/add') == \
            'transpose(jvp(GCActor))'


_COMPILE = '''
import jax, jax.numpy as jnp
jax.config.update('jax_persistent_cache_min_compile_time_secs', 0)
hits = []
jax.monitoring.register_event_listener(
    lambda name, **kw: hits.append(name) if name == '/jax/compilation_cache/cache_hits' else None)
f = jax.jit(lambda x: jnp.sin(x) @ x.T + jnp.cumsum(x, axis=0))
f(jnp.ones((8, 8))).block_until_ready()
print('hits', len(hits))
'''


def test_xla_cache_carries_compiles_to_a_fresh_cache(tmp_path):
    """bench/xla_cache.py: a program compiled into a cache, packed, the cache emptied and
    unpacked again, is loaded by a fresh process (a cache hit, not a compile); pack keeps the
    newest entries within its bytes and writes no partial entry; unpack keeps entries it has
    and refuses a member that is not a cache entry."""
    import os
    import shutil
    import subprocess
    import sys
    import tarfile

    import pytest

    from bench import xla_cache

    def compile_in(cache):
        env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PLATFORMS='cpu')
        out = subprocess.run([sys.executable, '-c', _COMPILE], capture_output=True, text=True, env=env, timeout=120)
        assert out.returncode == 0, out.stderr
        return int(out.stdout.split('hits ')[-1])

    # the fresh machine's cache sits at the same path (a key hashes the path, through XLA's
    # autotune-cache option): here the cache is emptied and filled again from the tar
    cache = tmp_path / 'cache'
    assert compile_in(cache) == 0
    n, size, left = xla_cache.pack(str(cache), str(tmp_path / 'c.tar'), 2 ** 30)
    assert n >= 1 and size > 0 and left == 0
    carried = tmp_path / 'carried'
    carried.mkdir()
    os.replace(tmp_path / 'c.tar', carried / 'h100.tar')
    shutil.rmtree(cache)
    assert xla_cache.unpack(str(carried), str(cache)) == (n, 0)
    assert compile_in(cache) >= 1
    assert xla_cache.unpack(str(carried), str(cache)) == (0, n)  # a second unpack adds nothing

    # newest first, within the bytes; an entry's -atime travels with it
    fake = tmp_path / 'fake'
    fake.mkdir()
    for i, (key, nbytes) in enumerate([('old', 150), ('mid', 300), ('new', 200)]):
        for suffix in ('-cache', '-atime'):
            (fake / f'{key}{suffix}').write_bytes(b'x' * (nbytes if suffix == '-cache' else 8))
            os.utime(fake / f'{key}{suffix}', (1000 + i, 1000 + i))
    (fake / 'xla_gpu_per_fusion_autotune_cache_dir').mkdir()  # XLA's own cache: not packed
    out = tmp_path / 'fake.tar'
    assert xla_cache.pack(str(fake), str(out), 320) == (1, 208, 2)  # neither older one fits beside 'new'
    assert sorted(tarfile.open(out).getnames()) == ['new-atime', 'new-cache']
    assert xla_cache.pack(str(fake), str(out), 370) == (2, 366, 1)  # 'mid' does not fit after 'new'; 'old' does
    assert xla_cache.pack(str(fake), str(out), 10 ** 6)[0] == 3

    bad = tmp_path / 'bad'
    bad.mkdir()
    with tarfile.open(bad / 'x.tar', 'w') as tar:
        tar.add(fake / 'new-cache', arcname='../escape-cache')
    with pytest.raises(SystemExit, match='not a jax cache entry'):
        xla_cache.unpack(str(bad), str(tmp_path / 'd'))
    assert not (tmp_path / 'escape-cache').exists()


def test_bench_expert_counts_each_bodys_falls_and_its_reward():
    """bench_expert's falls column: the humanoid's `falls` metric (it is never terminated), the
    ant's terminations; both from a scripted env, one fall / termination every 3rd step. Its
    reward column: the mean of the steps' rewards (0.1 t at steps t = 2..10: 0.6)."""
    from typing import NamedTuple

    import jax
    import jax.numpy as jnp

    from bench.bench_expert import make_run

    class S(NamedTuple):
        obs: jax.Array
        t: jax.Array
        terminated: jax.Array
        reward: jax.Array
        metrics: dict

    class Scripted:
        act_dim = 2

        def __init__(self, metric_names):
            self.metric_names = metric_names

        def _state(self, t):
            every3 = (t % 3) == 0
            metrics = {'speed': jnp.float32(0.5)}
            if 'falls' in self.metric_names:
                metrics['falls'] = every3.astype(jnp.float32)
            return S(jnp.zeros(4), t, every3 & ('falls' not in self.metric_names), 0.1 * t.astype(jnp.float32),
                     metrics)

        def reset(self, key):
            return self._state(jnp.int32(1))

        def step(self, s, a):
            return self._state(s.t + 1)

    policy = lambda obs, direction: jnp.zeros(2)
    for names in (('speed', 'falls'), ('speed', 'ctrl_cost')):
        speed, fell, reward = make_run(Scripted(names), policy, 9)(jax.random.split(jax.random.PRNGKey(0), 2),
                                                                   1.0, 0.0, 0.0)
        assert fell.tolist() == [3.0, 3.0] and speed.tolist() == [0.5, 0.5], (names, fell, speed)
        np.testing.assert_allclose(reward, [0.6, 0.6], rtol=1e-6)
