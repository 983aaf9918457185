"""GCIVL (OGBench): implicit V-learning with an ensemble of two value heads on concat(s, g)
and an AWR actor; optional Eikonal term (Pi-GCIVL). Same interface as `HIQLAgent`."""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple, Optional, Tuple

import flax
import jax
import jax.numpy as jnp

from mjx_gcrl.agents import eikonal, fused
from mjx_gcrl.agents.common import (OneActorAgent, actor_info, apply_gradients, awr_loss, awr_weights, ivl_value_loss,
                                    online_value_and_eikonal, optimizer, polyak, prefixed, trainable)
from mjx_gcrl.agents.eikonal import EikonalConfig, SpeedGeometry
from mjx_gcrl.agents.networks import GCActor, GCValue, check_fold_norm


@dataclasses.dataclass(frozen=True)
class GCIVLConfig:
    """GCIVL hyperparameters (OGBench defaults)."""

    lr: float = 3e-4
    """Adam learning rate."""
    actor_hidden_dims: Tuple[int, ...] = (512, 512, 512)
    """Hidden layers of the actor."""
    value_hidden_dims: Tuple[int, ...] = (512, 512, 512)
    """Hidden layers of each value head."""
    layer_norm: bool = True
    """LayerNorm in the value heads."""
    actor_layer_norm: bool = False
    """LayerNorm in the actor (OGBench's GCActor has none)."""
    discount: float = 0.99
    """Discount (OGBench uses 0.995 on giant and humanoid mazes)."""
    tau: float = 0.005
    """Polyak rate of the target value net, applied after every step."""
    expectile: float = 0.9
    """Expectile of the IVL value loss."""
    alpha: float = 10.0
    """AWR inverse temperature of the actor."""
    eikonal: EikonalConfig = EikonalConfig()
    """The Eikonal regulariser on the value net (weight 0 = plain GCIVL)."""
    dtype: str = 'float32'
    """Compute dtype of the networks (params stay float32), e.g. 'bfloat16'."""
    fold_norm: str = 'weights'
    """Leave part of each LayerNorm's work to the Dense after it (`networks.MLP`): 'weights',
    its scale and shift, applied to the weights; 'output', its normalisation as well, applied
    to the matmul's output; 'none': flax's order. The same function and parameters, fewer
    full-size passes (8 bf16 Pi-HIQL seeds on an H100: +16% for 'weights', +18% for 'output')."""
    frozen_kernel: str = 'xla'
    """How the value net's passes without gradient run (the target net's, the actor's AWR
    weights'): 'xla', 'pallas' or 'interpret' (`fused.FrozenValue`)."""

    def __post_init__(self):
        check_fold_norm(self.fold_norm)
        fused.check_frozen_kernel(self.frozen_kernel, self.layer_norm, self.value_hidden_dims)


class GCIVLNetworks(NamedTuple):
    value: GCValue
    actor: GCActor


def build_networks(cfg: GCIVLConfig, act_dim: int) -> GCIVLNetworks:
    kw = dict(dtype=jnp.dtype(cfg.dtype), fold_norm=cfg.fold_norm)
    return GCIVLNetworks(
        value=GCValue(tuple(cfg.value_hidden_dims), rep_dim=None, layer_norm=cfg.layer_norm, **kw),
        actor=GCActor(tuple(cfg.actor_hidden_dims), act_dim, layer_norm=cfg.actor_layer_norm, **kw))


class GCIVLAgent(OneActorAgent):
    """params: {'value', 'target_value', 'actor'}."""

    params: dict
    opt_state: Any
    rng: jnp.ndarray
    geometry: Optional[SpeedGeometry]
    config: GCIVLConfig = flax.struct.field(pytree_node=False)
    nets: GCIVLNetworks = flax.struct.field(pytree_node=False)

    @classmethod
    def create(cls, key, obs_dim: int, act_dim: int, cfg: GCIVLConfig = GCIVLConfig(),
               geometry: Optional[SpeedGeometry] = None) -> 'GCIVLAgent':
        eikonal.validate(cfg.eikonal, obs_dim, geometry)
        nets = build_networks(cfg, act_dim)
        # jit: eager flax init of the vmapped ensemble takes seconds on CPU.
        k_value, k_actor, k_rng = jax.random.split(key, 3)
        s = jnp.zeros((1, obs_dim), jnp.float32)
        value = jax.jit(nets.value.init)(k_value, s, s)['params']
        actor = jax.jit(nets.actor.init)(k_actor, jnp.zeros((1, 2 * obs_dim)))['params']
        params = {'value': value, 'target_value': value, 'actor': actor}
        opt_state = optimizer(cfg).init(trainable(params))
        return cls(params=params, opt_state=opt_state, rng=k_rng, geometry=geometry, config=cfg, nets=nets)

    def _value(self, params, s, g):
        return self.nets.value.apply({'params': params}, s, g)

    @property
    def frozen(self) -> fused.FrozenValue:
        """The value net for passes no gradient goes through (`config.frozen_kernel`)."""
        return fused.FrozenValue(self.nets.value, self.config.frozen_kernel)

    def value_loss(self, batch, grad_params, v=None):
        """The IVL loss; `v`, when given, is V(s, g) of grad_params' value net, already computed."""
        target = self.params['target_value']
        b = batch['observations'].shape[0]
        # Both target-net passes as one batch of 2B (every sample is independent).
        v_t_both = self.frozen(target, jnp.concatenate([batch['next_observations'], batch['observations']]),
                               jnp.concatenate([batch['value_goals'], batch['value_goals']]))
        next_v_t, v_t = v_t_both[:, :b], v_t_both[:, b:]
        if v is None:
            v = self._value(grad_params['value'], batch['observations'], batch['value_goals'])
        return ivl_value_loss(v, next_v_t, v_t, batch['rewards'], batch['masks'], self.config.discount,
                              self.config.expectile)

    def actor_loss(self, batch, grad_params):
        value, goals = self.params['value'], batch['actor_goals']
        b = goals.shape[0]
        v_both = self.frozen(value, jnp.concatenate([batch['observations'], batch['next_observations']]),
                             jnp.concatenate([goals, goals]))
        weights, adv = awr_weights(v_both[:, :b], v_both[:, b:], self.config.alpha)
        dist = self.nets.actor.apply({'params': grad_params['actor']},
                                     jnp.concatenate([batch['observations'], goals], -1))
        loss = awr_loss(weights, dist.log_prob(batch['actions']))
        return loss, actor_info(loss, weights, adv, dist, batch['actions'])

    def total_loss(self, batch, grad_params, key):
        v, eik_loss, eik_info = online_value_and_eikonal(self.config.eikonal, self.nets.value,
                                                         grad_params['value'], batch, self.geometry, key)
        value_loss, value_info = self.value_loss(batch, grad_params, v=v)
        actor_loss, act_info = self.actor_loss(batch, grad_params)
        total = value_loss + actor_loss + eik_loss
        info = {**prefixed('value', value_info), **prefixed('actor', act_info), **prefixed('eikonal', eik_info)}
        info['total_loss'] = total
        return total, info

    def update(self, batch):
        rng, key = jax.random.split(self.rng)
        params, opt_state, info = apply_gradients(self, batch, key)
        # The target moves towards the online net of before this update (OGBench's order).
        target = polyak(self.params['value'], self.params['target_value'], self.config.tau)
        return self.replace(params={**params, 'target_value': target}, opt_state=opt_state, rng=rng), info

