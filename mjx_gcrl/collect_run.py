"""A collection run on the host: the chunk size from the device's memory, the chunks written
to disk as they finish (mjx_gcrl.chunkstore, resumable), then one OGBench .npz per split or
shards with an index, and the dataset card. The episodes themselves are mjx_gcrl.collect's.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mjx_gcrl import chunkstore, collect, datafiles, interrupts, sharding
from mjx_gcrl.env import EnvConfig, MazeEnv, make_env
from mjx_gcrl.expert import check_expert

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


def plan_chunks(env: MazeEnv, recipe: collect.Recipe, episodes: int, devices: int = 1, chunk_episodes: int | None = None,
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
        collect.check_int('chunk_episodes', chunk_episodes, 1, 2 ** 31 - 1, 'a chunk holds whole episodes')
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
                index=d / f'{stem}{datafiles.INDEX_SUFFIX}', val_index=d / f'{stem}-val{datafiles.INDEX_SUFFIX}',
                shards=d / f'{stem}.shards', partial=chunkstore.partial_dir(d, stem))


def dataset_path(out_dir: str, name: str) -> Path | None:
    """The training file of dataset `name` in out_dir: NAME-v0.npz, else its shard index, else None."""
    p = _stem_paths(out_dir, collect.file_stem(name))
    return next((x for x in (p['npz'], p['index']) if x.is_file()), None)


def write_dataset(name: str, out_dir: str = collect.DATASETS_DIR, num_episodes: int | None = None,
                  seed: int | None = None, recipe: collect.Recipe | None = None, log=print, devices: int = 0,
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
    recipe = recipe or collect.load_recipe(name)
    n = recipe.num_episodes if num_episodes is None else num_episodes
    seed = recipe.seed if seed is None else seed
    recipe = dataclasses.replace(recipe, num_episodes=n, seed=seed).check()
    check_expert(recipe.body)  # before anything is built or written
    if output not in OUTPUTS:
        raise ValueError(f'output = {output!r}; one of {", ".join(OUTPUTS)}')
    n_val = max(1, n // 10)
    stem = collect.file_stem(name)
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
                    keys=collect.KEYS, chunk_episodes=chunk, solver=solver)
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
        with interrupts.sigterm_interrupts():
            fn = jax.jit(collect.make_chunk(env, recipe, mesh))
            if todo:  # compiled ahead of the first chunk, so its time is known apart
                fn = fn.lower(np.int32(seed), *collect.schedule(n, n_val, chunk, todo[0])).compile()
            t0 = time.perf_counter()
            if todo:
                log(f'compiled the chunk program in {t0 - t_setup:.1f} s')
            for c, arrays in collect.run_chunks(fn, seed, n, n_val, chunk, todo):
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
                keys=collect.KEYS, solver=solver, output=output,
                chunking=dict(plan.describe(), collected_chunks=len(todo), adopted=adopt), files={})
    ranges = dict(train=(0, n * steps), val=(n * steps, (n + n_val) * steps))
    shapes = {k: [None, *v[0][1:]] for k, v in datafiles.npz_members(store.npz(0)).items()}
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
    with datafiles.atomic_file(paths['card'], 'w') as f:
        json.dump(card, f, indent=1)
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
