"""Generate an OGBench-format dataset with MJX (NAME-v0.npz, NAME-v0-val.npz, NAME-v0.card.json).

Episodes are collected in chunks, each written to DIR/NAME-v0.partial/ as it finishes. An
interrupted collection (Ctrl-C, SIGTERM, a crash, kill -9) is RESUMED BY DEFAULT: running
the same command again, or `--resume DIR/NAME`, continues from its last finished chunk and
writes the same files as an uninterrupted run; a partial collection with other settings
is refused (`--fresh` discards it).

Examples:
  python collect.py --dataset pointmaze-medium-navigate
  python collect.py --dataset pointmaze-giant-stitch --num-episodes 100 --out-dir /tmp/data
  python collect.py --dataset pointmaze-medium-navigate --num-episodes 1000000 --output shards
  python collect.py --resume datasets/pointmaze-medium-navigate      # continue an interrupted one
  python collect.py --merge datasets/pointmaze-medium-navigate       # shards -> NAME-v0.npz, NAME-v0-val.npz
  python collect.py --shard datasets/antmaze-large-navigate --shard-episodes 100   # NAME-v0[-val].npz -> shards
"""

import dataclasses
import os
import sys
from typing import Literal, Optional

import tyro


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    """Generate a dataset from its card in datasets/<dataset>.json. A partial collection of the
    same card, seed and size found in --out-dir is resumed by default."""

    dataset: str = 'pointmaze-medium-navigate'
    """Dataset name, e.g. pointmaze-large-stitch (see datasets/*.json)."""
    num_episodes: Optional[int] = None
    """Episodes in the training file (default: the card's); the -val file gets a tenth more."""
    out_dir: str = 'datasets'
    """Output directory."""
    seed: Optional[int] = None
    """Seed (default: the card's)."""
    chunk_episodes: Optional[int] = None
    """Episodes per compiled chunk (default: from the device's memory, mjx_gcrl.collect_run.plan_chunks;
    a resumed collection keeps its own)."""
    output: Literal['auto', 'npz', 'shards'] = 'auto'
    """npz: one OGBench .npz per split; shards: NAME-v0.shards/ plus NAME-v0[-val].index.json;
    auto: npz up to a quarter of host memory, shards above."""
    devices: int = 0
    """Devices to split each chunk over (0: all visible)."""
    resume: Optional[str] = None
    """DIR/NAME of an interrupted collection to continue with its own settings (the same
    command with --dataset resumes by default too)."""
    fresh: bool = False
    """Discard a partial collection of this dataset in --out-dir and start over."""
    merge: Optional[str] = None
    """DIR/NAME of a sharded dataset: write its shards into DIR/NAME-v0.npz and -val.npz, then stop."""
    shard: Optional[str] = None
    """DIR/NAME of a dataset in .npz files (ours, or any in OGBench's format): write
    DIR/NAME-v0.npz and -val.npz (where it exists) as shards of --shard-episodes episodes with
    their indexes (for train.py --shard-rotation), then stop; the .npz files stay."""
    shard_episodes: int = 1000
    """Episodes per shard for --shard."""
    progress: bool = True
    """Show a progress bar (episodes, transitions/s, ETA)."""


def _merge(stem: str):
    from mjx_gcrl import collect, datafiles
    stem = os.path.join(os.path.dirname(stem), collect.file_stem(os.path.basename(stem)))
    for split in ('', '-val'):
        out = datafiles.merge_shards(f'{stem}{split}{datafiles.INDEX_SUFFIX}')
        print(f'wrote {out}')


def _shard(stem: str, shard_episodes: int):
    from mjx_gcrl import collect, datafiles
    stem = os.path.join(os.path.dirname(stem), collect.file_stem(os.path.basename(stem)))
    if not os.path.isfile(f'{stem}.npz'):
        raise ValueError(f'--shard: no {stem}.npz')
    for split in ('', '-val'):
        if os.path.isfile(f'{stem}{split}.npz'):
            index = datafiles.split_npz(f'{stem}{split}.npz', shard_episodes)
            print(f'wrote {index} and {len(datafiles.read_index(index)["shards"])} shard(s)')


def _resumed(cfg: CollectConfig):
    """The settings of the partial collection at cfg.resume: (config, its recipe)."""
    from mjx_gcrl import chunkstore, collect
    out_dir, name = os.path.split(os.path.normpath(cfg.resume))
    stem = collect.file_stem(name)
    manifest = chunkstore.read_manifest(chunkstore.partial_dir(out_dir or '.', stem))
    if manifest is None:
        raise ValueError(f'--resume {cfg.resume}: no partial collection there '
                         f'({chunkstore.partial_dir(out_dir or ".", stem)}/manifest.json is missing)')
    cfg = dataclasses.replace(cfg, dataset=stem, out_dir=out_dir or '.', num_episodes=manifest['num_episodes'],
                              seed=manifest['seed'], chunk_episodes=manifest['chunk_episodes'], fresh=False)
    return cfg, collect.recipe_from_card(dict(recipe=manifest['recipe']), f'{cfg.resume} (its manifest)')


def main(argv=None):
    cfg = tyro.cli(CollectConfig, args=argv)
    from mjx_gcrl import collect_run

    try:
        if cfg.merge:
            return _merge(cfg.merge)
        if cfg.shard:
            return _shard(cfg.shard, cfg.shard_episodes)
        recipe = None
        if cfg.resume:
            cfg, recipe = _resumed(cfg)
        collect_run.write_dataset(cfg.dataset, cfg.out_dir, num_episodes=cfg.num_episodes, seed=cfg.seed, recipe=recipe,
                              devices=cfg.devices, chunk_episodes=cfg.chunk_episodes, output=cfg.output,
                              resume=not cfg.fresh, progress=cfg.progress)
    except ValueError as e:
        sys.exit(f'error: {e}')
    except KeyboardInterrupt:
        sys.exit(130)


if __name__ == '__main__':
    main()
