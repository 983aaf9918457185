"""Batched evaluation speed: tasks x episodes x 1000 steps with a Pi-HIQL policy in MJX.

  python bench/bench_eval.py [--env pointmaze-medium-navigate] [--episodes 50] [--seeds 1 8]
  python bench/bench_eval.py --seeds 1 --variants trainer agent zero

Variants (each its own compiled program, timed on the same device in the same run):
  trainer  `Trainer.evaluate`, the program train.py runs (vmapped over seeds): the baseline
  agent    `evaluate.make_evaluate` with seed 0's policy, no seed vmap
  zero     the same rollout with a zero action: the physics and bookkeeping alone
`agent - zero` is what the policy costs per rollout; `trainer - agent` what the seed vmap costs.
"""

import argparse

import jax
import jax.numpy as jnp

from bench.common import table, timed
from mjx_gcrl import evaluate
from mjx_gcrl.config import TrainConfig
from mjx_gcrl.trainer import Trainer, eval_keys, seed_keys

VARIANTS = ('trainer', 'agent', 'zero')


def variant_fn(name, tr, states, episodes):
    """(jitted fn, its args) for one variant."""
    keys = eval_keys(seed_keys(tr.cfg), 0)
    if name == 'trainer':
        return tr.evaluate, (states, keys)
    env = tr.env
    run = evaluate.make_evaluate(env, episodes)
    agent = jax.tree.map(lambda x: x[0], states.agent)

    def policy(obs, goal, k):
        if name.startswith('zero'):
            return jnp.zeros(env.act_dim)
        return agent.sample_actions(obs, goal, k, temperature=0.0)
    return jax.jit(lambda k: run(policy, k)), (keys[0],)


def main():
    p = argparse.ArgumentParser()
    p.add_argument('--env', default='pointmaze-medium-navigate')
    p.add_argument('--episodes', type=int, default=50)
    p.add_argument('--seeds', nargs='+', type=int, default=[1, 8])
    p.add_argument('--variants', nargs='+', default=['trainer'], choices=VARIANTS,
                   help='programs to time (see the module docstring); the non-trainer ones use 1 seed')
    p.add_argument('--repeats', type=int, default=1, help='timed runs after the compiling one (best kept)')
    a = p.parse_args()
    rows = []
    for s in a.seeds:
        cfg = TrainConfig(env=a.env, agent='pi-hiql', seeds=s, eval_episodes=a.episodes, progress=False)
        tr = Trainer(cfg)
        states = tr.init(seed_keys(cfg), None)
        for v in a.variants:
            if v != 'trainer' and s != 1:
                continue
            fn, args = variant_fn(v, tr, states, a.episodes)
            first, best, out = timed(fn, *args, repeats=a.repeats)
            eps = s * tr.env.num_tasks * a.episodes
            rows.append([v, s, eps, tr.env.cfg.episode_length, f'{first - best:.1f}', f'{best:.2f}',
                         f'{eps * tr.env.cfg.episode_length / best:,.0f}'])
            print(rows[-1], flush=True)
    table(f'evaluation, {a.env} on {jax.devices()[0].device_kind} (untrained policy: every episode runs all steps)',
          ['program', 'seeds', 'episodes', 'steps', 'compile s', 'run s', 'env steps/s'], rows, 'bench_eval.md')


if __name__ == '__main__':
    main()
