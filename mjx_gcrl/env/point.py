"""OGBench's point maze in MJX: a sphere on two slide joints that moves 0.2 * action per step."""

from __future__ import annotations

import jax.numpy as jnp
import mujoco

from mjx_gcrl.env.maze import EnvConfig, MazeEnv, add_floor, add_walls
from mjx_gcrl.env.mazes import Maze


def build_point_model(cfg: EnvConfig, maze: Maze) -> mujoco.MjModel:
    """The point maze model (OGBench's point.xml with the maze's floor and walls)."""
    spec = mujoco.MjSpec()
    spec.compiler.inertiafromgeom = True
    spec.option.timestep = 0.02
    spec.option.integrator = (mujoco.mjtIntegrator.mjINT_RK4 if cfg.integrator == 'rk4'
                              else mujoco.mjtIntegrator.mjINT_EULER)
    add_floor(spec, maze)
    _build_point(spec)
    add_walls(spec, maze, cfg.walls)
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


class PointMazeEnv(MazeEnv):
    """The point maze: observation qpos (xy), action a 2-d velocity command in [-1, 1]."""

    act_dim = 2

    # Solver budget of the MJX model. For the point, 4 Newton iterations with 3 line-search
    # steps give the same trajectories as OGBench's 100 / 50 and as 4 / 8 (max |dxy| against
    # the ogbench env over 32 x 200 steps: 1.0e-4 on medium, 1.2e-4 on giant, for 8, 4 and 3
    # line-search steps alike; 2 steps: 2.1e-3 on medium; `bench/bench_solver.py`). Under
    # vmap every line-search step runs for every world, so 3 instead of 8 halves the GPU
    # kernels of each Newton iteration. The C-engine model keeps OGBench's settings.
    mjx_solver_iterations: int | None = 4
    mjx_ls_iterations: int | None = 3

    def __init__(self, cfg: EnvConfig = EnvConfig(), maze: Maze | None = None):
        if cfg.body != 'point':
            raise ValueError(f'PointMazeEnv builds the point maze, not {cfg.body!r}; use env.make_env(cfg)')
        if cfg.max_contacts:
            raise ValueError('max_contacts applies to the ant (the point has one contact per wall box)')
        super().__init__(cfg, maze)

    def build_model(self) -> mujoco.MjModel:
        return build_point_model(self.cfg, self.maze)

    def get_obs(self, data):
        return data.qpos

    def physics(self, data, action):
        """OGBench's point step rule: qpos += 0.2 a, qvel = 0, then frame_skip physics steps."""
        # Local walls are placed from the cell the step starts in (see env/maze.py).
        data = self._place_walls(data)
        data = data.replace(qpos=data.qpos + 0.2 * jnp.clip(action, -1.0, 1.0), qvel=jnp.zeros_like(data.qvel))
        return self._substeps(data)
