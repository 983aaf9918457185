"""The value net's frozen passes alone: XLA's program against the fused kernels (`mjx_gcrl.agents.fused`).

The shapes of one Pi-HIQL update's actor pass (`HIQLAgent.actor_value_pass`): phi on 5 x B
(state, goal) pairs and both value heads on 4 x B, for S vmapped seeds, in the compute dtype.
Each variant runs `--reps` passes in one jitted scan (inputs change every pass), timed after
a warm-up; the error column is the largest |difference| from the float32 flax network.

  python bench/bench_fused.py [--seeds 8] [--batch 1024] [--tiles 128:128:64:8:3 64:128:64:4:3]
"""

import argparse
import time

import jax
import jax.numpy as jnp

from bench.common import table
from mjx_gcrl.agents import fused
from mjx_gcrl.agents.networks import GCValue


def main():
    p = argparse.ArgumentParser()
    p.add_argument('--seeds', type=int, default=8)
    p.add_argument('--batch', type=int, default=1024)
    p.add_argument('--reps', type=int, default=50)
    p.add_argument('--dtype', default='bfloat16')
    p.add_argument('--tiles', nargs='+',
                   default=['128:128:64:8:3', '128:128:64:8:3:output:exact', '128:128:64:8:3:input',
                            '64:128:64:4:3', '64:128:64:4:3:input', '128:128:128:8:3', '128:128:128:8:3:input',
                            '128:128:64:8:4', '128:256:64:8:3', '128:256:64:8:3:input', '64:128:128:4:3:input'],
                   help='block_m:block_n:block_k:num_warps:num_stages[:norm[:tanh]] of each fused variant '
                        '(fused.KernelConfig.parse)')
    p.add_argument('--interpret', action='store_true', help="the kernels in Pallas' interpreter (a CPU smoke run)")
    p.add_argument('--out-name', default='bench_fused.md')
    a = p.parse_args()
    dt = jnp.dtype(a.dtype)
    b, d = a.batch, 2
    net = GCValue((512, 512, 512), rep_dim=10, dtype=dt)
    net32 = GCValue((512, 512, 512), rep_dim=10, dtype=jnp.float32)
    keys = jax.random.split(jax.random.PRNGKey(0), a.seeds)
    params = jax.vmap(lambda k: net.init(k, jnp.zeros((1, d)), jnp.zeros((1, d)))['params'])(keys)
    # LayerNorm parameters away from their initial 1 / 0, so the fold is exercised
    params = jax.tree_util.tree_map_with_path(
        lambda path, v: v * (1 + 0.2 * jnp.sin(jnp.arange(v.size).reshape(v.shape))) if 'LayerNorm' in str(path) else v,
        params)

    def actor_pass(fv):
        def one(prm, s, g):
            z = fv.rep(prm, s, g)
            return fv.from_rep(prm, s[:4 * b], z[:4 * b]), z
        return jax.vmap(one)

    def inputs(k):
        s = jax.random.uniform(k, (a.seeds, 5 * b, d), minval=-20, maxval=20)
        return s, jnp.roll(s, 7, axis=1)

    ref = jax.jit(actor_pass(fused.FrozenValue(net32, 'xla')))(params, *inputs(jax.random.PRNGKey(1)))
    variants = [('xla (flax modules)', fused.FrozenValue(net, 'xla'))]
    for t in a.tiles:
        variants.append((f'pallas {t}', fused.FrozenValue(net, 'interpret' if a.interpret else 'pallas',
                                                          fused.KernelConfig.parse(t))))
    rows, base = [], None
    for name, fv in variants:
        f = actor_pass(fv)

        @jax.jit
        def loop(prm, key):
            def body(acc, k):
                v, z = f(prm, *inputs(k))
                return acc + jnp.sum(v) + jnp.sum(z), None
            return jax.lax.scan(body, 0.0, jax.random.split(key, a.reps))[0]
        try:
            out = jax.jit(f)(params, *inputs(jax.random.PRNGKey(1)))
            err = max(float(jnp.max(jnp.abs(o - r))) for o, r in zip(out, ref))
            t0 = time.perf_counter()
            jax.block_until_ready(loop(params, jax.random.PRNGKey(2)))
            comp = time.perf_counter() - t0
            t0 = time.perf_counter()
            jax.block_until_ready(loop(params, jax.random.PRNGKey(3)))
            ms = (time.perf_counter() - t0) / a.reps * 1e3
        except Exception as e:  # a tile that does not compile is a row, not the end of the run
            rows.append([name, '-', '-', '-', f'failed: {type(e).__name__}: {str(e)[:120]}'])
            print(rows[-1], flush=True)
            continue
        base = base or ms
        rows.append([name, f'{ms:.3f}', f'{base / ms:.2f}x', f'{comp:.0f}', f'{err:.2e}'])
        print(rows[-1], flush=True)
    table(f'the actor pass of the frozen value net ({a.seeds} seeds, phi on 5 x {b}, heads on 4 x {b}, {a.dtype}), '
          f'on {jax.devices()[0].device_kind}',
          ['variant', 'ms per pass', 'vs xla', 'compile s', 'max |error| vs float32'], rows, a.out_name)


if __name__ == '__main__':
    main()
