"""HIQL (Park et al. 2023) with OGBench's defaults, plus the optional Eikonal term (Pi-HIQL).

Networks: the value net is phi (goal representation of concat(s, g), length-normalised to
norm sqrt(rep_dim)) plus two value heads on concat(s, phi([s; g])); a target copy of it;
a low actor pi(a | s, phi([s; w])) that never trains phi; a high actor that predicts
phi([s; s_{t+k}]) from concat(s, g).

The array-level losses (`expectile_loss`, `ivl_value_loss`, `awr_weights`, `awr_loss`)
and `polyak` are shared with GCIVL.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple, Optional, Tuple

import flax
import jax
import jax.numpy as jnp
import optax

from mjx_gcrl import eikonal, fused
from mjx_gcrl.eikonal import EikonalConfig, SpeedGeometry
from mjx_gcrl.networks import GCActor, GCValue, value_and_state_gradients

ADV_WEIGHT_CLIP = 100.0


# ----------------------------------------------------------------------------------------
# Array-level losses (pure functions of network outputs; tested against numpy).


def expectile_loss(adv, diff, expectile):
    """|tau - 1(adv < 0)| * diff^2: the asymmetric weight is chosen by the advantage."""
    weight = jnp.where(adv >= 0, expectile, 1 - expectile)
    return weight * diff ** 2


def ivl_value_loss(v, next_v_target, v_target, rewards, masks, discount, expectile):
    """OGBench's implicit V-learning loss over an ensemble; values are [H, B].

    The advantage uses the target net (min over heads for the next value, mean over heads
    for the current one); each head regresses to its own target-head backup.
    """
    q = rewards + discount * masks * jnp.min(next_v_target, axis=0)
    adv = q - jnp.mean(v_target, axis=0)
    q_heads = rewards + discount * masks * next_v_target
    loss = jnp.sum(jnp.mean(expectile_loss(adv, q_heads - v, expectile), axis=-1))
    info = {'loss': loss, 'v_mean': v.mean(), 'v_max': v.max(), 'v_min': v.min(), 'adv_mean': adv.mean(),
            'adv_pos_frac': jnp.mean(adv >= 0)}
    return loss, info


def awr_weights(v, next_v, alpha):
    """exp(alpha * (mean_h V(s', g) - mean_h V(s, g))), clipped at 100, no gradient. Values [H, B]."""
    adv = jnp.mean(next_v, axis=0) - jnp.mean(v, axis=0)
    w = jnp.minimum(jnp.exp(alpha * adv), ADV_WEIGHT_CLIP)
    return jax.lax.stop_gradient(w), jax.lax.stop_gradient(adv)


def awr_loss(weights, log_prob):
    return -jnp.mean(weights * log_prob)


def actor_info(loss, weights, adv, dist, target):
    return {'loss': loss, 'adv_mean': adv.mean(), 'weight_mean': weights.mean(),
            'weight_clip_frac': jnp.mean(weights >= ADV_WEIGHT_CLIP),
            'bc_log_prob': dist.log_prob(target).mean(), 'mse': jnp.mean((dist.mode() - target) ** 2)}


def polyak(online, target, tau):
    return jax.tree_util.tree_map(lambda o, t: tau * o + (1 - tau) * t, online, target)


def prefixed(prefix, info):
    return {f'{prefix}/{k}': v for k, v in info.items()}


def trainable(params):
    return {k: v for k, v in params.items() if k != 'target_value'}


REMAT_POLICIES = {'none': None, 'dots': jax.checkpoint_policies.dots_saveable}


FOLD_NORMS = ('none', 'weights', 'output')


def check_remat(remat: str, fold_norm: str = 'none'):
    """Agent configs call this on construction: an unknown remat policy or LayerNorm fold is
    refused before anything compiles."""
    if remat not in REMAT_POLICIES:
        raise ValueError(f'unknown remat {remat!r}; available: {", ".join(map(repr, REMAT_POLICIES))}')
    if fold_norm not in FOLD_NORMS:
        raise ValueError(f'unknown fold_norm {fold_norm!r}; available: {", ".join(map(repr, FOLD_NORMS))}')


def loss_grad(cfg, loss_fn, params):
    """grad of `loss_fn(params) -> (loss, info)` with `cfg.remat`'s rematerialisation:
    'none' keeps every residual the forward pass makes for the backward one; 'dots' keeps only
    matmul outputs and recomputes the elementwise work (GELU, LayerNorm) inside the backward
    pass. The same values; fewer stored activations for more arithmetic."""
    policy = REMAT_POLICIES[cfg.remat]
    if policy is not None:
        loss_fn = jax.checkpoint(loss_fn, policy=policy)
    return jax.grad(loss_fn, has_aux=True)(params)


def optimizer(cfg) -> optax.GradientTransformation:
    """Adam at `cfg.lr`; with `cfg.flat_optimizer`, over the parameters raveled into one
    vector (`optax.flatten`): the same arithmetic, as one elementwise pass instead of one
    per parameter leaf. The optimiser state's layout differs, so checkpoints of one do not
    restore into the other."""
    tx = optax.adam(cfg.lr)
    return optax.flatten(tx) if cfg.flat_optimizer else tx


def online_value_and_eikonal(cfg: EikonalConfig, value_net, value_params, batch, geometry, key):
    """V(s, g) of the online value net on (observations, value_goals), and the Eikonal term.

    With the regulariser on, V and its input derivative come from one forward pass of the
    value net, shared by the value loss and the residual; input gradients (here and at the
    obstacle term's wall points) come from `value_and_state_gradients`. Returns
    (V [H, B], loss, info); loss 0 and info {} when the regulariser is off.
    """
    def value_fn(p, s, g):
        return value_net.apply({'params': p}, s, g)

    def gradients_fn(fn, p, s, g):
        del fn  # value_fn is value_net's apply: take the cheaper per-head reverse pass
        return value_and_state_gradients(value_net, p, s, g)[1]

    obs, goals = batch['observations'], batch['value_goals']
    if not cfg.enabled:
        return value_fn(value_params, obs, goals), 0.0, {}
    if cfg.variant == 'eikonal':
        v, derivative = value_and_state_gradients(value_net, value_params, obs, goals)
    else:
        v, derivative = eikonal.value_and_directional_derivatives(value_fn, value_params, obs, goals,
                                                                  batch['next_observations'] - obs)
    loss, info = eikonal.eikonal_loss(value_fn, value_params, batch, cfg, geometry, key, derivative=derivative,
                                      gradients_fn=gradients_fn)
    return v, loss, info


# ----------------------------------------------------------------------------------------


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
    norm_in_dtype: bool = False
    """Run the LayerNorms' elementwise arithmetic in `dtype` (statistics still accumulated in
    float32); off: float32, as flax's LayerNorm. Same parameters either way."""
    fold_norm: str = 'weights'
    """Leave part of each LayerNorm's work to the Dense after it (`networks.MLP`): 'weights',
    its scale and shift, applied to the weights; 'output', its normalisation as well, applied
    to the matmul's output; 'none': flax's order. The same function and parameters, fewer
    full-size passes (8 bf16 Pi-HIQL seeds on an H100: +16% for 'weights', +18% for 'output')."""
    frozen_kernel: str = 'xla'
    """How the value net's passes without gradient run (the target net's, `actor_value_pass`):
    'xla', 'pallas' or 'interpret' (`fused.FrozenValue`)."""
    flat_optimizer: bool = False
    """Run Adam over all parameters raveled into one vector (`optimizer`); same updates."""
    remat: str = 'none'
    """Rematerialisation of the loss's backward pass: 'none' or 'dots' (`loss_grad`)."""

    def __post_init__(self):
        check_remat(self.remat, self.fold_norm)
        fused.check_frozen_kernel(self.frozen_kernel, self.layer_norm, self.value_hidden_dims)


class HIQLNetworks(NamedTuple):
    value: GCValue
    low_actor: GCActor
    high_actor: GCActor


def build_networks(cfg: HIQLConfig, act_dim: int) -> HIQLNetworks:
    kw = dict(dtype=jnp.dtype(cfg.dtype), norm_in_dtype=cfg.norm_in_dtype, fold_norm=cfg.fold_norm)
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

    def low_actor_loss(self, batch, grad_params, pre=None):
        pre = pre if pre is not None else self.actor_value_pass(batch)
        weights, adv = awr_weights(pre['low_v'], pre['low_next_v'], self.config.low_alpha)
        dist = self.nets.low_actor.apply({'params': grad_params['low_actor']},
                                         jnp.concatenate([batch['observations'], pre['low_rep']], -1))
        loss = awr_loss(weights, dist.log_prob(batch['actions']))
        return loss, actor_info(loss, weights, adv, dist, batch['actions'])

    def high_actor_loss(self, batch, grad_params, pre=None):
        pre = pre if pre is not None else self.actor_value_pass(batch)
        weights, adv = awr_weights(pre['high_v'], pre['high_target_v'], self.config.high_alpha)
        target_rep = pre['high_target_rep']
        dist = self.nets.high_actor.apply({'params': grad_params['high_actor']},
                                          jnp.concatenate([batch['observations'], batch['high_actor_goals']], -1))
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
        params = trainable(self.params)
        grads, info = loss_grad(self.config, lambda p: self.total_loss(batch, p, key), params)
        updates, opt_state = optimizer(self.config).update(grads, self.opt_state, params)
        params = optax.apply_updates(params, updates)
        # The target heads move towards the online heads of before this update (OGBench's order).
        target = {'heads': polyak(self.params['value']['heads'], self.params['target_value']['heads'],
                                  self.config.tau)}
        info['grad_norm'] = optax.tree.norm(grads)
        return self.replace(params={**params, 'target_value': target}, opt_state=opt_state, rng=rng), info

    def sample_actions(self, observations, goals, key=None, temperature=0.0):
        """Actions in [-1, 1] for one state [d] or a batch [B, d]; temperature 0 (or key None) = mode."""
        k_high, k_low = jax.random.split(key) if key is not None else (None, None)
        high = self.nets.high_actor.apply({'params': self.params['high_actor']},
                                          jnp.concatenate([observations, goals], -1))
        rep = high.sample(k_high, temperature)
        rep = rep / jnp.linalg.norm(rep, axis=-1, keepdims=True) * math.sqrt(self.config.rep_dim)
        low = self.nets.low_actor.apply({'params': self.params['low_actor']},
                                        jnp.concatenate([observations, rep], -1))
        return jnp.clip(low.sample(k_low, temperature), -1.0, 1.0)
