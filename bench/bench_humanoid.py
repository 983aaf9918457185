"""Humanoid maze: MJX (float32) against MuJoCo's C engine (float64) from near-wall states,
per MJX solver budget and contact cap, beside the C engine against itself started 1e-6 away
(the floor any float32 run can reach on chaotic contacts), and env steps/s.

  python bench/bench_humanoid.py --steps 10 --envs 4                        # CPU check (~2 min)
  python bench/bench_humanoid.py --solvers default 100/50 4/4 --max-contacts -1 0 --steps 20 --envs 16

Starts (humanoid.near_wall_starts): OGBench's reset pose, 40 random-action steps (it lands),
then moved next to a wall with a push towards it; then `--steps` env steps of random
actions. The C reference is the per-cell model, whose C-engine steps equal ogbench's own
env.step() (tests/test_humanoid.py). One compile per solver x max-contacts (about a minute
on a CPU). Error: max over the state (qpos, qvel) after step t, max / median over starts.
"""

import argparse

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from bench.common import table, timed
from mjx_gcrl.env import EnvConfig, humanoid, make_env, mazes


def make_run(env):
    """jit(states, acts [T, B, 21]) -> [T, B, 55] states after each step, wall contact [T, B]."""
    step = jax.vmap(env.step)
    wall = jnp.asarray(env.mj_model.geom_conaffinity == 2)

    @jax.jit
    def run(states, acts):
        def body(s, a):
            s = step(s, a)
            c = s.data._impl.contact
            touch = ((wall[c.geom1] | wall[c.geom2]) & (c.dist < c.includemargin)).any(-1)
            return s, (jnp.concatenate([s.data.qpos, s.data.qvel], -1), touch)
        return jax.lax.scan(body, states, acts)[1]
    return run


def starts(maze, n, seed=0):
    ref = humanoid.build_humanoid_spec(maze, 'cells').compile()
    rng = np.random.default_rng(seed)
    qpos, qvel, _ = humanoid.near_wall_starts(maze, ref, rng, n)
    return ref, qpos, qvel


def c_reference(ref, qpos, qvel, acts, perturb=0.0, seed=1):
    rng = np.random.default_rng(seed)
    outs = [humanoid.c_rollout(ref, q + perturb * rng.standard_normal(q.shape) * (np.arange(len(q)) >= 7), v, a)
            for q, v, a in zip(qpos, qvel, acts)]
    return np.stack([o[0] for o in outs]), np.stack([o[1] for o in outs])  # [P, T, 55], [P, T]


def errs(traj, ref):
    e = np.abs(traj - ref).max(-1)  # [P, T]
    return e


def main():
    p = argparse.ArgumentParser()
    p.add_argument('--layout', default='medium')
    p.add_argument('--solvers', nargs='+', default=['default'],
                   help='MJX solver budgets "iterations/ls_iterations", or "default" (HumanoidMazeEnv\'s)')
    p.add_argument('--max-contacts', nargs='+', type=int, default=[-1],
                   help='contacts MJX keeps per contact dimension (0: all; -1: HumanoidMazeEnv\'s default)')
    p.add_argument('--walls', default='local')
    p.add_argument('--steps', type=int, default=20, help='env steps from each start')
    p.add_argument('--envs', type=int, default=8, help='near-wall starts')
    a = p.parse_args()
    maze = mazes.load_maze(a.layout)
    ref, qpos, qvel = starts(maze, a.envs)
    acts = np.random.default_rng(2).uniform(-1, 1, (a.envs, a.steps, 21))
    c_traj, c_touch = c_reference(ref, qpos, qvel, acts)
    c_pert, _ = c_reference(ref, qpos, qvel, acts, perturb=1e-6)
    floor = errs(c_pert, c_traj)
    marks = sorted({1, 5, 10, a.steps} & set(range(1, a.steps + 1)))
    fmt = lambda e: f'{e.max():.1e} / {np.median(e):.1e}'  # noqa: E731
    rows = [['C engine, started 1e-6 away', '-', '-', '-'] + [fmt(floor[:, t - 1]) for t in marks]
            + [f'{c_touch.mean():.2f}', '-']]
    print(rows[-1], flush=True)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    for solver in a.solvers:
        for max_con in a.max_contacts:
            it, ls = (None, None) if solver == 'default' else map(int, solver.split('/'))
            env = make_env(EnvConfig(body='humanoid', maze=a.layout, walls=a.walls, solver_iterations=it,
                                     ls_iterations=ls, max_contacts=None if max_con < 0 else max_con))
            ncon = len(mjx.make_data(env.model)._impl.contact.dist)
            states = jax.vmap(env.state_at)(jax.random.split(jax.random.PRNGKey(0), a.envs), f32(qpos), f32(qvel),
                                            f32(qpos[:, :2] + 100.0))
            first, best, (traj, touch) = timed(make_run(env), states, f32(acts.transpose(1, 0, 2)))
            e = errs(np.asarray(traj).transpose(1, 0, 2), c_traj)
            same_touch = (np.asarray(touch).T == c_touch).mean()
            rows.append([f'MJX {env.mj_model.opt.iterations}/{env.mj_model.opt.ls_iterations}', ncon,
                         f'{first - best:.0f}', f'{a.envs * a.steps / best:,.0f}']
                        + [fmt(e[:, t - 1]) for t in marks] + [f'{c_touch.mean():.2f}', f'{same_touch:.2f}'])
            print(rows[-1], flush=True)
    table(f'humanoid maze ({a.layout}, walls {a.walls}) on {jax.devices()[0].device_kind}: |state - C engine| '
          f'after step t, max / median over {a.envs} near-wall starts',
          ['engine (solver iterations / line search)', 'contact slots', 'compile s', 'env steps/s']
          + [f't={t}' for t in marks] + ['C wall touch', 'same touch'], rows, 'bench_humanoid.md')


if __name__ == '__main__':
    main()
