"""Dataset generation speed: MJX collector (wall variants) vs the ogbench CPU env loop.

  python bench/bench_collect.py [--dataset pointmaze-medium-navigate] [--ogbench-steps 20000]
  python bench/bench_collect.py --dataset antmaze-large-navigate --walls local --ogbench-steps 2000

The ogbench baseline steps its env (random actions, no policy) in a Python loop on one
core; its time for the whole dataset is extrapolated from --ogbench-steps steps. For the
ant the MJX collector also runs the expert network at every step.
"""

import argparse
import dataclasses
import itertools
import time

import jax
import numpy as np

from bench.common import ogbench_locomaze, table, timed
from mjx_gcrl import collect
from mjx_gcrl.env import EnvConfig, make_env


def ogbench_steps_per_s(body, maze, steps):
    import gymnasium
    ogbench_locomaze()  # registers the envs
    env = gymnasium.make(f'{body}maze-{maze}-v0', terminate_at_goal=False, max_episode_steps=10**9).unwrapped
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    acts = np.clip(rng.normal(size=(steps, env.action_space.shape[0])), -1, 1)
    t0 = time.perf_counter()
    for a in acts:
        env.step(a)
    return steps / (time.perf_counter() - t0)


def main():
    p = argparse.ArgumentParser()
    p.add_argument('--dataset', default='pointmaze-medium-navigate')
    p.add_argument('--ogbench-steps', type=int, default=20000)
    p.add_argument('--walls', nargs='+', default=['local', 'cells'])
    p.add_argument('--integrators', nargs='+', default=['rk4'])
    p.add_argument('--episodes', type=int, default=None)
    p.add_argument('--repeats', type=int, default=2, help='timed runs after the first (compiling) one')
    p.add_argument('--steps', type=int, default=None, help='override the episode length (time scales linearly)')
    p.add_argument('--solvers', nargs='+', default=['default'],
                   help="MJX solver budgets 'iterations:ls_iterations' ('default': the body's; OGBench's XML: 100:50)")
    a = p.parse_args()
    recipe = collect.load_recipe(a.dataset)
    if a.steps:
        recipe = dataclasses.replace(recipe, episode_steps=a.steps)
    n = a.episodes or recipe.num_episodes
    rows, sps = [], None
    if a.ogbench_steps:
        try:
            sps = ogbench_steps_per_s(recipe.body, recipe.maze, a.ogbench_steps)
            rows.append(['ogbench CPU env loop (1 core, baseline)', '-', '-', f'{n * recipe.episode_steps / sps:.1f} (est.)',
                         f'{sps:,.0f}', '1.0x'])
        except (ImportError, ModuleNotFoundError, OSError) as e:
            print(f'ogbench baseline unavailable: {e}', flush=True)
            sps = None
    for walls, integ, solver in itertools.product(a.walls, a.integrators, a.solvers):
        it, ls = (None, None) if solver == 'default' else map(int, solver.split(':'))
        env = make_env(EnvConfig(body=recipe.body, maze=recipe.maze, walls=walls, integrator=integ,
                                 solver_iterations=it, ls_iterations=ls))
        fn = jax.jit(collect.make_collect_episodes(env, recipe))
        keys = jax.random.split(jax.random.PRNGKey(0), n)
        first, best, out = timed(fn, keys, repeats=a.repeats)
        tps = n * recipe.episode_steps / best
        name = f'MJX walls={walls} {integ} solver {env.mj_model.opt.iterations}/{env.mj_model.opt.ls_iterations}'
        rows.append([name, len(env.mj_model.geom_bodyid), f'{first - best:.1f}',
                     f'{best:.2f}', f'{tps:,.0f}', f'{tps / sps:.1f}x' if sps else '-'])
        print(rows[-1], flush=True)
    table(f'{a.dataset}: {n} episodes x {recipe.episode_steps} steps on {jax.devices()[0].device_kind}',
          ['collector', 'geoms', 'compile s', 'run s', 'transitions/s', 'vs ogbench'], rows, 'bench_collect.md')


if __name__ == '__main__':
    main()
