"""The env wing: maze layouts and tables (`mazes`), the physics MJX needs to agree with
MuJoCo's C engine (`physics`), what every maze env shares (`maze`), one file per body
(`point`, `ant`, `humanoid`), and the registry `make_env`. Imports nothing above it.
"""

from __future__ import annotations

from mjx_gcrl.env.ant import AntMazeEnv
from mjx_gcrl.env.humanoid import HumanoidMazeEnv
from mjx_gcrl.env.maze import EnvConfig, MazeEnv, State, env_name, parse_env_name
from mjx_gcrl.env.mazes import Maze
from mjx_gcrl.env.point import PointMazeEnv

ENVS: dict[str, type[MazeEnv]] = {'point': PointMazeEnv, 'ant': AntMazeEnv, 'humanoid': HumanoidMazeEnv}
BODIES = tuple(ENVS)

__all__ = ['AntMazeEnv', 'BODIES', 'ENVS', 'EnvConfig', 'HumanoidMazeEnv', 'MazeEnv', 'PointMazeEnv', 'State',
           'env_name', 'make_env', 'parse_env_name']


def make_env(cfg: EnvConfig | str = EnvConfig(), maze: Maze | None = None) -> MazeEnv:
    """The env for `cfg.body` (a maze of envs/<cfg.maze>.txt unless `maze` is given). `cfg`
    may also be a dataset or env name, e.g. 'humanoidmaze-medium-navigate' (the rest of the
    config at its defaults)."""
    if isinstance(cfg, str):
        body, layout, _ = parse_env_name(cfg if cfg.count('-') >= 2 else f'{cfg}-navigate')
        cfg = EnvConfig(body=body, maze=layout)
    if cfg.body not in ENVS:
        raise ValueError(f'unknown body {cfg.body!r}; available: {", ".join(BODIES)}')
    return ENVS[cfg.body](cfg, maze)
