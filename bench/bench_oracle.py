"""The dataset expert alone, steered by the BFS oracle, on each layout's 5 evaluation tasks:
success rate and mean steps, N episodes per task, OGBench's 1000-step episodes, one batched
MJX rollout per layout (mjx_gcrl.evaluate with evaluate.oracle_policy). For the ant this is
the trained direction-following expert (mjx_gcrl/assets/ant_expert.npz) with the BFS
subgoal's direction as its command; the bar is >= 90% on antmaze-large and -giant.

  python bench/bench_oracle.py [--body ant] [--layouts large giant] [--episodes 50]
"""

import argparse

import jax
import numpy as np

from bench.common import table, timed
from mjx_gcrl import evaluate
from mjx_gcrl.env import EnvConfig, make_env


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--body', default='ant', choices=['point', 'ant'])
    p.add_argument('--layouts', nargs='+', default=['large', 'giant'])
    p.add_argument('--episodes', type=int, default=50, help='episodes per task')
    p.add_argument('--episode-length', type=int, default=1000)
    p.add_argument('--noise', type=float, default=0.0, help='Gaussian action noise (the datasets use 0.2)')
    a = p.parse_args()
    rows = []
    for layout in a.layouts:
        env = make_env(EnvConfig(body=a.body, maze=layout, episode_length=a.episode_length))
        run = evaluate.make_evaluate(env, a.episodes)
        oracle = evaluate.oracle_policy(env)

        def policy(obs, goal, key):
            act = oracle(obs, goal, key)
            return jax.numpy.clip(act + a.noise * jax.random.normal(key, act.shape), -1.0, 1.0)

        fn = jax.jit(lambda key: run(policy, key))
        first, best, out = timed(fn, jax.random.PRNGKey(0), repeats=0 if a.body == 'ant' else 1)
        secs = best if np.isfinite(best) else first
        out = jax.device_get(out)
        per_task = ' '.join(f'{100 * x:.0f}' for x in out['per_task'])
        steps = ' '.join(f'{x:.0f}' for x in out['steps'])
        rows.append([f'{a.body}maze-{layout}', f'{100 * float(out["success"]):.1f}', per_task, steps,
                     env.num_tasks * a.episodes, f'{secs:.1f}'])
        print(rows[-1], flush=True)
    table(f'{a.body} expert + BFS oracle, {a.episodes} episodes x 5 tasks x {a.episode_length} steps, '
          f'noise {a.noise}, on {jax.devices()[0].device_kind}',
          ['env', 'success %', 'per task %', 'mean steps per task', 'episodes', 'seconds (compile incl.)'],
          rows, 'bench_oracle.md')


if __name__ == '__main__':
    main()
