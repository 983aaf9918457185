"""The expert wing: the dataset experts the collector drives, and how the ant's is trained.

An expert is a function `expert(obs, direction) -> action` that moves the body along a
commanded unit xy direction; the collector and the oracle policy take one (`expert_for`).
- point: the direction itself (OGBench's point mass moves along its action);
- ant, humanoid: a PPO policy (`policy.cached_expert`) that sees the observation without xy,
  from $MJX_GCRL_<BODY>_EXPERT or the shipped mjx_gcrl/assets/<body>_expert.npz; a body
  whose file is missing is refused before a collection builds anything.

Modules: `direction` (the open-floor task), `ppo`, `train` (`python -m mjx_gcrl.expert`, the
ant), `humanoid` (the humanoid's task, `python -m mjx_gcrl.expert.humanoid`), `maze_finetune`
(`python -m mjx_gcrl.expert.maze_finetune`, the ant), `policy` (the weight files' loader).
"""

from __future__ import annotations

import os
from typing import Callable

from mjx_gcrl.expert.policy import TRAIN_COMMAND, cached_expert, expert_path

EXPERTS = ('point', 'ant', 'humanoid')
LEARNED = ('ant', 'humanoid')
"""Bodies whose expert is a trained policy file."""


def check_expert(body: str):
    """Raise ValueError, with the reason, when `body` has no dataset expert (before a
    collection builds or writes anything)."""
    if body not in EXPERTS:
        raise ValueError(f'no dataset expert for body {body!r}; available: {", ".join(EXPERTS)}')
    if body in LEARNED and not os.path.isfile(expert_path(body)):
        raise ValueError(f'no {body} expert at {expert_path(body)}: {body}maze datasets need a locomotion policy '
                         f'expert(obs, direction) -> action that walks the {body} along a commanded direction; '
                         f'train one with `{TRAIN_COMMAND[body]} --out DIR` and set MJX_GCRL_{body.upper()}_EXPERT='
                         f'DIR/{body}_expert.npz (or copy it to {expert_path(body)})')


def point_expert(obs, direction):
    """The point mass moves along the commanded direction itself."""
    del obs
    return direction


def learned_expert(body: str) -> Callable:
    """The policy file of `body` ($MJX_GCRL_<BODY>_EXPERT, else the shipped one) as an expert."""
    policy = cached_expert(body)
    return lambda obs, direction: policy(obs[..., 2:], direction)


def expert_for(body: str) -> Callable:
    """The dataset expert of `body`: `expert(obs, direction) -> action` (pure; jit/vmap it)."""
    if body == 'point':
        return point_expert
    check_expert(body)
    return learned_expert(body)
