"""Value-function maps (the paper's Figures 1 and 5): V(s, g) over the maze for a fixed goal.

Point mazes only (the observation is the xy position). The grid is evaluated in one
jitted, vmapped call; matplotlib is needed only to draw (`pip install -e ".[plots]"`).

A run's maps can be kept as a small file of grids (`save_value_grids`: every task's goal,
seed 0; `eval.py --value-maps` and `bench/protocol.py --value-maps` write them), and runs'
files drawn side by side, one column per run, one row per task:

  python -m mjx_gcrl.plots HIQL.npz PI_HIQL.npz --out docs/value_maps.png [--tasks 1 3]
"""

from __future__ import annotations

import argparse
import io
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from mjx_gcrl.env.mazes import MAZE_UNIT, OFFSET, Maze


def grid_xy(maze: Maze, per_cell: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Cell-centred sample points over the whole layout: xs [W*per_cell], ys [H*per_cell]."""
    h, w = maze.shape
    step = MAZE_UNIT / per_cell
    xs = -OFFSET - MAZE_UNIT / 2 + step * (np.arange(w * per_cell) + 0.5)
    ys = -OFFSET - MAZE_UNIT / 2 + step * (np.arange(h * per_cell) + 0.5)
    return xs, ys


@jax.jit
def _values(agent, pts, goals):
    """[G, P] mean-over-heads V(pts, goal) for each of goals [G, 2]."""
    def one(goal):
        return agent._value(agent.params['value'], pts, jnp.broadcast_to(goal, pts.shape)).mean(0)
    return jax.vmap(one)(goals)


def value_maps(agent, maze: Maze, goals, per_cell: int = 8) -> np.ndarray:
    """[G, H*per_cell, W*per_cell] mean-over-heads value of every grid point for each goal
    of goals [G, 2], in one call; NaN in walls."""
    xs, ys = grid_xy(maze, per_cell)
    xx, yy = np.meshgrid(xs, ys)
    pts = jnp.asarray(np.stack([xx.ravel(), yy.ravel()], -1), jnp.float32)
    v = np.asarray(_values(agent, pts, jnp.asarray(np.reshape(goals, (-1, 2)), jnp.float32)))
    v = v.reshape((-1,) + xx.shape)
    wall = maze.grid[np.floor((yy + OFFSET + MAZE_UNIT / 2) / MAZE_UNIT).astype(int),
                     np.floor((xx + OFFSET + MAZE_UNIT / 2) / MAZE_UNIT).astype(int)]
    return np.where(wall, np.nan, v)


def value_map(agent, maze: Maze, goal_xy, per_cell: int = 8) -> np.ndarray:
    """[H*per_cell, W*per_cell] mean-over-heads value of every grid point for goal_xy; NaN in walls."""
    return value_maps(agent, maze, np.asarray(goal_xy)[None], per_cell)[0]


GRID_KEYS = ('values', 'xs', 'ys', 'goals', 'label', 'maze')


def save_value_grids(path: str, agent, maze: Maze, goals, label: str, per_cell: int = 8) -> str:
    """One run's maps for every goal of goals [T, 2] (its tasks), written atomically as a
    small .npz (values [T, H, W], xs, ys, goals, label, maze) for `draw_value_maps`."""
    from mjx_gcrl.datafiles import atomic_write

    xs, ys = grid_xy(maze, per_cell)
    buf = io.BytesIO()
    np.savez_compressed(buf, values=value_maps(agent, maze, goals, per_cell).astype(np.float32), xs=xs, ys=ys,
                        goals=np.asarray(goals, np.float32), label=np.array(label), maze=np.array(maze.name))
    atomic_write(path, buf.getvalue())
    return path


def load_value_grids(path: str) -> dict:
    """A `save_value_grids` file, checked; ValueError naming the file otherwise."""
    try:
        with np.load(path, allow_pickle=False) as f:
            got = {k: f[k] for k in f.files}
    except (OSError, ValueError, EOFError) as e:
        raise ValueError(f'{path}: not a value-maps file ({e})') from e
    missing = [k for k in GRID_KEYS if k not in got]
    if missing:
        raise ValueError(f'{path}: not a value-maps file (no {", ".join(missing)}); eval.py --value-maps writes them')
    v = got['values']
    if v.ndim != 3 or v.shape[1:] != (len(got['ys']), len(got['xs'])) or len(got['goals']) != len(v):
        raise ValueError(f'{path}: values {v.shape} do not match its grid ({len(got["ys"])} x {len(got["xs"])}) '
                         f'and {len(got["goals"])} goals')
    got['label'], got['maze'] = str(got['label']), str(got['maze'])
    return got


def draw_value_maps(paths, out: str, tasks=(1,)) -> str:
    """Runs' value maps side by side (the paper's Figure 1): one column per file, one row per
    task (1-based), each panel with its own colour scale and the goal as a red star."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    from mjx_gcrl.datafiles import atomic_file

    grids = [load_value_grids(p) for p in paths]
    if len({g['maze'] for g in grids}) > 1:
        raise ValueError('value maps of different mazes: ' + ', '.join(f'{p} ({g["maze"]})' for p, g in zip(paths, grids)))
    for p, g in zip(paths, grids):
        bad = [t for t in tasks if not 1 <= t <= len(g['values'])]
        if bad:
            raise ValueError(f'{p} has tasks 1-{len(g["values"])}, not {bad}')
    xs, ys = grids[0]['xs'], grids[0]['ys']
    cells_w, cells_h = (xs[-1] - xs[0]) / MAZE_UNIT + 1, (ys[-1] - ys[0]) / MAZE_UNIT + 1
    w, h = 1 + 0.5 * cells_w, 0.5 * cells_h + 0.4  # half an inch a cell, a colour bar and a title
    fig, axes = plt.subplots(len(tasks), len(grids), figsize=(w * len(grids), h * len(tasks)), squeeze=False)
    for r, t in enumerate(tasks):
        for c, g in enumerate(grids):
            ax, v = axes[r][c], g['values'][t - 1]
            im = ax.imshow(v, origin='lower', extent=(xs[0], xs[-1], ys[0], ys[-1]), cmap='viridis')
            ax.contour(xs, ys, v, levels=15, colors='white', linewidths=0.5)
            ax.plot(*g['goals'][t - 1], marker='*', color='red', markersize=14)
            ax.set_title(f'{g["label"]}: task {t}')
            ax.set_xticks([]), ax.set_yticks([])
            fig.colorbar(im, ax=ax, fraction=0.04)
    buf = io.BytesIO()
    fig.savefig(buf, format='png', dpi=100, bbox_inches='tight')
    plt.close(fig)
    with atomic_file(out) as f:
        f.write(buf.getvalue())
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('files', nargs='+', help="value-maps files (eval.py --value-maps: RUN/value-maps-STEP.npz)")
    p.add_argument('--out', required=True, help='the PNG to write')
    p.add_argument('--tasks', nargs='+', type=int, default=[1], help='tasks to draw, one row each (1-5)')
    a = p.parse_args(argv)
    for f in a.files:
        if not os.path.isfile(f):
            sys.exit(f'error: {f}: no such file')
    try:
        print(draw_value_maps(a.files, a.out, tuple(a.tasks)))
    except ValueError as e:
        sys.exit(f'error: {e}')


if __name__ == '__main__':
    main()
