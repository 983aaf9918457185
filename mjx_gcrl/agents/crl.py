"""CRL (OGBench): contrastive RL with a DDPG+BC actor. Same interface as `HIQLAgent`.

The critic is bilinear, Q_h(s, a, g) = phi_h(s, a) . psi_h(g) / sqrt(latent_dim), an
ensemble of two (phi, psi) pairs, each an MLP to `latent_dim` (512). It is trained by
noise-contrastive estimation over the batch: for the B (state, action) rows and the B
value goals (a future state of the row's own trajectory, at a geometric offset), row i's
goal is the positive of row i and the other B - 1 goals are its negatives. OGBench's loss
is binary: a sigmoid cross-entropy on every one of the B x B logits, label 1 on the
diagonal and 0 elsewhere, averaged over the logits and heads. The logit then estimates
log p(g | s, a) / p(g) (the discounted occupancy of g over its marginal), so it orders
goals like a value, and the actor maximises min_h Q_h at its own action with OGBench's
DDPG+BC loss (`common.ddpgbc_loss`). No rewards, no TD backup, no target net.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple, Sequence, Tuple

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

from mjx_gcrl.agents.common import OneActorAgent, ddpgbc_actor_loss, optimizer, prefixed, trainable
from mjx_gcrl.agents.networks import MLP, Dtype, GCActor, check_fold_norm, ensemblize


@dataclasses.dataclass(frozen=True)
class CRLConfig:
    """CRL hyperparameters (OGBench defaults)."""

    lr: float = 3e-4
    """Adam learning rate."""
    actor_hidden_dims: Tuple[int, ...] = (512, 512, 512)
    """Hidden layers of the actor."""
    value_hidden_dims: Tuple[int, ...] = (512, 512, 512)
    """Hidden layers of phi and psi."""
    latent_dim: int = 512
    """Size of the representations phi(s, a) and psi(g)."""
    layer_norm: bool = True
    """LayerNorm in phi and psi."""
    actor_layer_norm: bool = False
    """LayerNorm in the actor (OGBench's GCActor has none)."""
    alpha: float = 0.1
    """Behaviour-cloning weight of the DDPG+BC actor (the presets set it per body and
    dataset kind: point 0.03, ant 0.1, ant explore 0.003, humanoid 0.1)."""
    dtype: str = 'float32'
    """Compute dtype of the networks (params stay float32), e.g. 'bfloat16'."""
    fold_norm: str = 'weights'
    """How each LayerNorm shares its work with the next Dense (`networks.MLP`): 'weights',
    'output' or 'none'. The same function and parameters."""

    def __post_init__(self):
        check_fold_norm(self.fold_norm)
        if self.latent_dim < 1:
            raise ValueError(f'CRLConfig.latent_dim must be >= 1, got {self.latent_dim}')


class BilinearCritic(nn.Module):
    """An ensemble of `num_heads` pairs phi_h(concat(s, a)), psi_h(g), each an MLP to
    `latent_dim` (OGBench's GCBilinearValue); `__call__` gives phi and psi [H, B, latent_dim]."""

    hidden_dims: Sequence[int]
    latent_dim: int
    num_heads: int = 2
    layer_norm: bool = True
    dtype: Dtype = jnp.float32
    fold_norm: str = 'none'

    def setup(self):
        mlp = ensemblize(MLP, self.num_heads)
        kw = dict(activate_final=False, layer_norm=self.layer_norm, dtype=self.dtype, fold_norm=self.fold_norm)
        self.phi = mlp((*self.hidden_dims, self.latent_dim), **kw)
        self.psi = mlp((*self.hidden_dims, self.latent_dim), **kw)

    def __call__(self, observations, actions, goals):
        return self.phi(jnp.concatenate([observations, actions], -1)), self.psi(goals)


def bilinear(phi, psi):
    """Q_h(s_b, a_b, g_b) = phi_h,b . psi_h,b / sqrt(latent_dim): [H, B]."""
    return jnp.sum(phi * psi, axis=-1) / math.sqrt(phi.shape[-1])


def contrastive_loss(phi, psi):
    """OGBench's binary NCE over the batch; phi, psi [H, B, D].

    logits[i, j, h] = phi_h,i . psi_h,j / sqrt(D): row i's goal (j = i) is its positive, the
    other rows' goals its negatives; loss = mean over i, j, h of the sigmoid cross-entropy
    with label 1(i = j).
    """
    b = phi.shape[1]
    logits = jnp.einsum('eik,ejk->ije', phi, psi) / math.sqrt(phi.shape[-1])
    labels = jnp.eye(b)[:, :, None]
    loss = jnp.mean(optax.sigmoid_binary_cross_entropy(logits, jnp.broadcast_to(labels, logits.shape)))
    mean = jnp.mean(logits, axis=-1)
    eye = jnp.eye(b)
    return loss, {'loss': loss, 'binary_accuracy': jnp.mean((mean > 0) == eye),
                  'categorical_accuracy': jnp.mean(jnp.argmax(mean, axis=1) == jnp.arange(b)),
                  'logits_pos': jnp.sum(mean * eye) / b, 'logits_neg': jnp.sum(mean * (1 - eye)) / (b * (b - 1)),
                  'logits': mean.mean()}


class CRLNetworks(NamedTuple):
    critic: BilinearCritic
    actor: GCActor


class CRLAgent(OneActorAgent):
    """params: {'critic', 'actor'}."""

    params: dict
    opt_state: Any
    rng: jnp.ndarray
    config: CRLConfig = flax.struct.field(pytree_node=False)
    nets: CRLNetworks = flax.struct.field(pytree_node=False)

    @classmethod
    def create(cls, key, obs_dim: int, act_dim: int, cfg: CRLConfig = CRLConfig(), geometry=None) -> 'CRLAgent':
        if geometry is not None:
            raise ValueError('CRL has no TD value function, so no Eikonal term to give a SpeedGeometry to')
        dt = jnp.dtype(cfg.dtype)
        nets = CRLNetworks(
            critic=BilinearCritic(tuple(cfg.value_hidden_dims), cfg.latent_dim, layer_norm=cfg.layer_norm, dtype=dt,
                                  fold_norm=cfg.fold_norm),
            actor=GCActor(tuple(cfg.actor_hidden_dims), act_dim, layer_norm=cfg.actor_layer_norm, dtype=dt,
                          fold_norm=cfg.fold_norm))
        k_critic, k_actor, k_rng = jax.random.split(key, 3)
        s = jnp.zeros((1, obs_dim), jnp.float32)
        critic = jax.jit(nets.critic.init)(k_critic, s, jnp.zeros((1, act_dim)), s)['params']
        actor = jax.jit(nets.actor.init)(k_actor, jnp.zeros((1, 2 * obs_dim)))['params']
        params = {'critic': critic, 'actor': actor}
        return cls(params=params, opt_state=optimizer(cfg).init(trainable(params)), rng=k_rng, config=cfg, nets=nets)

    def _embed(self, params, s, a, g):
        return self.nets.critic.apply({'params': params}, s, a, g)

    def critic_loss(self, batch, grad_params):
        phi, psi = self._embed(grad_params['critic'], batch['observations'], batch['actions'], batch['value_goals'])
        loss, info = contrastive_loss(phi, psi)
        q = bilinear(phi, psi)
        info.update(q_mean=q.mean(), q_max=q.max(), q_min=q.min())
        return loss, info

    def actor_loss(self, batch, grad_params):
        critic = self.params['critic']  # held fixed: the actor's loss trains the actor only

        def q_fn(actions):
            return jnp.min(bilinear(*self._embed(critic, batch['observations'], actions, batch['actor_goals'])), axis=0)
        return ddpgbc_actor_loss(self.nets.actor, grad_params['actor'], q_fn, batch, self.config.alpha)

    def total_loss(self, batch, grad_params, key):
        del key  # nothing random in the losses
        c_loss, c_info = self.critic_loss(batch, grad_params)
        a_loss, a_info = self.actor_loss(batch, grad_params)
        total = c_loss + a_loss
        return total, {**prefixed('critic', c_info), **prefixed('actor', a_info), 'total_loss': total}

