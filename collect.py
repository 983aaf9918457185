"""Generate an OGBench-format dataset with MJX (NAME-v0.npz, NAME-v0-val.npz, NAME-v0.card.json).

Examples:
  python collect.py --dataset pointmaze-medium-navigate
  python collect.py --dataset pointmaze-giant-stitch --num-episodes 100 --out-dir /tmp/data
"""

import dataclasses
import sys
from typing import Optional

import tyro


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    """Generate a dataset from its card in datasets/<dataset>.json."""

    dataset: str = 'pointmaze-medium-navigate'
    """Dataset name, e.g. pointmaze-large-stitch (see datasets/*.json)."""
    num_episodes: Optional[int] = None
    """Episodes in the training file (default: the card's); the -val file gets a tenth more."""
    out_dir: str = 'datasets'
    """Output directory."""
    seed: Optional[int] = None
    """Seed (default: the card's)."""


def main(argv=None):
    cfg = tyro.cli(CollectConfig, args=argv)
    from mjx_gcrl import collect

    try:
        collect.write_dataset(cfg.dataset, cfg.out_dir, num_episodes=cfg.num_episodes, seed=cfg.seed)
    except ValueError as e:
        sys.exit(f'error: {e}')


if __name__ == '__main__':
    main()
