"""Pi-HiQRL (Eik-HiQRL): HIQL's hierarchy with a quasimetric value for the high level.

Two value functions, as the authors' published code computes them:
- the low value is Pi-HIQL's: V(s, phi([s; g])) with two heads, the IVL loss with target
  heads, the Eikonal term on both heads (`HIQLAgent`'s value loss, unchanged); the low actor
  pi(a | s, phi([s; w])) and phi are HIQL's;
- the high value is a learnt quasimetric d_H(s, g) (IQE, `agents.quasimetric`) on the first
  `high_level_dims` observation entries (the xy position), trained with QRL's objective
  under the Eikonal bound |grad_s d_H| <= 1 / S (one-sided; `quasimetric.value_loss`); with
  the regulariser off both levels fall back: plain IVL below, QRL's dual constraint above.
  The high actor reads (s, g) on the same entries and predicts phi([s; s_{t+k}]) with AWR
  weights exp(high_alpha * (d_H(s, g) - d_H(s_{t+k}, g))).

The low actor's AWR weight is the mean over the two heads of each head's clipped
exp(low_alpha * (V_h(s', w) - V_h(s, w))), as the published code computes it (HIQL takes
the exponential of the heads' mean advantage).

Built on `HIQLAgent`: the value loss, the target step, the low and high actor losses and
`sample_actions` are HIQL's; this file adds the quasimetric and routes the high level to it.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from mjx_gcrl.agents import eikonal, hiql, quasimetric
from mjx_gcrl.agents.common import ADV_WEIGHT_CLIP, optimizer, prefixed, trainable
from mjx_gcrl.agents.eikonal import SpeedGeometry
from mjx_gcrl.agents.hiql import HIQLAgent, HIQLConfig
from mjx_gcrl.agents.networks import GCActor, GCValue
from mjx_gcrl.agents.quasimetric import IQEValue


@dataclasses.dataclass(frozen=True)
class PiHiQRLConfig(HIQLConfig):
    """HIQL's hyperparameters plus the high-level quasimetric's (the published defaults)."""

    latent_dim: int = 512
    """Size of the high value's IQE latent."""
    dim_per_component: int = 8
    """Entries per IQE component."""
    eps: float = 0.05
    """Bound of QRL's per-transition constraint (used only with the regulariser off)."""
    high_level_dims: Optional[int] = 2
    """The high value and the high actor read the first this many observation entries (2: the
    xy position, the published setting for every maze dataset); None: the whole observation."""

    def __post_init__(self):
        super().__post_init__()
        quasimetric.check_latent(self.latent_dim, self.dim_per_component)
        quasimetric.check_eikonal(self.eikonal)
        if self.high_level_dims is not None and self.high_level_dims < 1:
            raise ValueError(f'high_level_dims must be >= 1 (or None for the whole observation), '
                             f'got {self.high_level_dims}')


class PiHiQRLNetworks(NamedTuple):
    value: GCValue
    low_actor: GCActor
    high_actor: GCActor
    high_value: IQEValue


class PiHiQRLAgent(HIQLAgent):
    """params: HIQL's {'value', 'target_value', 'low_actor', 'high_actor'} plus 'high_value'
    (the quasimetric) and, with the regulariser off, 'log_lam' (QRL's multiplier)."""

    @classmethod
    def create(cls, key, obs_dim: int, act_dim: int, cfg: PiHiQRLConfig = PiHiQRLConfig(),
               geometry: Optional[SpeedGeometry] = None) -> 'PiHiQRLAgent':
        eikonal.validate(cfg.eikonal, obs_dim, geometry)
        k = cfg.high_level_dims or obs_dim
        if k > obs_dim or (cfg.eikonal.needs_geometry and k < 2):
            raise ValueError(f'high_level_dims={cfg.high_level_dims} must lie in [1, obs_dim={obs_dim}] '
                             '(at least 2, the xy the speed profile reads, with a non-constant speed)')
        kw = dict(dtype=jnp.dtype(cfg.dtype), fold_norm=cfg.fold_norm)
        nets = PiHiQRLNetworks(*hiql.build_networks(cfg, act_dim), high_value=IQEValue(
            tuple(cfg.value_hidden_dims), cfg.latent_dim, cfg.dim_per_component, cfg.layer_norm, **kw))
        k_value, k_low, k_high, k_hv, k_rng = jax.random.split(key, 5)
        s, s_high = jnp.zeros((1, obs_dim), jnp.float32), jnp.zeros((1, k), jnp.float32)
        value = jax.jit(nets.value.init)(k_value, s, s)['params']
        params = {'value': value, 'target_value': {'heads': value['heads']},
                  'low_actor': jax.jit(nets.low_actor.init)(k_low, jnp.zeros((1, obs_dim + cfg.rep_dim)))['params'],
                  'high_actor': jax.jit(nets.high_actor.init)(k_high, jnp.zeros((1, 2 * k)))['params'],
                  'high_value': jax.jit(nets.high_value.init)(k_hv, s_high, s_high)['params']}
        if not cfg.eikonal.enabled:
            params['log_lam'] = jnp.zeros((), jnp.float32)
        opt_state = optimizer(cfg).init(trainable(params))
        return cls(params=params, opt_state=opt_state, rng=k_rng, geometry=geometry, config=cfg, nets=nets)

    def _high(self, x):
        """The observation entries the high level reads."""
        k = self.config.high_level_dims
        return x if k is None else x[..., :k]

    def high_actor_inputs(self, observations, goals):
        return jnp.concatenate([self._high(observations), self._high(goals)], -1)

    def high_distance(self, params, s, g):
        """d_H(s, g) of the quasimetric parameters `params`, on the high level's entries of s and g."""
        return self.nets.high_value.apply({'params': params}, self._high(s), self._high(g))

    def high_value_loss(self, batch, grad_params):
        h = self._high
        loss, info, _ = quasimetric.value_loss(
            self.nets.high_value, grad_params['high_value'], grad_params.get('log_lam'), h(batch['observations']),
            h(batch['value_goals']), h(batch['next_observations']), self.config.eikonal, self.config.eps,
            self.geometry)
        return loss, info

    def actor_value_pass(self, batch):
        """What the actor losses read from the frozen value nets: V(s, w), V(s', w) and
        phi([s; w]) for the low actor (phi on 3 pairs, the heads on 2, as one batch each),
        -d_H(s, g), -d_H(s_{t+k}, g) and phi([s; s_{t+k}]) for the high actor."""
        value = self.params['value']
        obs, nxt = batch['observations'], batch['next_observations']
        low_g, high_g, tgt = batch['low_actor_goals'], batch['high_actor_goals'], batch['high_actor_targets']
        b = obs.shape[0]
        s = jnp.concatenate([obs, nxt, obs])
        z = self.frozen.rep(value, s, jnp.concatenate([low_g, low_g, tgt]))
        v = self.frozen.from_rep(value, s[:2 * b], z[:2 * b])
        d = self.high_distance(self.params['high_value'], jnp.concatenate([obs, tgt]),
                               jnp.concatenate([high_g, high_g]))
        return jax.lax.stop_gradient(dict(low_v=v[:, :b], low_next_v=v[:, b:], low_rep=z[:b],
                                          high_v=-d[None, :b], high_target_v=-d[None, b:], high_target_rep=z[2 * b:]))

    def low_actor_weights(self, pre):
        """mean_h min(exp(low_alpha * (V_h(s', w) - V_h(s, w))), 100), and the mean advantage."""
        adv = pre['low_next_v'] - pre['low_v']  # [H, B]
        weights = jnp.minimum(jnp.exp(self.config.low_alpha * adv), ADV_WEIGHT_CLIP).mean(axis=0)
        return jax.lax.stop_gradient(weights), jax.lax.stop_gradient(adv.mean(axis=0))

    def total_loss(self, batch, grad_params, key):
        total, info = HIQLAgent.total_loss(self, batch, grad_params, key)
        loss, high_info = self.high_value_loss(batch, grad_params)
        info.update(prefixed('high_value', high_info))
        info['total_loss'] = total = total + loss
        return total, info
