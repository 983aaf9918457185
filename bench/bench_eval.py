"""Batched evaluation speed: tasks x episodes x 1000 steps with a Pi-HIQL policy in MJX.

  python bench/bench_eval.py [--env pointmaze-medium-navigate] [--episodes 50]
"""

import argparse

import jax

from bench.common import table, timed
from mjx_gcrl.config import TrainConfig
from mjx_gcrl.trainer import Trainer, eval_keys, seed_keys


def main():
    p = argparse.ArgumentParser()
    p.add_argument('--env', default='pointmaze-medium-navigate')
    p.add_argument('--episodes', type=int, default=50)
    p.add_argument('--seeds', nargs='+', type=int, default=[1, 8])
    a = p.parse_args()
    rows = []
    for s in a.seeds:
        cfg = TrainConfig(env=a.env, agent='pi-hiql', seeds=s, eval_episodes=a.episodes, progress=False)
        tr = Trainer(cfg)
        states = tr.init(seed_keys(cfg), None)
        first, best, out = timed(tr.evaluate, states, eval_keys(seed_keys(cfg), 0), repeats=2)
        eps = s * tr.env.num_tasks * a.episodes
        rows.append([s, eps, tr.env.cfg.episode_length, f'{first - best:.1f}', f'{best:.2f}',
                     f'{eps * tr.env.cfg.episode_length / best:,.0f}'])
        print(rows[-1], flush=True)
    table(f'evaluation, {a.env} on {jax.devices()[0].device_kind} (untrained policy: every episode runs all steps)',
          ['seeds', 'episodes', 'steps', 'compile s', 'run s', 'env steps/s'], rows, 'bench_eval.md')


if __name__ == '__main__':
    main()
