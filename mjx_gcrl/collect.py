"""Offline dataset generation with the MJX env: vmap over episodes, lax.scan over time.

Recipes (OGBench's) are JSON cards in `datasets/<name>.json`; a user adds a dataset by
adding a card (or asks a card for another size with `num_episodes`). Output is OGBench's
file layout.

Episodes are collected in chunks of a fixed number of episodes by one compiled program,
each chunk written to disk as it finishes (mjx_gcrl.chunkstore), so a collection of any
size runs in bounded device and host memory and an interrupted one resumes from its last
finished chunk. Episode i of a split depends only on (seed, split, i) (`episode_keys`): a
dataset of N episodes is the first N episodes of any larger one with the same seed,
whatever the chunk size or the number of devices the chunk is split over
(mjx_gcrl.sharding).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import shutil
import signal
import threading
import time
from pathlib import Path
from typing import Callable, Literal

import jax
import jax.numpy as jnp
import numpy as np

from mjx_gcrl import chunkstore, data, sharding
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
        returns self. The episode length's limit on a device is `plan_chunks`'."""
        if self.body not in BODIES:
            raise ValueError(f'unknown body {self.body!r}; one of {", ".join(BODIES)}')
        if self.maze not in mazes.available_mazes():
            raise ValueError(f'unknown maze {self.maze!r}; one of {", ".join(mazes.available_mazes())} '
                             f'(a new maze is a file envs/<maze>.txt)')
        if self.kind not in KINDS:
            raise ValueError(f'unknown dataset kind {self.kind!r}; one of {", ".join(KINDS)}')
        _check_int('num_episodes', self.num_episodes, 1, 2 ** 31 - 1,
                   'a dataset needs at least one episode; episode indices are int32')
        _check_int('episode_steps', self.episode_steps, 2, 2 ** 31 - 1,
                   'an episode records at least one transition and its last observation')
        _check_int('seed', self.seed, 0, 2 ** 31 - 1, 'PRNGKey seeds here are non-negative int32')
        _check_int('stitch_steps', self.stitch_steps, 1, 2 ** 31 - 1, 'a stitch goal lies at least one BFS step away')
        _check_int('explore_every', self.explore_every, 1, 2 ** 31 - 1, 'a direction is held for at least one step')
        if isinstance(self.noise, bool) or not isinstance(self.noise, (int, float)) or not math.isfinite(self.noise) \
                or not 0 <= self.noise <= MAX_NOISE:
            raise ValueError(f'noise = {self.noise!r}: the action-noise std must be a number in [0, {MAX_NOISE:g}] '
                             f'(OGBench: 0.5 point, 0.2 ant, 1.0 explore)')
        return self


def _check_int(name, value, lo, hi, why):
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


def _wait(tree, poll_s: float = 0.01):
    """Block until every array of `tree` is computed, in short sleeps, so Ctrl-C is handled
    within `poll_s` where a blocking wait would hold it until the device is done."""
    leaves = [x for x in jax.tree.leaves(tree) if isinstance(x, jax.Array)]
    while not all(x.is_ready() for x in leaves):
        time.sleep(poll_s)
    return tree


@contextlib.contextmanager
def _sigterm_interrupts():
    """SIGTERM raises KeyboardInterrupt inside the block, as Ctrl-C does (main thread only)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    def handler(signum, frame):
        raise KeyboardInterrupt(f'signal {signum}')
    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def _chunks(fn, seed: int, n: int, n_val: int, chunk: int, todo):
    """Yields (c, arrays) for each chunk c of `todo`: chunk c + 1 is computing on the device
    while the caller writes chunk c, and only one chunk's arrays live on the device."""
    def launch(c):
        split, idx = schedule(n, n_val, chunk, c)
        return fn(np.int32(seed), split, idx)
    todo = list(todo)
    pending = launch(todo[0]) if todo else None
    for j, c in enumerate(todo):
        rec = sharding.to_host(_wait(pending))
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
    parts = [a for _, a in _chunks(fn, seed, n, val_episodes, chunk, range(num_chunks))]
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


checksum = data.checksum


# ----------------------------------------------------------------------------------------
# Chunk size from the device's memory

CHUNK_MEMORY_FRACTION = 0.5
"""Share of each device's memory (sharding.device_memory) one chunk may take."""
WORK_STATES = 32
"""Device memory of one episode's working set, in copies of its env State (the scan's
carry, the physics' and solver's temporaries)."""
CHUNK_MAX_BYTES = 2 ** 31
"""Most recorded bytes in one chunk: its host copy and its file stay this small (2 GiB)."""


@dataclasses.dataclass(frozen=True)
class ChunkPlan:
    """How a collection is chunked, and the figures the chunk size came from."""

    chunk_episodes: int
    num_chunks: int
    max_chunk: int
    """The most episodes per chunk the formula allows."""
    row_bytes: int
    """Recorded bytes per env step: float32 observations, actions, qpos, qvel."""
    state_bytes: int
    """Device bytes of one episode's env State."""
    episode_bytes: int
    """Device bytes per episode: 2 x steps x row_bytes (the scan's output, then the
    episode-major copy) + WORK_STATES x state_bytes."""
    device_bytes: int
    devices: int
    given: bool
    """chunk_episodes came from the caller (else from the formula)."""

    def describe(self) -> dict:
        return dict(dataclasses.asdict(self), formula=(
            'max_chunk = min(floor(CHUNK_MEMORY_FRACTION x device_bytes / episode_bytes) x devices, '
            'floor(CHUNK_MAX_BYTES / (steps x row_bytes))), a multiple of devices; chunk_episodes = the '
            'multiple of devices at or above episodes / ceil(episodes / max_chunk)'),
            CHUNK_MEMORY_FRACTION=CHUNK_MEMORY_FRACTION, WORK_STATES=WORK_STATES, CHUNK_MAX_BYTES=CHUNK_MAX_BYTES)


def _round_up(x: int, m: int) -> int:
    return -(-x // m) * m


def plan_chunks(env: MazeEnv, recipe: Recipe, episodes: int, devices: int = 1, chunk_episodes: int | None = None,
                device_bytes: int | None = None) -> ChunkPlan:
    """The chunk size for collecting `episodes` episodes over `devices` devices of
    `device_bytes` each (default: sharding.device_memory()): see ChunkPlan.describe. The
    chunks are balanced (the last one is not mostly padding). Raises ValueError before
    anything compiles if one episode per device does not fit (the episode length's limit
    on this device), or if a given `chunk_episodes` cannot fit its devices."""
    device_bytes = sharding.device_memory() if device_bytes is None else device_bytes
    steps = recipe.episode_steps
    row_bytes = 4 * (env.obs_dim + env.act_dim + env.mj_model.nq + env.mj_model.nv)
    state = jax.eval_shape(lambda k: env.reset_to(k, jnp.zeros(2), jnp.zeros(2)), jax.random.PRNGKey(0))
    state_bytes = int(sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(state)))
    episode_bytes = 2 * steps * row_bytes + WORK_STATES * state_bytes
    per_device = int(CHUNK_MEMORY_FRACTION * device_bytes) // episode_bytes
    if per_device < 1:
        longest = (int(CHUNK_MEMORY_FRACTION * device_bytes) - WORK_STATES * state_bytes) // (2 * row_bytes)
        raise ValueError(
            f'episode_steps = {steps}: one episode takes {episode_bytes / 2 ** 20:.1f} MiB of device memory '
            f'({row_bytes} B per step recorded twice + {WORK_STATES} x its {state_bytes} B env state), over the '
            f'{CHUNK_MEMORY_FRACTION:.0%} of the device\'s {device_bytes / 2 ** 30:.2f} GiB a chunk may take: '
            f'at most {max(longest, 0)} steps fit this device')
    cap = max(devices, CHUNK_MAX_BYTES // (steps * row_bytes) // devices * devices)
    max_chunk = min(per_device * devices, cap)
    if chunk_episodes is not None:
        _check_int('chunk_episodes', chunk_episodes, 1, 2 ** 31 - 1, 'a chunk holds whole episodes')
        need = -(-chunk_episodes // devices) * episode_bytes
        if need > device_bytes:
            raise ValueError(f'chunk_episodes = {chunk_episodes}: {-(-chunk_episodes // devices)} episodes per device '
                             f'take {need / 2 ** 30:.2f} GiB, more than the device\'s {device_bytes / 2 ** 30:.2f} GiB; '
                             f'at most {device_bytes // episode_bytes * devices} fit (the formula picks up to {max_chunk})')
        chunk = min(chunk_episodes, _round_up(episodes, devices))
    else:
        chunk = _round_up(-(-episodes // -(-episodes // max_chunk)), devices)
    return ChunkPlan(chunk_episodes=chunk, num_chunks=-(-episodes // chunk), max_chunk=max_chunk, row_bytes=row_bytes,
                     state_bytes=state_bytes, episode_bytes=episode_bytes, device_bytes=int(device_bytes),
                     devices=devices, given=chunk_episodes is not None)


# ----------------------------------------------------------------------------------------
# Writing a dataset: chunks to disk, resumable, then one .npz per split or shards

OUTPUTS = ('auto', 'npz', 'shards')
NPZ_MAX_HOST_FRACTION = 0.25
"""`output='auto'` writes one .npz per split up to this share of host memory, shards above:
`ogbench.utils.load_dataset` reads a whole .npz and holds about three copies of it (the
arrays, the float32 casts, next_observations and the rows without terminals)."""


def _stem_paths(out_dir: str, stem: str) -> dict[str, Path]:
    d = Path(out_dir)
    return dict(card=d / f'{stem}.card.json', npz=d / f'{stem}.npz', val_npz=d / f'{stem}-val.npz',
                index=d / f'{stem}{data.INDEX_SUFFIX}', val_index=d / f'{stem}-val{data.INDEX_SUFFIX}',
                shards=d / f'{stem}.shards', partial=chunkstore.partial_dir(d, stem))


def dataset_path(out_dir: str, name: str) -> Path | None:
    """The training file of dataset `name` in out_dir: NAME-v0.npz, else its shard index, else None."""
    p = _stem_paths(out_dir, file_stem(name))
    return next((x for x in (p['npz'], p['index']) if x.is_file()), None)


def _write_json(path: Path, obj) -> None:
    tmp = path.parent / f'.{path.name}.tmp{os.getpid()}'
    with open(tmp, 'w') as f:
        json.dump(obj, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_dataset(name: str, out_dir: str = DATASETS_DIR, num_episodes: int | None = None,
                  seed: int | None = None, recipe: Recipe | None = None, log=print, devices: int = 0,
                  chunk_episodes: int | None = None, output: str = 'auto', resume: bool = True,
                  progress: bool = False, device_bytes: int | None = None) -> dict:
    """Generate NAME-v0.npz and NAME-v0-val.npz (or, with `output='shards'`, or 'auto' above
    NPZ_MAX_HOST_FRACTION of host memory, their shards and NAME-v0[-val].index.json) and
    NAME-v0.card.json in out_dir, with the episodes split over the first `devices` devices
    (0: all), in chunks of `chunk_episodes` (default: `plan_chunks`' formula).

    Each chunk is on disk as soon as it is collected (NAME-v0.partial/, mjx_gcrl.chunkstore);
    with `resume`, a partial collection found there with the same settings continues (a
    chunk size left to the formula takes the partial's), one with other settings is refused.
    The card records the recipe, the seed and key scheme, the chunking, every file's (and
    shard's) checksum and the MJX solver budget."""
    t_start = time.perf_counter()
    recipe = recipe or load_recipe(name)
    n = recipe.num_episodes if num_episodes is None else num_episodes
    seed = recipe.seed if seed is None else seed
    recipe = dataclasses.replace(recipe, num_episodes=n, seed=seed).check()
    if output not in OUTPUTS:
        raise ValueError(f'output = {output!r}; one of {", ".join(OUTPUTS)}')
    n_val = max(1, n // 10)
    stem = file_stem(name)
    paths = _stem_paths(out_dir, stem)
    if not resume and paths['partial'].exists():
        shutil.rmtree(paths['partial'])
    old = chunkstore.read_manifest(paths['partial'])
    env = make_env(EnvConfig(body=recipe.body, maze=recipe.maze))
    mesh = sharding.make_mesh(devices)
    adopt = old is not None and chunk_episodes is None and isinstance(old.get('chunk_episodes'), int)
    plan = plan_chunks(env, recipe, n + n_val, mesh.size, old['chunk_episodes'] if adopt else chunk_episodes,
                       device_bytes)
    chunk, steps = plan.chunk_episodes, recipe.episode_steps
    if output == 'auto':
        output = 'shards' if n * steps * (plan.row_bytes + 1) > NPZ_MAX_HOST_FRACTION * sharding.host_memory() else 'npz'
    solver = dict(iterations=int(env.mj_model.opt.iterations), ls_iterations=int(env.mj_model.opt.ls_iterations))
    manifest = dict(name=stem, recipe=dataclasses.asdict(recipe), num_episodes=n, val_episodes=n_val, seed=seed,
                    keys=KEYS, chunk_episodes=chunk, solver=solver)
    store = chunkstore.ChunkStore(paths['partial'], manifest)
    chunk_rows = chunk * steps
    done = store.done(plan.num_chunks, chunk_rows, log)
    todo = [c for c in range(plan.num_chunks) if c not in done]
    source = "the partial collection's" if adopt else 'given' if plan.given else 'from device memory'
    if done:
        log(f'resuming {paths["partial"]}: {len(done)} of {plan.num_chunks} chunks done')
    log(f'{stem}: {n} + {n_val} (val) episodes x {steps} steps in {plan.num_chunks} chunk(s) of {chunk} episodes '
        f'on {mesh.size} device(s) ({source}), writing {output}')

    t_setup = time.perf_counter()
    total = n + n_val
    real = lambda c: min(chunk, total - c * chunk)  # noqa: E731 (the last chunk's padding is not counted)
    bar = _progress_bar(progress, total, sum(real(c) for c in done))
    try:
        with _sigterm_interrupts():
            fn = jax.jit(make_chunk(env, recipe, mesh))
            if todo:  # compiled ahead of the first chunk, so its time is known apart
                fn = fn.lower(np.int32(seed), *schedule(n, n_val, chunk, todo[0])).compile()
            t0 = time.perf_counter()
            if todo:
                log(f'compiled the chunk program in {t0 - t_setup:.1f} s')
            for c, arrays in _chunks(fn, seed, n, n_val, chunk, todo):
                store.put(c, arrays)
                if bar is not None:
                    bar.update(real(c))
                    rate = (bar.n - bar.initial) * steps / max(time.perf_counter() - t0, 1e-9)
                    bar.set_postfix_str(f'{rate:,.0f} transitions/s', refresh=False)
    except KeyboardInterrupt:
        bar and bar.close()
        on_disk = len(list(store.dir.glob('chunk-*.sha256')))
        log(f'interrupted: {on_disk} of {plan.num_chunks} chunks are on disk in {paths["partial"]}; '
            f'continue with: python collect.py --resume {Path(out_dir) / stem}')
        raise
    bar and bar.close()
    t_finish = time.perf_counter()

    card = dict(name=stem, recipe=dataclasses.asdict(recipe), num_episodes=n, val_episodes=n_val, seed=seed,
                keys=KEYS, solver=solver, output=output,
                chunking=dict(plan.describe(), collected_chunks=len(todo), adopted=adopt), files={})
    ranges = dict(train=(0, n * steps), val=(n * steps, (n + n_val) * steps))
    shapes = {k: [None, *v[0][1:]] for k, v in data.npz_members(store.npz(0)).items()}
    for split, count, npz, index in (('train', n, paths['npz'], paths['index']),
                                     ('val', n_val, paths['val_npz'], paths['val_index'])):
        rows = ranges[split][1] - ranges[split][0]
        file_shapes = {k: [rows, *v[1:]] for k, v in shapes.items()}
        if output == 'npz':
            digest = chunkstore.finish_npz(store, ranges[split], chunk_rows, npz)
            index.unlink(missing_ok=True)
            card['files'][npz.name] = dict(episodes=count, transitions=rows, sha256=digest, shapes=file_shapes)
            log(f'wrote {npz}: {count} episodes, {rows} transitions')
        else:
            idx = chunkstore.finish_shards(store, ranges[split], chunk_rows, steps, paths['shards'], split, index,
                                           dict(name=stem, shapes=file_shapes))
            npz.unlink(missing_ok=True)
            card['files'][index.name] = dict(episodes=count, transitions=rows, sha256=idx['sha256'],
                                             shapes=file_shapes, shards=idx['shards'])
            log(f'wrote {index} and {len(idx["shards"])} shard(s) in {paths["shards"]}: {count} episodes, '
                f'{rows} transitions')
    if output == 'npz' and paths['shards'].is_dir():
        shutil.rmtree(paths['shards'])
    now = time.perf_counter()
    card['timing'] = dict(setup_s=round(t_setup - t_start, 2), compile_s=round(t0 - t_setup, 2),
                          collect_s=round(t_finish - t0, 2), finish_s=round(now - t_finish, 2))
    card['seconds'] = round(now - t_start, 2)
    _write_json(paths['card'], card)
    store.remove()
    log(f'generated {n + n_val} episodes in {card["seconds"]:.1f} s ({card["timing"]["compile_s"]:.1f} s compiling, '
        f'{card["timing"]["collect_s"]:.1f} s collecting {len(todo)} chunk(s), {card["timing"]["finish_s"]:.1f} s '
        'writing the files)')
    return card


def _progress_bar(enabled: bool, total: int, initial: int):
    if not enabled:
        return None
    from tqdm import tqdm
    return tqdm(total=total, initial=initial, unit='ep', dynamic_ncols=True, smoothing=0.1)
