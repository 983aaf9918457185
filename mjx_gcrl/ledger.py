"""The results ledger: one small JSON summary per finished run, and the protocols it names.

A summary (`summary.json` in a run directory; committed copies under `results/`) holds what
a reader needs to trust a success figure without the checkpoints: the dataset, the agent,
the settings that differ from the defaults, the seeds, and the success of every seed on
every task at every evaluation (with its update count), plus the dtype, the device, the
wall-clock, the commit and the package versions that produced it.

A protocol is a named set of settings (`PROTOCOLS`); a run labelled with one is checked
against it before anything compiles, so a row labelled "100k" is a 100k run. `custom` is
the label of anything else.
"""

from __future__ import annotations

import dataclasses
import datetime
import importlib.metadata
import json
import os
import subprocess

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from mjx_gcrl.config import TrainConfig

VERSION = 1
SUMMARY_FILE = 'summary.json'
PACKAGES = ('jax', 'jaxlib', 'mujoco', 'mujoco-mjx', 'flax', 'optax')


class LedgerError(ValueError):
    """A file that is not a valid ledger summary, or a run that breaks its protocol's settings."""


@dataclasses.dataclass(frozen=True)
class Protocol:
    """A named set of TrainConfig settings (`fixed`), what it is for, and the seeds it allows."""

    description: str
    fixed: dict
    max_seed: int | None = None
    """Seed ids must stay below this (so summaries of one protocol split over several calls
    merge into the same seeds); None: any."""


# OGBench's per-dataset hyper-parameters are the presets (config.presets), so a protocol
# run leaves every override unset.
_PRESETS = dict(hidden_dims=None, batch_size=1024, discount=None, value_goal_probs=None, actor_goal_probs=None,
                eikonal_weight=None, eikonal_speed=None, eikonal_variant=None, eikonal_obstacle=None,
                eval_episode_length=None)

PROTOCOLS = {
    '100k': Protocol(
        '100k updates, 8 seeds (4 where memory or time forces it), evaluation every 25k updates on the 5 tasks x '
        "50 episodes with deterministic actions, OGBench's per-dataset hyper-parameters, float32 (bfloat16 only "
        'where a ledger row shows it gives the same success on the same dataset and program)',
        dict(train_steps=100_000, eval_interval=25_000, eval_episodes=50, **_PRESETS), max_seed=8),
    'cpu-smoke': Protocol(
        'a CPU-sized check that the pipeline learns and is recorded: the tiny maze, nets 64 x 64, batch 256, '
        '4000 updates, evaluation every 1000 on the 5 tasks x 20 episodes of 100 steps, float32',
        dict(train_steps=4000, eval_interval=1000, eval_episodes=20, eval_episode_length=100, hidden_dims=(64, 64),
             batch_size=256, dtype='float32', discount=None, value_goal_probs=None, actor_goal_probs=None,
             eikonal_weight=None, eikonal_speed=None, eikonal_variant=None, eikonal_obstacle=None), max_seed=8),
    'custom': Protocol('any other settings (the summary lists every setting that differs from the defaults)', {}),
}

# TrainConfig fields a summary records at its top level, or that say where and how a run
# ran rather than what it computed: left out of `config_changes`.
_NOT_CHANGES = ('env', 'agent', 'seed', 'seeds', 'dtype', 'protocol', 'run_dir', 'resume', 'dataset_dir',
                'progress', 'devices', 'distributed', 'checkpoint_interval_s', 'num_episodes')


def check_protocol(cfg: TrainConfig) -> TrainConfig:
    """Refuse a run whose settings break its protocol's, naming each one; returns cfg."""
    if cfg.protocol not in PROTOCOLS:
        raise ValueError(f'unknown protocol {cfg.protocol!r}; known: {", ".join(PROTOCOLS)} '
                         '(a new protocol is an entry of mjx_gcrl.ledger.PROTOCOLS)')
    p = PROTOCOLS[cfg.protocol]
    bad = [f'{k}={getattr(cfg, k)!r} (the protocol has {v!r})' for k, v in p.fixed.items() if getattr(cfg, k) != v]
    if p.max_seed is not None and cfg.seed + cfg.seeds > p.max_seed:
        bad.append(f'seeds {cfg.seed}..{cfg.seed + cfg.seeds - 1} (the protocol has seed ids below {p.max_seed})')
    if bad:
        raise ValueError(f'protocol {cfg.protocol!r} ({p.description}) does not allow ' + '; '.join(bad)
                         + ". Label the run --protocol custom, or change those settings")
    return cfg


def _flat(d: dict, prefix: str = '') -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f'{prefix}{k}.'))
        else:
            out[f'{prefix}{k}'] = v
    return out


def _asdict(obj) -> dict:
    from mjx_gcrl import config
    return _flat(json.loads(config.to_json(obj)))


def config_changes(cfg: TrainConfig) -> dict:
    """The settings of cfg that differ from the defaults: TrainConfig fields, then the agent's
    and the sampler's config (after the per-dataset presets) against the agent's registry
    config and the sampler's defaults. Nested fields are dotted (eikonal.weight)."""
    from mjx_gcrl import agents, config
    from mjx_gcrl.config import TrainConfig
    from mjx_gcrl.data import SamplerConfig

    def diff(now, default, skip=()):
        return {k: v for k, v in now.items() if k not in skip and default.get(k) != v}

    acfg, scfg = config.presets(cfg)
    return dict(train=diff(_asdict(cfg), _asdict(TrainConfig()), _NOT_CHANGES),
                agent=diff(_asdict(acfg), _asdict(agents.agent_config(cfg.agent))),
                sampler=diff(_asdict(scfg), _asdict(SamplerConfig())))


def git_commit() -> tuple[str | None, bool | None]:
    """(commit, whether the tree has uncommitted changes) of the checkout this package runs
    from; MJX_GCRL_COMMIT overrides it (a copy of the tree without .git, e.g. a batch machine).
    (None, None) where neither is available."""
    if os.environ.get('MJX_GCRL_COMMIT'):
        return os.environ['MJX_GCRL_COMMIT'], None
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

    def git(*args):
        out = subprocess.run(['git', '-C', root, *args], capture_output=True, text=True, timeout=10)
        if out.returncode:
            raise OSError(out.stderr)
        return out.stdout.strip()
    try:
        return git('rev-parse', 'HEAD'), bool(git('status', '--porcelain', '--untracked-files=no'))
    except (OSError, subprocess.SubprocessError):
        return None, None


def package_versions() -> dict:
    out = {}
    for name in PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


def device_info(num_devices: int) -> dict:
    import jax
    d = jax.devices()[0]
    return dict(kind=d.device_kind, platform=d.platform, count=int(num_devices))


def make_summary(cfg: TrainConfig, evaluations: list[tuple[int, np.ndarray]], *, dataset_transitions: int,
                 num_devices: int, wall_clock_s: dict, source: str, commit: tuple | None = None) -> dict:
    """The summary of a finished run. evaluations: (updates, success [seeds, tasks]) in update
    order; dataset_transitions: the training file's size; wall_clock_s: {'total': s, 'compile':
    s or None, ...} (seconds, as measured); commit: git_commit() read when the run started (the
    code that ran; the tree may change while it runs), else read now."""
    commit, dirty = commit or git_commit()
    summary = dict(
        ledger_version=VERSION, protocol=cfg.protocol, dataset=cfg.env, dataset_transitions=int(dataset_transitions),
        agent=cfg.agent,
        seeds=list(range(cfg.seed, cfg.seed + cfg.seeds)), updates=int(evaluations[-1][0]) if evaluations else 0,
        eval_episodes=cfg.eval_episodes, dtype=cfg.dtype, config_changes=config_changes(cfg),
        evaluations=[dict(updates=int(u), success=np.round(np.asarray(s, np.float64), 6).tolist())
                     for u, s in evaluations],
        device=device_info(num_devices), wall_clock_s={k: None if v is None else round(float(v), 1)
                                                        for k, v in wall_clock_s.items()},
        commit=commit, dirty=dirty, packages=package_versions(), source=source,
        written=datetime.datetime.now(datetime.timezone.utc).strftime('%Y-%m-%dT%H:%M:%SZ'))
    validate(summary, 'the new summary')
    return summary


def dumps(summary: dict, source: str = 'the summary') -> str:
    """The summary's file text, after validating it (write it with runner.atomic_write)."""
    validate(summary, source)
    return json.dumps(summary, indent=1) + '\n'


def is_summary(d) -> bool:
    """Whether a parsed JSON value claims to be a ledger summary (valid or not)."""
    return isinstance(d, dict) and 'ledger_version' in d


_FIELDS = dict(protocol=str, dataset=str, dataset_transitions=int, agent=str, seeds=list, updates=int, eval_episodes=int, dtype=str,
               config_changes=dict, evaluations=list, device=dict, wall_clock_s=dict, packages=dict)


def validate(d, source: str) -> dict:
    """Raise LedgerError (naming `source` and what is wrong) unless d is a valid summary."""
    def fail(msg):
        raise LedgerError(f'{source}: not a valid ledger summary: {msg}')
    if not is_summary(d):
        fail('no ledger_version field (ledger summaries are written by train.py and bench/protocol.py)')
    if d['ledger_version'] != VERSION:
        fail(f'ledger_version {d["ledger_version"]!r}; this mjx_gcrl reads version {VERSION}')
    for k, t in _FIELDS.items():
        if k not in d:
            fail(f'missing field {k!r}')
        if not isinstance(d[k], t) or (t is int and isinstance(d[k], bool)):
            fail(f'field {k!r} is {type(d[k]).__name__}, expected {t.__name__}')
    seeds = d['seeds']
    if not seeds or not all(isinstance(s, int) for s in seeds) or len(set(seeds)) != len(seeds):
        fail(f'seeds must be distinct integers, got {seeds!r}')
    if not d['evaluations']:
        fail('no evaluations')
    last, tasks = -1, None
    for i, ev in enumerate(d['evaluations']):
        if not isinstance(ev, dict) or not isinstance(ev.get('updates'), int) or 'success' not in ev:
            fail(f'evaluation {i} needs an integer "updates" and a "success" [seeds][tasks] table')
        if ev['updates'] <= last:
            fail(f'evaluation {i}: updates {ev["updates"]} not after {last} (evaluations are in update order)')
        last = ev['updates']
        try:
            s = np.asarray(ev['success'], np.float64)
        except (TypeError, ValueError):
            fail(f'evaluation {i}: success is not a [seeds][tasks] table of numbers')
        if s.ndim != 2 or s.shape[0] != len(seeds) or s.shape[1] < 1:
            fail(f'evaluation {i}: success has shape {list(s.shape)}, expected [{len(seeds)} seeds, tasks]')
        if tasks is not None and s.shape[1] != tasks:
            fail(f'evaluation {i}: {s.shape[1]} tasks, evaluation 0 has {tasks}')
        tasks = s.shape[1]
        if not np.isfinite(s).all() or (s < 0).any() or (s > 1).any():
            fail(f'evaluation {i}: success values must lie in [0, 1]')
    if d['updates'] != last:
        fail(f'updates {d["updates"]} is not the last evaluation\'s ({last})')
    return d


def load_summary(path: str) -> dict:
    """A summary file, validated; LedgerError naming the file if it is not one."""
    try:
        with open(path) as f:
            d = json.load(f)
    except json.JSONDecodeError as e:
        raise LedgerError(f'{path}: not a valid ledger summary: not JSON ({e})') from None
    except OSError as e:
        raise LedgerError(f'{path}: cannot read it ({e.strerror})') from None
    return validate(d, path)


def success_table(summary: dict) -> tuple[np.ndarray, np.ndarray]:
    """(updates [E], success [E, seeds, tasks]) of a valid summary."""
    evs = summary['evaluations']
    return (np.array([e['updates'] for e in evs]), np.array([e['success'] for e in evs], np.float64))
