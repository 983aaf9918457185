"""Offline dataset generation with the MJX env: vmap over episodes, lax.scan over time.

Recipes (OGBench's) are JSON cards in `datasets/<name>.json`; a
user adds a dataset by adding a card. Output is OGBench's file layout. The episode batch
is split over a device mesh (mjx_gcrl.sharding); the numbers do not depend on its size.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import time
from typing import Callable, Literal

import jax
import jax.numpy as jnp
import numpy as np

from mjx_gcrl import data, sharding
from mjx_gcrl.env import EnvConfig, MazeEnv, make_env, mazes
from mjx_gcrl.expert import expert_for

Expert = Callable[[jax.Array, jax.Array], jax.Array]  # expert(obs, direction) -> action

DATASETS_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'datasets')
KINDS = ('navigate', 'stitch', 'explore')


@dataclasses.dataclass(frozen=True)
class Recipe:
    """How a dataset is generated (one card per dataset)."""

    body: str = 'point'
    """Agent body: 'point' or 'ant' (the ant's expert: mjx_gcrl/assets/ant_expert.npz)."""
    maze: str = 'medium'
    """Layout name (envs/<maze>.txt)."""
    kind: Literal['navigate', 'stitch', 'explore'] = 'navigate'
    """Collector: navigate (vertex-cell goals, new goal on success), stitch (goals 4 BFS steps
    away, short episodes) or explore (random direction every `explore_every` steps)."""
    num_episodes: int = 1000
    """Episodes in the training file (the validation file has num_episodes // 10 more)."""
    episode_steps: int = 1001
    """Transitions recorded per episode."""
    noise: float = 0.5
    """Std of the Gaussian action noise added to the expert's action (then clipped to [-1, 1])."""
    seed: int = 0
    """Seed of the training file; the validation file uses seed + 1."""
    stitch_steps: int = 4
    """BFS distance of stitch goals."""
    explore_every: int = 10
    """Steps between direction changes in explore datasets."""

    def check(self):
        if self.kind not in KINDS:
            raise ValueError(f'unknown dataset kind {self.kind!r}; one of {", ".join(KINDS)}')
        if self.num_episodes < 1 or self.episode_steps < 2:
            raise ValueError('a dataset needs num_episodes >= 1 and episode_steps >= 2')
        if self.noise < 0:
            raise ValueError('noise must be >= 0')
        return self


def dataset_names(cards_dir: str = DATASETS_DIR) -> list[str]:
    if not os.path.isdir(cards_dir):
        return []
    return sorted(f[:-5] for f in os.listdir(cards_dir) if f.endswith('.json') and not f.endswith('.card.json'))


def load_recipe(name: str, cards_dir: str = DATASETS_DIR) -> Recipe:
    """Recipe of dataset `name` (e.g. 'pointmaze-medium-navigate'; a '-v0' suffix is accepted)."""
    name = name[:-3] if name.endswith('-v0') else name
    path = os.path.join(cards_dir, f'{name}.json')
    if not os.path.isfile(path):
        raise ValueError(f'unknown dataset {name!r}; available: {", ".join(dataset_names(cards_dir))} '
                         f'(a new dataset is a card {path})')
    with open(path) as f:
        card = json.load(f)
    fields = {f.name for f in dataclasses.fields(Recipe)}
    unknown = set(card.get('recipe', {})) - fields
    if unknown:
        raise ValueError(f'{path}: unknown recipe fields {sorted(unknown)}; known: {sorted(fields)}')
    return Recipe(**card['recipe']).check()


def file_stem(name: str) -> str:
    name = name[:-3] if name.endswith('-v0') else name
    return f'{name}-v0'


def _goal_cell(key, recipe: Recipe, t: mazes.MazeTables, start_cell):
    """A goal cell for an episode starting in `start_cell`."""
    if recipe.kind == 'stitch':
        cand = t.dist[start_cell] == recipe.stitch_steps
        logits = jnp.where(cand, 0.0, -jnp.inf)
        pick = jax.random.categorical(key, logits)
        return jnp.where(cand.any(), pick, start_cell)
    return jax.random.categorical(key, jnp.where(t.vertex, 0.0, -jnp.inf))


def make_collect_episodes(env: MazeEnv, recipe: Recipe, expert: Expert | None = None):
    """Returns episodes(keys [E]) -> dict of [E, T, ...] arrays; pure, jittable. `expert(obs,
    direction) -> action` moves the body along the oracle's direction (default: the body's,
    `mjx_gcrl.expert.expert_for`)."""
    recipe.check()
    t = env.tables
    expert = expert or expert_for(env.cfg.body)

    def episode(key):
        k_start, k_goal, k_noise_s, k_noise_g, k_reset, k_run = jax.random.split(key, 6)
        start = jax.random.randint(k_start, (), 0, t.free_xy.shape[0])
        goal_cell = _goal_cell(k_goal, recipe, t, start)
        state = env.reset_to(k_reset, env.noise_xy(k_noise_s, t.free_xy[start]),
                             env.noise_xy(k_noise_g, t.free_xy[goal_cell]))

        def body(carry, k):
            state, goal_cell, direction = carry
            k_act, k_new, k_noise, k_dir = jax.random.split(k, 4)
            # The oracle steers from the physical position, which differs from the observation
            # right after a teleport's jump (OGBench's collector reads the env's xy too).
            xy = state.data.qpos[:2]
            if recipe.kind == 'explore':
                angle = jax.random.uniform(k_dir, (), minval=0.0, maxval=2 * jnp.pi)
                fresh = jnp.stack([jnp.cos(angle), jnp.sin(angle)])
                direction = jnp.where(state.t % recipe.explore_every == 0, fresh, direction)
            else:
                sub = mazes.oracle_subgoal(t, xy, goal_cell)
                direction = (sub - xy) / (jnp.linalg.norm(sub - xy) + 1e-6)
            action = expert(state.obs, direction)
            action = jnp.clip(action + recipe.noise * jax.random.normal(k_act, action.shape), -1.0, 1.0)
            rec = dict(observations=state.obs, actions=action, qpos=state.data.qpos, qvel=state.data.qvel)
            state = env.step(state, action)
            if recipe.kind == 'navigate':
                new_cell = _goal_cell(k_new, recipe, t, goal_cell)
                new_xy = env.noise_xy(k_noise, t.free_xy[new_cell])
                goal_cell = jnp.where(state.success, new_cell, goal_cell)
                state = state.replace(goal_xy=jnp.where(state.success, new_xy, state.goal_xy))
            return (state, goal_cell, direction), rec

        keys = jax.random.split(k_run, recipe.episode_steps)
        _, rec = jax.lax.scan(body, (state, goal_cell, jnp.zeros(2)), keys)
        return rec

    return jax.vmap(episode)


def make_collect(env: MazeEnv, recipe: Recipe, mesh, expert: Expert | None = None):
    """Returns episodes(keys [E]) -> dict of [E', T, ...] arrays with the episode axis split
    over `mesh`; pure, call inside jit. E' is E padded to a multiple of the mesh size (the
    last key repeated): episodes E: are the padding, for the caller to drop."""
    episodes = make_collect_episodes(env, recipe, expert)

    def run(keys):
        keys = sharding.constrain_spread(sharding.pad_leading(keys, mesh.size), mesh)
        return sharding.constrain_spread(episodes(keys), mesh)

    return run


def collect(recipe: Recipe, env: MazeEnv | None = None, num_episodes: int | None = None, seed: int | None = None,
            val_episodes: int = 0, mesh=None):
    """Generate episodes -> OGBench arrays (numpy). With `val_episodes`, returns
    (train, val): the validation episodes (seeded with seed + 1) run in the same compiled
    call, so generating both costs one compilation. The episodes are split over `mesh`
    (default: every visible device)."""
    env = env or make_env(EnvConfig(body=recipe.body, maze=recipe.maze))
    mesh = sharding.make_mesh() if mesh is None else mesh
    n = recipe.num_episodes if num_episodes is None else num_episodes
    seed = recipe.seed if seed is None else seed
    keys = jax.random.split(jax.random.PRNGKey(seed), n)
    if val_episodes:
        keys = jnp.concatenate([keys, jax.random.split(jax.random.PRNGKey(seed + 1), val_episodes)])
    keys = sharding.put_spread(sharding.pad_leading(keys, mesh.size), mesh)
    rec = sharding.to_host(jax.jit(make_collect(env, recipe, mesh))(keys))
    parts = [_to_arrays({k: v[:n] for k, v in rec.items()})]
    if val_episodes:
        parts.append(_to_arrays({k: v[n:n + val_episodes] for k, v in rec.items()}))
    return tuple(parts) if val_episodes else parts[0]


def _to_arrays(rec) -> dict[str, np.ndarray]:
    e, tt = rec['observations'].shape[:2]
    out = {k: np.asarray(v).reshape(e * tt, *v.shape[2:]).astype(np.float32) for k, v in rec.items()}
    terminals = np.zeros((e, tt), dtype=bool)
    terminals[:, -1] = True
    out['terminals'] = terminals.reshape(-1)
    return out


def checksum(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for k in sorted(arrays):
        h.update(k.encode())
        h.update(np.ascontiguousarray(arrays[k]).tobytes())
    return h.hexdigest()


def write_dataset(name: str, out_dir: str = DATASETS_DIR, num_episodes: int | None = None,
                  seed: int | None = None, recipe: Recipe | None = None, log=print, devices: int = 0) -> dict:
    """Generate NAME-v0.npz and NAME-v0-val.npz (+ NAME-v0.card.json) in out_dir, with the
    episodes split over the first `devices` devices (0: all). The card records the recipe,
    the seeds, each file's checksum and the MJX solver budget."""
    recipe = recipe or load_recipe(name)
    n = recipe.num_episodes if num_episodes is None else num_episodes
    seed = recipe.seed if seed is None else seed
    env = make_env(EnvConfig(body=recipe.body, maze=recipe.maze))
    stem = file_stem(name)
    card = dict(name=stem, recipe=dataclasses.asdict(recipe), num_episodes=n, seed=seed, val_seed=seed + 1,
                files={},
                solver=dict(iterations=int(env.mj_model.opt.iterations), ls_iterations=int(env.mj_model.opt.ls_iterations)))
    t0 = time.perf_counter()
    n_val = max(1, n // 10)
    train, val = collect(recipe, env, n, seed, val_episodes=n_val, mesh=sharding.make_mesh(devices))
    secs = time.perf_counter() - t0
    card['seconds'] = round(secs, 2)
    for suffix, count, arrays in (('', n, train), ('-val', n_val, val)):
        path = os.path.join(out_dir, f'{stem}{suffix}.npz')
        data.save_npz(path, arrays)
        card['files'][os.path.basename(path)] = dict(
            episodes=count, transitions=int(len(arrays['terminals'])), sha256=checksum(arrays),
            shapes={k: list(v.shape) for k, v in arrays.items()})
        log(f'wrote {path}: {count} episodes, {len(arrays["terminals"])} transitions')
    log(f'generated {n + n_val} episodes in {secs:.1f} s (compilation included)')
    card_path = os.path.join(out_dir, f'{stem}.card.json')
    tmp = card_path + '.tmp'
    with open(tmp, 'w') as f:
        json.dump(card, f, indent=1)
    os.replace(tmp, card_path)
    return card

