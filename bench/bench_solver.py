"""The point maze's MJX solver budget: parity with the ogbench env against time per step.

  python bench/bench_solver.py [--layouts medium giant] [--budgets 4:8 4:3 4:2 3:3]
                               [--starts 32] [--steps 200] [--worlds 250]

A budget is `iterations:ls_iterations` of MJX's Newton solver. For each one:

- parity: the ogbench env's own `step()` (C MuJoCo, OGBench's 100 / 50 solver) and our
  MJX env (float32) run from the same `--starts` states with the same random actions for
  `--steps` steps; max and median |dxy| over all of them, and how many steps hit a wall.
- time: `--worlds` vmapped worlds (an evaluation's 5 tasks x 50 episodes) stepped
  `--steps` times with the same kind of random actions, one compiled scan; run seconds
  per env step on this device, compile excluded; the first budget is the baseline (4 / 8).

Under vmap MJX's line search (a scan of `ls_iterations` conditional steps) computes every
step for every world, and its outer loop runs until the slowest world stops, so the
line-search budget sets the cost of each solver iteration on a GPU.
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

from bench.common import ogbench_locomaze, table
from mjx_gcrl.env import EnvConfig, PointMazeEnv


def parse_budget(s):
    parts = s.split(':')
    if len(parts) != 2:
        raise SystemExit(f'--budgets {s}: expected iterations:ls_iterations')
    return int(parts[0]), int(parts[1])


def make_env(layout, budget):
    it, ls = budget
    return PointMazeEnv(EnvConfig(maze=layout, solver_iterations=it, ls_iterations=ls))


def rollout_fn(env):
    return jax.jit(jax.vmap(env.physics_rollout))


def random_walk(env, n, steps, seed):
    rng = np.random.default_rng(seed)
    m = env.maze
    starts = m.ij_to_xy(m.free_ij[rng.integers(m.num_free, size=n)]) + rng.uniform(-1.5, 1.5, (n, 2))
    acts = np.clip(rng.normal(0, 1, (n, steps, 2)) + rng.normal(0, 1, (n, 1, 2)), -1, 1)
    return starts.astype(np.float32), acts.astype(np.float32)


def reference(layout, starts, acts):
    """The ogbench env's trajectories and the number of steps that touched a wall."""
    import gymnasium
    ogbench_locomaze()
    ref = gymnasium.make(f'pointmaze-{layout}-v0').unwrapped
    out, hits = np.zeros(acts.shape, np.float64), 0
    for k in range(len(starts)):
        ref.reset(seed=k)
        ref.set_state(starts[k].astype(np.float64), np.zeros(2))
        for t in range(acts.shape[1]):
            before = ref.data.qpos.copy()
            ob, *_ = ref.step(acts[k, t])
            hits += np.abs(ob - (before + 0.2 * acts[k, t])).max() > 1e-4
            out[k, t] = ob
    return out, hits


def main():
    p = argparse.ArgumentParser()
    p.add_argument('--layouts', nargs='+', default=['medium', 'giant'])
    p.add_argument('--budgets', nargs='+', default=['4:8', '4:4', '4:3', '4:2', '3:3'])
    p.add_argument('--starts', type=int, default=32)
    p.add_argument('--steps', type=int, default=200)
    p.add_argument('--worlds', type=int, default=250)
    p.add_argument('--no-parity', action='store_true', help='time only (no ogbench needed)')
    a = p.parse_args()
    budgets = [parse_budget(b) for b in a.budgets]
    rows = []
    for layout in a.layouts:
        env0 = make_env(layout, budgets[0])
        starts, acts = random_walk(env0, a.starts, a.steps, 0)
        ref, hits = (None, 0) if a.no_parity else reference(layout, starts, acts)
        wstarts, wacts = random_walk(env0, a.worlds, a.steps, 1)
        base = None
        for b in budgets:
            env = make_env(layout, b)
            run = rollout_fn(env)
            if ref is not None:
                ours = np.asarray(run(jnp.asarray(starts), jnp.asarray(acts)))
                err = np.abs(ours - ref).max(axis=-1)
                par = (f'{err.max():.1e}', f'{np.median(err):.1e}', f'{hits}/{err.size}')
            else:
                par = ('-', '-', '-')
            ws, wa = jnp.asarray(wstarts), jnp.asarray(wacts)
            jax.block_until_ready(run(ws, wa))  # compile
            best = float('inf')
            for _ in range(2):
                t0 = time.perf_counter()
                jax.block_until_ready(run(ws, wa))
                best = min(best, time.perf_counter() - t0)
            ms = 1e3 * best / a.steps
            base = base or ms
            name = f'{b[0]} / {b[1]}'
            rows.append([layout, name, *par, f'{ms:.2f}', f'{base / ms:.2f}x'])
            print(rows[-1], flush=True)
    table(f'point-maze MJX solver budget on {jax.devices()[0].device_kind}: parity with the ogbench env '
          f'({a.starts} starts x {a.steps} steps) and time per step ({a.worlds} worlds)',
          ['layout', 'iterations / line search', 'max |dxy|', 'median |dxy|', 'wall steps',
           'ms per env step', 'vs first row'], rows, 'bench_solver.md')


if __name__ == '__main__':
    main()
