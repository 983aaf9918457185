"""Batched evaluation: every task x N episodes as one vmapped, scanned rollout in MJX."""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from mjx_gcrl import sharding
from mjx_gcrl.env import MazeEnv, mazes
from mjx_gcrl.expert import expert_for

# policy(obs [d], goal_obs [d], key) -> action [a]
Policy = Callable[[jax.Array, jax.Array, jax.Array], jax.Array]


def make_evaluate(env: MazeEnv, num_episodes: int, episode_length: int | None = None, mesh=None):
    """Returns `run(policy, key) -> dict(success, per_task, steps)`, pure; call it inside jit.

    Episodes end on success: `success` and `steps` are those of the first arrival (a
    finished episode's later steps change neither).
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
            new = jax.vmap(env.step)(states, actions)
            # A finished episode keeps stepping (under vmap that costs nothing), but its step
            # count stops and env.step latches `done`, so success and steps-to-goal are those
            # of the first arrival. Only `t` is selected: a select over every array of
            # mjx.Data would add a pass over the whole state to each of the 1000 steps.
            return new.replace(t=jnp.where(states.done, states.t, new.t)), None

        states, _ = jax.lax.scan(body, states, jax.random.split(k_run, length))
        states = jax.tree.map(lambda x: x[:n], states)
        success = states.done.astype(jnp.float32).reshape(env.num_tasks, num_episodes)
        per_task = success.mean(axis=1)
        return dict(success=per_task.mean(), per_task=per_task, steps=jnp.where(states.done, states.t, length)
                    .reshape(env.num_tasks, num_episodes).astype(jnp.float32).mean(axis=1))

    return run


def oracle_policy(env: MazeEnv, expert=None):
    """The BFS oracle with the dataset expert (default: the body's, `expert_for`): walks
    toward the subgoal cell of the goal's cell (the goal itself once in its cell); for
    checks and the expert's success bar."""
    expert = expert or expert_for(env.cfg.body)

    def policy(obs, goal_obs, key):
        del key
        goal_cell = jnp.maximum(mazes.cell_of(env.tables, goal_obs[:2]), 0)
        sub = mazes.oracle_subgoal(env.tables, obs[:2], goal_cell)
        here = mazes.cell_of(env.tables, obs[:2]) == goal_cell
        sub = jnp.where(here, goal_obs[:2], sub)
        d = sub - obs[:2]
        return expert(obs, d / (jnp.linalg.norm(d) + 1e-6))

    return policy
