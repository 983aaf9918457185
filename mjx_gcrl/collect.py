"""Offline dataset generation with the MJX env: vmap over episodes, lax.scan over time.

Recipes (OGBench's) are JSON cards in `datasets/<name>.json`; a user adds a dataset by
adding a card (or asks a card for another size with `num_episodes`). Output is OGBench's
file layout.

Episodes are collected in chunks of a fixed number of episodes by one compiled program,
each chunk written to disk as it finishes (mjx_gcrl.collect_run), so a collection of any
size runs in bounded device and host memory and an interrupted one resumes from its last
finished chunk. Episode i of a split depends only on (seed, split, i) (`episode_keys`): a
dataset of N episodes is the first N episodes of any larger one with the same seed,
whatever the chunk size or the number of devices the chunk is split over
(mjx_gcrl.sharding).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from typing import Callable, Literal

import jax
import jax.numpy as jnp
import numpy as np

from mjx_gcrl import interrupts, sharding
from mjx_gcrl.env import BODIES, EnvConfig, MazeEnv, make_env, mazes
from mjx_gcrl.expert import expert_for

Expert = Callable[[jax.Array, jax.Array], jax.Array]  # expert(obs, direction) -> action

DATASETS_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'datasets')
KINDS = ('navigate', 'stitch', 'explore')
CARD_KEYS = ('description', 'recipe')
MAX_NOISE = 10.0
"""Largest action-noise std a recipe may ask for: at 10 the clipped actions are +-1 in 92% of
their coordinates whatever the expert says, so the data would no longer follow it."""
SPLITS = {'train': 0, 'val': 1}
KEYS = 'episode i of a split: fold_in(fold_in(PRNGKey(seed), s), i), s = 0 for train, 1 for val'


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
    """Seed of both files; the training and validation episodes are separate streams of it
    (`episode_keys`)."""
    stitch_steps: int = 4
    """BFS distance of stitch goals."""
    explore_every: int = 10
    """Steps between direction changes in explore datasets."""

    def check(self) -> 'Recipe':
        """Raises ValueError naming the first impossible value (before anything is built);
        returns self. The episode length's limit on a device is `collect_run.plan_chunks`'."""
        if self.body not in BODIES:
            raise ValueError(f'unknown body {self.body!r}; one of {", ".join(BODIES)}')
        if self.maze not in mazes.available_mazes():
            raise ValueError(f'unknown maze {self.maze!r}; one of {", ".join(mazes.available_mazes())} '
                             f'(a new maze is a file envs/<maze>.txt)')
        if self.kind not in KINDS:
            raise ValueError(f'unknown dataset kind {self.kind!r}; one of {", ".join(KINDS)}')
        check_int('num_episodes', self.num_episodes, 1, 2 ** 31 - 1,
                   'a dataset needs at least one episode; episode indices are int32')
        check_int('episode_steps', self.episode_steps, 2, 2 ** 31 - 1,
                   'an episode records at least one transition and its last observation')
        check_int('seed', self.seed, 0, 2 ** 31 - 1, 'PRNGKey seeds here are non-negative int32')
        check_int('stitch_steps', self.stitch_steps, 1, 2 ** 31 - 1, 'a stitch goal lies at least one BFS step away')
        check_int('explore_every', self.explore_every, 1, 2 ** 31 - 1, 'a direction is held for at least one step')
        if isinstance(self.noise, bool) or not isinstance(self.noise, (int, float)) or not math.isfinite(self.noise) \
                or not 0 <= self.noise <= MAX_NOISE:
            raise ValueError(f'noise = {self.noise!r}: the action-noise std must be a number in [0, {MAX_NOISE:g}] '
                             f'(OGBench: 0.5 point, 0.2 ant, 1.0 explore)')
        return self


def check_int(name, value, lo, hi, why):
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not lo <= value <= hi:
        raise ValueError(f'{name} = {value!r}: must be an integer in [{lo}, {hi}] ({why})')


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
        try:
            card = json.load(f)
        except ValueError as e:
            raise ValueError(f'{path} is not valid JSON: {e}') from None
    return recipe_from_card(card, path)


def recipe_from_card(card: dict, where: str = 'the card') -> Recipe:
    """A card's recipe, checked: unknown keys and impossible values are refused with the reason."""
    if not isinstance(card, dict) or not isinstance(card.get('recipe'), dict):
        raise ValueError(f'{where}: a card is a JSON object with a "recipe" object; got {card!r:.80}')
    unknown = set(card) - set(CARD_KEYS)
    if unknown:
        raise ValueError(f'{where}: unknown card keys {sorted(unknown)}; known: {list(CARD_KEYS)}')
    fields = {f.name for f in dataclasses.fields(Recipe)}
    unknown = set(card['recipe']) - fields
    if unknown:
        raise ValueError(f'{where}: unknown recipe fields {sorted(unknown)}; known: {sorted(fields)}')
    try:
        return Recipe(**card['recipe']).check()
    except ValueError as e:
        raise ValueError(f'{where}: {e}') from None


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


def episode_keys(seed, split, idx):
    """Keys of episodes `idx` [E] (int32) of splits `split` [E] (SPLITS' codes) for `seed`:
    episode i of a split depends on (seed, split, i) only (`KEYS`). Jittable; seed may be traced."""
    base = jax.random.PRNGKey(seed)
    return jax.vmap(lambda s, i: jax.random.fold_in(jax.random.fold_in(base, s), i))(split, idx)


def make_chunk(env: MazeEnv, recipe: Recipe, mesh, expert: Expert | None = None):
    """Returns chunk(seed, split [C], idx [C]) -> dict of [C', T, ...] episode arrays split
    over `mesh` (C' >= C: the padding to a multiple of the mesh size comes last); pure, jit
    it once and call it for every chunk of a collection."""
    run = make_collect(env, recipe, mesh, expert)
    return lambda seed, split, idx: run(episode_keys(seed, split, idx))


def schedule(num_episodes: int, val_episodes: int, chunk_episodes: int, c: int):
    """(split, idx) int32 [chunk_episodes] of chunk c: the training episodes 0..N-1 come
    first, then the validation ones 0..V-1, then (padding the last chunk) more validation
    episodes, which are collected and dropped."""
    pos = np.arange(c * chunk_episodes, (c + 1) * chunk_episodes)
    val = pos >= num_episodes
    return val.astype(np.int32), np.where(val, pos - num_episodes, pos).astype(np.int32)


def run_chunks(fn, seed: int, n: int, n_val: int, chunk: int, todo):
    """Yields (c, arrays) for each chunk c of `todo`: chunk c + 1 is computing on the device
    while the caller writes chunk c, and only one chunk's arrays live on the device."""
    def launch(c):
        split, idx = schedule(n, n_val, chunk, c)
        return fn(np.int32(seed), split, idx)
    todo = list(todo)
    pending = launch(todo[0]) if todo else None
    for j, c in enumerate(todo):
        rec = sharding.to_host(interrupts.wait_ready(pending))
        del pending
        pending = launch(todo[j + 1]) if j + 1 < len(todo) else None
        yield c, _to_arrays({k: v[:chunk] for k, v in rec.items()})


def collect(recipe: Recipe, env: MazeEnv | None = None, num_episodes: int | None = None, seed: int | None = None,
            val_episodes: int = 0, mesh=None, chunk_episodes: int | None = None):
    """Generate episodes -> OGBench arrays (numpy), in host memory. With `val_episodes`,
    returns (train, val). One compiled program collects every chunk of `chunk_episodes`
    (default: everything in one); the episodes are split over `mesh` (default: every
    visible device). The same episodes as `write_dataset`'s files."""
    env = env or make_env(EnvConfig(body=recipe.body, maze=recipe.maze))
    mesh = sharding.make_mesh() if mesh is None else mesh
    n = recipe.num_episodes if num_episodes is None else num_episodes
    seed = recipe.seed if seed is None else seed
    dataclasses.replace(recipe, num_episodes=n, seed=seed).check()
    chunk = chunk_episodes or n + val_episodes
    fn = jax.jit(make_chunk(env, recipe, mesh))
    num_chunks = -(-(n + val_episodes) // chunk)
    parts = [a for _, a in run_chunks(fn, seed, n, val_episodes, chunk, range(num_chunks))]
    whole = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    rows = n * recipe.episode_steps
    train = {k: v[:rows] for k, v in whole.items()}
    if not val_episodes:
        return train
    return train, {k: v[rows:rows + val_episodes * recipe.episode_steps] for k, v in whole.items()}


def _to_arrays(rec) -> dict[str, np.ndarray]:
    e, tt = rec['observations'].shape[:2]
    out = {k: np.asarray(v).reshape(e * tt, *v.shape[2:]).astype(np.float32) for k, v in rec.items()}
    terminals = np.zeros((e, tt), dtype=bool)
    terminals[:, -1] = True
    out['terminals'] = terminals.reshape(-1)
    return out
