"""A compact PPO for MJX envs: rollout, GAE, clipped objective and minibatch epochs in one
compiled `lax.scan` over iterations; the host loop only runs between chunks of iterations.

Why our own and not Brax's `ppo.train`: brax 0.14.2 (the latest) installs next to our pins
without changing them, but its PPO stops at start-up on jax 0.10
(`jax.device_put_replicated`, which it calls to replicate the train state, was removed from
jax), and it would pull in eleven packages the project does not otherwise need (Flask,
Werkzeug, Jinja2, jaxopt, ml_collections, ...) as pre-built wheels for the offline GPU
machine. Its parameters also live in Brax's own network layout, so loading the shipped
expert would need Brax in the data collector too. This file is the same algorithm as
Brax's PPO (GAE, clipped ratio, value loss, entropy bonus, observation normalisation,
minibatch epochs, tanh-Gaussian policy) in one 300-line file, with the policy a plain
`networks.MLP`, the env state carried as a named pytree, and each piece of the loss a pure
function tested against hand-computed numbers.

Conventions:
- The env is vmapped by this module: `env.reset(key) -> S` and `env.step(S, action) -> S`
  act on one env, and `S` has `obs`, `reward`, `terminated`, `truncated`, `final_obs` (the
  observation the step reached, before an automatic reset) and `metrics` (a dict of
  per-step scalars averaged into the logs). The env resets itself when an episode ends.
  An env with `first_reset(key) -> S` starts the run's envs with it instead of `reset`
  (e.g. episodes of spread lengths, so the envs do not all restart in one step).
- Policy: tanh-Gaussian. The network gives the mean and softplus(.) + min_std of a Gaussian
  over pre-tanh actions u; the env receives tanh(u). PPO's ratio only needs log-probs of the
  stored u, where the tanh Jacobian cancels, so the ratio is that of the Gaussian over u;
  the entropy bonus is Brax's one-sample estimate for tanh(u), Jacobian included (with the
  Gaussian's alone the std grows without bound where tanh saturates, as a CPU run showed).
  The deterministic action is tanh(mean).
- Truncated episodes bootstrap with V(final_obs); terminated ones do not.
- Observations are normalised by running statistics, started from the first reset's
  observations and updated after each iteration's update (the rollout and its update see
  the same statistics, so the ratio starts at 1).
- Policy and value have separate Adam states and gradient clips: early value gradients
  are ~10x the policy's, and a shared global-norm clip would shrink the policy's steps.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from mjx_gcrl.agents.networks import MLP, default_init


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO hyperparameters. Defaults are sized for one GPU, with Brax's MJX-ant settings where
    they carry over (lr, discount, lambda, clip, entropy, 4 epochs, minibatches of 10,240:
    32 gradient steps per 81,920 env steps, Brax's 128 per 327,680)."""

    num_envs: int = 8192
    """Parallel environments."""
    unroll_length: int = 10
    """Env steps per environment per iteration (a batch is num_envs * unroll_length transitions)."""
    num_minibatches: int = 8
    """Minibatches per epoch over the iteration's batch."""
    update_epochs: int = 4
    """Passes over the batch per iteration."""
    learning_rate: float = 3e-4
    """Adam learning rate (constant)."""
    max_grad_norm: float = 1.0
    """Gradient-norm clip, applied to the policy's and the value's gradients separately."""
    discount: float = 0.97
    """Discount per env step."""
    gae_lambda: float = 0.95
    """GAE lambda."""
    clip_eps: float = 0.3
    """PPO ratio clip."""
    value_coef: float = 0.5
    """Weight of the value loss 0.5 * mean((V - return)^2)."""
    entropy_coef: float = 1e-2
    """Weight of the entropy bonus (entropy of the tanh-Gaussian action, one-sample estimate)."""
    reward_scale: float = 1.0
    """Rewards are multiplied by this before GAE."""
    policy_hidden: tuple[int, ...] = (256, 256)
    """Policy MLP hidden sizes (this is the network that is shipped)."""
    value_hidden: tuple[int, ...] = (256, 256, 256)
    """Value MLP hidden sizes."""
    min_std: float = 1e-3
    """Floor of the policy std (std = softplus(raw) + min_std)."""
    normalize_obs: bool = True
    """Normalise observations with running mean/std (kept with the policy weights)."""

    def check(self):
        batch = self.num_envs * self.unroll_length
        if batch % self.num_minibatches:
            raise ValueError(f'num_envs * unroll_length = {batch} is not divisible by '
                             f'num_minibatches = {self.num_minibatches}')
        return self


# --- networks -------------------------------------------------------------------------


class TanhGaussianPolicy(nn.Module):
    """x -> (mean, std) of a Gaussian over pre-tanh actions."""

    hidden_dims: Sequence[int]
    act_dim: int
    min_std: float = 1e-3

    @nn.compact
    def __call__(self, x):
        h = MLP(tuple(self.hidden_dims), activate_final=True)(x)
        out = nn.Dense(2 * self.act_dim, kernel_init=default_init(1e-2))(h)
        mean, raw = jnp.split(out, 2, axis=-1)
        return mean, jax.nn.softplus(raw) + self.min_std


class ValueNet(nn.Module):
    hidden_dims: Sequence[int]

    @nn.compact
    def __call__(self, x):
        return MLP((*self.hidden_dims, 1))(x)[..., 0]


@struct.dataclass
class Normalizer:
    """Running mean and variance (parallel Welford); `apply` clips to +-10 std."""

    count: jax.Array
    mean: jax.Array
    m2: jax.Array

    @classmethod
    def create(cls, dim):
        return cls(count=jnp.zeros(()), mean=jnp.zeros(dim), m2=jnp.zeros(dim))

    def update(self, x):
        x = x.reshape(-1, x.shape[-1])
        n, mean = x.shape[0], x.mean(0)
        m2 = ((x - mean) ** 2).sum(0)
        total = self.count + n
        delta = mean - self.mean
        return Normalizer(count=total, mean=self.mean + delta * n / total,
                          m2=self.m2 + m2 + delta ** 2 * self.count * n / total)

    @property
    def std(self):
        return jnp.sqrt(jnp.maximum(self.m2 / jnp.maximum(self.count, 1.0), 1e-6))

    def apply(self, x):
        return jnp.clip((x - self.mean) / self.std, -10.0, 10.0)


# --- pure pieces of the loss (tested against hand-computed values) -----------------------


def gaussian_log_prob(u, mean, std):
    z = (u - mean) / std
    return jnp.sum(-0.5 * z * z - jnp.log(std) - 0.5 * math.log(2 * math.pi), axis=-1)


def gaussian_entropy(std):
    return jnp.sum(jnp.log(std) + 0.5 * (1.0 + math.log(2 * math.pi)), axis=-1)


def tanh_log_det(u):
    """sum log(1 - tanh(u)^2), the log-Jacobian of a = tanh(u), computed stably."""
    return jnp.sum(2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)


def tanh_gaussian_entropy(mean, std, eps):
    """One-sample estimate of the entropy of a = tanh(u), u ~ N(mean, std): H(u) + E log|da/du|,
    at u = mean + std * eps (reparametrised). Unlike H(u) alone it cannot be raised for free
    by widening u where tanh saturates."""
    return gaussian_entropy(std) + tanh_log_det(mean + std * eps)


def gae(rewards, values, next_values, terminated, done, discount, lam):
    """Advantages and returns over time-major [T, ...] arrays.

    delta_t = r_t + discount * (1 - terminated_t) * V(next_obs_t) - V(obs_t);
    A_t = delta_t + discount * lam * (1 - done_t) * A_{t+1}, A_T = 0; returns = A + V."""
    deltas = rewards + discount * (1.0 - terminated) * next_values - values

    def back(acc, x):
        delta, d = x
        acc = delta + discount * lam * (1.0 - d) * acc
        return acc, acc

    _, adv = jax.lax.scan(back, jnp.zeros_like(values[0]), (deltas, done), reverse=True)
    return adv, adv + values


def ppo_terms(new_logp, old_logp, adv, values, returns, entropy, cfg: PPOConfig):
    """(total loss, info) from per-sample arrays; advantages are normalised over the minibatch."""
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    log_ratio = new_logp - old_logp
    ratio = jnp.exp(log_ratio)
    surrogate = jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - cfg.clip_eps, 1 + cfg.clip_eps) * adv)
    policy_loss = -surrogate.mean()
    value_loss = 0.5 * jnp.mean((values - returns) ** 2)
    ent = entropy.mean()
    total = policy_loss + cfg.value_coef * value_loss - cfg.entropy_coef * ent
    info = dict(policy_loss=policy_loss, value_loss=value_loss, entropy=ent,
                approx_kl=jnp.mean((ratio - 1) - log_ratio),
                clip_frac=jnp.mean(jnp.abs(ratio - 1) > cfg.clip_eps))
    return total, info


# --- training ---------------------------------------------------------------------------


@struct.dataclass
class Transition:
    obs: jax.Array
    next_obs: jax.Array   # the observation the step reached (before any reset)
    u: jax.Array          # pre-tanh action
    log_prob: jax.Array
    reward: jax.Array
    terminated: jax.Array
    done: jax.Array
    metrics: dict


@struct.dataclass
class TrainState:
    params: dict          # {'policy': ..., 'value': ...}
    opt_state: Any
    norm: Normalizer
    env_state: Any        # batched env state [num_envs, ...]
    key: jax.Array
    iteration: jax.Array


class PPO:
    """`init(key) -> TrainState`; `train_chunk(state, n) -> (state, metrics averaged over n
    iterations)`, compiled once per `n`. `policy_apply`/`normalize` serve inference."""

    def __init__(self, env, cfg: PPOConfig):
        self.env, self.cfg = env, cfg.check()
        self.policy = TanhGaussianPolicy(cfg.policy_hidden, env.act_dim, cfg.min_std)
        self.value = ValueNet(cfg.value_hidden)
        self.tx = optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.learning_rate))
        self.train_chunk = jax.jit(self._train_chunk, static_argnums=1, donate_argnums=0)
        # Jitted so that no two leaves share a buffer (train_chunk donates them all).
        self.init = jax.jit(self._init)

    def _init(self, key) -> TrainState:
        k_pi, k_v, k_env, key = jax.random.split(key, 4)
        x = jnp.zeros((1, self.env.obs_dim))
        params = dict(policy=self.policy.init(k_pi, x)['params'], value=self.value.init(k_v, x)['params'])
        first = getattr(self.env, 'first_reset', self.env.reset)
        env_state = jax.vmap(first)(jax.random.split(k_env, self.cfg.num_envs))
        # Statistics of the first observations, so that the first rollout does not see every
        # feature divided by the empty statistics' 1e-3 (and clipped to +-10).
        norm = Normalizer.create(self.env.obs_dim)
        norm = norm.update(env_state.obs) if self.cfg.normalize_obs else norm
        return TrainState(params=params, opt_state={k: self.tx.init(v) for k, v in params.items()}, norm=norm,
                          env_state=env_state, key=key, iteration=jnp.zeros((), jnp.int32))

    def _norm(self, norm, obs):
        return norm.apply(obs) if self.cfg.normalize_obs else obs

    def _dist(self, params, norm, obs):
        return self.policy.apply({'params': params['policy']}, self._norm(norm, obs))

    def _v(self, params, norm, obs):
        return self.value.apply({'params': params['value']}, self._norm(norm, obs))

    def rollout(self, params, norm, env_state, key):
        def step(s, k):
            mean, std = self._dist(params, norm, s.obs)
            u = mean + std * jax.random.normal(k, mean.shape)
            nxt = jax.vmap(self.env.step)(s, jnp.tanh(u))
            tr = Transition(obs=s.obs, next_obs=nxt.final_obs, u=u, log_prob=gaussian_log_prob(u, mean, std),
                            reward=nxt.reward * self.cfg.reward_scale, terminated=nxt.terminated.astype(jnp.float32),
                            done=(nxt.terminated | nxt.truncated).astype(jnp.float32), metrics=nxt.metrics)
            return nxt, tr

        return jax.lax.scan(step, env_state, jax.random.split(key, self.cfg.unroll_length))

    def loss(self, params, norm, batch, key):
        mean, std = self._dist(params, norm, batch['obs'])
        entropy = tanh_gaussian_entropy(mean, std, jax.random.normal(key, mean.shape))
        return ppo_terms(gaussian_log_prob(batch['u'], mean, std), batch['log_prob'], batch['adv'],
                         self._v(params, norm, batch['obs']), batch['ret'], entropy, self.cfg)

    def learn(self, params, opt_state, norm: Normalizer, traj: Transition, key):
        """GAE and the minibatch epochs on one rollout `traj` ([T, N, ...] leaves) ->
        (params, opt_state, norm, metrics). The rollout may come from any env, in JAX or not."""
        cfg = self.cfg
        k_perm, k_ent = jax.random.split(key)
        values = self._v(params, norm, traj.obs)
        next_values = self._v(params, norm, traj.next_obs)
        adv, ret = gae(traj.reward, values, next_values, traj.terminated, traj.done, cfg.discount, cfg.gae_lambda)
        flat = jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]),
                            dict(obs=traj.obs, u=traj.u, log_prob=traj.log_prob, adv=adv, ret=ret))
        n = flat['adv'].shape[0]

        def sgd(carry, xs):
            params, opt_state = carry
            idx, k = xs
            mb = jax.tree.map(lambda x: x[idx], flat)
            (_, info), grads = jax.value_and_grad(self.loss, has_aux=True)(params, norm, mb, k)
            # One optimiser (and gradient clip) per network: a large value gradient early on
            # must not scale the policy's step down through a shared global-norm clip.
            new_params, new_opt = {}, {}
            for k in params:
                updates, new_opt[k] = self.tx.update(grads[k], opt_state[k], params[k])
                new_params[k] = optax.apply_updates(params[k], updates)
                info[f'{k}_grad_norm'] = jnp.sqrt(sum(jnp.sum(g * g) for g in jax.tree.leaves(grads[k])))
            return (new_params, new_opt), info

        perms = jax.vmap(lambda k: jax.random.permutation(k, n))(jax.random.split(k_perm, cfg.update_epochs))
        idx = perms.reshape(cfg.update_epochs * cfg.num_minibatches, n // cfg.num_minibatches)
        ent_keys = jax.random.split(k_ent, idx.shape[0])
        (params, opt_state), info = jax.lax.scan(sgd, (params, opt_state), (idx, ent_keys))
        norm = norm.update(traj.obs) if cfg.normalize_obs else norm
        metrics = {k: v.mean() for k, v in info.items()}
        metrics.update({f'env/{k}': v.mean() for k, v in traj.metrics.items()})
        metrics['reward'] = traj.reward.mean() / cfg.reward_scale
        metrics['done_frac'] = traj.done.mean()
        metrics['terminated_frac'] = traj.terminated.mean()
        metrics['std'] = self._dist(params, norm, traj.obs[0])[1].mean()
        return params, opt_state, norm, metrics

    def iteration(self, ts: TrainState):
        key, k_roll, k_learn = jax.random.split(ts.key, 3)
        env_state, traj = self.rollout(ts.params, ts.norm, ts.env_state, k_roll)
        params, opt_state, norm, metrics = self.learn(ts.params, ts.opt_state, ts.norm, traj, k_learn)
        ts = ts.replace(params=params, opt_state=opt_state, norm=norm, env_state=env_state, key=key,
                        iteration=ts.iteration + 1)
        return ts, metrics

    def _train_chunk(self, ts: TrainState, n: int):
        ts, metrics = jax.lax.scan(lambda s, _: self.iteration(s), ts, None, length=n)
        return ts, jax.tree.map(jnp.mean, metrics)

    def deterministic_action(self, params, norm, obs):
        return jnp.tanh(self._dist(params, norm, obs)[0])
