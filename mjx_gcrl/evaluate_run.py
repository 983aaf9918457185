"""Evaluate a saved run: restore its checkpoint into a template and run the evaluator."""

from __future__ import annotations

import dataclasses
import functools
import json
import os

import jax
import numpy as np

from mjx_gcrl import config, data, plots, rotation, sharding
from mjx_gcrl.checkpoint import Checkpoints
from mjx_gcrl.runner import atomic_write, ensure_dataset, summarize
from mjx_gcrl.trainer import eval_keys, seed_keys, trainer_for


def restore_run(run_dir: str, eval_episodes: int | None = None, step: int | None = None):
    path = os.path.join(run_dir, 'config.json')
    if not os.path.isfile(path):
        raise FileNotFoundError(f'{run_dir} is not a run directory (no config.json)')
    with open(path) as f:
        cfg = config.from_json(f.read(), path)
    if eval_episodes is not None:
        cfg = dataclasses.replace(cfg, eval_episodes=eval_episodes)
    path = ensure_dataset(cfg)
    if cfg.shard_rotation is None:
        ds = data.load_dataset(path)
    else:  # a dataset in rotation may not fit the device: one group gives the template
        ds = data.Dataset(**rotation.make_plan(path, cfg).host_group(0))
    tr = trainer_for(cfg, int(ds.observations.shape[-1]), int(ds.actions.shape[-1]))
    # Placed as train_run places them, so the Trainer's compiled init and evaluate are reused
    # (unplaced keys would be a new input type: a second trace of the whole evaluation).
    keys, ds = tr.place(seed_keys(cfg), ds)
    template = tr.init(keys, tr.geometry(ds))
    ckpt = Checkpoints(os.path.join(run_dir, 'checkpoints'))
    states, step = ckpt.restore(template, step)
    ckpt.close()
    return cfg, tr, states, step, keys


def evaluate_run(run_dir: str, eval_episodes: int | None = None, step: int | None = None,
                 ogbench: bool = False, value_maps: bool = False) -> dict:
    cfg, tr, states, step, keys = restore_run(run_dir, eval_episodes, step)
    if value_maps:
        grids = save_value_grids(cfg, tr, _value_map_agent(cfg, tr, states), step,
                                 os.path.join(run_dir, f'value-maps-{step}.npz'))
        for t in range(1, tr.env.num_tasks + 1):
            plots.draw_value_maps([grids], os.path.join(run_dir, f'value-task{t}-{step}.png'), tasks=(t,))
    if ogbench:
        ev = _ogbench_eval(cfg, tr, states)
    else:
        ev = sharding.to_host(tr.evaluate(states, eval_keys(keys, step + 1)))
    res = summarize(cfg, ev, step, tr.env.num_tasks)
    res['backend'] = 'ogbench' if ogbench else 'mjx'
    atomic_write(os.path.join(run_dir, f'eval-{res["backend"]}-{step}.json'), json.dumps(res, indent=1))
    return res


def _value_map_agent(cfg, tr, states):
    """Seed 0's agent of a run whose value can be drawn over xy; ValueError otherwise."""
    if tr.obs_dim != 2:
        raise ValueError('--value-maps draws V over xy, so it needs a point maze (2-d observations)')
    agent = jax.tree.map(lambda x: x[0], states.agent)
    if 'value' not in agent.params:
        raise ValueError(f'--value-maps draws V(s, g), and agent {cfg.agent!r} has no state-value net')
    return agent


def save_value_grids(cfg, tr, agent, step: int, path: str) -> str:
    """One agent's value maps for each of its env's task goals, as `plots.save_value_grids`."""
    return plots.save_value_grids(path, agent, tr.env.maze, np.asarray(tr.env.task_goal),
                                  label=f'{cfg.agent} (seed {cfg.seed}, {step:,} updates)')


def value_grids_of_run(run_dir: str, path: str) -> str:
    """The value maps of a run's latest checkpoint (its first seed) for each task's goal,
    written to path (`plots.draw_value_maps` draws such files side by side)."""
    cfg, tr, states, step, _ = restore_run(run_dir)
    return save_value_grids(cfg, tr, _value_map_agent(cfg, tr, states), step, path)


def ogbench_env(env: str, episode_length: int):
    """The `ogbench` package's gymnasium env of dataset `env` (e.g. pointmaze-medium-navigate)."""
    try:
        import gymnasium
        import ogbench  # noqa: F401  (registers the envs)
    except ImportError as e:
        raise ValueError('--ogbench needs the parity extra: pip install -e ".[parity]"') from e
    body, maze, _ = config.parse_env_name(env)
    name = f'{body}maze-{maze}-v0'
    if name not in gymnasium.registry:
        raise ValueError(f'--ogbench: the ogbench package has no env {name} (the {maze!r} layout is ours only); '
                         'evaluate it in MJX instead')
    return gymnasium.make(name, max_episode_steps=episode_length)


@jax.jit
def _deterministic_action(agent, obs, goal):
    # The agent is an argument, not a constant: one compile serves every seed.
    return agent.sample_actions(obs, goal, None, temperature=0.0)


def ogbench_success(env, agent, num_tasks: int, episodes: int) -> np.ndarray:
    """Per-task success [T] of one agent's deterministic policy in an `ogbench_env`, stepped on
    the CPU: episode e of every task resets with seed e, and an episode counts as a success
    when the env reports success at its last step (OGBench's evaluate)."""
    act = functools.partial(_deterministic_action, agent)
    per_task = np.zeros(num_tasks)
    for t in range(num_tasks):
        wins = 0
        for ep in range(episodes):
            ob, info = env.reset(seed=ep, options=dict(task_id=t + 1))
            goal, done = info['goal'].astype(np.float32), False
            while not done:
                a = np.clip(np.asarray(act(ob.astype(np.float32), goal)), -1, 1)
                ob, _, term, trunc, info = env.step(a)
                done = term or trunc
            wins += info['success'] > 0
        per_task[t] = wins / episodes
    return per_task


def _ogbench_eval(cfg, tr, states):
    """Every seed's deterministic policy in OGBench's gymnasium env."""
    env = ogbench_env(cfg.env, tr.env.cfg.episode_length)
    per_task = np.stack([ogbench_success(env, jax.tree.map(lambda x: x[i], states.agent), tr.env.num_tasks,
                                         cfg.eval_episodes) for i in range(cfg.seeds)])
    return dict(per_task=per_task, success=per_task.mean(axis=1))
