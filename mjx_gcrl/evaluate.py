"""Batched evaluation: every task x N episodes as one vmapped, scanned rollout in MJX."""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from mjx_gcrl import sharding
from mjx_gcrl.env import MazeEnv

# policy(obs [d], goal_obs [d], key) -> action [a]
Policy = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]


def make_evaluate(env: MazeEnv, num_episodes: int, episode_length: int | None = None, mesh=None):
    """Returns `run(policy, key) -> dict(success, per_task, steps)`, pure; call it inside jit.

    Episodes end on success: a finished episode is frozen for the remaining steps.
    With `mesh`, the tasks x episodes batch is split over it (padded to a multiple of its
    size with repeats of the last episode, which are left out of the results). Leave it None
    when vmapping over seeds that already sit on a mesh (the Trainer does).
    """
    length = env.cfg.episode_length if episode_length is None else episode_length
    n = env.num_tasks * num_episodes
    tasks = jnp.repeat(jnp.arange(env.num_tasks), num_episodes)

    def place(x):
        return x if mesh is None else sharding.constrain_spread(sharding.pad_leading(x, mesh.size), mesh)

    def run(policy: Policy, key):
        k_reset, k_run = jax.random.split(key)
        states = jax.vmap(env.reset)(*place((jax.random.split(k_reset, n), tasks)))

        def body(states, k):
            keys = place(jax.random.split(k, n))
            actions = jax.vmap(policy)(states.obs, states.goal_obs, keys)
            # Finished episodes are frozen: stepping them would waste nothing under vmap but
            # could teleport them out of the goal; freezing keeps the final state meaningful.
            new = jax.vmap(env.step)(states, actions)
            new = jax.tree.map(lambda a, b: jnp.where(_bcast(states.done, a), a, b), states, new)
            return new, None

        states, _ = jax.lax.scan(body, states, jax.random.split(k_run, length))
        states = jax.tree.map(lambda x: x[:n], states)
        success = states.done.astype(jnp.float32).reshape(env.num_tasks, num_episodes)
        per_task = success.mean(axis=1)
        return dict(success=per_task.mean(), per_task=per_task, steps=jnp.where(states.done, states.t, length)
                    .reshape(env.num_tasks, num_episodes).astype(jnp.float32).mean(axis=1))

    return run


def _bcast(mask, x):
    return mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim))


def oracle_policy(env: MazeEnv):
    """The BFS oracle with the dataset expert: walks toward the subgoal cell of the goal's
    cell (the goal itself once in its cell); for checks and the expert's success bar."""
    from mjx_gcrl import mazes

    def policy(obs, goal_obs, key):
        del key
        goal_cell = jnp.maximum(mazes.cell_of(env.tables, goal_obs[:2]), 0)
        sub = mazes.oracle_subgoal(env.tables, obs[:2], goal_cell)
        here = mazes.cell_of(env.tables, obs[:2]) == goal_cell
        sub = jnp.where(here, goal_obs[:2], sub)
        d = sub - obs[:2]
        return env.expert_action(obs, d / (jnp.linalg.norm(d) + 1e-6))

    return policy
