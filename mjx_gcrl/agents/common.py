"""What the agents share: the IVL value loss, the expectile, AWR and DDPG+BC losses, the
target net's Polyak step, the optimiser, and the online value pass with the Eikonal term.

Each is a pure function of network outputs or parameters (tested against hand-computed
values in tests/test_agents.py); an algorithm file composes them.
"""

from __future__ import annotations

import flax
import jax
import jax.numpy as jnp
import optax

from mjx_gcrl.agents import eikonal
from mjx_gcrl.agents.eikonal import EikonalConfig
from mjx_gcrl.agents.networks import value_and_state_gradients

ADV_WEIGHT_CLIP = 100.0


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


def ddpgbc_loss(q, log_prob, alpha):
    """OGBench's DDPG+BC actor loss: -mean(Q) / mean|Q| - alpha * mean(log pi(a_data | s, g)).

    q [B] is the critic at the actor's own actions; the normaliser mean|Q| + 1e-6 carries no
    gradient, so the Q term's gradient has the same scale whatever the scale of the values
    (which grows with the horizon), and one alpha weighs behaviour cloning alike on every
    dataset of a body.
    """
    q_loss = -jnp.mean(q) / jax.lax.stop_gradient(jnp.mean(jnp.abs(q)) + 1e-6)
    bc_loss = -alpha * jnp.mean(log_prob)
    loss = q_loss + bc_loss
    return loss, {'loss': loss, 'q_loss': q_loss, 'bc_loss': bc_loss, 'q_mean': jnp.mean(q),
                  'q_abs_mean': jnp.mean(jnp.abs(q))}


def ddpgbc_actor_loss(actor_net, actor_params, q_fn, batch, alpha):
    """The DDPG+BC actor of GCIQL and CRL: pi(. | s, g) on (observations, actor_goals); the
    critic `q_fn(actions) -> [B]` (min over its heads, its parameters held fixed) reads the
    actor's mode clipped to [-1, 1], so the Q term's gradient reaches the actor through its
    actions only; behaviour cloning on the dataset's actions."""
    dist = actor_net.apply({'params': actor_params}, jnp.concatenate([batch['observations'], batch['actor_goals']], -1))
    q = q_fn(jnp.clip(dist.mode(), -1.0, 1.0))
    log_prob = dist.log_prob(batch['actions'])
    loss, info = ddpgbc_loss(q, log_prob, alpha)
    info.update(bc_log_prob=jnp.mean(log_prob), mse=jnp.mean((dist.mode() - batch['actions']) ** 2))
    return loss, info


def polyak(online, target, tau):
    """The target's step towards the online parameters (OGBench passes the pre-update ones)."""
    return jax.tree_util.tree_map(lambda o, t: tau * o + (1 - tau) * t, online, target)


def prefixed(prefix, info):
    return {f'{prefix}/{k}': v for k, v in info.items()}


def trainable(params):
    """The parameters the optimiser trains: all but the target nets' ('target_*')."""
    return {k: v for k, v in params.items() if not k.startswith('target_')}


def optimizer(cfg) -> optax.GradientTransformation:
    """Adam at `cfg.lr` (OGBench's)."""
    return optax.adam(cfg.lr)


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


def apply_gradients(agent, batch, key):
    """One optimiser step on `agent.total_loss(batch, params, key)` over the trainable
    parameters: (new trainable parameters, new optimiser state, info with the gradient norm)."""
    params = trainable(agent.params)
    grads, info = jax.grad(lambda p: agent.total_loss(batch, p, key), has_aux=True)(params)
    updates, opt_state = optimizer(agent.config).update(grads, agent.opt_state, params)
    info['grad_norm'] = optax.tree.norm(grads)
    return optax.apply_updates(params, updates), opt_state, info


class OneActorAgent(flax.struct.PyTreeNode):
    """The policy of the agents with one goal-conditioned actor on concat(s, g) (GCBC, GCIVL,
    GCIQL, CRL, QRL), and the update of those without a target net. Subclasses hold `nets`
    (with `actor`), `params`, `opt_state`, `rng` and define `total_loss`."""

    def update(self, batch):
        rng, key = jax.random.split(self.rng)
        params, opt_state, info = apply_gradients(self, batch, key)
        return self.replace(params=params, opt_state=opt_state, rng=rng), info

    def sample_actions(self, observations, goals, key=None, temperature=0.0):
        """Actions in [-1, 1] for one state [d] or a batch [B, d]; temperature 0 (or key None) = mode."""
        dist = self.nets.actor.apply({'params': self.params['actor']}, jnp.concatenate([observations, goals], -1))
        return jnp.clip(dist.sample(key, temperature), -1.0, 1.0)
