"""GCIQL (OGBench): implicit Q-learning with goals and a DDPG+BC actor; optional Eikonal
term (Pi-GCIQL). Same interface as `HIQLAgent`.

Networks: V(s, g), one head on concat(s, g); Q(s, a, g), an ensemble of two heads on
concat(s, g, a) (a `GCValue` whose goal input is concat(g, a)) with a slow target copy;
a Gaussian actor on concat(s, g). With g the value goal:

- V regresses to min_h Q_target,h(s, a, g) by the expectile loss (0.9): an upper expectile
  of Q over the dataset's actions, i.e. close to max_a Q inside the data's support.
- Q regresses to r + discount * mask * V(s', g) (V's pre-update parameters, no gradient),
  the squared errors summed over the two heads.
- The actor maximises min_h Q_h(s, pi(s, g), g) / mean|Q| plus alpha * log pi(a_data | s, g)
  on the actor goals (`common.ddpgbc_loss`).

Pi-GCIQL puts the Eikonal residual on V, the state-value: with rewards -1 per step until
the goal, -V(s, g) is a discounted travel time, which solves |grad_s d| = 1 / S(s). Q is
not a function of the state alone (its action is fixed, not the best one), so the PDE
does not hold for it. The regularised V then shapes Q through its target
r + discount * V(s', g), and the actor through Q. The residual is computed from V's own
forward pass on (observations, value_goals), shared with the expectile loss
(`common.online_value_and_eikonal`), with the same options as Pi-HIQL and Pi-GCIVL.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple, Optional, Tuple

import flax
import jax
import jax.numpy as jnp

from mjx_gcrl.agents import eikonal, fused
from mjx_gcrl.agents.common import (OneActorAgent, apply_gradients, ddpgbc_actor_loss, expectile_loss,
                                    online_value_and_eikonal, optimizer, polyak, prefixed, trainable)
from mjx_gcrl.agents.eikonal import EikonalConfig, SpeedGeometry
from mjx_gcrl.agents.networks import GCActor, GCValue, check_fold_norm


@dataclasses.dataclass(frozen=True)
class GCIQLConfig:
    """GCIQL hyperparameters (OGBench defaults)."""

    lr: float = 3e-4
    """Adam learning rate."""
    actor_hidden_dims: Tuple[int, ...] = (512, 512, 512)
    """Hidden layers of the actor."""
    value_hidden_dims: Tuple[int, ...] = (512, 512, 512)
    """Hidden layers of V and of each Q head."""
    layer_norm: bool = True
    """LayerNorm in V and Q."""
    actor_layer_norm: bool = False
    """LayerNorm in the actor (OGBench's GCActor has none)."""
    discount: float = 0.99
    """Discount (OGBench uses 0.995 on giant and humanoid mazes)."""
    tau: float = 0.005
    """Polyak rate of the target Q net, applied after every step."""
    expectile: float = 0.9
    """Expectile of V's regression to Q."""
    alpha: float = 0.3
    """Behaviour-cloning weight of the DDPG+BC actor (the presets set it per body and
    dataset kind: point 0.003, ant 0.3, ant explore 0.01, humanoid 0.1)."""
    eikonal: EikonalConfig = EikonalConfig()
    """The Eikonal regulariser on V (weight 0 = plain GCIQL)."""
    dtype: str = 'float32'
    """Compute dtype of the networks (params stay float32), e.g. 'bfloat16'."""
    fold_norm: str = 'weights'
    """How each LayerNorm shares its work with the next Dense (`networks.MLP`): 'weights',
    'output' or 'none'. The same function and parameters."""
    frozen_kernel: str = 'xla'
    """How the passes without gradient run (the target Q's, and V(s', g) in Q's target):
    'xla', 'pallas' or 'interpret' (`fused.FrozenValue`)."""

    def __post_init__(self):
        check_fold_norm(self.fold_norm)
        fused.check_frozen_kernel(self.frozen_kernel, self.layer_norm, self.value_hidden_dims)


class GCIQLNetworks(NamedTuple):
    value: GCValue
    critic: GCValue
    actor: GCActor


def build_networks(cfg: GCIQLConfig, act_dim: int) -> GCIQLNetworks:
    kw = dict(layer_norm=cfg.layer_norm, dtype=jnp.dtype(cfg.dtype), fold_norm=cfg.fold_norm)
    hidden = tuple(cfg.value_hidden_dims)
    return GCIQLNetworks(
        value=GCValue(hidden, rep_dim=None, num_heads=1, **kw),
        critic=GCValue(hidden, rep_dim=None, num_heads=2, **kw),
        actor=GCActor(tuple(cfg.actor_hidden_dims), act_dim, layer_norm=cfg.actor_layer_norm,
                      dtype=jnp.dtype(cfg.dtype), fold_norm=cfg.fold_norm))


def critic_loss(q, target):
    """sum over Q's heads of mean_b (Q_h - target)^2 (OGBench: ((q1 - q)^2 + (q2 - q)^2).mean()); q [H, B]."""
    return jnp.sum(jnp.mean((q - target) ** 2, axis=-1))


class GCIQLAgent(OneActorAgent):
    """params: {'value', 'critic', 'target_critic', 'actor'}."""

    params: dict
    opt_state: Any
    rng: jnp.ndarray
    geometry: Optional[SpeedGeometry]
    config: GCIQLConfig = flax.struct.field(pytree_node=False)
    nets: GCIQLNetworks = flax.struct.field(pytree_node=False)

    @classmethod
    def create(cls, key, obs_dim: int, act_dim: int, cfg: GCIQLConfig = GCIQLConfig(),
               geometry: Optional[SpeedGeometry] = None) -> 'GCIQLAgent':
        eikonal.validate(cfg.eikonal, obs_dim, geometry)
        nets = build_networks(cfg, act_dim)
        k_value, k_critic, k_actor, k_rng = jax.random.split(key, 4)
        s = jnp.zeros((1, obs_dim), jnp.float32)
        value = jax.jit(nets.value.init)(k_value, s, s)['params']
        critic = jax.jit(nets.critic.init)(k_critic, s, jnp.zeros((1, obs_dim + act_dim)))['params']
        actor = jax.jit(nets.actor.init)(k_actor, jnp.zeros((1, 2 * obs_dim)))['params']
        params = {'value': value, 'critic': critic, 'target_critic': critic, 'actor': actor}
        opt_state = optimizer(cfg).init(trainable(params))
        return cls(params=params, opt_state=opt_state, rng=k_rng, geometry=geometry, config=cfg, nets=nets)

    def _value(self, params, s, g):
        """V(s, g): [1, B] (one head)."""
        return self.nets.value.apply({'params': params}, s, g)

    def _critic(self, params, s, g, a):
        """Q_h(s, a, g): [2, B]."""
        return self.nets.critic.apply({'params': params}, s, jnp.concatenate([g, a], -1))

    def _frozen(self, net):
        return fused.FrozenValue(net, self.config.frozen_kernel)

    def value_loss(self, batch, grad_params, v=None):
        """Expectile regression of V(s, g) to min_h Q_target,h(s, a, g); `v`, when given, is
        V(s, g) [1, B] of grad_params' value net, already computed."""
        obs, goals = batch['observations'], batch['value_goals']
        q = jnp.min(self._frozen(self.nets.critic)(self.params['target_critic'], obs,
                                                    jnp.concatenate([goals, batch['actions']], -1)), axis=0)
        v = (self._value(grad_params['value'], obs, goals) if v is None else v)[0]
        loss = jnp.mean(expectile_loss(q - v, q - v, self.config.expectile))
        return loss, {'loss': loss, 'v_mean': v.mean(), 'v_max': v.max(), 'v_min': v.min(),
                      'adv_pos_frac': jnp.mean(q >= v)}

    def critic_loss(self, batch, grad_params):
        """Q_h(s, a, g) regressed to r + discount * mask * V(s', g), V without gradient."""
        next_v = self._frozen(self.nets.value)(self.params['value'], batch['next_observations'],
                                               batch['value_goals'])[0]
        target = batch['rewards'] + self.config.discount * batch['masks'] * next_v
        q = self._critic(grad_params['critic'], batch['observations'], batch['value_goals'], batch['actions'])
        loss = critic_loss(q, target)
        return loss, {'loss': loss, 'q_mean': target.mean(), 'q_max': target.max(), 'q_min': target.min()}

    def actor_loss(self, batch, grad_params):
        critic = self.params['critic']  # held fixed: the actor's loss trains the actor only

        def q_fn(actions):
            return jnp.min(self._critic(critic, batch['observations'], batch['actor_goals'], actions), axis=0)
        return ddpgbc_actor_loss(self.nets.actor, grad_params['actor'], q_fn, batch, self.config.alpha)

    def total_loss(self, batch, grad_params, key):
        v, eik_loss, eik_info = online_value_and_eikonal(self.config.eikonal, self.nets.value,
                                                         grad_params['value'], batch, self.geometry, key)
        value_loss, value_info = self.value_loss(batch, grad_params, v=v)
        c_loss, c_info = self.critic_loss(batch, grad_params)
        a_loss, a_info = self.actor_loss(batch, grad_params)
        total = value_loss + c_loss + a_loss + eik_loss
        info = {**prefixed('value', value_info), **prefixed('critic', c_info), **prefixed('actor', a_info),
                **prefixed('eikonal', eik_info), 'total_loss': total}
        return total, info

    def update(self, batch):
        rng, key = jax.random.split(self.rng)
        params, opt_state, info = apply_gradients(self, batch, key)
        # The target moves towards the online critic of before this update (OGBench's order).
        target = polyak(self.params['critic'], self.params['target_critic'], self.config.tau)
        return self.replace(params={**params, 'target_critic': target}, opt_state=opt_state, rng=rng), info

