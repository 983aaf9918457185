"""The env wing: maze layouts and tables (`mazes`), the physics MJX needs to agree with
MuJoCo's C engine (`physics`), what every maze env shares (`maze`), one file per body
(`point`, `ant`), and the registry `make_env`. Imports nothing above it.
"""

from __future__ import annotations

from mjx_gcrl.env.ant import AntMazeEnv
from mjx_gcrl.env.maze import EnvConfig, MazeEnv, State, env_name
from mjx_gcrl.env.mazes import Maze
from mjx_gcrl.env.point import PointMazeEnv

ENVS: dict[str, type[MazeEnv]] = {'point': PointMazeEnv, 'ant': AntMazeEnv}
BODIES = tuple(ENVS)

__all__ = ['AntMazeEnv', 'BODIES', 'ENVS', 'EnvConfig', 'MazeEnv', 'PointMazeEnv', 'State', 'env_name', 'make_env']


def make_env(cfg: EnvConfig = EnvConfig(), maze: Maze | None = None) -> MazeEnv:
    """The env for `cfg.body` (a maze of envs/<cfg.maze>.txt unless `maze` is given)."""
    if cfg.body not in ENVS:
        raise ValueError(f'unknown body {cfg.body!r}; available: {", ".join(BODIES)}')
    return ENVS[cfg.body](cfg, maze)
