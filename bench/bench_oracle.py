"""The dataset expert alone, steered by the BFS oracle, on each layout's 5 evaluation tasks:
success rate and mean steps, N episodes per task, OGBench's episode lengths, one batched
MJX rollout per layout (mjx_gcrl.evaluate with evaluate.oracle_policy). For the ant this is
the trained direction-following expert (mjx_gcrl/assets/ant_expert.npz) with the BFS
subgoal's direction as its command; the bar is >= 90% on antmaze-large and -giant.

  python bench/bench_oracle.py [--body ant] [--layouts large giant] [--episodes 50]
  python bench/bench_oracle.py --engine ogbench ...   # the same policy in the `ogbench` env (C engine, CPU loop)
"""

import argparse
import time

import jax
import numpy as np

from bench.common import table, timed
from mjx_gcrl import evaluate
from mjx_gcrl.env import EnvConfig, make_env


def ogbench_rollouts(body, layout, episodes, length, policy):
    """Success per task of `policy(obs, goal_obs)` in the `ogbench` package's own env."""
    import gymnasium

    from bench.common import ogbench_locomaze
    ogbench_locomaze()  # registers the envs
    env = gymnasium.make(f'{body}maze-{layout}-v0', max_episode_steps=length)
    act = jax.jit(policy)
    per_task, steps = [], []
    for task in range(5):
        wins, used = 0, []
        for ep in range(episodes):
            ob, info = env.reset(seed=1000 * task + ep, options=dict(task_id=task + 1))
            goal, done, t = info['goal'], False, 0
            while not done:
                a = np.asarray(act(ob.astype(np.float32), goal.astype(np.float32)))
                ob, _, term, trunc, info = env.step(np.clip(a, -1, 1))
                done, t = term or trunc, t + 1
            wins += bool(info['success'])
            used.append(t if info['success'] else length)
        per_task.append(wins / episodes)
        steps.append(np.mean(used))
    return dict(success=np.mean(per_task), per_task=np.array(per_task), steps=np.array(steps))


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--body', default='ant', choices=['point', 'ant', 'humanoid'])
    p.add_argument('--layouts', nargs='+', default=['large', 'giant'])
    p.add_argument('--episodes', type=int, default=50, help='episodes per task')
    p.add_argument('--episode-length', type=int, default=None,
                   help="episode length (default: the env's; OGBench: 1000, humanoid 2000, giant humanoid 4000)")
    p.add_argument('--noise', type=float, default=0.0, help='Gaussian action noise (the datasets use 0.2)')
    p.add_argument('--engine', default='mjx', choices=['mjx', 'ogbench'],
                   help="mjx: one batched MJX rollout; ogbench: the ogbench env stepped on the CPU (deterministic)")
    a = p.parse_args()
    rows = []
    for layout in a.layouts:
        env = make_env(EnvConfig(body=a.body, maze=layout, episode_length=a.episode_length))
        length = env.cfg.episode_length
        run = evaluate.make_evaluate(env, a.episodes)
        oracle = evaluate.oracle_policy(env)

        def policy(obs, goal, key):
            act = oracle(obs, goal, key)
            return jax.numpy.clip(act + a.noise * jax.random.normal(key, act.shape), -1.0, 1.0)

        if a.engine == 'ogbench':
            t0 = time.perf_counter()
            out = ogbench_rollouts(a.body, layout, a.episodes, length,
                                   lambda o, g: oracle(o, g, jax.random.PRNGKey(0)))
            secs = time.perf_counter() - t0
        else:
            fn = jax.jit(lambda key: run(policy, key))
            first, best, out = timed(fn, jax.random.PRNGKey(0), repeats=0 if a.body != 'point' else 1)
            secs = best if np.isfinite(best) else first
            out = jax.device_get(out)
        per_task = ' '.join(f'{100 * x:.0f}' for x in out['per_task'])
        steps = ' '.join(f'{x:.0f}' for x in out['steps'])
        rows.append([f'{a.body}maze-{layout}', f'{100 * float(out["success"]):.1f}', per_task, steps,
                     env.num_tasks * a.episodes, f'{secs:.1f}'])
        print(rows[-1], flush=True)
    table(f'{a.body} expert + BFS oracle ({a.engine}), {a.episodes} episodes x 5 tasks x {a.episode_length or "default"} steps, '
          f'noise {a.noise}, on {jax.devices()[0].device_kind}',
          ['env', 'success %', 'per task %', 'mean steps per task', 'episodes', 'seconds (compile incl.)'],
          rows, 'bench_oracle.md')


if __name__ == '__main__':
    main()
