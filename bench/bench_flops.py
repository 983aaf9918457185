"""The floor for training throughput: XLA's FLOP and byte counts for one update (batch 1024).

  python bench/bench_flops.py [--agents hiql pi-hiql gcivl pi-gcivl] [--dtype bfloat16]
Divide by the device's measured matmul rate and memory bandwidth for the two time floors.
"""

import argparse

import jax
import jax.numpy as jnp

from bench.common import table
from mjx_gcrl import agents

KEYS = ['observations', 'next_observations', 'actions', 'value_goals', 'actor_goals', 'low_actor_goals',
        'high_actor_goals', 'high_actor_targets']


def main():
    p = argparse.ArgumentParser()
    p.add_argument('--agents', nargs='+', default=['hiql', 'pi-hiql', 'gcivl', 'pi-gcivl'])
    p.add_argument('--batch', type=int, default=1024)
    p.add_argument('--obs-dim', type=int, default=2)
    p.add_argument('--dtype', default='float32', help='compute dtype of the networks (TrainConfig.dtype)')
    a = p.parse_args()
    rows = []
    for name in a.agents:
        cfg = agents.agent_config(name, dtype=a.dtype)
        ag = agents.make_agent(name, jax.random.PRNGKey(0), a.obs_dim, 2, cfg)
        batch = {k: jnp.zeros((a.batch, 2 if k == 'actions' else a.obs_dim)) for k in KEYS}
        batch['rewards'], batch['masks'] = -jnp.ones(a.batch), jnp.ones(a.batch)
        ca = jax.jit(lambda g, b: g.update(b)).lower(ag, batch).compile().cost_analysis()
        ca = ca[0] if isinstance(ca, list) else ca
        rows.append([name, a.dtype, f'{ca.get("flops", 0) / 1e9:.1f}', f'{ca.get("bytes accessed", 0) / 1e9:.2f}'])
        print(rows[-1], flush=True)
    table(f'one update, batch {a.batch}, obs dim {a.obs_dim}, XLA cost analysis on {jax.devices()[0].device_kind}',
          ['agent', 'dtype', 'GFLOP', 'GB accessed'], rows, 'bench_flops.md')


if __name__ == '__main__':
    main()
