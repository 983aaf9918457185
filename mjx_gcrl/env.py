"""The maze environment in MJX: static structure on the object, pure reset/step over State.

The model is built with `mujoco.MjSpec` from the layout (no XML files). Walls come in
three forms, selected by `EnvConfig.walls`:

- "cells": one box per wall cell, as OGBench's XML has it (the reference geometry);
- "merged": wall cells merged into few rectangles (same solid, fewer collision pairs);
- "local": the 8 cells around the agent's current cell as mocap boxes, moved every env
  step (a wall box sits on each wall neighbour, free neighbours park their box far
  away). Within one env step the point moves at most 0.2*sqrt(2), so only the 8
  neighbour cells of the cell it starts in can be touched: the contact set is the
  same as with "cells", at a constant 8 collision pairs whatever the maze size.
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

from mjx_gcrl import mazes
from mjx_gcrl.mazes import MAZE_HEIGHT, MAZE_UNIT, Maze

BODIES = ('point',)
_PARK = np.array([0.0, 0.0, -50.0])  # where a "local" wall box waits when its cell is free


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Which environment to build."""

    body: Literal['point'] = 'point'
    """Agent body. 'point' is OGBench's point mass (ant and humanoid are added by later work)."""
    maze: str = 'medium'
    """Layout name: a file envs/<maze>.txt."""
    walls: Literal['cells', 'merged', 'local'] = 'local'
    """Wall geometry in the MJX model (see the module docstring); all three are the same solid."""
    episode_length: int = 1000
    """Evaluation episode length in env steps (OGBench: 1000 for point and ant mazes)."""
    integrator: Literal['rk4', 'euler'] = 'rk4'
    """Physics integrator. OGBench uses RK4; Euler is faster but does not match it."""
    unroll_substeps: bool = False
    """Unroll the 5 physics substeps in the graph (longer compile, maybe faster on GPU)."""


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


def env_name(body: str, maze: str) -> str:
    return f'{body}maze-{maze}'


def _add_walls_cells(spec, maze: Maze):
    h = MAZE_UNIT / 2
    for i, j in maze.wall_cells_ij():
        x, y = maze.ij_to_xy((i, j))
        g = spec.worldbody.add_geom(name=f'block_{i}_{j}', type=mujoco.mjtGeom.mjGEOM_BOX,
                                    pos=[x, y, MAZE_HEIGHT / 2 * MAZE_UNIT],
                                    size=[h, h, MAZE_HEIGHT / 2 * MAZE_UNIT])
        _wall_geom(g)


def _add_walls_merged(spec, maze: Maze):
    for k, (x0, y0, x1, y1) in enumerate(maze.walls):
        g = spec.worldbody.add_geom(name=f'wall_{k}', type=mujoco.mjtGeom.mjGEOM_BOX,
                                    pos=[(x0 + x1) / 2, (y0 + y1) / 2, MAZE_HEIGHT / 2 * MAZE_UNIT],
                                    size=[(x1 - x0) / 2, (y1 - y0) / 2, MAZE_HEIGHT / 2 * MAZE_UNIT])
        _wall_geom(g)


def _add_walls_local(spec):
    h = MAZE_UNIT / 2
    for k in range(8):
        b = spec.worldbody.add_body(name=f'local_wall_{k}', mocap=True, pos=_PARK + [10.0 * k, 0, 0])
        g = b.add_geom(name=f'local_wall_geom_{k}', type=mujoco.mjtGeom.mjGEOM_BOX,
                       size=[h, h, MAZE_HEIGHT / 2 * MAZE_UNIT])
        _wall_geom(g)


def _wall_geom(g):
    # Walls only receive contacts (contype 0, conaffinity bit 2), from the agent (contype 3).
    # Mocap walls are separate bodies, so with contype 2 they would also collide with each
    # other and with the floor: 28 box-box pairs whose contacts move nothing (11x slower).
    g.contype, g.conaffinity = 0, 2
    g.friction = [1.0, 0.5, 0.5]
    g.condim = 3


def build_mj_model(cfg: EnvConfig, maze: Maze) -> mujoco.MjModel:
    if cfg.body not in BODIES:
        raise ValueError(f'unknown body {cfg.body!r}; available: {", ".join(BODIES)}')
    spec = mujoco.MjSpec()
    spec.compiler.inertiafromgeom = True
    spec.option.timestep = 0.02
    spec.option.integrator = (mujoco.mjtIntegrator.mjINT_RK4 if cfg.integrator == 'rk4'
                              else mujoco.mjtIntegrator.mjINT_EULER)
    h, w = maze.shape
    floor = spec.worldbody.add_geom(name='floor', type=mujoco.mjtGeom.mjGEOM_PLANE,
                                    pos=[2 * (w - 3), 2 * (h - 3), 0], size=[2 * w, 2 * h, 0.2])
    floor.contype, floor.conaffinity, floor.condim = 1, 1, 3
    _build_point(spec)
    {'cells': lambda: _add_walls_cells(spec, maze), 'merged': lambda: _add_walls_merged(spec, maze),
     'local': lambda: _add_walls_local(spec)}[cfg.walls]()
    return spec.compile()


def _build_point(spec):
    # OGBench point.xml: sphere r 0.7 at z 0.7, density 100, two unlimited slide joints.
    torso = spec.worldbody.add_body(name='torso')
    g = torso.add_geom(name='pointbody', type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.7, 0, 0], pos=[0, 0, 0.7])
    g.density, g.condim, g.friction = 100.0, 3, [1.0, 0.5, 0.5]
    g.contype, g.conaffinity = 3, 0
    for name, axis in (('ballx', [1, 0, 0]), ('bally', [0, 1, 0])):
        torso.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=axis)
    for name in ('ballx', 'bally'):
        a = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.ctrlrange, a.ctrllimited = [-1, 1], True


class MazeEnv:
    """A point maze in MJX. Holds only static structure; `reset` and `step` are pure."""

    frame_skip = 5
    act_dim = 2
    success_radius = 1.0
    num_random_reset_steps = 5

    def __init__(self, cfg: EnvConfig = EnvConfig(), maze: Maze | None = None):
        self.cfg = cfg
        self.maze = maze if maze is not None else mazes.load_maze(cfg.maze)
        self.mj_model = build_mj_model(cfg, self.maze)
        self.model = mjx.put_model(self.mj_model)
        self.tables = mazes.tables(self.maze)
        self.obs_dim = self.mj_model.nq
        self.task_init = jnp.asarray(self.maze.ij_to_xy(self.maze.tasks[:, 0]), jnp.float32)
        self.task_goal = jnp.asarray(self.maze.ij_to_xy(self.maze.tasks[:, 1]), jnp.float32)
        self.num_tasks = len(self.maze.tasks)
        m = self.maze
        self._tele_in = jnp.asarray(m.ij_to_xy(m.teleport_in), jnp.float32).reshape(-1, 2)
        self._tele_out = jnp.asarray(m.ij_to_xy(m.teleport_out), jnp.float32).reshape(-1, 2)
        if cfg.walls == 'local':
            self._ring = jnp.asarray(_ring_table(m), jnp.float32)  # [H, W, 8, 3]

    @property
    def name(self):
        return env_name(self.cfg.body, self.maze.name)

    # --- pieces -----------------------------------------------------------------------

    def get_obs(self, data):
        return data.qpos

    def noise_xy(self, key, xy):
        """OGBench's start/goal noise: U(-1, 1) * maze_unit / 4 on each axis."""
        return xy + jax.random.uniform(key, xy.shape, minval=-1.0, maxval=1.0) * (MAZE_UNIT / 4)

    def _init_data(self, key):
        k1, k2 = jax.random.split(key)
        d = mjx.make_data(self.model)
        qpos = jnp.asarray(self.mj_model.qpos0) + jax.random.uniform(k1, (self.mj_model.nq,), minval=-0.1, maxval=0.1)
        qvel = 0.1 * jax.random.normal(k2, (self.mj_model.nv,))
        return d.replace(qpos=qpos, qvel=qvel)

    def _place_walls(self, data):
        if self.cfg.walls != 'local':
            return data
        ij = mazes.xy_to_ij(data.qpos[:2])
        h, w = self.maze.shape
        pos = self._ring[jnp.clip(ij[0], 0, h - 1), jnp.clip(ij[1], 0, w - 1)]
        return data.replace(mocap_pos=pos)

    def physics(self, data, action):
        """OGBench's point step rule: qpos += 0.2 a, qvel = 0, then frame_skip physics steps."""
        # Local walls are placed from the cell the step starts in (see the module docstring).
        data = self._place_walls(data)
        data = data.replace(qpos=data.qpos + 0.2 * jnp.clip(action, -1.0, 1.0), qvel=jnp.zeros_like(data.qvel))
        if self.cfg.unroll_substeps:
            for _ in range(self.frame_skip):
                data = mjx.step(self.model, data)
            return data
        return jax.lax.fori_loop(0, self.frame_skip, lambda _, d: mjx.step(self.model, d), data)

    def set_xy(self, data, xy):
        return data.replace(qpos=data.qpos.at[:2].set(xy))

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
        data = self._init_data(k_goal)
        acts = jax.random.uniform(k_acts, (self.num_random_reset_steps, self.act_dim), minval=-1.0, maxval=1.0)
        data, _ = jax.lax.scan(lambda d, a: (self.physics(d, a), None), data, acts)
        goal_obs = self.get_obs(self.set_xy(data, goal_xy))
        data = self.set_xy(self._init_data(k_init), init_xy)
        return State(data=data, obs=self.get_obs(data), goal_xy=goal_xy, goal_obs=goal_obs, key=k_state,
                     t=jnp.zeros((), jnp.int32), success=jnp.zeros((), bool), done=jnp.zeros((), bool))

    def reset(self, key, task) -> State:
        """Reset for evaluation task `task` (0-based), with OGBench's start and goal noise."""
        k1, k2, k3 = jax.random.split(key, 3)
        init_xy = self.noise_xy(k1, self.task_init[task])
        goal_xy = self.noise_xy(k2, self.task_goal[task])
        return self.reset_to(k3, init_xy, goal_xy)

    def step(self, state: State, action) -> State:
        key, k_tele = jax.random.split(state.key)
        data = self.physics(state.data, action)
        success = jnp.linalg.norm(data.qpos[:2] - state.goal_xy) <= self.success_radius  # before teleport
        data = self._teleport(data, k_tele)
        return state.replace(data=data, obs=self.get_obs(data), key=key, t=state.t + 1, success=success,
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
                    out[i, j, k] = _PARK + [10.0 * k, 0, 0]
    return out
