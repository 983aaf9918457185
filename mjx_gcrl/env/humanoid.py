"""OGBench's humanoid maze in MJX: the dm_control-style humanoid built with `mujoco.MjSpec`,
and `HumanoidMazeEnv`.

The body is the 21-motor CMU-like humanoid of OGBench's humanoidmaze, written here field
by field (bodies, joints with their springs and limits, capsule / sphere geoms, motors);
tests/test_humanoid.py checks the compiled model against the `ogbench` package's env.
Options are that env's: dt 0.005, Euler (implicit in joint damping), Newton with 100 / 50
iterations, pyramidal cones; 5 physics steps per env step.

Contacts (as OGBench's XML): the humanoid's geoms (condim 1, friction 0.7) collide with
each other (not parent with child), with the floor and with the walls (MuJoCo's default
geom: condim 3, friction 1), margin 0. Here the bits say so: humanoid contype 3 /
conaffinity 1, floor 1 / 1, walls 0 / 2 (env/maze.py), so walls never pair with the
floor or each other. MJX runs the C engine's contact rules for plane-capsule,
capsule-box and sphere-box (env/physics.py).

Reset (OGBench's humanoid `reset_model`, not the ant's): the torso at its model height
1.5 with a random orientation (a uniform [0, 1)^4 quaternion, normalised), every hinge
uniform in its range, qvel = 0.1 N(0, 1), drawn again until the pose touches nothing;
then 40 random actions before the goal observation (env/maze.py's `reset_to`).

Walls: every point of the humanoid lies within HUMANOID_REACH of the torso centre (the
free joint's origin) whatever its joint angles, so 'local' (8 boxes around the torso's
cell, the default) is exact while the torso moves less than 4 - HUMANOID_REACH per env
step (0.025 s), far beyond any speed it reaches.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx
from mujoco.mjx._src import smooth

from mjx_gcrl.env import physics
from mjx_gcrl.env.maze import EnvConfig, MazeEnv, add_floor, add_walls, make_mjx_data
from mjx_gcrl.env.mazes import Maze

INIT_Z = 1.5
# Geom contact fields of the humanoid ('body' class) and of the floor and walls (MuJoCo's defaults).
BODY_CONTACT = dict(condim=1, friction=[0.7, 0.005, 0.0001], solref=[0.015, 1.0],
                    solimp=[0.9, 0.99, 0.003, 0.5, 2.0], margin=0.0)
WORLD_CONTACT = dict(condim=3, friction=[1.0, 0.005, 0.0001], solref=[0.02, 1.0],
                     solimp=[0.9, 0.95, 0.001, 0.5, 2.0], margin=0.0)
# Joint classes: (damping, stiffness); armature 0.01 and the limit's solimp for all.
SMALL, BIG, BIG_STIFF = (0.2, 1.0), (5.0, 10.0), (5.0, 20.0)
LIMIT_SOLIMP = [0.0, 0.99, 0.01, 0.5, 2.0]


def _j(name, axis, rng, cls=SMALL, pos=(0, 0, 0), stiffness=None):
    return dict(name=name, axis=axis, range=rng, cls=cls, pos=pos, stiffness=stiffness)


def _cap(name, fromto, r):
    return dict(name=name, type='capsule', fromto=fromto, size=r)


def _sph(name, r):
    return dict(name=name, type='sphere', size=r)


def _b(name, pos, joints=(), geoms=(), children=(), quat=None):
    return dict(name=name, pos=pos, quat=quat, joints=joints, geoms=geoms, children=children)


def _leg(side):
    """A leg: thigh (hip x, z, y), shin (knee), foot (ankle y, x), its two toe capsules."""
    s = -1 if side == 'right' else 1  # y sign of the leg
    other = 'left' if side == 'right' else 'right'
    ankle = (_j(f'{side}_ankle_y', (0, 1, 0), (-50, 50), pos=(0, 0, 0.08), stiffness=6.0),
             _j(f'{side}_ankle_x', (1, 0, 0.5), (-50, 50), pos=(0, 0, 0.04), stiffness=3.0))
    feet = (_cap(f'{side}_{side}_foot', (-0.07, 0.02 * s, 0, 0.14, 0.04 * s, 0), 0.027),
            _cap(f'{other}_{side}_foot', (-0.07, 0, 0, 0.14, -0.02 * s, 0), 0.027))
    foot = _b(f'{side}_foot', (0, 0, -0.39), ankle, feet)
    shin = _b(f'{side}_shin', (0, -0.01 * s, -0.403), (_j(f'{side}_knee', (0, -1, 0), (-160, 2), pos=(0, 0, 0.02)),),
              (_cap(f'{side}_shin', (0, 0, 0, 0, 0, -0.3), 0.049),), (foot,))
    hips = (_j(f'{side}_hip_x', (-s, 0, 0), (-25, 5), BIG), _j(f'{side}_hip_z', (0, 0, -s), (-60, 35), BIG),
            _j(f'{side}_hip_y', (0, 1, 0), (-110, 20) if side == 'right' else (-120, 20), BIG_STIFF))
    return _b(f'{side}_thigh', (0, 0.1 * s, -0.04), hips, (_cap(f'{side}_thigh', (0, 0, 0, 0, -0.01 * s, -0.34), 0.06),),
              (shin,))


def _arm(side):
    """An arm: upper arm (shoulder 1, 2), lower arm (elbow, no spring), hand."""
    s = -1 if side == 'right' else 1
    rng = (-85, 60) if side == 'right' else (-60, 85)
    hand = _b(f'{side}_hand', (0.18, -0.18 * s, 0.18), (), (_sph(f'{side}_hand', 0.04),))
    lower = _b(f'{side}_lower_arm', (0.18, 0.18 * s, -0.18), (_j(f'{side}_elbow', (0, -1, -s), (-90, 50), stiffness=0.0),),
               (_cap(f'{side}_lower_arm', (0.01, -0.01 * s, 0.01, 0.17, -0.17 * s, 0.17), 0.031),), (hand,))
    return _b(f'{side}_upper_arm', (0, 0.17 * s, 0.06),
              (_j(f'{side}_shoulder1', (2, -s, 1), rng), _j(f'{side}_shoulder2', (0, s, 1), rng)),
              (_cap(f'{side}_upper_arm', (0, 0, 0, 0.16, 0.16 * s, -0.16), 0.04),), (lower,))


TILT = (1.0, 0.0, -0.002, 0.0)  # the waist bodies' small pitch (normalised by the compiler)
PELVIS = _b('pelvis', (0, 0, -0.165), (_j('abdomen_x', (1, 0, 0), (-35, 35), BIG, pos=(0, 0, 0.1)),),
            (_cap('butt', (-0.02, -0.07, 0, -0.02, 0.07, 0), 0.09),), (_leg('right'), _leg('left')), quat=TILT)
TORSO = _b('torso', (0, 0, INIT_Z), (), (_cap('torso', (0, -0.07, 0, 0, 0.07, 0), 0.07),
                                          _cap('upper_waist', (-0.01, -0.06, -0.12, -0.01, 0.06, -0.12), 0.06)),
           (_b('head', (0, 0, 0.19), (), (_sph('head', 0.09),)),
            _b('lower_waist', (-0.01, 0, -0.26),
               (_j('abdomen_z', (0, 0, 1), (-45, 45), BIG_STIFF, pos=(0, 0, 0.065)),
                _j('abdomen_y', (0, 1, 0), (-75, 30), BIG, pos=(0, 0, 0.065))),
               (_cap('lower_waist', (0, -0.06, 0, 0, 0.06, 0), 0.06),), (PELVIS,), quat=TILT),
            _arm('right'), _arm('left')))
# Motors (OGBench's order) and their gears; ctrl in [-1, 1].
MOTORS = (('abdomen_y', 40), ('abdomen_z', 40), ('abdomen_x', 40),
          ('right_hip_x', 40), ('right_hip_z', 40), ('right_hip_y', 120), ('right_knee', 80),
          ('right_ankle_x', 20), ('right_ankle_y', 20),
          ('left_hip_x', 40), ('left_hip_z', 40), ('left_hip_y', 120), ('left_knee', 80),
          ('left_ankle_x', 20), ('left_ankle_y', 20),
          ('right_shoulder1', 20), ('right_shoulder2', 20), ('right_elbow', 40),
          ('left_shoulder1', 20), ('left_shoulder2', 20), ('left_elbow', 40))
# Bodies the observation reads: head (height), hands and feet (in the torso frame).
HEAD, EXTREMITIES = 'head', ('left_hand', 'left_foot', 'right_hand', 'right_foot')


def _walk(tree):
    yield tree
    for c in tree['children']:
        yield from _walk(c)


HUMANOID_GEOMS = tuple(g['name'] for b in _walk(TORSO) for g in b['geoms'])
BODY_ID = {b['name']: i + 1 for i, b in enumerate(_walk(TORSO))}  # the compiled ids (0: world)


def _add_body(parent, b):
    body = parent.add_body(name=b['name'], pos=list(b['pos']))
    if b['quat'] is not None:
        body.quat = list(b['quat'])
    for j in b['joints']:
        jnt = body.add_joint(name=j['name'], type=mujoco.mjtJoint.mjJNT_HINGE, axis=list(j['axis']),
                             pos=list(j['pos']), range=list(j['range']))
        damping, stiffness = j['cls']
        jnt.damping = [damping, 0.0, 0.0]  # linear coefficient first
        jnt.stiffness = [stiffness if j['stiffness'] is None else j['stiffness'], 0.0, 0.0]
        jnt.armature, jnt.limited, jnt.solimp_limit = 0.01, mujoco.mjtLimited.mjLIMITED_TRUE, LIMIT_SOLIMP
    for g in b['geoms']:
        kw = dict(type=mujoco.mjtGeom.mjGEOM_CAPSULE, fromto=list(g['fromto'])) if g['type'] == 'capsule' \
            else dict(type=mujoco.mjtGeom.mjGEOM_SPHERE)
        geom = body.add_geom(name=g['name'], size=[g['size'], 0, 0], **kw)
        geom.contype, geom.conaffinity = 3, 1  # bit 1: each other and the floor; bit 2: the walls
        for k, v in BODY_CONTACT.items():
            setattr(geom, k, v)
    for c in b['children']:
        _add_body(body, c)
    return body


def add_humanoid(spec: mujoco.MjSpec) -> mujoco.MjsBody:
    """Add OGBench's humanoid (torso at z 1.5, free joint, 21 hinges, 21 motors) to `spec`."""
    torso = _add_body(spec.worldbody, TORSO)
    torso.add_freejoint(name='root')
    for name, gear in MOTORS:
        a = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        a.gear = [float(gear), 0, 0, 0, 0, 0]
        a.ctrlrange, a.ctrllimited = [-1.0, 1.0], mujoco.mjtLimited.mjLIMITED_TRUE
    return torso


def build_humanoid_spec(maze: Maze | None = None, walls: str = 'local', max_contacts: int | None = None) -> mujoco.MjSpec:
    """OGBench's humanoid maze as an MjSpec (maze=None: an open floor). max_contacts: MJX
    keeps that many contacts per contact dimension, the deepest (the C engine ignores it)."""
    spec = physics.mark(mujoco.MjSpec())  # MJX: the C engine's contact rules (physics.py)
    spec.compiler.degree = True
    spec.option.timestep = 0.005
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_EULER
    add_floor(spec, maze, **WORLD_CONTACT)
    add_humanoid(spec)
    if maze is not None:
        add_walls(spec, maze, walls, **WORLD_CONTACT)
    if max_contacts:
        spec.add_numeric(name='max_contact_points', data=[float(max_contacts)])
    return spec


def _reach(b, base=0.0):
    """The farthest any point of body tree `b` can get from its parent's origin (joints
    at any angle): the offsets along the chain plus the farthest geom point."""
    here = base + float(np.linalg.norm(b['pos']))
    ends = [here + max(np.linalg.norm(g['fromto'][:3]), np.linalg.norm(g['fromto'][3:])) + g['size']
            if g['type'] == 'capsule' else here + g['size'] for g in b['geoms']]
    return max(ends + [_reach(c, here) for c in b['children']])


HUMANOID_REACH = max(_reach(c) for c in TORSO['children'])  # 1.53, from the torso's origin


def observe(model: mjx.Model, data: mjx.Data) -> jax.Array:
    """OGBench's 69-d observation of the state (qpos, qvel): xy (2), hinge angles (21), head
    height (1), left hand, left foot, right hand, right foot relative to the torso in its
    frame (12), the torso frame's z row (3), the centre-of-mass velocity (3), qvel (27).
    Computed from qpos and qvel alone (a kinematics pass of its own), on any model that
    holds the humanoid's bodies first (the mazes' and the open floor's)."""
    torso = BODY_ID['torso']
    d = mjx.com_vel(model, mjx.com_pos(model, mjx.kinematics(model, data)))
    rot = d.xmat[torso]
    limbs = (d.xpos[np.array([BODY_ID[n] for n in EXTREMITIES])] - d.xpos[torso]) @ rot
    com_vel = smooth.subtree_vel(model, d)._impl.subtree_linvel[torso]  # MuJoCo's subtreelinvel sensor
    return jnp.concatenate([data.qpos[:2], data.qpos[7:], d.xpos[BODY_ID[HEAD], 2:], limbs.reshape(-1),
                            rot[2], com_vel, data.qvel])


def _touching(model: mjx.Model, qpos) -> jax.Array:
    d = make_mjx_data(model).replace(qpos=qpos)
    c = mjx.collision(model, mjx.kinematics(model, d))._impl.contact
    return (c.dist < 0).any()  # margins are 0: MuJoCo reports a contact where the geoms overlap


def random_pose(model: mjx.Model, mj_model: mujoco.MjModel, key) -> mjx.Data:
    """OGBench's humanoid reset: qpos0 (torso at z 1.5) with a random orientation (a
    uniform [0, 1)^4 quaternion, normalised) and every hinge uniform in its range, qvel
    0.1 N(0, 1); drawn again until no geoms overlap (3 of 4 draws pass)."""
    qpos0 = jnp.asarray(mj_model.qpos0, jnp.float32)
    hinge_range = jnp.asarray(mj_model.jnt_range[1:], jnp.float32)

    def draw(k):
        kq, kj, kv = jax.random.split(k, 3)
        quat = jax.random.uniform(kq, (4,))
        hinge = jax.random.uniform(kj, (len(hinge_range),), minval=hinge_range[:, 0], maxval=hinge_range[:, 1])
        qpos = qpos0.at[3:7].set(quat / jnp.linalg.norm(quat)).at[7:].set(hinge)
        return qpos, 0.1 * jax.random.normal(kv, (mj_model.nv,))

    def again(c):
        k, _, _, bad = c
        k, sub = jax.random.split(k)
        qpos, qvel = draw(sub)
        return k, qpos, qvel, _touching(model, qpos)

    _, qpos, qvel, _ = jax.lax.while_loop(lambda c: c[3], again,
                                          (key, qpos0, jnp.zeros(mj_model.nv), jnp.ones((), bool)))
    return make_mjx_data(model).replace(qpos=qpos, qvel=qvel)


class HumanoidMazeEnv(MazeEnv):
    """OGBench's humanoid maze in MJX: the 69-d observation (xy first; see `get_obs`), action
    in [-1, 1]^21 to the 21 motors for 5 physics steps of 0.005 s; success within 0.5 of
    the goal; episodes of 2000 steps (giant 4000). Reset, teleport and walls as `MazeEnv`,
    with the humanoid's start pose (module docstring) and 40 random actions."""

    frame_skip = 5
    act_dim = 21
    success_radius = 0.5
    num_random_reset_steps = 40
    # MJX budget (the C-engine model keeps OGBench's 100 / 50 and every contact). Measured
    # against the C engine from 8 near-wall states (landed, pushed into a wall; walls touched
    # on 29% of steps) on a CPU, bench/bench_humanoid.py, max / median |state error|:
    #   after step   1        5        10       20
    #   8 / 4      1.0e-3   1.8e-3   3.4e-3   2.2e-2 / 2.8e-3 (medians 1e-4 .. 2.8e-3)
    #   100 / 50   1.0e-3   1.9e-3   3.4e-3   4.6e-3 / 2.8e-3
    #   C, 1e-6    2.1e-4   3.8e-4   1.3e-3   8.6e-4 / 4.9e-4 (the C engine against itself)
    # 8 / 4 equals 100 / 50 up to step 10 and in the median at 20 (one start of 8 parts more
    # by step 20), at 2.5x its speed; the step-1 error is the same for both, so it is not the
    # solver's (float32 rounding, most likely; not checked against MJX in float64). Contacts:
    # the C engine never had more than 16 active in 400 near-wall steps, so MJX keeps the 32
    # deepest per contact dimension (frictionless self-contacts; floor and walls); the
    # effect of keeping all of them was not measured.
    mjx_solver_iterations = 8
    mjx_ls_iterations = 4
    mjx_max_contacts = 32

    def __init__(self, cfg: EnvConfig = EnvConfig(body='humanoid'), maze: Maze | None = None):
        if cfg.body != 'humanoid':
            cfg = dataclasses.replace(cfg, body='humanoid')
        if cfg.integrator != 'rk4':  # EnvConfig's default names the point's and ant's integrator
            raise ValueError('the humanoid runs OGBench\'s Euler integrator; EnvConfig.integrator does not apply')
        super().__init__(cfg, maze)

    @staticmethod
    def default_episode_length(maze: Maze) -> int:
        return 4000 if maze.name == 'giant' else 2000

    def build_model(self) -> mujoco.MjModel:
        k = self.cfg.max_contacts if self.cfg.max_contacts is not None else self.mjx_max_contacts
        return build_humanoid_spec(self.maze, self.cfg.walls, max_contacts=k).compile()

    def get_obs(self, data):
        """OGBench's 69-d observation (see `observe`)."""
        return observe(self.model, data)

    def mjx_step(self, data):
        return physics.step(self.model, data)

    def physics(self, data, action):
        """ctrl = action, then frame_skip physics steps (walls placed from the torso's cell).
        OGBench steps the humanoid dm_control-style (mj_step2, mj_step x 4, mj_step1): with
        the Euler integrator that is 5 mj_steps, the observation read after positions and
        velocities are brought up to date."""
        data = self._place_walls(data)
        return self._substeps(data.replace(ctrl=jnp.clip(action, -1.0, 1.0)))

    def _init_pair(self, k_goal, k_init):
        # One vmapped draw loop, not two: its collision pass compiles once (the same draws).
        both = jax.vmap(self._init_data)(jnp.stack([k_goal, k_init]))
        return jax.tree_util.tree_map(lambda x: x[0], both), jax.tree_util.tree_map(lambda x: x[1], both)

    def _init_data(self, key):
        """OGBench's humanoid reset pose (`random_pose`)."""
        return random_pose(self.model, self.mj_model, key)


# --- helpers for checks against the C engine (tests, bench) -------------------------------


def c_reset_pose(mj_model, rng):
    """OGBench's humanoid reset pose on the C engine (numpy): (qpos, qvel) at xy (0, 0)."""
    d = mujoco.MjData(mj_model)
    while True:
        q = rng.uniform(size=4)
        d.qpos[:] = mj_model.qpos0
        d.qpos[3:7] = q / np.linalg.norm(q)
        d.qpos[7:] = rng.uniform(mj_model.jnt_range[1:, 0], mj_model.jnt_range[1:, 1])
        mujoco.mj_forward(mj_model, d)
        if d.ncon == 0:
            return d.qpos.copy(), 0.1 * rng.standard_normal(mj_model.nv)


def near_wall_starts(maze: Maze, mj_model, rng, n, settle=40, offset=(1.0, 1.4), speed=(0.5, 2.0)):
    """n humanoid states next to a wall: OGBench's reset pose, `settle` random-action env
    steps on the C engine at the origin's cell (it falls and lands), then the torso moved
    `offset` from a free cell's centre towards a wall neighbour (the face 0.6-1.0 away:
    the limbs reach 1.53), anywhere along it, with `speed` towards the wall added.
    Returns qpos, qvel, direction."""
    d = mujoco.MjData(mj_model)
    qpos, qvel, toward = [], [], []
    while len(qpos) < n:
        i, j = maze.free_ij[rng.integers(maze.num_free)]
        dirs = [(di, dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)) if maze.grid[i + di, j + dj]]
        if not dirs:
            continue
        di, dj = dirs[rng.integers(len(dirs))]
        u = np.array([dj, di], float)
        mujoco.mj_resetData(mj_model, d)
        d.qpos[:], d.qvel[:] = c_reset_pose(mj_model, rng)
        d.qpos[:2] = maze.ij_to_xy(maze.free_ij[0])  # a free cell, away from the walls while it lands
        for _ in range(settle):
            d.ctrl[:] = rng.uniform(-1, 1, mj_model.nu)
            mujoco.mj_step(mj_model, d, nstep=HumanoidMazeEnv.frame_skip)
        q, v = d.qpos.copy(), d.qvel.copy()
        q[:2] = maze.ij_to_xy((i, j)) + u * rng.uniform(*offset) + u[::-1] * rng.uniform(-1.5, 1.5)
        v[:2] += u * rng.uniform(*speed)
        qpos.append(q), qvel.append(v), toward.append(u)
    return np.array(qpos), np.array(qvel), np.array(toward)


def c_rollout(mj_model, qpos, qvel, acts, frame_skip=HumanoidMazeEnv.frame_skip):
    """The C engine (per-cell walls) from (qpos, qvel) under acts [T, 21]. Returns the state
    concat(qpos, qvel) [T, 55] after each step and whether any wall touches the humanoid
    (a contact) at the end of it [T]."""
    wall = mj_model.geom_conaffinity == 2
    d = mujoco.MjData(mj_model)
    d.qpos[:], d.qvel[:] = qpos, qvel
    out, touch = [], []
    for a in acts:
        d.ctrl[:] = a
        mujoco.mj_step(mj_model, d, nstep=frame_skip)
        out.append(np.concatenate([d.qpos, d.qvel]))
        touch.append(bool(wall[d.contact.geom[:d.ncon]].any()) if d.ncon else False)
    return np.array(out), np.array(touch)
