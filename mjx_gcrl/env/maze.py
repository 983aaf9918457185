"""What every maze env shares in MJX: static structure on the object, pure reset/step over State.

Each body's model is built with `mujoco.MjSpec` from the layout (no XML files). Walls come in
four forms, selected by `EnvConfig.walls`:

- "cells": one box per wall cell, as OGBench's XML has it (the reference geometry);
- "merged": wall cells merged into few rectangles (same solid, fewer collision pairs);
- "local": the 8 cells around the agent's current cell as mocap boxes, moved every env
  step (a wall box sits on each wall neighbour, free neighbours park their box far
  away). Within one env step the point moves at most 0.2*sqrt(2), so only the 8
  neighbour cells of the cell it starts in can be touched: the contact set is the
  same as with "cells", at a constant 8 collision pairs whatever the maze size.
- "near": 3 mocap boxes on the neighbours next to the quadrant of the cell the agent
  is in (the side neighbour in x, in y, and the diagonal between them). Exact while the
  agent's reach (its extent around qpos[:2] plus how far it moves in one env step) stays
  below half a cell (2): the point's is 0.7 + 0.28; the ant's see env/ant.py.

A body (env/point.py, env/ant.py, env/humanoid.py) subclasses `MazeEnv` with its model, observation and
physics step; the floor, walls, State and reset/step are shared.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx

from mjx_gcrl.env import mazes
from mjx_gcrl.env.mazes import MAZE_HEIGHT, MAZE_UNIT, Maze

WALLS = ('cells', 'merged', 'local', 'near')
_PARK = np.array([0.0, 0.0, -50.0])  # where a "local" wall box waits when its cell is free


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Which environment to build."""

    body: str = 'point'
    """Agent body: 'point' (OGBench's point mass), 'ant' or 'humanoid' (env.BODIES); use `env.make_env(cfg)`."""
    maze: str = 'medium'
    """Layout name: a file envs/<maze>.txt."""
    walls: Literal['cells', 'merged', 'local', 'near'] = 'local'
    """Wall geometry in the MJX model (see the module docstring); all are the same solid."""
    episode_length: int | None = None
    """Evaluation episode length in env steps (None: the body's; OGBench: 1000 for point and
    ant mazes, 2000 for humanoid mazes, 4000 on the giant one)."""
    integrator: Literal['rk4', 'euler'] = 'rk4'
    """Physics integrator of the point and the ant. OGBench uses RK4 for them; Euler is faster
    but does not match it. (The humanoid always runs OGBench's Euler.)"""
    solver_iterations: int | None = None
    """Constraint solver iterations in MJX (None: the body's `mjx_solver_iterations`).
    OGBench's XML has 100 with tolerance 1e-8, which float32 never reaches: under vmap
    the solver's while loop then runs all of them for every env."""
    ls_iterations: int | None = None
    """Line-search iterations per solver iteration in MJX (None: the body's
    `mjx_ls_iterations`; OGBench's XML has 50)."""
    max_contacts: int | None = None
    """Contacts MJX keeps per env, the deepest first (MJX's max_contact_points; ant only).
    None: the body's `mjx_max_contacts`; 0: all of them."""


@struct.dataclass
class State:
    """Everything that changes during an episode."""

    data: mjx.Data
    obs: jax.Array
    goal_xy: jax.Array
    goal_obs: jax.Array
    key: jax.Array
    t: jax.Array
    success: jax.Array   # reached the goal at this step
    done: jax.Array      # succeeded at some step so far (evaluation ends episodes there)


def _local_device():
    # MJX places models and data on jax.devices()[0] by default, which another host's
    # process cannot address in a multi-host run; this process's first device always can.
    return jax.local_devices()[0]


def put_mjx_model(mj_model: mujoco.MjModel, iterations: int | None, ls_iterations: int | None) -> mjx.Model:
    """Set the MJX solver budget on `mj_model` (None keeps the model's own) and put it on
    this process's first device."""
    if iterations is not None:
        mj_model.opt.iterations = iterations
    if ls_iterations is not None:
        mj_model.opt.ls_iterations = ls_iterations
    return mjx.put_model(mj_model, device=_local_device())


def make_mjx_data(model: mjx.Model) -> mjx.Data:
    return mjx.make_data(model, device=_local_device())


def env_name(body: str, maze: str) -> str:
    return f'{body}maze-{maze}'


def parse_env_name(name: str) -> tuple[str, str, str]:
    """'pointmaze-medium-navigate' -> ('point', 'medium', 'navigate') (a '-v0' suffix is accepted)."""
    name = name[:-3] if name.endswith('-v0') else name
    parts = name.split('-')
    if len(parts) != 3 or not parts[0].endswith('maze'):
        raise ValueError(f'cannot read dataset name {name!r}; expected BODYmaze-MAZE-KIND, '
                         'e.g. pointmaze-medium-navigate')
    return parts[0][:-4], parts[1], parts[2]


def add_floor(spec, maze: Maze | None, **contact):
    """OGBench's floor: a plane centred on the maze (or at the origin when there is none)."""
    if maze is None:
        pos, size = [0, 0, 0], [100, 100, 0.2]
    else:
        h, w = maze.shape
        pos, size = [2 * (w - 3), 2 * (h - 3), 0], [2 * w, 2 * h, 0.2]
    floor = spec.worldbody.add_geom(name='floor', type=mujoco.mjtGeom.mjGEOM_PLANE, pos=pos, size=size)
    floor.contype, floor.conaffinity, floor.condim = 1, 1, 3
    _set_contact(floor, contact)
    return floor


def add_walls(spec, maze: Maze, walls: str, **contact):
    """Add the maze's walls in the given form (see the module docstring). `contact` sets
    geom contact fields (friction, margin, solref, solimp) to the body's, as OGBench's
    walls inherit the body XML's geom defaults."""
    if walls not in WALLS:
        raise ValueError(f'unknown walls {walls!r}; available: {", ".join(WALLS)}')
    h, z = MAZE_UNIT / 2, MAZE_HEIGHT / 2 * MAZE_UNIT
    if walls == 'cells':
        for i, j in maze.wall_cells_ij():
            x, y = maze.ij_to_xy((i, j))
            _wall_geom(spec.worldbody.add_geom(name=f'block_{i}_{j}', type=mujoco.mjtGeom.mjGEOM_BOX,
                                               pos=[x, y, z], size=[h, h, z]), contact)
    elif walls == 'merged':
        for k, (x0, y0, x1, y1) in enumerate(maze.walls):
            _wall_geom(spec.worldbody.add_geom(name=f'wall_{k}', type=mujoco.mjtGeom.mjGEOM_BOX,
                                               pos=[(x0 + x1) / 2, (y0 + y1) / 2, z],
                                               size=[(x1 - x0) / 2, (y1 - y0) / 2, z]), contact)
    else:
        for k in range(NUM_MOCAP_WALLS[walls]):
            b = spec.worldbody.add_body(name=f'local_wall_{k}', mocap=True, pos=_park(k))
            _wall_geom(b.add_geom(name=f'local_wall_geom_{k}', type=mujoco.mjtGeom.mjGEOM_BOX,
                                  size=[h, h, z]), contact)


NUM_MOCAP_WALLS = {'local': 8, 'near': 3}


def _park(k):
    return _PARK + [10.0 * k, 0, 0]


def _wall_geom(g, contact):
    # Walls only receive contacts (contype 0, conaffinity bit 2), from the agent (contype 3).
    # Mocap walls are separate bodies, so with contype 2 they would also collide with each
    # other and with the floor: 28 box-box pairs whose contacts move nothing (11x slower).
    g.contype, g.conaffinity = 0, 2
    g.friction = [1.0, 0.5, 0.5]
    g.condim = 3
    _set_contact(g, contact)


def _set_contact(g, contact):
    for k, v in contact.items():
        setattr(g, k, v)


class MazeEnv:
    """What every body's maze env shares: OGBench's locomaze rules (reset procedure, start
    and goal noise, walls, teleports, success). Holds only static structure; `reset` and
    `step` are pure. A body (env/point.py, env/ant.py) supplies `build_model`, `get_obs`,
    `physics` and its action size and MJX solver budget."""

    frame_skip = 5
    act_dim: int
    success_radius = 1.0
    num_random_reset_steps = 5
    # MJX solver budget (None: the model's own); each body sets its own
    mjx_solver_iterations: int | None = None
    mjx_ls_iterations: int | None = None

    def __init__(self, cfg: EnvConfig = EnvConfig(), maze: Maze | None = None):
        self.maze = maze if maze is not None else mazes.load_maze(cfg.maze)
        if cfg.episode_length is None:
            cfg = dataclasses.replace(cfg, episode_length=self.default_episode_length(self.maze))
        self.cfg = cfg
        self.mj_model = self.build_model()
        self.model = put_mjx_model(
            self.mj_model,
            cfg.solver_iterations if cfg.solver_iterations is not None else self.mjx_solver_iterations,
            cfg.ls_iterations if cfg.ls_iterations is not None else self.mjx_ls_iterations)
        self.tables = mazes.tables(self.maze)
        self.obs_dim = int(jax.eval_shape(self.get_obs, make_mjx_data(self.model)).shape[0])
        self.task_init = jnp.asarray(self.maze.ij_to_xy(self.maze.tasks[:, 0]), jnp.float32)
        self.task_goal = jnp.asarray(self.maze.ij_to_xy(self.maze.tasks[:, 1]), jnp.float32)
        self.num_tasks = len(self.maze.tasks)
        m = self.maze
        self._tele_in = jnp.asarray(m.ij_to_xy(m.teleport_in), jnp.float32).reshape(-1, 2)
        self._tele_out = jnp.asarray(m.ij_to_xy(m.teleport_out), jnp.float32).reshape(-1, 2)
        if cfg.walls in NUM_MOCAP_WALLS:
            self._wall_table = jnp.asarray(mocap_wall_table(m, cfg.walls), jnp.float32)
        # the physics steps as one jitted function: every reset, step and rollout of a program
        # (a collection, an evaluation) calls this one trace rather than tracing its own (the
        # CPU tests' one-program run, collection to evaluation, traces in 26.5 s where it took
        # 40.3: bench/bench_trace.py)
        self._substeps = jax.jit(self._frame_steps)

    @staticmethod
    def default_episode_length(maze: Maze) -> int:
        """OGBench's evaluation episode length on `maze` (point and ant: 1000 everywhere)."""
        del maze
        return 1000

    def build_model(self) -> mujoco.MjModel:
        raise NotImplementedError

    def get_obs(self, data):
        raise NotImplementedError

    def physics(self, data, action):
        """One env step of the body's physics from `data` under `action`."""
        raise NotImplementedError

    @property
    def name(self):
        return env_name(self.cfg.body, self.maze.name)

    # --- pieces -----------------------------------------------------------------------

    def noise_xy(self, key, xy):
        """OGBench's start/goal noise: U(-1, 1) * maze_unit / 4 on each axis."""
        return xy + jax.random.uniform(key, xy.shape, minval=-1.0, maxval=1.0) * (MAZE_UNIT / 4)

    def _init_data(self, key):
        """OGBench's reset_model: qpos0 + U(-0.1, 0.1), qvel = 0.1 N(0, 1)."""
        k1, k2 = jax.random.split(key)
        d = make_mjx_data(self.model)
        qpos = jnp.asarray(self.mj_model.qpos0) + jax.random.uniform(k1, (self.mj_model.nq,), minval=-0.1, maxval=0.1)
        qvel = 0.1 * jax.random.normal(k2, (self.mj_model.nv,))
        return d.replace(qpos=qpos, qvel=qvel)

    def _init_pair(self, k_goal, k_init):
        """The two `_init_data` draws of a reset (the goal's, the start's)."""
        return self._init_data(k_goal), self._init_data(k_init)

    def _place_walls(self, data):
        """Move the mocap wall boxes to the agent's cell (from qpos[:2] when the step starts)."""
        if self.cfg.walls not in NUM_MOCAP_WALLS:
            return data
        return data.replace(mocap_pos=mocap_wall_pos(self._wall_table, data.qpos[:2]))

    def mjx_step(self, data):
        """One physics step (the ant's follows the C engine: env/physics.py)."""
        return mjx.step(self.model, data)

    def _frame_steps(self, data):
        """frame_skip physics steps (called as `_substeps`, its jitted form)."""
        # Full float32 matmuls: GPUs otherwise run float32 dots as TF32 (10-bit mantissa),
        # which puts the ant 0.28 (median) off the C engine after 20 steps on an H100.
        with jax.default_matmul_precision('highest'):
            return jax.lax.fori_loop(0, self.frame_skip, lambda _, d: self.mjx_step(d), data)

    def set_xy(self, data, xy):
        return data.replace(qpos=data.qpos.at[:2].set(xy))

    def physics_rollout(self, xy, actions):
        """qpos after each of `actions` [T, act_dim], stepping the physics alone (no reset
        noise, goals or teleports) from rest at `xy`: what parity checks against the
        ogbench env's own `step()` compare. Pure; vmap it over starts."""
        def body(d, a):
            d = self.physics(d, a)
            return d, d.qpos
        return jax.lax.scan(body, self.set_xy(self._init_data(jax.random.PRNGKey(0)), xy), actions)[1]

    def _teleport(self, data, key):
        if not self.maze.has_teleport:
            return data
        xy = data.qpos[:2]
        near = jnp.linalg.norm(self._tele_in - xy, axis=-1) <= self.maze.teleport_radius * 1.5
        out = self._tele_out[jax.random.randint(key, (), 0, len(self._tele_out))]
        return self.set_xy(data, jnp.where(near.any(), out, xy))

    # --- the interface ----------------------------------------------------------------

    def reset_to(self, key, init_xy, goal_xy) -> State:
        """OGBench's reset: random steps, goal observation at goal_xy, then reset at init_xy.

        init_xy and goal_xy are used as given (callers add the start/goal noise)."""
        k_goal, k_acts, k_init, k_state = jax.random.split(key, 4)
        data, init = self._init_pair(k_goal, k_init)
        acts = jax.random.uniform(k_acts, (self.num_random_reset_steps, self.act_dim), minval=-1.0, maxval=1.0)
        data, _ = jax.lax.scan(lambda d, a: (self.physics(d, a), None), data, acts)
        goal_obs = self.get_obs(self.set_xy(data, goal_xy))
        data = self.set_xy(init, init_xy)
        return State(data=data, obs=self.get_obs(data), goal_xy=goal_xy, goal_obs=goal_obs, key=k_state,
                     t=jnp.zeros((), jnp.int32), success=jnp.zeros((), bool), done=jnp.zeros((), bool))

    def state_at(self, key, qpos, qvel, goal_xy) -> State:
        """An episode's first State at a given physical state (no reset procedure, no goal
        observation): for checks against another engine from the same state."""
        data = make_mjx_data(self.model).replace(qpos=qpos, qvel=qvel)
        obs = self.get_obs(data)
        return State(data=data, obs=obs, goal_xy=goal_xy, goal_obs=jnp.zeros_like(obs), key=key,
                     t=jnp.zeros((), jnp.int32), success=jnp.zeros((), bool), done=jnp.zeros((), bool))

    def reset(self, key, task) -> State:
        """Reset for evaluation task `task` (0-based), with OGBench's start and goal noise."""
        k1, k2, k3 = jax.random.split(key, 3)
        init_xy = self.noise_xy(k1, self.task_init[task])
        goal_xy = self.noise_xy(k2, self.task_goal[task])
        return self.reset_to(k3, init_xy, goal_xy)

    def step(self, state: State, action) -> State:
        """OGBench's maze step: the physics, then success at the new position, then a
        teleport's jump. As in OGBench, the observation returned is the one from before the
        jump; the physical state (`data`) is already at the exit, and the next step starts
        there."""
        key, k_tele = jax.random.split(state.key)
        data = self.physics(state.data, action)
        obs = self.get_obs(data)
        success = jnp.linalg.norm(data.qpos[:2] - state.goal_xy) <= self.success_radius
        data = self._teleport(data, k_tele)
        return state.replace(data=data, obs=obs, key=key, t=state.t + 1, success=success,
                             done=state.done | success)


def _ring_table(maze: Maze) -> np.ndarray:
    """For each cell, the mocap positions of the 8 local wall boxes."""
    h, w = maze.shape
    z = MAZE_HEIGHT / 2 * MAZE_UNIT
    out = np.zeros((h, w, 8, 3))
    offs = [(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)]
    for i in range(h):
        for j in range(w):
            for k, (di, dj) in enumerate(offs):
                ni, nj = i + di, j + dj
                if 0 <= ni < h and 0 <= nj < w and maze.grid[ni, nj]:
                    x, y = maze.ij_to_xy((ni, nj))
                    out[i, j, k] = [x, y, z]
                else:
                    out[i, j, k] = _park(k)
    return out


def _near_table(maze: Maze) -> np.ndarray:
    """For each cell and quadrant (qy, qx) (1 = the upper half in y / x), the mocap
    positions of the 3 "near" wall boxes: x side, y side, the diagonal between them."""
    h, w = maze.shape
    z = MAZE_HEIGHT / 2 * MAZE_UNIT
    out = np.zeros((h, w, 2, 2, 3, 3))
    for i in range(h):
        for j in range(w):
            for qy in (0, 1):
                for qx in (0, 1):
                    di, dj = 2 * qy - 1, 2 * qx - 1
                    for k, (ni, nj) in enumerate(((i, j + dj), (i + di, j), (i + di, j + dj))):
                        if 0 <= ni < h and 0 <= nj < w and maze.grid[ni, nj]:
                            out[i, j, qy, qx, k] = [*maze.ij_to_xy((ni, nj)), z]
                        else:
                            out[i, j, qy, qx, k] = _park(k)
    return out


def mocap_wall_table(maze: Maze, walls: str) -> np.ndarray:
    """Mocap box positions per cell: [H, W, 8, 3] for 'local', [H, W, 2, 2, 3, 3] for 'near'."""
    return {'local': _ring_table, 'near': _near_table}[walls](maze)


def mocap_wall_pos(table, xy):
    """The mocap positions for an agent at xy (one xy; jax, or numpy when table is numpy)."""
    xp = jnp if isinstance(table, jax.Array) else np
    h, w = table.shape[:2]
    # OGBench's xy -> cell rule (mazes.xy_to_ij), written for either array library.
    ij = xp.floor((xy[::-1] + mazes.OFFSET + 0.5 * MAZE_UNIT) / MAZE_UNIT).astype(xp.int32)
    i, j = xp.clip(ij[0], 0, h - 1), xp.clip(ij[1], 0, w - 1)
    if table.ndim == 4:
        return table[i, j]
    centre = ij[::-1] * MAZE_UNIT - mazes.OFFSET
    q = (xy >= centre).astype(xp.int32)
    return table[i, j, q[1], q[0]]
