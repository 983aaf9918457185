"""Humanoid maze: MJX (float32) against MuJoCo's C engine (float64) from near-wall states,
per MJX solver budget and contact cap, beside the C engine against itself started 1e-6 away
(the floor any float32 run can reach on chaotic contacts) and 1e-4 away (how far the contacts
carry a larger nudge), and env steps/s; or (--throughput)
the env's steps/s at scale beside the C engine's on one CPU core.

  python bench/bench_humanoid.py --steps 10 --envs 4                        # CPU check (~2 min)
  python bench/bench_humanoid.py --solvers default 100/50 4/4 --max-contacts -1 0 --steps 20 --envs 16
  python bench/bench_humanoid.py --throughput --worlds 1024 8192 --layouts medium giant [--steps 100]
  python bench/bench_humanoid.py --throughput --worlds 8 --layouts tiny --steps 5   # CPU check (~2 min)

Throughput: per layout, `jax.vmap(env.reset)` of max(--worlds) worlds (task i % num_tasks;
in batches of 8 on a CPU, where XLA's runtime was seen to hang on 48 worlds of this reset's
while loop), then per --worlds the first that many of them, `--steps` env steps of random
actions in [-1, 1]^21 (vmapped `env.step` in a jitted `lax.scan`; one compile per layout x
worlds). Baseline, same run: MuJoCo's C engine on the per-cell model (ogbench's env's
physics, tests/test_humanoid.py) on one CPU core, `--c-steps` env steps of frame_skip
mj_steps under random actions, episodes of `--steps` steps from the first 8 MJX reset states.

Starts (humanoid.near_wall_starts): OGBench's reset pose, 40 random-action steps (it lands),
then moved next to a wall with a push towards it; then `--steps` env steps of random
actions. The C reference is the per-cell model, whose C-engine steps equal ogbench's own
env.step() (tests/test_humanoid.py). One compile per solver x max-contacts (about a minute
on a CPU). Error: max over the state (qpos, qvel) after step t, max / median over starts.
"""

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import mujoco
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


def cpu_batch(n):
    """Worlds per call: 8 on a CPU, where XLA's runtime was seen to hang on 48 worlds of the
    reset's while loop and on 64 near-wall starts' steps; n elsewhere."""
    return 8 if jax.default_backend() == 'cpu' else n


def batched_reset(env, n, seed=0):
    """n reset States (task i % num_tasks) and the seconds it took (compile included): one
    vmapped batch, or batches of 8 on a CPU (XLA's CPU runtime was seen to hang at 48)."""
    reset = jax.jit(jax.vmap(env.reset))
    chunk = cpu_batch(n)
    m = -(-n // chunk) * chunk  # equal batches: one compile
    keys = jax.random.split(jax.random.PRNGKey(seed), m)
    tasks = jnp.arange(m) % env.num_tasks
    t0 = time.perf_counter()
    parts = [reset(keys[i:i + chunk], tasks[i:i + chunk]) for i in range(0, m, chunk)]
    states = parts[0] if len(parts) == 1 else jax.tree.map(lambda *x: jnp.concatenate(x), *parts)
    states = jax.block_until_ready(jax.tree.map(lambda x: x[:n], states))
    return states, time.perf_counter() - t0


def make_steps(env):
    """jit(states, acts [T, B, 21]) -> the states after T vmapped env steps."""
    step = jax.vmap(env.step)
    return jax.jit(lambda states, acts: jax.lax.scan(lambda s, a: (step(s, a), None), states, acts)[0])


def c_steps_per_s(maze, qpos, qvel, steps, total, frame_skip, seed=3):
    """MuJoCo's C engine on the per-cell model, pinned to one CPU core: `total` env steps
    (frame_skip mj_steps each) of random actions, episodes of `steps` from (qpos, qvel) [P, 28 / 27]."""
    ref = humanoid.build_humanoid_spec(maze, 'cells').compile()
    d = mujoco.MjData(ref)
    acts = np.random.default_rng(seed).uniform(-1, 1, (total, ref.nu))
    cpus = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(cpus)})
    try:
        t0 = time.perf_counter()
        for i, a in enumerate(acts):
            if i % steps == 0:
                mujoco.mj_resetData(ref, d)
                k = (i // steps) % len(qpos)
                d.qpos[:], d.qvel[:] = qpos[k], qvel[k]
            d.ctrl[:] = a
            mujoco.mj_step(ref, d, nstep=frame_skip)
        dt = time.perf_counter() - t0
    finally:
        os.sched_setaffinity(0, cpus)
    return total / dt, bool(np.isfinite(d.qpos).all())


def throughput(a):
    steps = a.steps or 100
    rows = []
    header = ['layout', 'engine', 'worlds', 'reset s (max worlds, incl. compile)', 'compile s', 'run s',
              'env steps/s', 'vs C engine', 'finite']
    title = (f'humanoid maze env steps/s on {jax.devices()[0].device_kind} (walls {a.walls}, {steps} env steps of '
             f'random actions per run, 5 physics steps each) beside the C engine on one CPU core')
    for layout in a.layouts:
        env = make_env(EnvConfig(body='humanoid', maze=layout, walls=a.walls))
        all_states, reset_s = batched_reset(env, max(a.worlds))
        print(f'{layout}: reset of {max(a.worlds)} worlds {reset_s:.1f} s (compile included)', flush=True)
        q0 = np.asarray(all_states.data.qpos[:8], np.float64)
        v0 = np.asarray(all_states.data.qvel[:8], np.float64)
        c_sps, c_ok = c_steps_per_s(env.maze, q0, v0, steps, a.c_steps, env.frame_skip)
        rows.append([layout, f'C engine (MuJoCo {mujoco.__version__}, per-cell walls, 1 core, baseline)', 1, '-', '-',
                     f'{a.c_steps / c_sps:.2f}', f'{c_sps:,.0f}', '1.0x', f'{c_ok}'])
        print(rows[-1], flush=True)
        run = make_steps(env)
        label = f'MJX (solver {env.mj_model.opt.iterations}/{env.mj_model.opt.ls_iterations})'
        for i, w in enumerate(a.worlds):
            states = jax.tree.map(lambda x: x[:w], all_states)
            acts = jax.random.uniform(jax.random.PRNGKey(w), (steps, w, env.act_dim), minval=-1.0, maxval=1.0)
            try:
                first, best, out = timed(run, states, acts, repeats=a.repeats)
            except Exception as e:  # e.g. out of device memory
                rows.append([layout, label, w, '-', '-', '-', f'failed: {type(e).__name__}', '-', '-'])
                print(rows[-1], str(e)[:200], flush=True)
                continue
            finite = float(jnp.isfinite(out.data.qpos).all(-1).mean())
            sps = w * steps / best
            rows.append([layout, label, w, f'{reset_s:.1f}' if i == 0 else '', f'{first - best:.1f}', f'{best:.2f}',
                         f'{sps:,.0f}', f'{sps / c_sps:.1f}x', f'{finite:.3f}'])
            print(rows[-1], flush=True)
            del states, acts, out
        # the table so far after each layout: a run cut off at its time limit keeps what it measured
        table(title, header, rows, 'bench_humanoid_throughput.md')


def main():
    p = argparse.ArgumentParser()
    p.add_argument('--layout', default='medium')
    p.add_argument('--solvers', nargs='+', default=['default'],
                   help='MJX solver budgets "iterations/ls_iterations", or "default" (HumanoidMazeEnv\'s)')
    p.add_argument('--max-contacts', nargs='+', type=int, default=[-1],
                   help='contacts MJX keeps per contact dimension (0: all; -1: HumanoidMazeEnv\'s default)')
    p.add_argument('--walls', default='local')
    p.add_argument('--steps', type=int, default=None,
                   help='env steps from each start (default 20); --throughput: per timed run (default 100)')
    p.add_argument('--envs', type=int, default=8, help='near-wall starts')
    p.add_argument('--throughput', action='store_true', help='env steps/s at scale beside the C engine instead')
    p.add_argument('--worlds', nargs='+', type=int, default=[1024, 8192], help='--throughput: vmapped worlds')
    p.add_argument('--layouts', nargs='+', default=['medium', 'giant'], help='--throughput: layouts')
    p.add_argument('--c-steps', type=int, default=2000, help='--throughput: C-engine env steps per layout')
    p.add_argument('--repeats', type=int, default=2, help='--throughput: timed runs after the first (best kept)')
    a = p.parse_args()
    if a.throughput:
        return throughput(a)
    a.steps = a.steps or 20
    maze = mazes.load_maze(a.layout)
    ref, qpos, qvel = starts(maze, a.envs)
    acts = np.random.default_rng(2).uniform(-1, 1, (a.envs, a.steps, 21))
    c_traj, c_touch = c_reference(ref, qpos, qvel, acts)
    c_pert, _ = c_reference(ref, qpos, qvel, acts, perturb=1e-6)
    floor = errs(c_pert, c_traj)
    marks = sorted({1, 5, 10, a.steps} & set(range(1, a.steps + 1)))
    fmt = lambda e: f'{e.max():.1e} / {np.median(e):.1e}'  # noqa: E731
    past = lambda e: f'{(e[:, -1] > floor[:, -1].max()).sum()} of {a.envs}'  # noqa: E731
    rows = [['C engine, started 1e-6 away', '-', '-', '-'] + [fmt(floor[:, t - 1]) for t in marks]
            + [f'{c_touch.mean():.2f}', '-', '-']]
    print(rows[-1], flush=True)
    # a nudge 100x larger: how far the contacts carry it, beside where MJX's float32 and its
    # solver budget put it
    wide = errs(c_reference(ref, qpos, qvel, acts, perturb=1e-4)[0], c_traj)
    rows.append(['C engine, started 1e-4 away', '-', '-', '-'] + [fmt(wide[:, t - 1]) for t in marks]
                + [f'{c_touch.mean():.2f}', '-', past(wide)])
    print(rows[-1], flush=True)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    for solver in a.solvers:
        for max_con in a.max_contacts:
            it, ls = (None, None) if solver == 'default' else map(int, solver.split('/'))
            env = make_env(EnvConfig(body='humanoid', maze=a.layout, walls=a.walls, solver_iterations=it,
                                     ls_iterations=ls, max_contacts=None if max_con < 0 else max_con))
            ncon = len(mjx.make_data(env.model)._impl.contact.dist)
            run = make_run(env)
            state_at = jax.jit(jax.vmap(env.state_at))
            keys = jax.random.split(jax.random.PRNGKey(0), a.envs)

            def run_starts(idx):
                states = state_at(keys[idx], f32(qpos[idx]), f32(qvel[idx]), f32(qpos[idx, :2] + 100.0))
                return run(states, f32(acts[idx].transpose(1, 0, 2)))

            def run_all():
                chunk = cpu_batch(a.envs)
                outs = [run_starts(np.arange(i, min(i + chunk, a.envs))) for i in range(0, a.envs, chunk)]
                return jax.tree.map(lambda *x: jnp.concatenate(x, axis=1), *outs)

            first, best, (traj, touch) = timed(run_all)
            e = errs(np.asarray(traj).transpose(1, 0, 2), c_traj)
            same_touch = (np.asarray(touch).T == c_touch).mean()
            rows.append([f'MJX {env.mj_model.opt.iterations}/{env.mj_model.opt.ls_iterations}', ncon,
                         f'{first - best:.0f}', f'{a.envs * a.steps / best:,.0f}']
                        + [fmt(e[:, t - 1]) for t in marks] + [f'{c_touch.mean():.2f}', f'{same_touch:.2f}', past(e)])
            print(rows[-1], flush=True)
            worst = np.argsort(-e[:, -1])[:5]  # is MJX off where the contacts carry a nudge far?
            print(f'  worst starts at t={a.steps}: ' + ', '.join(
                f'{k}: MJX {e[k, -1]:.1e}, C nudged 1e-4 {wide[k, -1]:.1e}' for k in worst), flush=True)
    table(f'humanoid maze ({a.layout}, walls {a.walls}) on {jax.devices()[0].device_kind}: |state - C engine| '
          f'after step t, max / median over {a.envs} near-wall starts',
          ['engine (solver iterations / line search)', 'contact slots', 'compile s', 'env steps/s']
          + [f't={t}' for t in marks] + ['C wall touch', 'same touch', f'starts past the 1e-6 spread\'s max at t={a.steps}'],
          rows, 'bench_humanoid.md')


if __name__ == '__main__':
    main()
