"""The Eikonal regulariser of Pi-HIQL, as a term any value loss can add.

With d(s, g) = -V(s, g) read as a travel time, the Eikonal PDE is S(s) |grad_s d| = 1.
Per value head h the penalty is mean_b (S(s_b) |grad_s d_h(s_b, g_b)| - 1)^2, summed over
heads and scaled by `weight`. The gradient is taken w.r.t. the whole state input of the
value function passed in, so for HIQL (V = head(s, phi([s; g]))) it flows through phi too.
The loss is a function of the parameters through that input gradient (second-order
autodiff), so `jax.grad` of it trains the network.

`value_fn(params, s, g)` must map [B, d] states and goals to [H, B] values, with every
sample independent of the others (no batch statistics): the per-sample input gradient is
then the gradient of the per-head sum over the batch.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Optional

import flax
import jax
import jax.numpy as jnp
import numpy as np

from mjx_gcrl.env.mazes import MAZE_UNIT, wall_distance

SPEEDS = ('constant', 'linear', 'exponential')
VARIANTS = ('eikonal', 'hjb')


@dataclasses.dataclass(frozen=True)
class EikonalConfig:
    """Switch and shape of the Eikonal regulariser."""

    weight: float = 0.0
    """Scale of the whole term; 0 turns it off (the plain agent). The paper uses 1."""
    speed: str = 'constant'
    """Speed profile S(s): 'constant' (S = 1), 'linear' or 'exponential' in the wall distance."""
    s_min: float = 0.1
    """Floor of the exponential profile, and the speed inside walls for the obstacle term
    (with the linear profile the speed inside walls is its own floor, d_min / d_max)."""
    obstacle: bool = False
    """Add the residual at points sampled inside wall cells (2-d point maze only)."""
    obstacle_weight: float = 1.0
    """Scale of the obstacle residual relative to the data residual."""
    num_obstacle_points: Optional[int] = None
    """Wall points per update; None = the batch size."""
    variant: str = 'eikonal'
    """'eikonal': |grad_s d|; 'hjb': the derivative along the data, grad_s d . (s' - s), as the
    paper's code computes it (`hjb_residual`)."""

    def __post_init__(self):
        if self.speed not in SPEEDS:
            raise ValueError(f'EikonalConfig.speed must be one of {SPEEDS}, got {self.speed!r}')
        if self.variant not in VARIANTS:
            raise ValueError(f'EikonalConfig.variant must be one of {VARIANTS}, got {self.variant!r}')
        if self.weight < 0 or self.obstacle_weight < 0:
            raise ValueError('EikonalConfig.weight and obstacle_weight must be >= 0')
        if not 0 < self.s_min <= 1:
            raise ValueError(f'EikonalConfig.s_min must lie in (0, 1], got {self.s_min}')
        if self.num_obstacle_points is not None and self.num_obstacle_points < 1:
            raise ValueError('EikonalConfig.num_obstacle_points must be >= 1 (or None for the batch size)')

    @property
    def enabled(self) -> bool:
        return self.weight > 0

    @property
    def needs_geometry(self) -> bool:
        return self.enabled and (self.speed != 'constant' or self.obstacle)


class SpeedGeometry(flax.struct.PyTreeNode):
    """What the speed profile and the obstacle sampler need, as device arrays.

    walls: [B, 4] merged wall rectangles (x0, y0, x1, y1), for the wall distance.
    cells: [C, 4] one rectangle per wall cell, for uniform sampling inside walls.
    d_min, d_max: the smallest / largest wall distance over the dataset's states.
    """

    walls: jnp.ndarray
    cells: jnp.ndarray
    d_min: jnp.ndarray
    d_max: jnp.ndarray


def make_geometry(maze, observations, chunk: int = 65536) -> SpeedGeometry:
    """Geometry of `maze` with d_min / d_max over the xy (first two dims) of `observations`."""
    walls = jnp.asarray(maze.walls, jnp.float32)
    if isinstance(observations, jax.core.Tracer):  # inside a jitted program (make_train)
        d_min, d_max = _traced_wall_distance_range(walls, observations, chunk)
        return _geometry(maze, walls, d_min, d_max)
    xy = np.asarray(observations)[..., :2].reshape(-1, 2)
    if len(xy) == 0:
        raise ValueError('make_geometry needs at least one observation')
    dist = jax.jit(wall_distance)
    d_min, d_max = np.inf, -np.inf
    for i in range(0, len(xy), chunk):  # bounded memory on million-state datasets
        d = np.asarray(dist(walls, jnp.asarray(xy[i:i + chunk], jnp.float32)))
        d_min, d_max = min(d_min, float(d.min())), max(d_max, float(d.max()))
    return _geometry(maze, walls, jnp.float32(d_min), jnp.float32(d_max))


def _traced_wall_distance_range(walls, observations, chunk):
    """(min, max) wall distance over the xy of traced observations, chunk by chunk (lax.map)."""
    xy = observations[..., :2].reshape(-1, 2).astype(jnp.float32)
    n = xy.shape[0]
    if n == 0:
        raise ValueError('make_geometry needs at least one observation')
    chunk = min(chunk, n)
    pad = (-n) % chunk
    xy = jnp.concatenate([xy, jnp.broadcast_to(xy[:1], (pad, 2))]) if pad else xy  # repeats change no min/max
    d = jax.lax.map(lambda x: wall_distance(walls, x), xy.reshape(-1, chunk, 2))
    return d.min(), d.max()


def _geometry(maze, walls, d_min, d_max) -> SpeedGeometry:
    centres = maze.ij_to_xy(maze.wall_cells_ij())
    half = MAZE_UNIT / 2
    cells = np.concatenate([centres - half, centres + half], -1)
    return SpeedGeometry(walls=walls, cells=jnp.asarray(cells, jnp.float32), d_min=d_min, d_max=d_max)


def validate(cfg: EikonalConfig, obs_dim: int, geometry: Optional[SpeedGeometry]) -> None:
    """Refuse, at agent creation, a configuration that cannot run."""
    if not cfg.enabled:
        return
    if cfg.needs_geometry and geometry is None:
        raise ValueError(f'Eikonal speed {cfg.speed!r} / obstacle={cfg.obstacle} needs a SpeedGeometry: '
                         'pass geometry=make_geometry(maze, dataset_observations) to create()')
    if cfg.obstacle and obs_dim != 2:
        raise ValueError(f'the Eikonal obstacle term samples states inside walls, which only makes sense when '
                         f'the state is the 2-d position (point maze); got obs_dim={obs_dim}. '
                         'Set EikonalConfig(obstacle=False).')


def speed(cfg: EikonalConfig, geometry: Optional[SpeedGeometry], observations):
    """S(s) for states [..., d] (xy = the first two dims)."""
    if cfg.speed == 'constant':
        return jnp.ones(observations.shape[:-1], jnp.float32)
    d_obs = wall_distance(geometry.walls, observations[..., :2].astype(jnp.float32))
    d_min, d_max = geometry.d_min, geometry.d_max
    if cfg.speed == 'linear':
        return jnp.clip(d_obs / d_max, d_min / d_max, 1.0)
    span = jnp.maximum(d_max - d_min, 1e-6)
    return jnp.clip(cfg.s_min + (1 - cfg.s_min) * jnp.exp(-(d_max - d_obs) / span), cfg.s_min, 1.0)


def wall_speed(cfg: EikonalConfig, geometry: Optional[SpeedGeometry]):
    """The speed the obstacle term asks for inside walls: the profile's floor, d_min / d_max
    for the linear profile and s_min otherwise (the paper's code)."""
    if cfg.speed == 'linear':
        return geometry.d_min / geometry.d_max
    return jnp.float32(cfg.s_min)


def _safe_norm(x):
    # Exact norm whose gradient is 0 (not NaN) at x = 0.
    sq = jnp.sum(x * x, axis=-1)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def input_gradients(value_fn: Callable, params, observations, goals):
    """grad_s V_h(s_b, g_b): [H, B, d]. V_h summed over the batch, then one reverse pass per head."""
    return jax.jacrev(lambda s: value_fn(params, s, goals).sum(axis=-1))(observations)


def value_and_directional_derivatives(value_fn: Callable, params, observations, goals, directions):
    """(V_h(s_b, g_b), grad_s V_h(s_b, g_b) . u_b), both [H, B], by one forward-mode pass.

    A value loss on the same (s, g) can read V from here instead of running the network again.
    """
    return jax.jvp(lambda s: value_fn(params, s, goals), (observations,), (directions,))


def directional_derivatives(value_fn: Callable, params, observations, goals, directions):
    """grad_s V_h(s_b, g_b) . u_b: [H, B], by one forward-mode pass."""
    return value_and_directional_derivatives(value_fn, params, observations, goals, directions)[1]


def eikonal_residual(value_fn, params, observations, goals, speeds, grads=None, gradients_fn=input_gradients):
    """Residual S |grad_s d| - 1 per head and sample ([H, B]) and the gradient norms.

    `grads` ([H, B, d]), when given, are the input gradients already computed; otherwise
    `gradients_fn(value_fn, params, s, g)` computes them.
    """
    if grads is None:
        grads = gradients_fn(value_fn, params, observations, goals)
    grad_norm = _safe_norm(grads)
    return speeds * grad_norm - 1.0, grad_norm


def hjb_residual(value_fn, params, observations, goals, next_observations, speeds, dv=None):
    """Residual S grad_s d . (s' - s) - 1 with d = -V ([H, B]), and grad_s d . (s' - s).

    This is what the Eikonal paper's released code computes for its projected variant
    (`projection=True`): the travel time's derivative along the data step, pushed to 1/S.
    Along a step towards the goal the travel time falls (V(s') - V(s) = 1 for reward -1), so
    this asks the value to fall along the data; it is kept as published, as the baseline
    the paper compares against. `dv`, when given, is grad_s V . (s' - s) already computed.
    """
    if dv is None:
        dv = directional_derivatives(value_fn, params, observations, goals, next_observations - observations)
    dd = -dv
    return speeds * dd - 1.0, dd


def sample_wall_points(key, geometry: SpeedGeometry, num: int):
    """`num` points uniform over the union of wall cells (cells all have the same area)."""
    k_cell, k_pos = jax.random.split(key)
    idx = jax.random.randint(k_cell, (num,), 0, geometry.cells.shape[0])
    rect = geometry.cells[idx]
    u = jax.random.uniform(k_pos, (num, 2))
    return rect[:, :2] + u * (rect[:, 2:] - rect[:, :2])


def eikonal_loss(value_fn: Callable, params, batch, cfg: EikonalConfig,
                 geometry: Optional[SpeedGeometry] = None, key=None, derivative=None,
                 gradients_fn: Callable = input_gradients):
    """weight * (sum_h mean_b residual^2 [+ obstacle_weight * the same at wall points]).

    Uses batch['observations'], batch['value_goals'] and, for the 'hjb' variant,
    batch['next_observations']. `key` is needed only for the obstacle term. `derivative`,
    when given, is the data residual's derivative already computed on this batch (input
    gradients [H, B, d], or directional derivatives [H, B] for 'hjb'), so the data residual
    runs no network pass of its own. `gradients_fn(value_fn, params, s, g) -> [H, B, d]`
    computes input gradients where they are not given (default `input_gradients`, i.e.
    `jax.jacrev`). Returns (loss, info) with unprefixed info keys.
    """
    obs, goals = batch['observations'], batch['value_goals']
    s = speed(cfg, geometry, obs)
    if cfg.variant == 'eikonal':
        res, grad_norm = eikonal_residual(value_fn, params, obs, goals, s, grads=derivative,
                                          gradients_fn=gradients_fn)
        info = {'grad_norm_mean': grad_norm.mean()}
    else:
        res, dv = hjb_residual(value_fn, params, obs, goals, batch['next_observations'], s, dv=derivative)
        info = {'directional_mean': dv.mean()}  # grad_s d . (s' - s)
    data_loss = jnp.sum(jnp.mean(res * res, axis=-1))
    info.update(data_loss=data_loss, residual_mean=res.mean(), residual_abs_mean=jnp.abs(res).mean(),
                speed_mean=s.mean())
    total = data_loss
    if cfg.obstacle:
        if key is None:
            raise ValueError('the Eikonal obstacle term needs a PRNG key')
        num = cfg.num_obstacle_points or obs.shape[0]
        pts = sample_wall_points(key, geometry, num).astype(obs.dtype)
        wall_goals = goals[jnp.arange(num) % goals.shape[0]]
        # Obstacles use the |grad d| form in both variants: there is no data direction inside a wall.
        res_o, norm_o = eikonal_residual(value_fn, params, pts, wall_goals, jnp.full((num,), wall_speed(cfg, geometry)),
                                         gradients_fn=gradients_fn)
        obstacle_loss = jnp.sum(jnp.mean(res_o * res_o, axis=-1))
        total = total + cfg.obstacle_weight * obstacle_loss
        info.update(obstacle_loss=obstacle_loss, obstacle_grad_norm_mean=norm_o.mean())
    loss = cfg.weight * total
    info['loss'] = loss
    return loss, info
