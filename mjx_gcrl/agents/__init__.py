"""Agent registry: a name maps to (agent class, default config).

`pi-*` agents are the plain ones with the Eikonal regulariser at weight 1 and constant
speed (the paper's best setting). GCBC and CRL have no TD value function, so no `pi-` form.
"""

from __future__ import annotations

import dataclasses

from mjx_gcrl.agents.crl import CRLAgent, CRLConfig
from mjx_gcrl.agents.gcbc import GCBCAgent, GCBCConfig
from mjx_gcrl.agents.gciql import GCIQLAgent, GCIQLConfig
from mjx_gcrl.agents.gcivl import GCIVLAgent, GCIVLConfig
from mjx_gcrl.agents.hiql import HIQLAgent, HIQLConfig
from mjx_gcrl.agents.eikonal import EikonalConfig
from mjx_gcrl.agents.pi_hiqrl import PiHiQRLAgent, PiHiQRLConfig
from mjx_gcrl.agents.qrl import QRLAgent, QRLConfig

_PI = EikonalConfig(weight=1.0, speed='constant')

AGENTS = {
    'hiql': (HIQLAgent, HIQLConfig()),
    'pi-hiql': (HIQLAgent, HIQLConfig(eikonal=_PI)),
    'gcivl': (GCIVLAgent, GCIVLConfig()),
    'pi-gcivl': (GCIVLAgent, GCIVLConfig(eikonal=_PI)),
    'gcbc': (GCBCAgent, GCBCConfig()),
    'gciql': (GCIQLAgent, GCIQLConfig()),
    'pi-gciql': (GCIQLAgent, GCIQLConfig(eikonal=_PI)),
    'crl': (CRLAgent, CRLConfig()),
    'qrl': (QRLAgent, QRLConfig()),
    'pi-qrl': (QRLAgent, QRLConfig(eikonal=_PI, actor_loss='awr', alpha=3.0)),  # the published defaults
    'pi-hiqrl': (PiHiQRLAgent, PiHiQRLConfig(eikonal=_PI)),
}


def _lookup(name: str):
    if name not in AGENTS:
        raise ValueError(f'unknown agent {name!r}; valid agents: {", ".join(sorted(AGENTS))}')
    return AGENTS[name]


def config_fields(name: str) -> frozenset:
    """The fields of agent `name`'s config (not every agent has a value net, a discount,
    frozen passes or an Eikonal term)."""
    return frozenset(f.name for f in dataclasses.fields(_lookup(name)[1]))


def agent_config(name: str, **overrides):
    """The default config of `name` with fields replaced. `eikonal` may be an EikonalConfig
    or a dict of EikonalConfig fields, merged into the agent's default one."""
    default = _lookup(name)[1]
    fields = {f.name for f in dataclasses.fields(default)}
    unknown = sorted(set(overrides) - fields)
    if unknown:
        raise ValueError(f'{type(default).__name__} has no field(s) {unknown}; fields: {sorted(fields)}')
    if isinstance(overrides.get('eikonal'), dict):
        eik = overrides['eikonal']
        eik_fields = {f.name for f in dataclasses.fields(EikonalConfig)}
        bad = sorted(set(eik) - eik_fields)
        if bad:
            raise ValueError(f'EikonalConfig has no field(s) {bad}; fields: {sorted(eik_fields)}')
        overrides['eikonal'] = dataclasses.replace(default.eikonal, **eik)
    for key in ('actor_hidden_dims', 'value_hidden_dims'):
        if key in overrides:
            overrides[key] = tuple(overrides[key])  # keep the config hashable (it is static under jit)
    return dataclasses.replace(default, **overrides)


def make_agent(name: str, key, obs_dim: int, act_dim: int, cfg=None, geometry=None):
    """Create agent `name` (cfg defaults to its registry config)."""
    cls, default = _lookup(name)
    cfg = default if cfg is None else cfg
    if not isinstance(cfg, type(default)):
        raise ValueError(f'agent {name!r} takes a {type(default).__name__}, got {type(cfg).__name__}')
    return cls.create(key, obs_dim, act_dim, cfg, geometry)


__all__ = ['AGENTS', 'agent_config', 'config_fields', 'make_agent', 'HIQLAgent', 'HIQLConfig', 'GCIVLAgent',
           'GCIVLConfig', 'GCBCAgent', 'GCBCConfig', 'GCIQLAgent', 'GCIQLConfig', 'CRLAgent', 'CRLConfig']
