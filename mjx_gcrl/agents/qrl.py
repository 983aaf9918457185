"""QRL (quasimetric RL, Wang et al. 2023) with OGBench's defaults, and Pi-QRL.

The value is a learnt quasimetric d(s, g) (IQE, `agents.quasimetric`), trained without
rewards or bootstrapping: random goals are pushed far (the softplus objective) while one
dataset step may cost at most 1, `mean(relu(d(s, s') - 1)^2) <= eps`, enforced by a
Lagrange multiplier (QRL). With the Eikonal regulariser on (`eikonal.weight > 0`, Pi-QRL),
that per-transition constraint and its multiplier are replaced by the Eikonal bound
S |grad_s d(s, g)| <= 1 at the sampled (state, goal) pairs, weighted by `eikonal.weight`.

Actors (`actor_loss`):
- 'ddpgbc' (QRL's): a latent dynamics model z' = phi(s) + f(phi(s), a), trained so that
  (d(phi(s'), z') + d(z', phi(s'))) / 2 is small (its gradient reaches phi too), gives the
  actor a differentiable Q(s, a, g) = -d(z'(s, a), phi(g)); the loss is DDPG+BC with the
  Q term normalised by its mean magnitude (`common.ddpgbc_loss`).
- 'awr': advantage-weighted regression with A = d(s, g) - d(s', g) (Pi-QRL's published default,
  alpha 3).

No target network. Same interface as `HIQLAgent`.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple, Optional, Tuple

import flax
import jax
import jax.numpy as jnp

from mjx_gcrl.agents import eikonal, fused, quasimetric
from mjx_gcrl.agents.common import (OneActorAgent, actor_info, awr_loss, awr_weights, ddpgbc_loss, optimizer,
                                    prefixed, trainable)
from mjx_gcrl.agents.eikonal import EikonalConfig, SpeedGeometry
from mjx_gcrl.agents.networks import MLP, GCActor, check_fold_norm
from mjx_gcrl.agents.quasimetric import IQEValue

ACTOR_LOSSES = ('ddpgbc', 'awr')


@dataclasses.dataclass(frozen=True)
class QRLConfig:
    """QRL hyperparameters (OGBench defaults)."""

    lr: float = 3e-4
    """Adam learning rate, shared by all trained parameters (the multiplier's included)."""
    actor_hidden_dims: Tuple[int, ...] = (512, 512, 512)
    """Hidden layers of the actor."""
    value_hidden_dims: Tuple[int, ...] = (512, 512, 512)
    """Hidden layers of phi and of the latent dynamics model."""
    layer_norm: bool = True
    """LayerNorm in phi and the dynamics model."""
    actor_layer_norm: bool = False
    """LayerNorm in the actor (OGBench's GCActor has none)."""
    latent_dim: int = 512
    """Size of phi(s), the IQE latent."""
    dim_per_component: int = 8
    """Entries per IQE component (latent_dim / this = 64 components)."""
    eps: float = 0.05
    """Bound of the per-transition constraint mean(relu(d(s, s') - 1)^2) (QRL's dual)."""
    actor_loss: str = 'ddpgbc'
    """'ddpgbc' (latent dynamics + DDPG+BC) or 'awr'."""
    alpha: float = 0.003
    """BC weight of DDPG+BC, or the AWR inverse temperature."""
    discount: float = 0.99
    """Unused by the losses (QRL has no rewards); the sampler's geometric goal offsets use the run's."""
    eikonal: EikonalConfig = EikonalConfig()
    """The Eikonal bound that replaces the dual constraint (weight 0 = plain QRL)."""
    dtype: str = 'float32'
    """Compute dtype of the networks (params stay float32), e.g. 'bfloat16'."""
    fold_norm: str = 'weights'
    """Leave part of each LayerNorm's work to the Dense after it (`networks.MLP`)."""
    frozen_kernel: str = 'xla'
    """Accepted for every agent's interface; QRL's passes run as XLA's whatever it says (the
    fused kernels compute GCValue's heads, and QRL's DDPG+BC actor differentiates through d)."""

    def __post_init__(self):
        check_fold_norm(self.fold_norm)
        fused.check_frozen_kernel(self.frozen_kernel, self.layer_norm, self.value_hidden_dims)
        quasimetric.check_latent(self.latent_dim, self.dim_per_component)
        quasimetric.check_eikonal(self.eikonal)
        if self.actor_loss not in ACTOR_LOSSES:
            raise ValueError(f'unknown actor_loss {self.actor_loss!r}; available: {", ".join(ACTOR_LOSSES)}')
        if self.eps <= 0:
            raise ValueError(f'eps must be > 0, got {self.eps}')


class QRLNetworks(NamedTuple):
    value: IQEValue
    actor: GCActor
    dynamics: Optional[MLP]


def build_networks(cfg: QRLConfig, act_dim: int) -> QRLNetworks:
    kw = dict(dtype=jnp.dtype(cfg.dtype), fold_norm=cfg.fold_norm)
    dynamics = None
    if cfg.actor_loss == 'ddpgbc':
        dynamics = MLP((*cfg.value_hidden_dims, cfg.latent_dim), layer_norm=cfg.layer_norm, **kw)
    return QRLNetworks(
        value=IQEValue(tuple(cfg.value_hidden_dims), cfg.latent_dim, cfg.dim_per_component, cfg.layer_norm, **kw),
        actor=GCActor(tuple(cfg.actor_hidden_dims), act_dim, layer_norm=cfg.actor_layer_norm, **kw),
        dynamics=dynamics)


class QRLAgent(OneActorAgent):
    """params: {'value', 'actor'}, plus 'dynamics' (DDPG+BC) and 'log_lam' (the dual's
    multiplier, log lambda, initially 0; plain QRL only)."""

    params: dict
    opt_state: Any
    rng: jnp.ndarray
    geometry: Optional[SpeedGeometry]
    config: QRLConfig = flax.struct.field(pytree_node=False)
    nets: QRLNetworks = flax.struct.field(pytree_node=False)

    @classmethod
    def create(cls, key, obs_dim: int, act_dim: int, cfg: QRLConfig = QRLConfig(),
               geometry: Optional[SpeedGeometry] = None) -> 'QRLAgent':
        eikonal.validate(cfg.eikonal, obs_dim, geometry)
        nets = build_networks(cfg, act_dim)
        k_value, k_actor, k_dyn, k_rng = jax.random.split(key, 4)
        s = jnp.zeros((1, obs_dim), jnp.float32)
        params = {'value': jax.jit(nets.value.init)(k_value, s, s)['params'],
                  'actor': jax.jit(nets.actor.init)(k_actor, jnp.zeros((1, 2 * obs_dim)))['params']}
        if nets.dynamics is not None:
            params['dynamics'] = jax.jit(nets.dynamics.init)(k_dyn, jnp.zeros((1, cfg.latent_dim + act_dim)))['params']
        if not cfg.eikonal.enabled:
            params['log_lam'] = jnp.zeros((), jnp.float32)
        opt_state = optimizer(cfg).init(trainable(params))
        return cls(params=params, opt_state=opt_state, rng=k_rng, geometry=geometry, config=cfg, nets=nets)

    def distance(self, params, s, g):
        """d(s, g) of the value parameters `params`: [...]."""
        return self.nets.value.apply({'params': params}, s, g)

    def _value(self, params, s, g):
        """-d(s, g) as a one-head value [1, ...] (what the value maps draw)."""
        return -self.distance(params, s, g)[None]

    def value_loss(self, batch, grad_params):
        """`quasimetric.value_loss` on (s, value goal, s'); returns (loss, info, reps)."""
        return quasimetric.value_loss(self.nets.value, grad_params['value'], grad_params.get('log_lam'),
                                      batch['observations'], batch['value_goals'], batch['next_observations'],
                                      self.config.eikonal, self.config.eps, self.geometry)

    def _step(self, dyn_params, z, actions):
        """The latent dynamics model's prediction phi(s) + f(phi(s), a)."""
        return z + self.nets.dynamics.apply({'params': dyn_params}, jnp.concatenate([z, actions], -1))

    def dynamics_loss(self, batch, grad_params, reps=None):
        """mean(d(phi(s'), z') + d(z', phi(s'))) / 2; `reps` = (phi(s), phi(s')) when computed."""
        value = grad_params['value']
        if reps is None:
            n = batch['observations'].shape[0]
            z = self.nets.value.apply({'params': value}, jnp.concatenate([batch['observations'],
                                                                         batch['next_observations']]),
                                      method=IQEValue.encode)
            reps = (z[:n], z[n:])
        zs, zn = reps
        pred = self._step(grad_params['dynamics'], zs, batch['actions'])
        dist = lambda a, b: self.nets.value.apply({'params': value}, a, b, method=IQEValue.distance)  # noqa: E731
        loss = jnp.mean(dist(zn, pred) + dist(pred, zn)) / 2
        return loss, {'loss': loss}

    def actor_loss(self, batch, grad_params):
        obs, goals = batch['observations'], batch['actor_goals']
        dist = self.nets.actor.apply({'params': grad_params['actor']}, jnp.concatenate([obs, goals], -1))
        log_prob = dist.log_prob(batch['actions'])
        value = jax.lax.stop_gradient(self.params['value'])
        if self.config.actor_loss == 'awr':
            d = self.distance(value, jnp.concatenate([obs, batch['next_observations']]), jnp.concatenate([goals, goals]))
            n = obs.shape[0]
            weights, adv = awr_weights(-d[None, :n], -d[None, n:], self.config.alpha)
            loss = awr_loss(weights, log_prob)
            return loss, actor_info(loss, weights, adv, dist, batch['actions'])
        # DDPG+BC: the value net and the dynamics model are held fixed; the gradient reaches
        # the actor through its action, a = clip(mode).
        n = obs.shape[0]
        z = self.nets.value.apply({'params': value}, jnp.concatenate([obs, goals]), method=IQEValue.encode)
        pred = self._step(jax.lax.stop_gradient(self.params['dynamics']), z[:n], jnp.clip(dist.mode(), -1.0, 1.0))
        q = -self.nets.value.apply({'params': value}, pred, z[n:], method=IQEValue.distance)
        loss, info = ddpgbc_loss(q, log_prob, self.config.alpha)
        info.update(bc_log_prob=jnp.mean(log_prob), mse=jnp.mean((dist.mode() - batch['actions']) ** 2))
        return loss, info

    def total_loss(self, batch, grad_params, key):
        del key  # every term is deterministic
        total, value_info, reps = self.value_loss(batch, grad_params)
        info = prefixed('value', value_info)
        if self.nets.dynamics is not None:
            dyn_loss, dyn_info = self.dynamics_loss(batch, grad_params, reps)
            total = total + dyn_loss
            info.update(prefixed('dynamics', dyn_info))
        act_loss, act_info = self.actor_loss(batch, grad_params)
        total = total + act_loss
        info.update(prefixed('actor', act_info))
        info['total_loss'] = total
        return total, info

