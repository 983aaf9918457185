"""Maze layouts as data: parsing `envs/<name>.txt` and the tables every other module needs.

A layout file is a block of `#` (wall) and `.` (free) characters, one row per line, row
i counted from the top, plus `taskN: i j -> i j` lines and, for teleport mazes,
`teleport_in:` / `teleport_out:` / `teleport_radius:` lines. `#` starts a comment when it
is followed by a space. Adding a maze means adding a file.

Geometry follows OGBench's locomaze: cell (i, j) has its centre at
x = 4 j - 4, y = 4 i - 4 and spans +-2 around it.
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections import deque

import jax.numpy as jnp
import numpy as np

MAZE_UNIT = 4.0
MAZE_HEIGHT = 0.5
OFFSET = 4.0
ENVS_DIR = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), 'envs')
UNREACHABLE = 10**6


class MazeError(ValueError):
    """A layout file is missing or malformed."""


@dataclasses.dataclass(frozen=True, eq=False)
class Maze:
    """A parsed layout with its precomputed tables (numpy; `tables()` gives jax arrays).

    Attributes:
      name: layout name (the file stem).
      grid: [H, W] bool, True on wall cells.
      tasks: [T, 2, 2] int, (init_ij, goal_ij) per evaluation task.
      free_ij: [F, 2] int, free cells in row-major order.
      cell_index: [H, W] int, index into `free_ij` or -1 on walls.
      dist: [F, F] int, BFS (4-neighbour) distance between free cells; UNREACHABLE if none.
      vertex: [F] bool, free cells that are not straight hallway cells.
      teleport_in / teleport_out: [K, 2] cell indices (empty when the maze has none).
      teleport_radius: the teleport radius (inbound trigger distance is 1.5x this).
      walls: [B, 4] float, merged wall rectangles (x_min, y_min, x_max, y_max).
    """

    name: str
    grid: np.ndarray
    tasks: np.ndarray
    free_ij: np.ndarray
    cell_index: np.ndarray
    dist: np.ndarray
    vertex: np.ndarray
    teleport_in: np.ndarray
    teleport_out: np.ndarray
    teleport_radius: float
    walls: np.ndarray

    @property
    def shape(self):
        return self.grid.shape

    @property
    def num_free(self):
        return len(self.free_ij)

    @property
    def has_teleport(self):
        return len(self.teleport_in) > 0

    def ij_to_xy(self, ij):
        ij = np.asarray(ij, dtype=np.float64)
        return np.stack([ij[..., 1] * MAZE_UNIT - OFFSET, ij[..., 0] * MAZE_UNIT - OFFSET], -1)

    def wall_cells_ij(self):
        return np.argwhere(self.grid)


def available_mazes(envs_dir: str = ENVS_DIR) -> list[str]:
    if not os.path.isdir(envs_dir):
        return []
    return sorted(f[:-4] for f in os.listdir(envs_dir) if f.endswith('.txt'))


def _strip_comment(line: str) -> str:
    # '#' begins a comment only when it is followed by a space (map rows are made of '#').
    m = re.search(r'#\s', line)
    if m and m.start() == 0:
        return ''
    return line.rstrip()


def _parse_pairs(text: str, where: str) -> list[tuple[int, int]]:
    out = []
    for part in text.split(','):
        nums = part.split()
        if len(nums) != 2:
            raise MazeError(f'{where}: expected "i j" pairs separated by commas, got {text!r}')
        out.append((int(nums[0]), int(nums[1])))
    return out


def parse_maze(text: str, name: str = '<string>') -> Maze:
    rows, tasks = [], {}
    tele_in, tele_out, tele_r = [], [], 1.0
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = _strip_comment(raw)
        if not line.strip():
            continue
        where = f'{name}:{lineno}'
        if set(line.strip()) <= {'#', '.'}:
            rows.append(line.strip())
            continue
        key, sep, value = line.partition(':')
        if not sep:
            raise MazeError(f'{where}: cannot read line {raw!r} (expected a map row of "#"/"." or "key: value")')
        key = key.strip()
        if re.fullmatch(r'task\d+', key):
            m = re.fullmatch(r'\s*(\d+)\s+(\d+)\s*->\s*(\d+)\s+(\d+)\s*', value)
            if not m:
                raise MazeError(f'{where}: a task reads "taskN: i j -> i j", got {raw!r}')
            a, b, c, d = map(int, m.groups())
            tasks[int(key[4:])] = ((a, b), (c, d))
        elif key == 'teleport_in':
            tele_in = _parse_pairs(value, where)
        elif key == 'teleport_out':
            tele_out = _parse_pairs(value, where)
        elif key == 'teleport_radius':
            tele_r = float(value)
        else:
            raise MazeError(f'{where}: unknown key {key!r} (taskN, teleport_in, teleport_out, teleport_radius)')
    if not rows:
        raise MazeError(f'{name}: no map rows found')
    if len({len(r) for r in rows}) != 1:
        raise MazeError(f'{name}: map rows have different lengths {sorted({len(r) for r in rows})}')
    grid = np.array([[c == '#' for c in r] for r in rows], dtype=bool)
    if not (grid[0].all() and grid[-1].all() and grid[:, 0].all() and grid[:, -1].all()):
        raise MazeError(f'{name}: the map must be enclosed by walls on every side')
    if not tasks:
        raise MazeError(f'{name}: no evaluation tasks (add lines like "task1: 1 1 -> 6 6")')
    if sorted(tasks) != list(range(1, len(tasks) + 1)):
        raise MazeError(f'{name}: tasks must be numbered task1..taskN, got {sorted(tasks)}')
    task_arr = np.array([tasks[k] for k in sorted(tasks)], dtype=np.int32)
    for k, (a, b) in enumerate(task_arr, 1):
        for ij in (a, b):
            if not (0 <= ij[0] < grid.shape[0] and 0 <= ij[1] < grid.shape[1]) or grid[ij[0], ij[1]]:
                raise MazeError(f'{name}: task{k} uses cell {tuple(ij)}, which is not a free cell')
    if bool(tele_in) != bool(tele_out):
        raise MazeError(f'{name}: teleport_in and teleport_out must be given together')
    for ij in tele_in + tele_out:
        if grid[ij]:
            raise MazeError(f'{name}: teleport cell {ij} is a wall')
    return _build(name, grid, task_arr, np.array(tele_in, np.int32).reshape(-1, 2),
                  np.array(tele_out, np.int32).reshape(-1, 2), tele_r)


def _bfs_all_pairs(grid: np.ndarray, free_ij: np.ndarray, cell_index: np.ndarray) -> np.ndarray:
    n = len(free_ij)
    dist = np.full((n, n), UNREACHABLE, dtype=np.int32)
    h, w = grid.shape
    for s in range(n):
        dist[s, s] = 0
        q = deque([tuple(free_ij[s])])
        while q:
            i, j = q.popleft()
            d = dist[s, cell_index[i, j]]
            for di, dj in ((-1, 0), (0, -1), (1, 0), (0, 1)):
                ni, nj = i + di, j + dj
                if 0 <= ni < h and 0 <= nj < w and not grid[ni, nj]:
                    k = cell_index[ni, nj]
                    if dist[s, k] == UNREACHABLE:
                        dist[s, k] = d + 1
                        q.append((ni, nj))
    return dist


def _vertex_cells(grid: np.ndarray, free_ij: np.ndarray) -> np.ndarray:
    out = np.ones(len(free_ij), dtype=bool)
    for k, (i, j) in enumerate(free_ij):
        vert_free = not grid[i - 1, j] and not grid[i + 1, j]
        horz_free = not grid[i, j - 1] and not grid[i, j + 1]
        vert_wall = grid[i - 1, j] and grid[i + 1, j]
        horz_wall = grid[i, j - 1] and grid[i, j + 1]
        if (vert_free and horz_wall) or (horz_free and vert_wall):
            out[k] = False
    return out


def merge_walls(grid: np.ndarray) -> np.ndarray:
    """Cover the wall cells with few axis-aligned rectangles, exactly (no overlap, no gap).

    Greedy: take the first uncovered wall cell in row-major order, extend it right as far
    as wall cells go, then down while the whole row segment is uncovered wall.
    Returns [B, 4] cell-index rectangles (i0, j0, i1, j1), inclusive.
    """
    covered = np.zeros_like(grid)
    rects = []
    h, w = grid.shape
    for i in range(h):
        for j in range(w):
            if not grid[i, j] or covered[i, j]:
                continue
            j1 = j
            while j1 + 1 < w and grid[i, j1 + 1] and not covered[i, j1 + 1]:
                j1 += 1
            i1 = i
            while i1 + 1 < h and grid[i1 + 1, j:j1 + 1].all() and not covered[i1 + 1, j:j1 + 1].any():
                i1 += 1
            covered[i:i1 + 1, j:j1 + 1] = True
            rects.append((i, j, i1, j1))
    return np.array(rects, dtype=np.int32).reshape(-1, 4)


def _build(name, grid, tasks, tele_in, tele_out, tele_r) -> Maze:
    free_ij = np.argwhere(~grid).astype(np.int32)
    cell_index = -np.ones(grid.shape, dtype=np.int32)
    cell_index[free_ij[:, 0], free_ij[:, 1]] = np.arange(len(free_ij))
    rects = merge_walls(grid)
    half = MAZE_UNIT / 2
    walls = np.stack([rects[:, 1] * MAZE_UNIT - OFFSET - half, rects[:, 0] * MAZE_UNIT - OFFSET - half,
                      rects[:, 3] * MAZE_UNIT - OFFSET + half, rects[:, 2] * MAZE_UNIT - OFFSET + half], -1)
    return Maze(name=name, grid=grid, tasks=tasks, free_ij=free_ij, cell_index=cell_index,
                dist=_bfs_all_pairs(grid, free_ij, cell_index), vertex=_vertex_cells(grid, free_ij),
                teleport_in=tele_in, teleport_out=tele_out, teleport_radius=float(tele_r),
                walls=walls.astype(np.float64))


def load_maze(name: str, envs_dir: str = ENVS_DIR) -> Maze:
    path = os.path.join(envs_dir, f'{name}.txt')
    if not os.path.isfile(path):
        raise MazeError(f'unknown maze {name!r}; available: {", ".join(available_mazes(envs_dir)) or "none"} '
                        f'(add a layout file {path} to define a new one)')
    with open(path) as f:
        return parse_maze(f.read(), name)


# ----------------------------------------------------------------------------------------
# Device-side helpers (pure jax; take a MazeTables pytree so they can live inside jit).


@dataclasses.dataclass(frozen=True)
class MazeTables:
    """The jax arrays of a Maze, for use inside compiled code."""

    grid: jnp.ndarray
    cell_index: jnp.ndarray
    free_xy: jnp.ndarray
    dist: jnp.ndarray
    vertex: jnp.ndarray
    walls: jnp.ndarray


def tables(maze: Maze) -> MazeTables:
    return MazeTables(grid=jnp.asarray(maze.grid), cell_index=jnp.asarray(maze.cell_index),
                      free_xy=jnp.asarray(maze.ij_to_xy(maze.free_ij), jnp.float32),
                      dist=jnp.asarray(maze.dist), vertex=jnp.asarray(maze.vertex),
                      walls=jnp.asarray(maze.walls, jnp.float32))


def xy_to_ij(xy):
    """OGBench's xy -> cell rule (floor((v + 4 + 2) / 4)), elementwise over leading axes."""
    i = jnp.floor((xy[..., 1] + OFFSET + 0.5 * MAZE_UNIT) / MAZE_UNIT).astype(jnp.int32)
    j = jnp.floor((xy[..., 0] + OFFSET + 0.5 * MAZE_UNIT) / MAZE_UNIT).astype(jnp.int32)
    return jnp.stack([i, j], -1)


def ij_to_xy(ij):
    ij = jnp.asarray(ij)
    return jnp.stack([ij[..., 1] * MAZE_UNIT - OFFSET, ij[..., 0] * MAZE_UNIT - OFFSET], -1).astype(jnp.float32)


def cell_of(t: MazeTables, xy):
    """Free-cell index of the cell containing xy (clipped into the grid); -1 inside walls."""
    ij = xy_to_ij(xy)
    i = jnp.clip(ij[..., 0], 0, t.grid.shape[0] - 1)
    j = jnp.clip(ij[..., 1], 0, t.grid.shape[1] - 1)
    return t.cell_index[i, j]


def oracle_subgoal(t: MazeTables, xy, goal_cell):
    """OGBench's oracle: the neighbour cell (up, left, down, right) with the smallest BFS
    distance to the goal cell, strictly smaller than the current cell's; else the current
    cell. Returns the subgoal's centre xy. Works on a single xy (vmap for batches)."""
    ij = xy_to_ij(xy)
    h, w = t.grid.shape
    cur = t.cell_index[jnp.clip(ij[0], 0, h - 1), jnp.clip(ij[1], 0, w - 1)]
    # A point inside a wall (cannot happen with contacts, but be total): distance "infinite".
    best_d = jnp.where(cur >= 0, t.dist[jnp.maximum(cur, 0), goal_cell], UNREACHABLE + 1)
    best_ij = ij
    for di, dj in ((-1, 0), (0, -1), (1, 0), (0, 1)):
        ni, nj = ij[0] + di, ij[1] + dj
        inside = (ni >= 0) & (ni < h) & (nj >= 0) & (nj < w)
        k = t.cell_index[jnp.clip(ni, 0, h - 1), jnp.clip(nj, 0, w - 1)]
        d = jnp.where(inside & (k >= 0), t.dist[jnp.maximum(k, 0), goal_cell], UNREACHABLE + 2)
        better = d < best_d
        best_d = jnp.where(better, d, best_d)
        best_ij = jnp.where(better, jnp.stack([ni, nj]), best_ij)
    return ij_to_xy(best_ij)


def wall_distance(walls, xy):
    """Euclidean distance from xy [..., 2] to the nearest wall rectangle (0 inside a wall)."""
    lo, hi = walls[:, :2], walls[:, 2:]
    p = xy[..., None, :]
    d = jnp.maximum(jnp.maximum(lo - p, p - hi), 0.0)
    return jnp.sqrt(jnp.min(jnp.sum(d * d, -1), -1))
