"""HIQL (Park et al. 2023) with OGBench's defaults, plus the optional Eikonal term (Pi-HIQL).

Networks: the value net is phi (goal representation of concat(s, g), length-normalised to
norm sqrt(rep_dim)) plus two value heads on concat(s, phi([s; g])); a target copy of it;
a low actor pi(a | s, phi([s; w])) that never trains phi; a high actor that predicts
phi([s; s_{t+k}]) from concat(s, g).

The losses, the target step and the optimiser are shared with GCIVL (`agents.common`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple, Optional, Tuple

import flax
import jax
import jax.numpy as jnp

from mjx_gcrl.agents import eikonal, fused
from mjx_gcrl.agents.common import (actor_info, apply_gradients, awr_loss, awr_weights, ivl_value_loss,
                                    online_value_and_eikonal, optimizer, polyak, prefixed, trainable)
from mjx_gcrl.agents.eikonal import EikonalConfig, SpeedGeometry
from mjx_gcrl.agents.networks import GCActor, GCValue, check_fold_norm


@dataclasses.dataclass(frozen=True)
class HIQLConfig:
    """HIQL hyperparameters (OGBench defaults)."""

    lr: float = 3e-4
    """Adam learning rate, shared by all trained networks."""
    actor_hidden_dims: Tuple[int, ...] = (512, 512, 512)
    """Hidden layers of the low and high actors."""
    value_hidden_dims: Tuple[int, ...] = (512, 512, 512)
    """Hidden layers of the value heads and of phi."""
    layer_norm: bool = True
    """LayerNorm in the value heads and phi."""
    actor_layer_norm: bool = False
    """LayerNorm in the actors (OGBench's GCActor has none)."""
    discount: float = 0.99
    """Discount (OGBench uses 0.995 on giant and humanoid mazes)."""
    tau: float = 0.005
    """Polyak rate of the target value net, applied after every step."""
    expectile: float = 0.7
    """Expectile of the IVL value loss."""
    low_alpha: float = 3.0
    """AWR inverse temperature of the low actor."""
    high_alpha: float = 3.0
    """AWR inverse temperature of the high actor."""
    rep_dim: int = 10
    """Size of the goal representation phi([s; g])."""
    eikonal: EikonalConfig = EikonalConfig()
    """The Eikonal regulariser on the value net (weight 0 = plain HIQL)."""
    dtype: str = 'float32'
    """Compute dtype of the networks (params stay float32), e.g. 'bfloat16'."""
    fold_norm: str = 'weights'
    """Leave part of each LayerNorm's work to the Dense after it (`networks.MLP`): 'weights',
    its scale and shift, applied to the weights; 'output', its normalisation as well, applied
    to the matmul's output; 'none': flax's order. The same function and parameters, fewer
    full-size passes (8 bf16 Pi-HIQL seeds on an H100: +16% for 'weights', +18% for 'output')."""
    frozen_kernel: str = 'xla'
    """How the value net's passes without gradient run (the target net's, `actor_value_pass`):
    'xla', 'pallas' or 'interpret' (`fused.FrozenValue`)."""

    def __post_init__(self):
        check_fold_norm(self.fold_norm)
        fused.check_frozen_kernel(self.frozen_kernel, self.layer_norm, self.value_hidden_dims)


class HIQLNetworks(NamedTuple):
    value: GCValue
    low_actor: GCActor
    high_actor: GCActor


def build_networks(cfg: HIQLConfig, act_dim: int) -> HIQLNetworks:
    kw = dict(dtype=jnp.dtype(cfg.dtype), fold_norm=cfg.fold_norm)
    return HIQLNetworks(
        value=GCValue(tuple(cfg.value_hidden_dims), rep_dim=cfg.rep_dim, layer_norm=cfg.layer_norm, **kw),
        low_actor=GCActor(tuple(cfg.actor_hidden_dims), act_dim, layer_norm=cfg.actor_layer_norm, **kw),
        high_actor=GCActor(tuple(cfg.actor_hidden_dims), cfg.rep_dim, layer_norm=cfg.actor_layer_norm, **kw))


class HIQLAgent(flax.struct.PyTreeNode):
    """params: {'value', 'target_value', 'low_actor', 'high_actor'}; phi lives in 'value' and
    'target_value' holds only the target heads (`target_params`)."""

    params: dict
    opt_state: Any
    rng: jnp.ndarray
    geometry: Optional[SpeedGeometry]
    config: HIQLConfig = flax.struct.field(pytree_node=False)
    nets: HIQLNetworks = flax.struct.field(pytree_node=False)

    @classmethod
    def create(cls, key, obs_dim: int, act_dim: int, cfg: HIQLConfig = HIQLConfig(),
               geometry: Optional[SpeedGeometry] = None) -> 'HIQLAgent':
        eikonal.validate(cfg.eikonal, obs_dim, geometry)
        nets = build_networks(cfg, act_dim)
        # jit: eager flax init of the vmapped ensemble takes seconds on CPU.
        k_value, k_low, k_high, k_rng = jax.random.split(key, 4)
        s = jnp.zeros((1, obs_dim), jnp.float32)
        value = jax.jit(nets.value.init)(k_value, s, s)['params']
        low = jax.jit(nets.low_actor.init)(k_low, jnp.zeros((1, obs_dim + cfg.rep_dim)))['params']
        high = jax.jit(nets.high_actor.init)(k_high, jnp.zeros((1, 2 * obs_dim)))['params']
        # The target net is the target heads reading the online phi (phi is one module, as in
        # OGBench's HIQL): only the heads have a slow copy.
        params = {'value': value, 'target_value': {'heads': value['heads']}, 'low_actor': low, 'high_actor': high}
        opt_state = optimizer(cfg).init(trainable(params))
        return cls(params=params, opt_state=opt_state, rng=k_rng, geometry=geometry, config=cfg, nets=nets)

    def _value(self, params, s, g):
        return self.nets.value.apply({'params': params}, s, g)

    def _rep(self, params, s, g):
        return self.nets.value.apply({'params': params}, s, g, method=GCValue.rep)

    @property
    def frozen(self) -> fused.FrozenValue:
        """The value net for passes no gradient goes through (`config.frozen_kernel`)."""
        return fused.FrozenValue(self.nets.value, self.config.frozen_kernel)

    @property
    def target_params(self):
        """The target value net's parameters: the online phi (no gradient reaches it here: these
        are the parameters before the update) under the slow target heads."""
        return {**self.params['value'], 'heads': self.params['target_value']['heads']}

    def value_loss(self, batch, grad_params, v=None):
        """The IVL loss; `v`, when given, is V(s, g) of grad_params' value net, already computed."""
        target = self.target_params
        b = batch['observations'].shape[0]
        # Both target-net passes as one batch of 2B (every sample is independent).
        v_t_both = self.frozen(target, jnp.concatenate([batch['next_observations'], batch['observations']]),
                               jnp.concatenate([batch['value_goals'], batch['value_goals']]))
        next_v_t, v_t = v_t_both[:, :b], v_t_both[:, b:]
        if v is None:
            v = self._value(grad_params['value'], batch['observations'], batch['value_goals'])
        return ivl_value_loss(v, next_v_t, v_t, batch['rewards'], batch['masks'], self.config.discount,
                              self.config.expectile)

    def actor_value_pass(self, batch):
        """Everything the two actor losses read from the (frozen) value net, in one pass.

        phi on 5 (state, goal) pairs of B each, the heads on the first 4:
        V(s, w), V(s', w) for the low actor (w = low_actor_goals), V(s, g), V(s_{t+k}, g)
        for the high actor, and the representations phi([s; w]) and phi([s; s_{t+k}]).
        Equal to separate calls (no batch statistics), with 5x fewer, larger kernels.
        """
        value = self.params['value']
        obs, nxt = batch['observations'], batch['next_observations']
        low_g, high_g, tgt = batch['low_actor_goals'], batch['high_actor_goals'], batch['high_actor_targets']
        b = obs.shape[0]
        s = jnp.concatenate([obs, nxt, obs, tgt, obs])
        z = self.frozen.rep(value, s, jnp.concatenate([low_g, low_g, high_g, high_g, tgt]))
        v = self.frozen.from_rep(value, s[:4 * b], z[:4 * b])
        v = jax.lax.stop_gradient(v.reshape(v.shape[0], 4, b))
        z = jax.lax.stop_gradient(z.reshape(5, b, -1))
        return dict(low_v=v[:, 0], low_next_v=v[:, 1], low_rep=z[0],
                    high_v=v[:, 2], high_target_v=v[:, 3], high_target_rep=z[4])

    def low_actor_weights(self, pre):
        """The low actor's AWR weights and advantages from `actor_value_pass`'s values."""
        return awr_weights(pre['low_v'], pre['low_next_v'], self.config.low_alpha)

    def high_actor_inputs(self, observations, goals):
        """What the high actor reads: concat(s, g)."""
        return jnp.concatenate([observations, goals], -1)

    def low_actor_loss(self, batch, grad_params, pre=None):
        pre = pre if pre is not None else self.actor_value_pass(batch)
        weights, adv = self.low_actor_weights(pre)
        dist = self.nets.low_actor.apply({'params': grad_params['low_actor']},
                                         jnp.concatenate([batch['observations'], pre['low_rep']], -1))
        loss = awr_loss(weights, dist.log_prob(batch['actions']))
        return loss, actor_info(loss, weights, adv, dist, batch['actions'])

    def high_actor_loss(self, batch, grad_params, pre=None):
        pre = pre if pre is not None else self.actor_value_pass(batch)
        weights, adv = awr_weights(pre['high_v'], pre['high_target_v'], self.config.high_alpha)
        target_rep = pre['high_target_rep']
        dist = self.nets.high_actor.apply({'params': grad_params['high_actor']},
                                          self.high_actor_inputs(batch['observations'], batch['high_actor_goals']))
        loss = awr_loss(weights, dist.log_prob(target_rep))
        return loss, actor_info(loss, weights, adv, dist, target_rep)

    def total_loss(self, batch, grad_params, key):
        v, total, eik_info = online_value_and_eikonal(self.config.eikonal, self.nets.value, grad_params['value'],
                                                      batch, self.geometry, key)
        info = prefixed('eikonal', eik_info)
        pre = self.actor_value_pass(batch)
        terms = [('value', functools.partial(self.value_loss, v=v)),
                 ('low_actor', functools.partial(self.low_actor_loss, pre=pre)),
                 ('high_actor', functools.partial(self.high_actor_loss, pre=pre))]
        for prefix, fn in terms:
            loss, sub = fn(batch, grad_params)
            total = total + loss
            info.update(prefixed(prefix, sub))
        info['total_loss'] = total
        return total, info

    def update(self, batch):
        rng, key = jax.random.split(self.rng)
        params, opt_state, info = apply_gradients(self, batch, key)
        # The target heads move towards the online heads of before this update (OGBench's order).
        target = {'heads': polyak(self.params['value']['heads'], self.params['target_value']['heads'],
                                  self.config.tau)}
        return self.replace(params={**params, 'target_value': target}, opt_state=opt_state, rng=rng), info

    def sample_actions(self, observations, goals, key=None, temperature=0.0):
        """Actions in [-1, 1] for one state [d] or a batch [B, d]; temperature 0 (or key None) = mode."""
        k_high, k_low = jax.random.split(key) if key is not None else (None, None)
        high = self.nets.high_actor.apply({'params': self.params['high_actor']},
                                          self.high_actor_inputs(observations, goals))
        rep = high.sample(k_high, temperature)
        rep = rep / jnp.linalg.norm(rep, axis=-1, keepdims=True) * math.sqrt(self.config.rep_dim)
        low = self.nets.low_actor.apply({'params': self.params['low_actor']},
                                        jnp.concatenate([observations, rep], -1))
        return jnp.clip(low.sample(k_low, temperature), -1.0, 1.0)
