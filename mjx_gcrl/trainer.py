"""make_train: dataset -> scanned updates -> batched evaluation, vmapped over seeds.

Two ways to run the same pieces:
- `Trainer.init / run_chunk / evaluate`: compiled once each; the host loop in `train_run`
  calls them between chunks for logs, progress and checkpoints.
  Under --shard-rotation the loop calls `run_rotation` instead (mjx_gcrl.rotation): the
  same updates, `rotation_steps` of them, on one padded shard group.
- `make_train(cfg)(keys)`: the whole run (optionally collecting the dataset first) as one
  jitted program, for sweeps and benchmarks.

Both place arrays the same way (mjx_gcrl.sharding): seeds split over the Trainer's mesh,
the dataset replicated; the pure pieces carry the sharding constraints, so any jit of
them (one device or many) runs the same program.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from mjx_gcrl import agents, collect, config, data, evaluate, sharding
from mjx_gcrl.agents import eikonal
from mjx_gcrl.config import TrainConfig
from mjx_gcrl.env import EnvConfig, make_env


@struct.dataclass
class TrainState:
    """Per-seed training state (a leading seed axis when vmapped)."""

    agent: Any
    key: jax.Array
    step: jax.Array


@functools.lru_cache(maxsize=8)
def _cached_trainer(cfg: TrainConfig, obs_dim, act_dim):
    return Trainer(cfg, obs_dim, act_dim)


def trainer_for(cfg: TrainConfig, obs_dim: int | None = None, act_dim: int | None = None) -> 'Trainer':
    """A Trainer for cfg, shared between calls in one process (so a resumed or re-evaluated
    run reuses the traced and compiled functions). Fields that do not change the compiled
    programs (run_dir, resume, progress, distributed, protocol, and the first seed: the seeds'
    keys are inputs) are not part of the key."""
    key = dataclasses.replace(cfg, run_dir=None, resume=None, progress=False, distributed=False, protocol='custom',
                              seed=0)
    return _cached_trainer(key, obs_dim, act_dim)


def seed_keys(cfg: TrainConfig):
    return jnp.stack([jax.random.PRNGKey(cfg.seed + i) for i in range(cfg.seeds)])


class Trainer:
    """Static structure of a run: env, configs, compiled functions. No per-run state."""

    def __init__(self, cfg: TrainConfig, obs_dim: int | None = None, act_dim: int | None = None):
        self.cfg = config.check(cfg)
        body, maze, _ = config.parse_env_name(cfg.env)
        self.recipe = collect.load_recipe(cfg.env)
        self.env = make_env(EnvConfig(body=body, maze=maze, **(
            {} if cfg.eval_episode_length is None else dict(episode_length=cfg.eval_episode_length))))
        self.agent_cfg, self.sampler_cfg = config.presets(cfg)
        self.obs_dim = obs_dim or self.env.obs_dim
        self.act_dim = act_dim or self.env.act_dim
        self.chunk = config.chunk_steps(cfg)
        self.mesh = sharding.make_mesh(sharding.mesh_size(cfg.devices, cfg.seeds))
        # No mesh for the evaluator: it is vmapped over seeds that already sit on the mesh,
        # so each device rolls out its own seeds' episodes.
        self._eval = evaluate.make_evaluate(self.env, cfg.eval_episodes)
        per_seed = sharding.spread(self.mesh)
        self.init = jax.jit(self._init, out_shardings=per_seed)
        self.run_chunk = jax.jit(self._run_chunk, out_shardings=per_seed)
        self.evaluate = jax.jit(self._evaluate, out_shardings=per_seed)
        self.rotation_steps = config.rotation_call_steps(cfg)
        if self.rotation_steps is not None:
            self.run_rotation = jax.jit(self._run_rotation, out_shardings=per_seed)

    def place(self, keys, dataset: data.Dataset):
        """Host seed keys and dataset -> global arrays: keys split over the mesh, dataset replicated."""
        return sharding.put_spread(keys, self.mesh), sharding.put_replicated(dataset, self.mesh)

    # --- pieces (pure) ------------------------------------------------------------------

    def geometry(self, dataset: data.Dataset):
        if not self.agent_cfg.eikonal.needs_geometry:
            return None
        return eikonal.make_geometry(self.env.maze, dataset.observations)

    def _init_one(self, key, geometry):
        k_agent, k_state = jax.random.split(key)
        agent = agents.make_agent(self.cfg.agent, k_agent, self.obs_dim, self.act_dim, self.agent_cfg, geometry)
        return TrainState(agent=agent, key=k_state, step=jnp.zeros((), jnp.int32))

    def _init(self, keys, geometry):
        keys = sharding.constrain_spread(keys, self.mesh)
        geometry = sharding.constrain_replicated(geometry, self.mesh)
        return sharding.constrain_spread(jax.vmap(self._init_one, in_axes=(0, None))(keys, geometry), self.mesh)

    def _chunk_one(self, state: TrainState, dataset: data.Dataset, num_steps: int):
        def body(carry, _):
            agent, key = carry
            key, k = jax.random.split(key)
            batch = data.sample(k, dataset, self.cfg.batch_size, self.sampler_cfg)
            agent, info = agent.update(batch)
            return (agent, key), info

        (agent, key), infos = jax.lax.scan(body, (state.agent, state.key), None, length=num_steps)
        metrics = jax.tree.map(jnp.mean, infos)
        metrics['nonfinite'] = sum(jnp.sum(~jnp.isfinite(v)) for v in jax.tree.leaves(infos))
        return TrainState(agent=agent, key=key, step=state.step + num_steps), metrics

    def _run_steps(self, states, dataset, num_steps):
        states = sharding.constrain_spread(states, self.mesh)
        dataset = sharding.constrain_replicated(dataset, self.mesh)
        out = jax.vmap(self._chunk_one, in_axes=(0, None, None))(states, dataset, num_steps)
        return sharding.constrain_spread(out, self.mesh)

    def _run_chunk(self, states, dataset):
        return self._run_steps(states, dataset, self.chunk)

    def _run_rotation(self, states, dataset):
        """rotation_steps updates on one shard group (a Dataset padded to the largest group's
        size, with `valid` set): one program for every group."""
        return self._run_steps(states, dataset, self.rotation_steps)

    def _evaluate_one(self, state: TrainState, key):
        def policy(obs, goal, k):
            return state.agent.sample_actions(obs, goal, k, temperature=0.0)
        return self._eval(policy, key)

    def _evaluate(self, states, keys):
        """keys: [S] per-seed evaluation keys (see eval_keys)."""
        states, keys = sharding.constrain_spread((states, keys), self.mesh)
        return sharding.constrain_spread(jax.vmap(self._evaluate_one)(states, keys), self.mesh)


def eval_keys(seed_keys_, step):
    """Evaluation keys depend only on each seed's key and the step, so seed k of a
    multi-seed run evaluates exactly like a single-seed run of that seed."""
    return jax.vmap(lambda k: jax.random.fold_in(jax.random.fold_in(k, 7), step))(seed_keys_)


def make_train(cfg: TrainConfig, collect_dataset: bool = True, num_episodes: int | None = None):
    """The whole run as one pure function `train(keys [S], dataset=None) -> (states, evals)`.

    With `collect_dataset`, the dataset is generated inside the same program from the
    card's recipe (its own seed, so every training seed sees the same data); otherwise
    pass a Dataset. `evals` has one entry per eval_interval (plus the end). The dataset is
    one array here, so --shard-rotation does not apply.

    Collection splits its episodes over the Trainer's mesh, then the dataset is replicated
    (one all-gather); training and evaluation split the seeds."""
    tr = Trainer(cfg)
    n_chunks_per_eval = max(1, cfg.eval_interval // tr.chunk)
    n_evals = -(-cfg.train_steps // (tr.chunk * n_chunks_per_eval))
    collector = collect.make_collect(tr.env, tr.recipe, tr.mesh)
    n_eps = num_episodes or tr.recipe.num_episodes

    def train(keys, dataset=None):
        if dataset is None:
            if not collect_dataset:
                raise ValueError('make_train: pass a dataset or set collect_dataset=True')
            idx = jnp.arange(n_eps, dtype=jnp.int32)  # the training file's episodes (collect.episode_keys)
            rec = collector(collect.episode_keys(tr.recipe.seed, jnp.zeros_like(idx), idx))
            dataset = dataset_from_episodes(jax.tree.map(lambda x: x[:n_eps], rec))
        dataset = sharding.constrain_replicated(dataset, tr.mesh)
        states = tr._init(keys, tr.geometry(dataset))

        def period(states, _):
            states, metrics = jax.lax.scan(lambda s, _: tr._run_chunk(s, dataset), states, None,
                                           length=n_chunks_per_eval)
            ev = tr._evaluate(states, eval_keys(keys, states.step[0]))
            return states, (ev, jax.tree.map(lambda m: m[-1], metrics))

        states, (evals, metrics) = jax.lax.scan(period, states, None, length=n_evals)
        return states, evals, metrics

    return tr, train


def dataset_from_episodes(rec) -> data.Dataset:
    """[E, T, ...] episode arrays from a collector -> the transitions Dataset, on device.

    Same semantics as data.dataset_from_arrays on the saved file (the last step of each
    episode is only a next_observation)."""
    obs = rec['observations']
    e, t = obs.shape[:2]
    flat = lambda x: x.reshape(e * (t - 1), *x.shape[2:])
    idx = jnp.arange(e * (t - 1))
    traj_end = (idx // (t - 1)) * (t - 1) + (t - 2)
    terminals = (idx == traj_end).astype(jnp.float32)
    return data.Dataset(observations=flat(obs[:, :-1]), next_observations=flat(obs[:, 1:]),
                        actions=flat(rec['actions'][:, :-1]), terminals=terminals,
                        traj_end=traj_end.astype(jnp.int32))
