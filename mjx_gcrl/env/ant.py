"""OGBench's ant maze in MJX: the ant built with `mujoco.MjSpec`, and `AntMazeEnv`.

The body is the classic 4-legged ant of OGBench's locomaze,
written here field by field; tests/test_ant.py checks every compiled model field and
the trajectories against the `ogbench` package's env (identical on the C engine). The
start pose is OGBench's: gymnasium's MujocoEnv resets to the model's qpos0 (torso at z
0.75, joints at 0, outside the ankles' 30-70 deg range), not to the XML's unused
"init_qpos" numeric (z 0.55, ankles at +-1 rad).

MJX runs the ant with env/physics.py: MuJoCo C's RK4 for rotations and its contact
rules for plane-capsule, capsule-box and sphere-box, so that MJX (float64) follows the
C engine to ~1e-14 and float32 differs only by rounding, amplified by the ant's chaotic
contacts.

Walls (`EnvConfig.walls`, see env/maze.py). Every point of the ant lies within
ANT_REACH = 1.21 of the torso centre whatever its joint angles (hip capsule 0.28 + leg
0.28 + ankle 0.57 + radius 0.08), 1.23 with the contact margin (0.02, see below), so:
- "local" (default: 8 boxes on the neighbours of the torso's cell) is exact while the
  torso moves less than 4 - 1.23 = 2.77 in one env step (0.1 s), i.e. below 27 m/s;
- "near" (3 boxes: the x side, y side and diagonal of the torso's quadrant of its cell)
  is exact while it moves less than 2 - 1.23 = 0.77 per env step (7.7 m/s).
The ant walks at ~1 m/s; tests/test_ant.py measures the step length on its rollouts.

Contact pruning as in OGBench's XML: ant geoms have conaffinity 0, so they never pair
with each other, only with the floor and the walls (13 ant geoms x (1 + walls) pairs);
walls never pair with the floor or each other (contype 0). MuJoCo and MJX both add the
two geoms' margins, so every geom keeps OGBench's 0.01 (contact margin 0.02).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_gcrl.env import physics
from mjx_gcrl.env.maze import EnvConfig, MazeEnv, add_floor, add_walls, mocap_wall_pos, mocap_wall_table
from mjx_gcrl.env.mazes import Maze

ANT_REACH = 0.2 * 2 ** 0.5 * 4 + 0.08  # hip aux + leg + 2x ankle lengths, plus the capsule radius
INIT_Z = 0.75
# OGBench's geom defaults for the ant and everything it touches (ant.xml <default>).
CONTACT = dict(margin=0.01, friction=[1.0, 0.5, 0.5], solref=[0.02, 1.0], solimp=[0.8, 0.8, 0.01, 0.5, 2.0])
# name, hip direction (x, y), ankle axis, ankle range (deg); OGBench's ant.xml order.
LEGS = (
    ('front_left_leg', 1, (1, 1), (-1, 1, 0), (30, 70)),
    ('front_right_leg', 2, (-1, 1), (1, 1, 0), (-70, -30)),
    ('back_leg', 3, (-1, -1), (-1, 1, 0), (-70, -30)),
    ('right_back_leg', 4, (1, -1), (1, 1, 0), (30, 70)),
)
LEG_GEOMS = {1: ('aux_1_geom', 'left_leg_geom', 'left_ankle_geom'),
             2: ('aux_2_geom', 'right_leg_geom', 'right_ankle_geom'),
             3: ('aux_3_geom', 'back_leg_geom', 'third_ankle_geom'),
             4: ('aux_4_geom', 'rightback_leg_geom', 'fourth_ankle_geom')}
MOTORS = (4, 1, 2, 3)  # actuator order: (hip_k, ankle_k) for k in this order
ANT_GEOMS = ('torso_geom',) + sum((LEG_GEOMS[k] for k in (1, 2, 3, 4)), ())


def _ant_geom(body, name, **kw):
    g = body.add_geom(name=name, **kw)
    g.condim, g.density = 3, 5.0
    g.contype, g.conaffinity = 3, 0  # bit 1 meets the floor, bit 2 the walls; never each other
    for k, v in CONTACT.items():
        setattr(g, k, v)
    return g


def _capsule(body, name, to):
    return _ant_geom(body, name, type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.08, 0, 0],
                     fromto=[0, 0, 0, to[0], to[1], 0])


def _hinge(body, name, axis, rng):
    j = body.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_HINGE, axis=axis, range=rng)
    j.limited = mujoco.mjtLimited.mjLIMITED_TRUE
    j.armature, j.damping = 1.0, [1.0, 0.0, 0.0]  # damping: linear coefficient first
    return j


def add_ant(spec: mujoco.MjSpec) -> mujoco.MjsBody:
    """Add OGBench's ant (torso at z 0.75, free joint, 4 legs, 8 motors) to `spec`."""
    torso = spec.worldbody.add_body(name='torso', pos=[0, 0, INIT_Z])
    root = torso.add_freejoint(name='root')
    root.margin = 0.01  # as OGBench's XML (no effect: a free joint has no limit)
    _ant_geom(torso, 'torso_geom', type=mujoco.mjtGeom.mjGEOM_SPHERE, size=[0.25, 0, 0])
    for name, k, (sx, sy), axis, ankle_range in LEGS:
        aux_geom, leg_geom, ankle_geom = LEG_GEOMS[k]
        leg = torso.add_body(name=name)
        _capsule(leg, aux_geom, (0.2 * sx, 0.2 * sy))
        aux = leg.add_body(name=f'aux_{k}', pos=[0.2 * sx, 0.2 * sy, 0])
        _hinge(aux, f'hip_{k}', [0, 0, 1], [-30, 30])
        _capsule(aux, leg_geom, (0.2 * sx, 0.2 * sy))
        foot = aux.add_body(name=f'foot_{k}', pos=[0.2 * sx, 0.2 * sy, 0])
        _hinge(foot, f'ankle_{k}', list(axis), list(ankle_range))
        _capsule(foot, ankle_geom, (0.4 * sx, 0.4 * sy))
    for k in MOTORS:
        for joint in (f'hip_{k}', f'ankle_{k}'):
            a = spec.add_actuator(name=joint, target=joint, trntype=mujoco.mjtTrn.mjTRN_JOINT)
            a.gear = [30.0, 0, 0, 0, 0, 0]
            a.ctrlrange, a.ctrllimited = [-1.0, 1.0], mujoco.mjtLimited.mjLIMITED_TRUE
    return torso


def build_ant_spec(maze: Maze | None = None, walls: str = 'local', integrator: str = 'rk4',
                   max_contacts: int | None = None) -> mujoco.MjSpec:
    """OGBench's ant maze as an MjSpec: the ant, the floor and the maze's walls in the
    given form (maze=None: the ant on an open floor, no walls). Options are OGBench's
    (dt 0.02, RK4, Newton, 100 iterations, 50 line-search iterations, pyramidal cones);
    `spec.compile()` gives the MjModel. max_contacts: MJX keeps that many contacts, the
    deepest (the "max_contact_points" numeric; the C engine ignores it)."""
    spec = physics.mark(mujoco.MjSpec())  # MJX: the C engine's contact rules (physics.py)
    spec.compiler.degree = True
    spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_TRUE
    spec.option.timestep = 0.02
    spec.option.integrator = {'rk4': mujoco.mjtIntegrator.mjINT_RK4, 'euler': mujoco.mjtIntegrator.mjINT_EULER}[integrator]
    add_floor(spec, maze, **CONTACT)
    add_ant(spec)
    if maze is not None:
        add_walls(spec, maze, walls, **CONTACT)
    if max_contacts:
        spec.add_numeric(name='max_contact_points', data=[float(max_contacts)])
    return spec


class AntMazeEnv(MazeEnv):
    """OGBench's ant maze in MJX: observation concat(qpos 15, qvel 14), xy first; action in
    [-1, 1]^8 to the 8 motors (gear 30) for 5 physics steps; success within 0.5 of the goal.
    Reset, teleport and walls as `MazeEnv` (OGBench's locomaze rules)."""

    frame_skip = 5
    act_dim = 8
    success_radius = 0.5
    num_random_reset_steps = 5
    # MJX budget (the C-engine model keeps OGBench's 100 / 50 and every contact). Measured
    # against the C engine from 16 near-wall states over 20 steps (bench/bench_ant.py, CPU):
    # 6+ Newton iterations give the same states as 100 / 50 (median error 3.2e-5), 5 leave
    # one state off by 1.1, 4 / 8 all of them (median 0.22); 4 line-search steps are enough.
    # At most 10 contacts were ever active in 18000 substeps of wall pushes and falls, so
    # keeping the 32 deepest of the 225 ('local') changes nothing (median 3.1e-5) and cuts
    # the constraint rows 7x. 8 / 4 with 32 contacts: 18x OGBench's budget's speed on CPU.
    mjx_solver_iterations = 8
    mjx_ls_iterations = 4
    mjx_max_contacts = 32

    def __init__(self, cfg: EnvConfig = EnvConfig(body='ant'), maze: Maze | None = None):
        if cfg.body != 'ant':
            cfg = dataclasses.replace(cfg, body='ant')
        super().__init__(cfg, maze)

    def build_model(self) -> mujoco.MjModel:
        k = self.cfg.max_contacts if self.cfg.max_contacts is not None else self.mjx_max_contacts
        return build_ant_spec(self.maze, self.cfg.walls, self.cfg.integrator, max_contacts=k).compile()

    def get_obs(self, data):
        return jnp.concatenate([data.qpos, data.qvel])

    def mjx_step(self, data):
        return physics.step(self.model, data)

    def physics(self, data, action):
        """ctrl = action, then frame_skip physics steps (walls placed from the torso's cell)."""
        data = self._place_walls(data)
        return self._substeps(data.replace(ctrl=jnp.clip(action, -1.0, 1.0)))



# --- helpers for checks against the C engine (tests, bench) -------------------------------


def near_wall_starts(maze: Maze, qpos0, rng, n, offset=(0.6, 1.0), speed=(0.0, 1.0)):
    """n ant states next to a wall: the torso `offset` from its cell centre towards a wall
    neighbour (the wall face 1.0-1.4 away: the legs reach 1.21), anywhere along it,
    OGBench's reset noise, plus `speed` towards the wall. Returns qpos, qvel, direction."""
    qpos, qvel, toward = [], [], []
    while len(qpos) < n:
        i, j = maze.free_ij[rng.integers(maze.num_free)]
        dirs = [(di, dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)) if maze.grid[i + di, j + dj]]
        if not dirs:
            continue
        di, dj = dirs[rng.integers(len(dirs))]
        u = np.array([dj, di], float)
        q = np.asarray(qpos0, float) + rng.uniform(-0.1, 0.1, 15)
        q[:2] = maze.ij_to_xy((i, j)) + u * rng.uniform(*offset) + u[::-1] * rng.uniform(-1.5, 1.5)
        v = 0.1 * rng.standard_normal(14)
        v[:2] += u * rng.uniform(*speed)
        qpos.append(q), qvel.append(v), toward.append(u)
    return np.array(qpos), np.array(qvel), np.array(toward)


def c_rollout(mj_model, maze, walls, qpos, qvel, acts, frame_skip=5):
    """The C engine from (qpos, qvel) under acts [T, 8], mocap walls placed per env step as
    AntMazeEnv does. Returns obs [T, 29] after each step and whether any wall touches the
    ant (a contact within the margin) at the end of it."""
    table = mocap_wall_table(maze, walls) if walls in ('local', 'near') else None
    wall = mj_model.geom_conaffinity == 2
    d = mujoco.MjData(mj_model)
    d.qpos[:], d.qvel[:] = qpos, qvel
    obs, touch = [], []
    for a in acts:
        if table is not None:
            d.mocap_pos[:] = mocap_wall_pos(table, d.qpos[:2])
        d.ctrl[:] = a
        mujoco.mj_step(mj_model, d, nstep=frame_skip)
        obs.append(np.concatenate([d.qpos, d.qvel]))
        g = d.contact.geom[:d.ncon]
        touch.append(bool(wall[g].any()) if d.ncon else False)
    return np.array(obs), np.array(touch)
