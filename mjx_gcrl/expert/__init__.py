"""The expert wing: the dataset experts the collector drives, and how the ant's is trained.

An expert is a function `expert(obs, direction) -> action` that moves the body along a
commanded unit xy direction; the collector and the oracle policy take one (`expert_for`).
- point: the direction itself (OGBench's point mass moves along its action);
- ant: the shipped PPO policy (`policy.cached_expert`), which sees the observation without xy;
- humanoid: none yet (`NOT_TRAINED`): humanoid datasets cannot be collected until one is trained.

Modules: `direction` (the open-floor training task), `ppo`, `train` (`python -m mjx_gcrl.expert`),
`maze_finetune` (`python -m mjx_gcrl.expert.maze_finetune`), `policy` (the shipped file's loader).
"""

from __future__ import annotations

from typing import Callable

from mjx_gcrl.expert.policy import cached_expert

EXPERTS = ('point', 'ant')
NOT_TRAINED = ('humanoid',)
"""Bodies whose env exists but whose dataset expert does not (collection is refused up front)."""


def check_expert(body: str):
    """Raise ValueError, with the reason, when `body` has no dataset expert (before a
    collection builds or writes anything)."""
    if body in NOT_TRAINED:
        raise ValueError(f'the {body} expert is not trained yet: {body}maze datasets need a locomotion policy '
                         f'expert(obs, direction) -> action that walks the {body} along a commanded direction '
                         f'(as mjx_gcrl/expert trains the ant\'s); experts exist for {", ".join(EXPERTS)}')
    if body not in EXPERTS:
        raise ValueError(f'no dataset expert for body {body!r}; available: {", ".join(EXPERTS)}')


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
    check_expert(body)
    if body == 'ant':
        return ant_expert()
    raise AssertionError(body)  # check_expert knows every body
