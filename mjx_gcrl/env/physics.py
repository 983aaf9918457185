"""MJX physics made to agree with MuJoCo's C engine (mujoco 4.0.1, which runs OGBench's envs).

MJX 3.17 and the C engine part ways in three places that the ant meets on every step;
each is replaced here by a JAX version of the C engine's rule, and tests/test_ant.py
checks them against the C engine:

- RK4 and rotations: C integrates the rotation of free and ball joints with a
  Runge-Kutta-Munthe-Kaas scheme (each stage's angular velocity is passed through the
  inverse of the exponential map's differential before it is used to move the
  orientation); MJX's RK4 adds the stage angular velocities directly (1e-6 per step on
  a tumbling body). `step` below uses the C scheme.
- Plane-capsule contact frames: see `_plane_capsule`.
- Capsule-box and sphere-box contacts (the ant against the maze walls): MJX runs its
  generic convex routines, which give no contact inside the margin (only penetration)
  and other contact points; see `_sphere_box` and `_capsule_box`.

Nothing changes at import. `mark(spec)` (the ant's builder calls it) registers the colliders
in MJX's collision table, scoped to models that carry the numeric `MARKER`: every other
model keeps MJX's own routines, whatever was built before it was traced.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx
from mujoco.mjx._src import collision_driver, collision_primitive, scan
from mujoco.mjx._src import forward as mjx_forward
from mujoco.mjx._src import math as mjx_math
from mujoco.mjx._src.types import GeomType, IntegratorType, JointType

_RK4_A = (0.5, 0.5, 1.0)  # the classical tableau's sub-diagonal
_RK4_B = (1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 6.0)


# --- integration ---------------------------------------------------------------------------


def _angular_dofs(m) -> np.ndarray:
    """[J, 3] dof indices of the rotational velocity of each free / ball joint."""
    rows = []
    for typ, adr in zip(np.asarray(m.jnt_type), np.asarray(m.jnt_dofadr)):
        if typ == JointType.FREE:
            rows.append(adr + 3 + np.arange(3))
        elif typ == JointType.BALL:
            rows.append(adr + np.arange(3))
    return np.asarray(rows, dtype=np.int32).reshape(-1, 3)


def dexp_inv(theta, w):
    """The inverse differential of the exponential map of SO(3) at rotation vector theta,
    applied to w: w + theta x w / 2 + c(|theta|) theta x (theta x w)."""
    t2 = jnp.sum(theta * theta, -1, keepdims=True)
    t = jnp.sqrt(t2)
    half = 0.5 * jnp.maximum(t, 1e-3)
    exact = (1.0 - half / jnp.tan(half)) / jnp.maximum(t2, 1e-6)
    series = 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0  # accurate to float64 below 0.5
    c = jnp.where(t < 0.5, series, exact)
    tw = jnp.cross(theta, w)
    return w + 0.5 * tw + c * jnp.cross(theta, tw)


def _integrate_pos(m, qpos, qvel):
    fn = lambda *args: mjx_forward._integrate_pos(*args, dt=m.opt.timestep)  # noqa: E731
    return scan.flat(m, fn, 'jqv', 'q', m.jnt_type, qpos, qvel)


def rk4(m, d):
    """One RK4 step as MuJoCo's C engine takes it (mj_step with integrator RK4).

    Stage i (a = 0, 1/2, 1/2, 1) moves the positions by h a k_{i-1} and the velocities by
    h a F_{i-1} from the step's start, then evaluates forward dynamics: F_i the
    acceleration, k_i the position rate, i.e. qvel with the angular part of each free /
    ball joint replaced by dexp_inv(stage rotation, angular velocity). The step moves by
    h sum b_i k_i and h sum b_i F_i. The four evaluations are one scanned `mjx.forward`
    (stage 0 at the start state itself), so the graph holds one copy of it."""
    h = m.opt.timestep
    rot = _angular_dofs(m)
    d0 = d

    def stage(carry, tab):
        d, k, f, act_dot, ksum, fsum, asum = carry
        a, b, first = tab
        dq = a * k
        qvel = d0.qvel + h * a * f
        qpos = jnp.where(first, d0.qpos, _integrate_pos(m, d0.qpos, dq))
        d = mjx.forward(m, d.replace(qpos=qpos, qvel=qvel, act=d0.act + h * a * act_dot, time=d0.time + a * h))
        k = qvel.at[rot].set(dexp_inv(h * dq[rot], qvel[rot])) if len(rot) else qvel
        return (d, k, d.qacc, d.act_dot, ksum + b * k, fsum + b * d.qacc, asum + b * d.act_dot), None

    zero_v, zero_a = jnp.zeros_like(d.qvel), jnp.zeros_like(d.act)
    tab = (jnp.array((0.0,) + _RK4_A, d.qvel.dtype), jnp.array(_RK4_B, d.qvel.dtype), jnp.arange(4) == 0)
    carry = (d, zero_v, zero_v, zero_a, zero_v, zero_v, zero_a)
    (d, _, _, _, ksum, fsum, asum), _ = jax.lax.scan(stage, carry, tab)
    d = d.replace(qpos=d0.qpos, qvel=d0.qvel, act=d0.act, time=d0.time)
    return mjx_forward._advance(m, d, asum, fsum, ksum)


def step(m, d):
    """`mjx.step` with the C engine's RK4 (other integrators: MJX's own)."""
    if m.opt.integrator != IntegratorType.RK4:
        return mjx.step(m, d)
    return rk4(m, d)


# --- collisions ----------------------------------------------------------------------------


@collision_primitive.collider(ncon=2)
def _plane_capsule(plane, cap):
    """Both engines give two contacts, at the capsule's end spheres, with the frame's
    second axis along the capsule axis projected on the plane. MJX 3.17 falls back to a
    fixed axis when that projection is shorter than 0.5 (capsule steeper than 60 deg);
    C (mju_makeFrame) tests the unprojected axis, so it never does. With pyramidal
    friction cones the frame changes the friction force."""
    n, axis = plane.mat[:, 2], cap.mat[:, 2]
    b, b_norm = mjx_math.normalize_with_norm(axis - n * jnp.dot(n, axis))
    b = jnp.where(b_norm < 1e-15, jnp.array([1.0, 0.0, 0.0]), b)
    frame = jnp.array([[n, b, jnp.cross(n, b)]])
    out = []
    for offset in (axis * cap.size[1], -axis * cap.size[1]):
        dist, pos = collision_primitive._plane_sphere(n, plane.pos, cap.pos + offset, cap.size[0])
        out.append((dist[None], pos[None], frame))
    return jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *out)


_FAR = 10.0  # the distance of an empty contact slot (inactive: beyond any margin)


def _sphere_box_local(c, r, size):
    """C's sphere-box contact in the box frame: (dist, pos, normal from sphere to box).

    Outside the box: the nearest box point, normal towards it, contact midway between it
    and the sphere's deepest point. Centre inside: the nearest face (first of -x, +x, -y,
    +y, -z, +z on ties), depth = distance to it + r."""
    clamped = jnp.clip(c, -size, size)
    n_out, d = mjx_math.normalize_with_norm(clamped - c)
    inside = d <= 1e-15
    face = jnp.abs(jnp.stack([-size, size], -1).reshape(-1) - jnp.repeat(c, 2))  # -x +x -y +y -z +z
    k = jnp.argmin(face)
    n_in = -jax.nn.one_hot(k // 2, 3, dtype=c.dtype) * jnp.where(k % 2 == 1, 1.0, -1.0)
    pos_in = c + n_in * (r - face[k]) / 2
    pos_out = 0.5 * (clamped + c + n_out * r)
    return jnp.where(inside, -face[k], d) - r, jnp.where(inside, pos_in, pos_out), jnp.where(inside, n_in, n_out)


def _to_world(box, dist, pos, n):
    return dist, box.mat @ pos + box.pos, mjx_math.make_frame(box.mat @ n)


@collision_primitive.collider(ncon=1)
def _sphere_box(sphere, box):
    """MuJoCo C's sphere-box contact (MJX's convex routine reports none inside the margin)."""
    c = box.mat.T @ (sphere.pos - box.pos)
    return _to_world(box, *_sphere_box_local(c, sphere.size[0], box.size))


def _capsule_box_points(pos, ha, size):
    """C's choice of the (up to) two points on the capsule segment pos + t ha, t in [-1, 1],
    that collide with the box as spheres (box frame; ha = half axis). Returns the two
    segment parameters and whether the second exists.

    The first is the segment point closest to the box: among the segment ends against the
    faces (an end whose box projection clamps at most one coordinate), then the 12 box
    edges against the segment, in C's order and tie rules. The second is placed by C's
    rules for a corner, an edge or a face as the closest box feature."""
    hl2 = jnp.dot(ha, ha)
    best, bsp, bbp = jnp.inf, 0.0, 0.0
    cltype, clface, clcorner, cledge = -4, -1, 0, 0
    for i in (-1, 1):
        p = pos + i * ha
        q = jnp.clip(p, -size, size)
        clamped = q != p
        n_clamped = clamped.sum()
        last = jnp.max(jnp.where(clamped, jnp.arange(3), -1))
        d2 = jnp.sum((q - p) ** 2)
        take = (n_clamped <= 1) & (d2 < best)
        best, bsp = jnp.where(take, d2, best), jnp.where(take, float(i), bsp)
        cltype, clface = jnp.where(take, -2 + i, cltype), jnp.where(take, last, clface)
    for j in range(3):
        for corner in range(8):
            if corner & (1 << j):
                continue
            e = jnp.array([size[0] * (1 if corner & 1 else -1), size[1] * (1 if corner & 2 else -1),
                           size[2] * (1 if corner & 4 else -1)]).at[j].set(0.0)
            dif = e - pos
            ma, mb, mc = size[j] ** 2, -size[j] * ha[j], hl2
            u, v = -size[j] * dif[j], jnp.dot(ha, dif)
            det = ma * mc - mb * mb
            ok = jnp.abs(det) >= 1e-15
            det = jnp.where(ok, det, 1.0)
            x1, x2 = (mc * u - mb * v) / det, (ma * v - mb * u) / det
            s1 = jnp.where(x1 > 1, 2, jnp.where(x1 < -1, 0, 1))
            x2 = jnp.where(x1 > 1, (v - mb) / mc, jnp.where(x1 < -1, (v + mb) / mc, x2))
            x1 = jnp.clip(x1, -1.0, 1.0)
            hi2, lo2 = x2 > 1, x2 < -1
            s2 = jnp.where(hi2, 2, jnp.where(lo2, 0, 1))
            x1r = jnp.where(hi2, (u - mb) / ma, (u + mb) / ma)
            s1 = jnp.where(hi2 | lo2, jnp.where(x1r > 1, 2, jnp.where(x1r < -1, 0, s1)), s1)
            x1 = jnp.where(hi2 | lo2, jnp.clip(x1r, -1.0, 1.0), x1)
            x2 = jnp.clip(x2, -1.0, 1.0)
            gap = dif - x2 * ha
            gap = gap.at[j].add(size[j] * x1)
            d2 = jnp.dot(gap, gap)
            code = s1 * 3 + s2
            take = ok & (d2 < best - 1e-15)
            best = jnp.where(take, d2, best)
            bsp, bbp = jnp.where(take, x2, bsp), jnp.where(take, x1, bbp)
            clcorner = jnp.where(take, corner + (1 << j) * (code // 6), clcorner)
            cledge, cltype = jnp.where(take, j, cledge), jnp.where(take, code, cltype)

    axis = ha / jnp.sqrt(hl2)
    aha = jnp.abs(ha)
    axisdir = (ha[0] > 0) * 1 + (ha[1] > 0) * 2 + (ha[2] > 0) * 4
    ratio = lambda k, num: num / aha[k]  # noqa: E731  (inf where the axis is flat: never the min)

    # the box corner is the closest feature
    c1 = axisdir ^ clcorner
    flip = (c1 == 3) | (c1 == 5) | (c1 == 6)
    c1n = jnp.where(flip, 7 - c1, c1)
    mul = jnp.where(flip, -1.0, 1.0)
    de, dp = jnp.where(flip, 1 + bsp, 1 - bsp), jnp.where(flip, 1 - bsp, 1 + bsp)
    ax = jnp.where(c1n == 1, 0, jnp.where(c1n == 2, 1, 2))
    ax1, ax2 = (ax + 1) % 3, (ax + 2) % 3
    along = axis[ax] ** 2 > 0.5
    sec_corner = jnp.where(along, mul * jnp.minimum(de, ratio(ax, 2 * size[ax])),
                           -mul * jnp.minimum(dp, jnp.minimum(ratio(ax1, 2 * size[ax1]), ratio(ax2, 2 * size[ax2]))))
    has_corner = (c1 != 0) & (c1 != 7)

    # the inside of a box edge is the closest feature
    c1 = (axisdir ^ clcorner) & (7 - (1 << cledge))
    has_edge = (c1 == 1) | (c1 == 2) | (c1 == 4)
    ax = cledge
    ax1, ax2 = (ax + 1) % 3, (ax + 2) % 3
    ax1 = jnp.where(jnp.abs(axis[ax1]) > jnp.abs(axis[ax2]), ax2, ax1)
    ax2 = 3 - ax - ax1
    bit = (c1 >> ax2) & 1
    sec = jnp.minimum(jnp.where(bit == 1, 1 - bsp, 1 + bsp), ratio(ax2, 2 * size[ax2]))
    e2 = jnp.where(((axisdir >> ax) & 1) == bit, 1 - bbp, 1 + bbp)
    sec_edge = jnp.where(bit == 1, 1.0, -1.0) * jnp.minimum(sec, ratio(ax, size[ax] * e2))

    # a segment end is closest to a face
    mul = jnp.where(cltype == -3, 1.0, -1.0)
    other = pos - mul * ha
    sec = 2.0
    for k in range(3):
        for bound in (size[k], -size[k]):
            e1 = (bound - other[k]) / jnp.where(ha[k] == 0, jnp.inf, ha[k]) * mul
            sec = jnp.where((k != clface) & (e1 > 0) & (e1 < sec), e1, sec)
    sec_face = sec * mul
    has_face = clface != -1

    is_face, is_edge = cltype < 0, (cltype >= 0) & (cltype // 3 == 1)
    second = jnp.where(is_face, sec_face, jnp.where(is_edge, sec_edge, sec_corner))
    has_second = jnp.where(is_face, has_face, jnp.where(is_edge, has_edge, has_corner)) & (cltype != -4)
    return bsp, bsp + second, has_second, cltype != -4


@collision_primitive.collider(ncon=2)
def _capsule_box(cap, box):
    """MuJoCo C's capsule-box contacts: spheres of the capsule's radius at up to two points
    of its segment, each against the box as in `_sphere_box`."""
    pos = box.mat.T @ (cap.pos - box.pos)
    ha = box.mat.T @ cap.mat[:, 2] * cap.size[1]
    t1, t2, has2, has1 = _capsule_box_points(pos, ha, box.size)
    out = []
    for t, valid in ((t1, has1), (t2, has2)):
        dist, p, n = _to_world(box, *_sphere_box_local(pos + t * ha, cap.size[0], box.size))
        out.append((jnp.where(valid, dist, _FAR)[None], p[None], n[None]))
    return jax.tree_util.tree_map(lambda *x: jnp.concatenate(x), *out)


MARKER = 'mjx_gcrl_c_contacts'


def mark(spec):
    """Ask for the C engine's contact rules in MJX for the model of this MjSpec (a numeric
    field; the C engine ignores it), and register them in MJX's collision table."""
    install()
    spec.add_numeric(name=MARKER, data=[1.0])
    return spec


def _scoped(ours, theirs):
    if ours.ncon != theirs.ncon:  # MJX sizes the contact arrays from ncon before it traces
        raise RuntimeError(f'collider {ours} gives {ours.ncon} contacts, MJX\'s {theirs.ncon}')

    def collide(m, d, key, geom):
        fn = ours if collision_driver._numeric(m, MARKER) > 0 else theirs  # static: read at trace time
        return fn(m, d, key, geom)

    collide.ncon = ours.ncon
    collide.ours, collide.theirs = ours, theirs
    return collide


def install():
    """Register the C-engine colliders for marked models in MJX's collision table
    (idempotent; `mark` calls it)."""
    table = collision_driver._COLLISION_FUNC
    for types, ours in (((GeomType.PLANE, GeomType.CAPSULE), _plane_capsule),
                        ((GeomType.SPHERE, GeomType.BOX), _sphere_box),
                        ((GeomType.CAPSULE, GeomType.BOX), _capsule_box)):
        theirs = getattr(table[types], 'theirs', table[types])
        table[types] = _scoped(ours, theirs)
