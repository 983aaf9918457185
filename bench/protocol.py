"""The full protocol as one compiled program per agent: collect -> train -> evaluate.

  python bench/protocol.py --agents pi-hiql hiql --seeds 8 --train-steps 1000000 --eval-interval 100000
Writes protocol.md / protocol.json (and per-agent results) to $OUT when set.
"""

import argparse
import json
import os
import time

import jax
import numpy as np

from bench.common import table
from mjx_gcrl.config import TrainConfig
from mjx_gcrl.runner import atomic_write
from mjx_gcrl.trainer import make_train, seed_keys


def main():
    p = argparse.ArgumentParser()
    p.add_argument('--env', default='pointmaze-medium-navigate')
    p.add_argument('--agents', nargs='+', default=['pi-hiql', 'hiql'])
    p.add_argument('--seeds', type=int, default=8)
    p.add_argument('--train-steps', type=int, default=1_000_000)
    p.add_argument('--eval-interval', type=int, default=100_000)
    p.add_argument('--log-interval', type=int, default=10_000)
    p.add_argument('--eval-episodes', type=int, default=50)
    p.add_argument('--dtype', default='float32')
    a = p.parse_args()
    rows, full = [], {}
    for agent in a.agents:
        cfg = TrainConfig(env=a.env, agent=agent, seeds=a.seeds, train_steps=a.train_steps,
                          eval_interval=a.eval_interval, log_interval=a.log_interval,
                          eval_episodes=a.eval_episodes, dtype=a.dtype, progress=False)
        tr, train = make_train(cfg)
        t0 = time.perf_counter()
        compiled = jax.jit(train).lower(seed_keys(cfg)).compile()
        comp = time.perf_counter() - t0
        t0 = time.perf_counter()
        states, evals, metrics = jax.block_until_ready(compiled(seed_keys(cfg)))
        wall = time.perf_counter() - t0
        per_task = np.asarray(evals['per_task'])  # [n_evals, S, T]
        curve = per_task.mean(-1)  # [n_evals, S]
        final = curve[-1]
        full[agent] = dict(curve_mean=curve.mean(1).tolist(), curve_std=curve.std(1).tolist(),
                           final_per_seed=final.tolist(), final_tasks_mean=per_task[-1].mean(0).tolist(),
                           wall_s=wall, compile_s=comp, metrics={k: np.asarray(v).tolist() for k, v in metrics.items()})
        rows.append([agent, a.seeds, a.train_steps, f'{comp:.0f}', f'{wall:.0f}',
                     f'{a.seeds * a.train_steps / wall:,.0f}', f'{100 * final.mean():.1f} +- {100 * final.std():.1f}',
                     ' '.join(f'{100 * x:.0f}' for x in per_task[-1].mean(0)),
                     ' '.join(f'{100 * x:.0f}' for x in curve.mean(1))])
        print(rows[-1], flush=True)
        # after every agent: a call cut off at its limit keeps the agents that finished
        table(f'full protocol on {a.env} in one program per agent ({jax.devices()[0].device_kind}): dataset '
              f'collection + {a.train_steps} updates + eval every {a.eval_interval} ({a.eval_episodes} episodes x 5 tasks)',
              ['agent', 'seeds', 'updates', 'compile s', 'run s', 'seed-upd/s', 'final success %', 'per task %',
               'curve %'], rows, 'protocol.md')
        if os.environ.get('OUT'):
            atomic_write(os.path.join(os.environ['OUT'], 'protocol_full.json'), json.dumps(full))


if __name__ == '__main__':
    main()
