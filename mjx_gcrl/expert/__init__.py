"""The expert wing: the dataset experts the collector drives, and how the ant's is trained.

An expert is a function `expert(obs, direction) -> action` that moves the body along a
commanded unit xy direction; the collector and the oracle policy take one (`expert_for`).
- point: the direction itself (OGBench's point mass moves along its action);
- ant: the shipped PPO policy (`policy.cached_expert`), which sees the observation without xy.

Modules: `direction` (the open-floor training task), `ppo`, `train` (`python -m mjx_gcrl.expert`),
`maze_finetune` (`python -m mjx_gcrl.expert.maze_finetune`), `policy` (the shipped file's loader).
"""

from __future__ import annotations

from typing import Callable

from mjx_gcrl.expert.policy import cached_expert

EXPERTS = ('point', 'ant')


def point_expert(obs, direction):
    """The point mass moves along the commanded direction itself."""
    del obs
    return direction


def ant_expert() -> Callable:
    """The shipped ant policy (or the file $MJX_GCRL_ANT_EXPERT names) as an expert."""
    policy = cached_expert()
    return lambda obs, direction: policy(obs[..., 2:], direction)


def expert_for(body: str) -> Callable:
    """The dataset expert of `body`: `expert(obs, direction) -> action` (pure; jit/vmap it)."""
    if body == 'point':
        return point_expert
    if body == 'ant':
        return ant_expert()
    raise ValueError(f'no dataset expert for body {body!r}; available: {", ".join(EXPERTS)}')
