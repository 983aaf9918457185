"""The shipped ant expert: OGBench collects ant data with a policy that takes (observation
without xy, direction); its weights are not public, so the project trains its own with PPO
(`python -m mjx_gcrl.expert`) and ships it in mjx_gcrl/assets/ant_expert.npz.

`load_expert()` returns a jit/vmap-friendly `policy(obs_without_xy, direction) -> action`
(the deterministic tanh(mean); the dataset recipe's noise is the collector's business).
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

ASSET_PATH = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), 'assets', 'ant_expert.npz')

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


def load_expert_file(path: str | None = None):
    """(policy params, obs mean, obs std, card) from an expert file (default: the shipped one)."""
    path = path or ASSET_PATH
    if not os.path.isfile(path):
        raise FileNotFoundError(f'no expert weights at {path}; train them with '
                                '`python -m mjx_gcrl.expert --out DIR` and copy DIR/ant_expert.npz there')
    with np.load(path, allow_pickle=False) as f:
        card = json.loads(str(f['card']))
        params = _unflatten({k[len('params/'):]: f[k] for k in f.files if k.startswith('params/')})
        mean, std = jnp.asarray(f['obs_mean']), jnp.asarray(f['obs_std'])
    if mean.shape != (OBS_DIM,):
        raise ValueError(f'{path}: expected a {OBS_DIM}-d observation, the file has {mean.shape}')
    return params, mean, std, card


def load_expert(path: str | None = None) -> Callable:
    """`policy(obs_without_xy [..., 27], direction [..., 2]) -> action [..., 8]` in [-1, 1]:
    the deterministic action tanh(mean) of the trained expert. Pure; jit/vmap it freely."""
    params, mean, std, card = load_expert_file(path)
    net = TanhGaussianPolicy(tuple(card['policy_hidden']), ACT_DIM, card['min_std'])
    normalize = card.get('normalize_obs', True)

    def policy(obs_without_xy, direction):
        x = jnp.concatenate([obs_without_xy, direction], axis=-1)
        if normalize:
            x = jnp.clip((x - mean) / std, -10.0, 10.0)
        return jnp.tanh(net.apply({'params': params}, x)[0])

    return policy


_LOADED: dict = {}


def cached_expert() -> Callable:
    """`load_expert` of the file $MJX_GCRL_ANT_EXPERT names (default: the shipped one),
    loaded once per process."""
    path = os.environ.get('MJX_GCRL_ANT_EXPERT') or ASSET_PATH
    if path not in _LOADED:
        _LOADED[path] = load_expert(path)
    return _LOADED[path]
