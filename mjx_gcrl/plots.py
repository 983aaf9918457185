"""Value-function maps (the paper's Figures 1 and 5): V(s, g) over the maze for a fixed goal.

Point mazes only (the observation is the xy position). The grid is evaluated in one
jitted, vmapped call; matplotlib is needed only to draw (`pip install -e ".[plots]"`).
"""

from __future__ import annotations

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


def value_map(agent, maze: Maze, goal_xy, per_cell: int = 8) -> np.ndarray:
    """[H*per_cell, W*per_cell] mean-over-heads value of every grid point for goal_xy; NaN in walls."""
    xs, ys = grid_xy(maze, per_cell)
    xx, yy = np.meshgrid(xs, ys)
    pts = jnp.asarray(np.stack([xx.ravel(), yy.ravel()], -1), jnp.float32)
    goal = jnp.broadcast_to(jnp.asarray(goal_xy, jnp.float32), pts.shape)
    v = np.asarray(jax.jit(lambda a, s, g: a._value(a.params['value'], s, g).mean(0))(agent, pts, goal))
    v = v.reshape(xx.shape)
    wall = maze.grid[np.floor((yy + OFFSET + MAZE_UNIT / 2) / MAZE_UNIT).astype(int),
                     np.floor((xx + OFFSET + MAZE_UNIT / 2) / MAZE_UNIT).astype(int)]
    return np.where(wall, np.nan, v)


def save_value_map(path: str, agent, maze: Maze, goal_xy, title: str = '', per_cell: int = 8) -> str:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    v = value_map(agent, maze, goal_xy, per_cell)
    xs, ys = grid_xy(maze, per_cell)
    fig, ax = plt.subplots(figsize=(1 + 0.5 * maze.shape[1], 0.5 * maze.shape[0]))
    im = ax.imshow(v, origin='lower', extent=(xs[0], xs[-1], ys[0], ys[-1]), cmap='viridis')
    ax.contour(xs, ys, v, levels=15, colors='white', linewidths=0.5)
    ax.plot(*np.asarray(goal_xy), marker='*', color='red', markersize=14)
    ax.set_title(title or f'{maze.name}: V(s, g)')
    fig.colorbar(im, ax=ax)
    fig.savefig(path, dpi=100, bbox_inches='tight')
    plt.close(fig)
    return path
