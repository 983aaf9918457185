"""Ant maze env steps/s in MJX per layout, wall form, solver budget and batch size, beside
the ogbench CPU env stepped by a Python loop (the baseline, same run), and the parity of
each MJX option with the C engine.

  python bench/bench_ant.py [--layouts medium large giant] [--batch 1024 4096 8192]
                            [--walls local near cells] [--solvers default 100/50] [--max-contacts -1 0]
                            [--steps 100]
  python bench/bench_ant.py --layouts tiny medium --batch 8 --steps 10 --ogbench-steps 200   # CPU check

Defaults: AntMazeEnv's MJX budget (8 Newton / 4 line-search iterations, the 32 deepest
contacts); "--solvers 100/50 --max-contacts 0" is OGBench's (every contact). One compile
per layout x walls x solver x max-contacts x batch.

Each batch runs `--steps` env steps of random actions from OGBench-like states (free cell
+ U(-1, 1) noise, the reset's joint noise), vmapped `AntMazeEnv.step` under `lax.scan`.
Parity: the first `--parity-envs` envs start next to a wall (ant.near_wall_starts); their
state after `--parity-steps` steps is compared with MuJoCo's C engine (float64) on the
per-cell model, which is ogbench's env exactly (tests/test_ant.py). "C vs C" is the C
engine against itself started 1e-6 away: the ant's chaotic contacts grow any rounding
error that much, so MJX float32 cannot be closer than about that.
"""

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from bench.common import ogbench_locomaze, table, timed
from mjx_gcrl.env import ant, mazes
from mjx_gcrl.env import EnvConfig, make_env


def ogbench_steps_per_s(layout, steps):
    import gymnasium
    ogbench_locomaze()  # registers the envs (without dm_control)
    env = gymnasium.make(f'antmaze-{layout}-v0', terminate_at_goal=False, max_episode_steps=10**9).unwrapped
    env.reset(seed=0)
    acts = np.random.default_rng(0).uniform(-1, 1, (steps, 8))
    t0 = time.perf_counter()
    for a in acts:
        env.step(a)
    return steps / (time.perf_counter() - t0)


def random_starts(maze, qpos0, rng, n):
    qpos = np.asarray(qpos0) + rng.uniform(-0.1, 0.1, (n, 15))
    qpos[:, :2] = maze.ij_to_xy(maze.free_ij[rng.integers(maze.num_free, size=n)]) + rng.uniform(-1, 1, (n, 2))
    return qpos, 0.1 * rng.standard_normal((n, 14))


def c_reference(maze, qpos, qvel, acts, perturb=0.0, seed=0, full=False):
    """C-engine states after the last step [P, 29] (full: every step [P, T, 29], and wall touches [P, T])."""
    ref = ant.build_ant_spec(maze, 'cells').compile()
    rng = np.random.default_rng(seed)
    outs = [ant.c_rollout(ref, maze, 'cells', q + perturb * rng.standard_normal(15), v, a)
            for q, v, a in zip(qpos, qvel, acts)]
    if full:
        return np.stack([o[0] for o in outs]), np.stack([o[1] for o in outs])
    return np.stack([o[0][-1] for o in outs])


OBS_PARTS = [('xy', 0, 2), ('z', 2, 3), ('quat', 3, 7), ('joints', 7, 15), ('lin vel', 15, 18),
             ('ang vel', 18, 21), ('joint vel', 21, 29)]


def diagnose(obs, c_traj, c_touch, floor_traj, label):
    """Per parity start: |MJX - C| after steps 1, 5, 10, ..., the first step above 1e-3, the
    part of the state the final error sits in, the C engine's own 1e-6 spread, wall touches."""
    err = np.abs(np.transpose(np.asarray(obs), (1, 0, 2)) - c_traj).max(-1)  # [P, T]
    t_n = err.shape[1]
    marks = sorted({1, 5, 10, 15, t_n} & set(range(1, t_n + 1)))
    rows = []
    for i in range(err.shape[0]):
        final = np.abs(np.asarray(obs)[-1, i] - c_traj[i, -1])
        part = next(n for n, lo, hi in OBS_PARTS if lo <= int(final.argmax()) < hi)
        above = np.nonzero(err[i] > 1e-3)[0]
        rows.append([i] + [f'{err[i, t - 1]:.1e}' for t in marks]
                    + [int(above[0]) + 1 if len(above) else '-', part, f'{floor_traj[i].max():.1e}',
                       ''.join('x' if c else '.' for c in c_touch[i])])
    table(f'ant parity per start, {label}: |MJX - C| max over the state after step t',
          ['start'] + [f't={t}' for t in marks] + ['first > 1e-3', 'final worst part', 'C vs C (1e-6)',
                                                   'C wall touch per step'], rows, 'bench_ant_diagnose.md')


def make_run(env, parity_envs):
    """jit(states, acts [T, B, 8]) -> (final states, obs of the first parity_envs envs [T, P, 29])."""
    step = jax.vmap(env.step)

    @jax.jit
    def run(states, acts):
        def body(s, a):
            s = step(s, a)
            return s, s.obs[:parity_envs]
        return jax.lax.scan(body, states, acts)
    return run


def main():
    p = argparse.ArgumentParser()
    p.add_argument('--layouts', nargs='+', default=['medium', 'large', 'giant'])
    p.add_argument('--batch', nargs='+', type=int, default=[1024, 4096, 8192])
    p.add_argument('--walls', nargs='+', default=['local', 'cells'])
    p.add_argument('--solvers', nargs='+', default=['default'],
                   help='MJX solver budgets "iterations/ls_iterations", or "default" (AntMazeEnv\'s)')
    p.add_argument('--max-contacts', nargs='+', type=int, default=[-1],
                   help='contacts MJX keeps per env (0: all; -1: AntMazeEnv\'s default)')
    p.add_argument('--steps', type=int, default=100, help='env steps per timed run')
    p.add_argument('--parity-envs', type=int, default=16)
    p.add_argument('--parity-steps', type=int, default=20)
    p.add_argument('--ogbench-steps', type=int, default=2000, help='0: skip the baseline')
    p.add_argument('--diagnose', action='store_true',
                   help='also print, per parity start, the error along the 20 steps (first layout x walls x solver)')
    a = p.parse_args()
    diagnosed = False
    rows = []
    for layout in a.layouts:
        maze = mazes.load_maze(layout)
        sps = None
        if a.ogbench_steps and layout in ('medium', 'large', 'giant', 'teleport'):
            try:
                sps = ogbench_steps_per_s(layout, a.ogbench_steps)
                rows.append([layout, 'ogbench CPU env loop (1 core, baseline)', '-', 1, '-', '-', f'{sps:,.0f}', '1.0x',
                             '0 (reference)', '-'])
                print(rows[-1], flush=True)
            except (ImportError, OSError) as e:
                print(f"ogbench baseline unavailable: {e}", flush=True)
                pass
        rng = np.random.default_rng(0)
        qpos0 = ant.build_ant_spec(None).compile().qpos0
        n_par = min(a.parity_envs, min(a.batch))
        t_par = min(a.parity_steps, a.steps)
        par_q, par_v, _ = ant.near_wall_starts(maze, qpos0, rng, n_par, offset=(1.2, 1.6))
        acts_all = rng.uniform(-1, 1, (a.steps, max(a.batch), 8)).astype(np.float32)
        par_acts = acts_all[:t_par, :n_par].transpose(1, 0, 2)
        c_traj, c_touch = c_reference(maze, par_q, par_v, par_acts, full=True)
        c_pert_traj, _ = c_reference(maze, par_q, par_v, par_acts, perturb=1e-6, full=True)
        c_final, c_pert = c_traj[:, -1], c_pert_traj[:, -1]
        floor = np.abs(c_pert - c_final).max(-1)
        floor_traj = np.abs(c_pert_traj - c_traj).max(-1)
        for walls in a.walls:
            for solver, max_con in [(s, c) for s in a.solvers for c in a.max_contacts]:
                it, ls = (None, None) if solver == 'default' else map(int, solver.split('/'))
                env = make_env(EnvConfig(body='ant', maze=layout, walls=walls, solver_iterations=it, ls_iterations=ls,
                                         max_contacts=None if max_con < 0 else max_con))
                label = f'MJX walls={walls} solver={env.mj_model.opt.iterations}/{env.mj_model.opt.ls_iterations}'
                ncon = len(mjx.make_data(env.model)._impl.contact.dist)
                run = make_run(env, n_par)
                parity = None
                for b in a.batch:
                    q, v = random_starts(maze, qpos0, rng, b)
                    q[:n_par], v[:n_par] = par_q, par_v
                    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
                    states = jax.vmap(env.state_at)(jax.random.split(jax.random.PRNGKey(0), b), f32(q), f32(v),
                                                    f32(q[:, :2] + 100.0))
                    try:
                        first, best, (_, obs) = timed(run, states, jnp.asarray(acts_all[:, :b]), repeats=2)
                    except Exception as e:  # e.g. out of device memory for large batches of per-cell walls
                        rows.append([layout, label, ncon, b, '-', '-', f'failed: {type(e).__name__}', '-', '-', '-'])
                        print(rows[-1], str(e)[:200], flush=True)
                        continue
                    if parity is None:
                        err = np.abs(np.asarray(obs[t_par - 1]) - c_final).max(-1)
                        parity = f'{err.max():.1e} / {np.median(err):.1e}'
                        if a.diagnose and not diagnosed:
                            diagnose(obs[:t_par], c_traj, c_touch, floor_traj, f'{layout} {label} batch {b}')
                            diagnosed = True
                    tps = b * a.steps / best
                    rows.append([layout, label, ncon, b, f'{first - best:.1f}', f'{best:.2f}', f'{tps:,.0f}',
                                 f'{tps / sps:.1f}x' if sps else '-', parity,
                                 f'{floor.max():.1e} / {np.median(floor):.1e}'])
                    print(rows[-1], flush=True)
    table(f'ant maze env steps on {jax.devices()[0].device_kind} ({a.steps} steps per run; parity: max / median '
          f'|state - C engine| over {n_par} near-wall starts after {t_par} steps)',
          ['layout', 'env', 'contacts', 'batch', 'compile s', 'run s', 'env steps/s', 'vs ogbench',
           'parity vs C', 'C vs C (1e-6)'], rows, 'bench_ant.md')


if __name__ == '__main__':
    main()
