"""GCBC (OGBench): goal-conditioned behaviour cloning. Same interface as `HIQLAgent`.

One Gaussian actor pi(a | s, g) with constant std 1 on concat(s, g), trained to maximise
the log-likelihood of the dataset's action for a goal relabelled from the same trajectory
(`actor_goals`); no value function.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple, Tuple

import flax
import jax
import jax.numpy as jnp

from mjx_gcrl.agents.common import OneActorAgent, optimizer, prefixed, trainable
from mjx_gcrl.agents.networks import GCActor, check_fold_norm


@dataclasses.dataclass(frozen=True)
class GCBCConfig:
    """GCBC hyperparameters (OGBench defaults)."""

    lr: float = 3e-4
    """Adam learning rate."""
    actor_hidden_dims: Tuple[int, ...] = (512, 512, 512)
    """Hidden layers of the actor."""
    actor_layer_norm: bool = False
    """LayerNorm in the actor (OGBench's GCActor has none)."""
    dtype: str = 'float32'
    """Compute dtype of the network (params stay float32), e.g. 'bfloat16'."""
    fold_norm: str = 'weights'
    """How a LayerNorm shares its work with the next Dense (`networks.MLP`); the actor has
    LayerNorms only with actor_layer_norm."""

    def __post_init__(self):
        check_fold_norm(self.fold_norm)


class GCBCNetworks(NamedTuple):
    actor: GCActor


def bc_loss(log_prob):
    """-mean log pi(a_data | s, g): the negative log-likelihood of the dataset's actions."""
    return -jnp.mean(log_prob)


class GCBCAgent(OneActorAgent):
    """params: {'actor'}."""

    params: dict
    opt_state: Any
    rng: jnp.ndarray
    config: GCBCConfig = flax.struct.field(pytree_node=False)
    nets: GCBCNetworks = flax.struct.field(pytree_node=False)

    @classmethod
    def create(cls, key, obs_dim: int, act_dim: int, cfg: GCBCConfig = GCBCConfig(), geometry=None) -> 'GCBCAgent':
        if geometry is not None:
            raise ValueError('GCBC has no value function, so no Eikonal term to give a SpeedGeometry to')
        nets = GCBCNetworks(actor=GCActor(tuple(cfg.actor_hidden_dims), act_dim, layer_norm=cfg.actor_layer_norm,
                                          dtype=jnp.dtype(cfg.dtype), fold_norm=cfg.fold_norm))
        k_actor, k_rng = jax.random.split(key)
        params = {'actor': jax.jit(nets.actor.init)(k_actor, jnp.zeros((1, 2 * obs_dim)))['params']}
        return cls(params=params, opt_state=optimizer(cfg).init(trainable(params)), rng=k_rng, config=cfg, nets=nets)

    def actor_loss(self, batch, grad_params):
        dist = self.nets.actor.apply({'params': grad_params['actor']},
                                     jnp.concatenate([batch['observations'], batch['actor_goals']], -1))
        log_prob = dist.log_prob(batch['actions'])
        loss = bc_loss(log_prob)
        return loss, {'loss': loss, 'bc_log_prob': log_prob.mean(),
                      'mse': jnp.mean((dist.mode() - batch['actions']) ** 2)}

    def total_loss(self, batch, grad_params, key):
        del key  # nothing random in the loss
        loss, info = self.actor_loss(batch, grad_params)
        return loss, {**prefixed('actor', info), 'total_loss': loss}

