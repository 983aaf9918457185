"""bfloat16 against float32 at trained scale: the value net's error, and the error of V
differences between nearby states (what AWR weights and the one-step advantage read).

A value net of the agents' shape is fitted in float32 to V*(s, g) = -(60 + 5 |s - g|) for
s, g in [20, 40]^2 (a trained point-maze value: |V| 65-200 at |xy| 20-40), then evaluated
with the same parameters in float32 (full matmul precision) and in bfloat16, through the
flax modules ('xla') and through the fused kernels ('pallas' on an NVIDIA GPU; 'interpret'
elsewhere). The table gives |V_bf16 - V_f32| and |dV_bf16 - dV_f32| for state pairs 0.05
apart (dV itself is about 0.15 there).

  python bench/bench_precision.py [--hidden 512 512 512] [--steps 1000]
"""

import argparse

import jax
import jax.numpy as jnp
import numpy as np
import optax

from bench.common import table
from mjx_gcrl.agents.fused import FrozenValue
from mjx_gcrl.agents.networks import GCValue


def fit(hidden, rep_dim, steps, batch=1024):
    net = GCValue(tuple(hidden), rep_dim=rep_dim)
    z = jnp.zeros((1, 2))
    params = net.init(jax.random.PRNGKey(0), z, z)['params']
    tx = optax.adam(3e-3)

    def step(carry, key):
        p, opt = carry
        s, g = jax.random.uniform(key, (2, batch, 2), minval=20, maxval=40)
        target = -(60.0 + 5.0 * jnp.linalg.norm(s - g, axis=-1))
        loss, grad = jax.value_and_grad(lambda q: jnp.mean((net.apply({'params': q}, s, g) - target) ** 2))(p)
        upd, opt = tx.update(grad, opt, p)
        return (optax.apply_updates(p, upd), opt), loss

    with jax.default_matmul_precision('highest'):
        (params, _), losses = jax.jit(lambda p: jax.lax.scan(step, (p, tx.init(p)),
                                                             jax.random.split(jax.random.PRNGKey(1), steps)))(params)
    return params, float(losses[-1])


def main():
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--hidden', type=int, nargs='+', default=[512, 512, 512])
    p.add_argument('--steps', type=int, default=2000, help='fitting steps')
    p.add_argument('--pairs', type=int, default=4096)
    p.add_argument('--label', default='', help='what this run measures (e.g. which program), for the table')
    p.add_argument('--out-name', default='bench_precision.md')
    a = p.parse_args()
    kernel = 'pallas' if jax.default_backend() == 'gpu' else 'interpret'
    ks = jax.random.split(jax.random.PRNGKey(9), 3)
    s, g = (jax.random.uniform(k, (a.pairs, 2), minval=20, maxval=40) for k in ks[:2])
    ang = jax.random.uniform(ks[2], (a.pairs,), maxval=2 * np.pi)
    s2 = s + 0.05 * jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1)
    rows = []
    for name, rep_dim in (('HIQL (phi + heads)', 10), ('GCIVL (heads)', None)):
        params, loss = fit(a.hidden, rep_dim, a.steps)

        def values(dtype, mode):
            f = jax.jit(lambda x, y: FrozenValue(GCValue(tuple(a.hidden), rep_dim=rep_dim, dtype=dtype), mode)(
                params, x, y))
            return np.asarray(f(s, g)), np.asarray(f(s2, g))

        with jax.default_matmul_precision('highest'):
            v, v2 = values(jnp.float32, 'xla')
        d = v2 - v
        for mode in ('xla', kernel):
            b, b2 = values(jnp.bfloat16, mode)
            e, ed = np.abs(b - v), np.abs((b2 - b) - d)
            rows.append([name, mode, f'{loss:.2f}', f'{np.abs(v).min():.0f}-{np.abs(v).max():.0f}',
                         f'{np.abs(d).mean():.3f}', f'{e.mean():.3f}', f'{e.max():.3f}', f'{ed.mean():.4f}',
                         f'{np.quantile(ed, 0.99):.4f}', f'{ed.max():.4f}'])
            print(rows[-1], flush=True)
    label = f' ({a.label})' if a.label else ''
    table(f'bfloat16 vs float32 at trained scale{label}, hidden {"x".join(map(str, a.hidden))}, {a.pairs} state '
          f'pairs 0.05 apart, on {jax.devices()[0].device_kind}',
          ['value net', 'bf16 pass', 'fit MSE', '|V|', 'mean |dV| (f32)', 'mean |V err|', 'max |V err|',
           'mean |dV err|', 'p99 |dV err|', 'max |dV err|'], rows, a.out_name)


if __name__ == '__main__':
    main()
