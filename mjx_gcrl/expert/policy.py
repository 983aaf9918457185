"""The experts' weight files: OGBench collects ant and humanoid data with a policy that
takes (observation without xy, direction); its weights are not public, so the project
trains its own with PPO (`python -m mjx_gcrl.expert`, `python -m mjx_gcrl.expert.humanoid`)
and ships them as mjx_gcrl/assets/<body>_expert.npz.

`load_expert(path, body)` returns a jit/vmap-friendly `policy(obs_without_xy, direction) ->
action` (the deterministic tanh(mean); the dataset recipe's noise is the collector's business).
"""

from __future__ import annotations

import json
import os
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from mjx_gcrl.datafiles import atomic_file
from mjx_gcrl.expert.direction import ACT_DIM, OBS_DIM
from mjx_gcrl.expert.ppo import Normalizer, TanhGaussianPolicy

ASSETS = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'assets')
ASSET_PATH = os.path.join(ASSETS, 'ant_expert.npz')
DIMS = {'ant': (OBS_DIM, ACT_DIM), 'humanoid': (69, 21)}
"""(policy input, action) sizes per body; the input is the observation without xy plus the direction."""
TRAIN_COMMAND = {'ant': 'python -m mjx_gcrl.expert', 'humanoid': 'python -m mjx_gcrl.expert.humanoid'}


def asset_path(body: str) -> str:
    """Where the shipped expert of `body` lives."""
    return os.path.join(ASSETS, f'{body}_expert.npz')


def expert_path(body: str) -> str:
    """The expert file of `body` in use: $MJX_GCRL_<BODY>_EXPERT, else the shipped one."""
    return os.environ.get(f'MJX_GCRL_{body.upper()}_EXPERT') or asset_path(body)

# --- the shipped policy -------------------------------------------------------------------


def _flatten(tree, prefix=''):
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f'{prefix}{k}/'))
        else:
            out[f'{prefix}{k}'] = np.asarray(v, np.float32)
    return out


def _unflatten(flat):
    tree = {}
    for path, v in flat.items():
        node = tree
        *parents, leaf = path.split('/')
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = jnp.asarray(v)
    return tree


def save_expert(path: str, policy_params, norm: Normalizer, card: dict) -> None:
    """Write the policy (weights, observation statistics, JSON card) to `path`, atomically."""
    arrays = {f'params/{k}': v for k, v in _flatten(jax.device_get(policy_params)).items()}
    arrays['obs_mean'] = np.asarray(norm.mean, np.float32)
    arrays['obs_std'] = np.asarray(norm.std, np.float32)
    arrays['card'] = np.array(json.dumps(card))
    with atomic_file(path) as f:
        np.savez(f, **arrays)


def load_expert_file(path: str | None = None, body: str = 'ant'):
    """(policy params, obs mean, obs std, card) from an expert file of `body` (default: the
    shipped one)."""
    path = path or asset_path(body)
    if not os.path.isfile(path):
        raise FileNotFoundError(f'no {body} expert weights at {path}; train them with '
                                f'`{TRAIN_COMMAND[body]} --out DIR` and copy DIR/{body}_expert.npz there '
                                f'(or set MJX_GCRL_{body.upper()}_EXPERT to its path)')
    with np.load(path, allow_pickle=False) as f:
        card = json.loads(str(f['card']))
        params = _unflatten({k[len('params/'):]: f[k] for k in f.files if k.startswith('params/')})
        mean, std = jnp.asarray(f['obs_mean']), jnp.asarray(f['obs_std'])
    if card.get('body', 'ant') != body:
        raise ValueError(f'{path} is a {card.get("body", "ant")} expert, not a {body} one')
    if mean.shape != (DIMS[body][0],):
        raise ValueError(f'{path}: expected a {DIMS[body][0]}-d policy input, the file has {mean.shape}')
    return params, mean, std, card


def load_expert(path: str | None = None, body: str = 'ant') -> Callable:
    """`policy(obs_without_xy [..., d], direction [..., 2]) -> action` in [-1, 1] (ant: d 27,
    8 actions; humanoid: d 67, 21 actions): the deterministic action tanh(mean) of the
    trained expert. Pure; jit/vmap it freely."""
    params, mean, std, card = load_expert_file(path, body)
    net = TanhGaussianPolicy(tuple(card['policy_hidden']), DIMS[body][1], card['min_std'])
    normalize = card.get('normalize_obs', True)

    def policy(obs_without_xy, direction):
        x = jnp.concatenate([obs_without_xy, direction], axis=-1)
        if normalize:
            x = jnp.clip((x - mean) / std, -10.0, 10.0)
        return jnp.tanh(net.apply({'params': params}, x)[0])

    return policy


_LOADED: dict = {}


def cached_expert(body: str = 'ant') -> Callable:
    """`load_expert` of `expert_path(body)` ($MJX_GCRL_<BODY>_EXPERT, default the shipped
    file), loaded once per process."""
    path = expert_path(body)
    if (path, body) not in _LOADED:
        _LOADED[path, body] = load_expert(path, body)
    return _LOADED[path, body]
