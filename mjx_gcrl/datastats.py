"""What a maze dataset holds, in numbers, and whether two datasets of one recipe look alike.

  python -m mjx_gcrl.datastats FILE.npz                       # one file's statistics
  python -m mjx_gcrl.datastats OURS.npz THEIRS.npz            # side by side, with the differences' significance
  python -m mjx_gcrl.datastats A.npz B.npz --maze medium --permutations 500 --out stats.md

Works on any OGBench-format maze file (ours, or one written by OGBench's own generator):
only the first two observation dimensions (the agent's xy, first for every body), the
actions and the terminals are read. The maze comes from the file's name (its dataset card)
unless --maze names it.

Per file: episodes and their lengths; the free cells visited; per episode, the mean step
length |xy[t+1] - xy[t]| (steps across an episode boundary are never counted), the mean
action norm, the fraction of action components at the +-1 clip, the net displacement
|xy[last] - xy[0]|, the path length, the distinct cells visited and the jumps (steps
longer than a quarter cell: teleports); and how far the episodes'
start cells are from uniform over the free cells (total variation).

Two files: each per-episode statistic's means and their difference in standard errors
(z, Welch), and the total variation between the two files' cell occupancies (the share of
steps spent in each free cell) with a permutation p-value: the episodes of both files are
pooled and split at random into groups of the two files' sizes, so the null spread is that
of whole episodes (steps within an episode are strongly correlated; permuting single steps
would call any two collections different).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys

import jax.numpy as jnp
import numpy as np

from mjx_gcrl import collect, datafiles
from mjx_gcrl.env import mazes

# The per-episode statistics, in table order: (key, label).
EPISODE_STATS = (
    ('step', 'step length'),
    ('action_norm', 'action norm'),
    ('clipped', 'actions at the clip'),
    ('net', 'net displacement'),
    ('path', 'path length'),
    ('cells', 'distinct cells'),
    ('jumps', 'teleport jumps'),
)

# A step longer than this (a quarter cell) is a jump: a teleport. No body moves that far in
# one env step (the point at most 0.28).
JUMP = 1.0


@dataclasses.dataclass(frozen=True)
class Stats:
    """One file's statistics. `per_episode[key]` is [E] for each key of EPISODE_STATS;
    `occupancy` is [E, F]: each episode's steps in each free cell (steps inside walls, which
    contacts forbid, are counted in no cell)."""

    path: str
    maze: str
    lengths: np.ndarray
    per_episode: dict
    occupancy: np.ndarray
    start_cells: np.ndarray
    num_free: int

    @property
    def episodes(self) -> int:
        return len(self.lengths)

    @property
    def cells_visited(self) -> int:
        return int((self.occupancy.sum(0) > 0).sum())

    @property
    def start_tv_from_uniform(self) -> float:
        counts = np.bincount(self.start_cells[self.start_cells >= 0], minlength=self.num_free)
        return total_variation(counts, np.ones(self.num_free))


def total_variation(p, q) -> float:
    """Total variation between two count vectors, each normalised to sum 1."""
    p = np.asarray(p, np.float64)
    q = np.asarray(q, np.float64)
    return 0.5 * float(np.abs(p / p.sum() - q / q.sum()).sum())


def maze_of(path: str) -> str:
    """The maze of a dataset file, from its card (`.../pointmaze-medium-navigate-v0.npz` -> medium)."""
    name = datafiles.dataset_name(path)
    try:
        return collect.load_recipe(name).maze
    except ValueError as e:
        raise ValueError(f'{path}: cannot tell its maze from its name ({e}); name it with --maze') from None


def dataset_stats(path: str, maze: str | None = None) -> Stats:
    arrays = datafiles.load_npz(path)
    maze = maze or maze_of(path)
    m = mazes.load_maze(maze)
    xy = np.asarray(arrays['observations'][:, :2], np.float64)
    act = np.asarray(arrays['actions'], np.float64)
    cells = _cells(m, xy)
    bounds = np.stack(datafiles.episode_bounds(arrays['terminals']), 1)
    per = {k: np.zeros(len(bounds)) for k, _ in EPISODE_STATS}
    occupancy = np.zeros((len(bounds), m.num_free), np.int64)
    for e, (a, b) in enumerate(bounds):
        p = xy[a:b + 1]
        steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
        per['step'][e] = steps.mean()  # a validated episode has at least one step
        per['path'][e] = steps.sum()
        per['jumps'][e] = np.count_nonzero(steps > JUMP)
        per['net'][e] = np.linalg.norm(p[-1] - p[0])
        per['action_norm'][e] = np.linalg.norm(act[a:b + 1], axis=1).mean()
        per['clipped'][e] = np.mean(np.abs(act[a:b + 1]) >= 1.0 - 1e-6)
        c = cells[a:b + 1]
        occupancy[e] = np.bincount(c[c >= 0], minlength=m.num_free)
        per['cells'][e] = np.count_nonzero(occupancy[e])
    return Stats(path=str(path), maze=maze, lengths=bounds[:, 1] - bounds[:, 0] + 1, per_episode=per,
                 occupancy=occupancy, start_cells=cells[bounds[:, 0]], num_free=m.num_free)


def _cells(m: mazes.Maze, xy: np.ndarray) -> np.ndarray:
    """Free-cell index of each xy (OGBench's xy -> cell rule, `mazes.cell_of`); -1 inside walls."""
    return np.asarray(mazes.cell_of(mazes.tables(m), jnp.asarray(xy, jnp.float32)))


@dataclasses.dataclass(frozen=True)
class Comparison:
    """Two files side by side: z[key] of each per-episode statistic (A's mean minus B's, in
    standard errors of that difference), the occupancies' total variation and its
    permutation p-value, and the null's mean TV (what two random groups of these episodes
    differ by)."""

    a: Stats
    b: Stats
    z: dict
    occupancy_tv: float
    occupancy_p: float
    null_tv: float
    permutations: int


def welch_z(x: np.ndarray, y: np.ndarray) -> float:
    se = math.sqrt(x.var(ddof=1) / len(x) + y.var(ddof=1) / len(y)) if min(len(x), len(y)) > 1 else 0.0
    diff = float(x.mean() - y.mean())
    if se == 0.0:
        return 0.0 if diff == 0.0 else math.copysign(math.inf, diff)
    return diff / se


def compare(a: Stats, b: Stats, permutations: int = 200, seed: int = 0) -> Comparison:
    if a.maze != b.maze:
        raise ValueError(f'{a.path} is a {a.maze} maze dataset and {b.path} a {b.maze} one: '
                         f'occupancies of different mazes cannot be compared')
    if permutations < 1:
        raise ValueError(f'permutations = {permutations}: at least 1')
    z = {k: welch_z(a.per_episode[k], b.per_episode[k]) for k, _ in EPISODE_STATS}
    observed = total_variation(a.occupancy.sum(0), b.occupancy.sum(0))
    pooled = np.concatenate([a.occupancy, b.occupancy])
    total = pooled.sum(0)
    rng = np.random.default_rng(seed)
    null = np.empty(permutations)
    for k in range(permutations):
        pick = rng.permutation(len(pooled))[:a.episodes]
        part = pooled[pick].sum(0)
        null[k] = total_variation(part, total - part)
    # The observed split counts as one of the permutations (p is never 0).
    p = (1 + np.count_nonzero(null >= observed - 1e-12)) / (1 + permutations)
    return Comparison(a=a, b=b, z=z, occupancy_tv=observed, occupancy_p=float(p), null_tv=float(null.mean()),
                      permutations=permutations)


def _fmt(x: np.ndarray) -> str:
    return f'{x.mean():.4g} +- {x.std():.2g}'


def stats_table(stats: list[Stats], comparison: Comparison | None = None) -> str:
    """A markdown table: a column per file (mean +- std over its episodes), and for two files
    the difference's z and, for the occupancy, its TV and p-value."""
    head = ['statistic'] + [s.path for s in stats] + (['A - B'] if comparison else [])
    rows = [
        ['episodes'] + [f'{s.episodes:,}' for s in stats],
        ['steps per episode'] + [f'{s.lengths.min()}' if s.lengths.min() == s.lengths.max()
                                 else f'{s.lengths.min()}-{s.lengths.max()}' for s in stats],
        ['cells visited'] + [f'{s.cells_visited} of {s.num_free}' for s in stats],
        ['start cells: TV from uniform'] + [f'{s.start_tv_from_uniform:.3f}' for s in stats],
    ]
    if comparison:
        for r in rows:
            r.append('')
    for key, label in EPISODE_STATS:
        row = [f'{label} (per episode)'] + [_fmt(s.per_episode[key]) for s in stats]
        if comparison:
            row.append(f'z = {comparison.z[key]:+.2f}')
        rows.append(row)
    if comparison:
        c = comparison
        rows.append(['cell occupancy', '', '',
                     f'TV {c.occupancy_tv:.4f} (random halves: {c.null_tv:.4f}), p = {c.occupancy_p:.3f} '
                     f'({c.permutations} permutations)'])
    lines = ['| ' + ' | '.join(head) + ' |', '|' + '---|' * len(head)]
    lines += ['| ' + ' | '.join(r) + ' |' for r in rows]
    return '\n'.join(lines) + '\n'


def main(argv=None):
    p = argparse.ArgumentParser(prog='python -m mjx_gcrl.datastats', description=__doc__.split('\n\n')[0])
    p.add_argument('files', nargs='+', help='one .npz, or two to compare')
    p.add_argument('--maze', default=None, help="the layout (default: from each file's dataset card)")
    p.add_argument('--permutations', type=int, default=200, help='splits of the pooled episodes for the p-value')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--out', default=None, help='also write the table to this file (markdown)')
    a = p.parse_args(argv)
    if len(a.files) > 2:
        p.error(f'{len(a.files)} files: give one, or two to compare')
    try:
        stats = [dataset_stats(f, a.maze) for f in a.files]
        comparison = compare(*stats, permutations=a.permutations, seed=a.seed) if len(stats) == 2 else None
    except (ValueError, datafiles.DatasetError, mazes.MazeError) as e:
        sys.exit(f'error: {e}')
    text = stats_table(stats, comparison)
    print(text, end='')
    if a.out:
        datafiles.atomic_write(a.out, text)


if __name__ == '__main__':
    main()
