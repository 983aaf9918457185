"""The IQE quasimetric and the value loss of quasimetric RL, shared by QRL, Pi-QRL and Pi-HiQRL.

IQE (interval quasimetric embedding, Wang & Isola 2022) as OGBench's QRL uses it: phi maps a
state to a latent of `latent_dim` numbers, read as `latent_dim / dim_per_component`
components of `dim_per_component` numbers each. Component c of the pair (x, y) = (phi(s),
phi(g)) is the total length of the union of the intervals [x_ci, y_ci] over its entries i
(an interval with x_ci >= y_ci is empty). The distance mixes the components' maximum and
mean, d = a * mean_c + (1 - a) * max_c, with a = sigmoid(a learnt scalar, initially 0).
Each component is a quasimetric (d(x, x) = 0, the triangle inequality holds, d(x, y) and
d(y, x) may differ), and so is any convex mix of their mean and maximum.

The value loss (`value_loss`) pushes the distance of random goals up through QRL's softplus
objective, `mean(100 softplus(5 - d(s, g) / 100))`, and holds it down by one of two
constraints:
- QRL's: one step costs at most 1, `mean(relu(d(s, s') - 1)^2) <= eps`, enforced by a
  Lagrange multiplier lambda = exp(log_lambda) trained on the dual (`dual_losses`);
- the Eikonal constraint of Pi-QRL / Pi-HiQRL: the travel time grows no faster than 1 / speed,
  `weight * mean(relu(S(s) |grad_s d(s, g)| - 1)^2)`, a one-sided penalty at the sampled
  (state, goal) pairs, with the gradient through phi (`eikonal_hinge`).
"""

from __future__ import annotations

from typing import Optional, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from mjx_gcrl.agents import eikonal
from mjx_gcrl.agents.eikonal import EikonalConfig, SpeedGeometry
from mjx_gcrl.agents.networks import MLP, Dtype


def iqe(x, y, dim_per_component: int, mix):
    """IQE distance between latents x and y ([..., n * k], broadcast together): [...].

    A component's union length without sorting: order its intervals by their starts; the
    intervals before interval i all start at or before x_i, so within [x_i, inf) they cover
    exactly [x_i, M_i], M_i the largest end among them, and interval i adds
    relu(y_i - max(x_i, M_i)) to the union (an empty interval, y_i <= x_i, adds 0 and cannot
    raise a later M beyond that interval's start). That is k^2 comparisons per component, and
    the same piecewise-linear function as the sorted sweep. `mix` (the sigmoid of the learnt
    scalar, in [0, 1]) weighs the components' mean against their maximum.
    """
    x, y = jnp.broadcast_arrays(x, y)
    k = dim_per_component
    if x.shape[-1] % k:
        raise ValueError(f'IQE latent size {x.shape[-1]} is not a multiple of dim_per_component={k}')
    lo = x.reshape(*x.shape[:-1], -1, k)  # [..., n, k]: the interval starts
    hi = y.reshape(*y.shape[:-1], -1, k)  # and ends
    xi, xj = lo[..., :, None], lo[..., None, :]
    order = jnp.arange(k)
    before = (xj < xi) | ((xj == xi) & (order[None, :] < order[:, None]))  # [..., n, i, j]: j comes before i
    reach = jnp.max(jnp.where(before, hi[..., None, :], -jnp.inf), axis=-1)  # M_i; -inf for the first
    components = jnp.sum(jax.nn.relu(hi - jnp.maximum(lo, reach)), axis=-1)  # [..., n]
    return mix * components.mean(axis=-1) + (1 - mix) * components.max(axis=-1)


class IQEValue(nn.Module):
    """d(s, g) = IQE(phi(s), phi(g)): phi an MLP to `latent_dim`, as OGBench's QRL.

    `__call__(s, g)` returns d [...]; `encode(x)` returns phi(x) and `distance(zs, zg)` the
    IQE of two latents, for the dynamics model of QRL's DDPG+BC actor. The mixing scalar is
    the parameter 'mix_logit' (OGBench's `alpha`, initially 0, so the mix starts at 1/2).
    """

    hidden_dims: Sequence[int]
    latent_dim: int = 512
    dim_per_component: int = 8
    layer_norm: bool = True
    dtype: Dtype = jnp.float32
    fold_norm: str = 'none'

    def setup(self):
        self.phi = MLP((*self.hidden_dims, self.latent_dim), activate_final=False, layer_norm=self.layer_norm,
                       dtype=self.dtype, fold_norm=self.fold_norm)
        self.mix_logit = self.param('mix_logit', nn.initializers.zeros, (), jnp.float32)

    def encode(self, x):
        return self.phi(x).astype(jnp.promote_types(self.dtype, jnp.float32))

    def distance(self, zs, zg):
        return iqe(zs, zg, self.dim_per_component, jax.nn.sigmoid(self.mix_logit))

    def __call__(self, observations, goals):
        z = self.encode(jnp.stack(jnp.broadcast_arrays(observations, goals)))  # one pass over both
        return self.distance(z[0], z[1])


def check_latent(latent_dim: int, dim_per_component: int) -> None:
    if dim_per_component < 1 or latent_dim < 1 or latent_dim % dim_per_component:
        raise ValueError(f'latent_dim ({latent_dim}) must be a positive multiple of dim_per_component '
                         f'({dim_per_component})')


def check_eikonal(cfg: EikonalConfig) -> None:
    """The Eikonal hinge bounds the slope from above; the obstacle term asks for a steep slope
    inside walls (|grad d| = 1 / s_min), which a one-sided bound cannot express."""
    if cfg.enabled and cfg.obstacle:
        raise ValueError('the quasimetric agents take the Eikonal constraint as a one-sided bound '
                         '(|grad d| <= 1 / speed), which has no obstacle term: set EikonalConfig(obstacle=False) '
                         '(--eikonal-obstacle False)')


def distance_objective(d):
    """QRL's shaped objective on the distances of random goals (minimised: it pushes d up,
    linearly below about 500 and flattening above)."""
    return jnp.mean(100.0 * jax.nn.softplus(5.0 - d / 100.0))


def transition_violation(d_pos):
    """mean(relu(d(s, s') - 1)^2): how far one step costs more than 1."""
    return jnp.mean(jax.nn.relu(d_pos - 1.0) ** 2)


def dual_losses(violation, log_lam, eps: float):
    """(the primal penalty lambda * violation with lambda held fixed, and the dual loss
    lambda * (eps - violation) with the violation held fixed). Gradient descent on the dual
    loss raises lambda while violation > eps and lowers it while violation < eps."""
    lam = jnp.exp(log_lam)
    return jax.lax.stop_gradient(lam) * violation, lam * (eps - jax.lax.stop_gradient(violation))


def eikonal_hinge(residual):
    """mean(relu(residual)^2): only a slope above the bound (residual > 0) is penalised."""
    return jnp.mean(jax.nn.relu(residual) ** 2)


def value_loss(net: IQEValue, params, log_lam, observations, goals, next_observations, cfg: EikonalConfig,
               eps: float, geometry: Optional[SpeedGeometry] = None):
    """The quasimetric value loss on (s, g, s'): the objective plus QRL's dual constraint
    (`cfg` off; `log_lam` the multiplier's parameter) or the Eikonal hinge (`cfg` on).

    The hinge's residual is eikonal.py's, with V = -d: S |grad_s d| - 1 (`eikonal_residual`)
    or, for the 'hjb' variant, S grad_s d . (s' - s) - 1 (`hjb_residual`, the published
    code's `projection=True`). Where eikonal.py squares the residual (a two-sided penalty,
    summed over heads), the hinge squares only its positive part: the quasimetric has one
    head, and Pi-QRL asks only that its slope not exceed 1 / S. The published code takes
    the norm of (grad + 1e-8); here the norm is exact. Returns (loss, info, reps): reps are
    (phi(s), phi(s')) with gradient when this loss computed them (the dual form), else None.
    """
    def dist(s):
        return net.apply({'params': params}, s, goals)

    if not cfg.enabled:
        n = observations.shape[0]
        z = net.apply({'params': params}, jnp.concatenate([observations, goals, next_observations]),
                      method=IQEValue.encode)
        zs, zg, zn = z[:n], z[n:2 * n], z[2 * n:]
        d = net.apply({'params': params}, zs, zg, method=IQEValue.distance)
        d_pos = net.apply({'params': params}, zs, zn, method=IQEValue.distance)
        objective, violation = distance_objective(d), transition_violation(d_pos)
        penalty, lam_loss = dual_losses(violation, log_lam, eps)
        loss = objective + penalty + lam_loss
        info = dict(loss=loss, objective=objective, violation=violation, lam=jnp.exp(log_lam), lam_loss=lam_loss,
                    d_pos_mean=d_pos.mean(), d_pos_max=d_pos.max())
        reps = (zs, zn)
    else:
        speeds = eikonal.speed(cfg, geometry, observations)
        if cfg.variant == 'eikonal':
            d, pullback = jax.vjp(dist, observations)
            grads = -pullback(jnp.ones_like(d))[0]  # grad_s V = -grad_s d
            residual, slope = eikonal.eikonal_residual(None, None, observations, goals, speeds, grads=grads[None])
        else:
            d, dd = jax.jvp(dist, (observations,), (next_observations - observations,))
            residual, slope = eikonal.hjb_residual(None, None, observations, goals, next_observations, speeds,
                                                   dv=-dd[None])
        objective, hinge = distance_objective(d), eikonal_hinge(residual)
        loss = objective + cfg.weight * hinge
        info = dict(loss=loss, objective=objective, eikonal_hinge=hinge, slope_mean=slope.mean(),
                    violation_frac=jnp.mean(residual > 0))
        reps = None
    info.update(d_mean=d.mean(), d_max=d.max(), d_min=d.min())
    return loss, info, reps
