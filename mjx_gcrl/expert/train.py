"""Train a direction-following expert with PPO on an open-floor MJX env.

`python -m mjx_gcrl.expert --out DIR [--time-budget-s S]` trains the ant's; it writes
DIR/ant_expert.npz (the policy: weights, observation statistics and a JSON card) every
`save_every_s` and at the end, DIR/ppo_state.msgpack (to resume), DIR/progress.csv, all
atomically. `train(cfg, env)` runs any body's task (`python -m mjx_gcrl.expert.humanoid`
is the humanoid's); the policy file is DIR/<body>_expert.npz.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time

import jax
import numpy as np
from flax import serialization

from mjx_gcrl.datafiles import atomic_write
from mjx_gcrl.expert.direction import DirectionEnv, DirectionEnvConfig
from mjx_gcrl.expert.policy import save_expert
from mjx_gcrl.expert.ppo import PPO, PPOConfig

# --- training -----------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ExpertTrainConfig:
    """Train the ant's direction-following expert with PPO on the open-floor MJX env."""

    out: str = 'runs/ant_expert'
    """Output directory: ant_expert.npz (the policy), ppo_state.msgpack, progress.csv."""
    seed: int = 0
    """Seed of the PPO run."""
    env_steps: int = 200_000_000
    """Stop after this many env steps (summed over the parallel envs)."""
    time_budget_s: float = 0.0
    """Stop before this many seconds since start-up (compilation included) would pass; 0 = none."""
    chunk_iterations: int = 5
    """PPO iterations per compiled chunk (one progress line per chunk)."""
    save_every_s: float = 60.0
    """Write the policy and the resume state at least this often."""
    resume: bool = True
    """Continue from OUT/ppo_state.msgpack when it exists (the envs restart from fresh resets)."""
    init: str | None = None
    """Start from this directory's ppo_state.msgpack (networks, optimiser, observation
    statistics) when OUT holds no run yet: e.g. the open-floor run, for a maze fine-tune."""
    env: DirectionEnvConfig = DirectionEnvConfig()
    """The task."""
    ppo: PPOConfig = PPOConfig()
    """PPO hyperparameters."""


def _card(cfg: ExpertTrainConfig, env, env_steps: int, iteration: int, metrics: dict) -> dict:
    opt = env.mj_model.opt
    return dict(body=env.body, obs_dim=env.obs_dim, act_dim=env.act_dim,
                policy_hidden=list(cfg.ppo.policy_hidden), min_std=cfg.ppo.min_std,
                solver=dict(iterations=int(opt.iterations), ls_iterations=int(opt.ls_iterations)),
                normalize_obs=cfg.ppo.normalize_obs, obs=getattr(env, 'obs_desc', 'concat(qpos[2:], qvel, direction)'),
                env_steps=env_steps, iteration=iteration, train_speed=metrics.get('env/speed'),
                env=dataclasses.asdict(cfg.env), ppo=dataclasses.asdict(cfg.ppo), seed=cfg.seed,
                **({'maze': cfg.maze} if getattr(cfg, 'maze', None) else {}))


def _resume_blob(ts):
    return dict(params=ts.params, opt_state=ts.opt_state, norm=ts.norm, key=ts.key, iteration=ts.iteration)


def write_run(out: str, blob: dict, card: dict) -> None:
    """OUT/<body>_expert.npz (the policy of `blob`; body from the card, default the ant) and
    OUT/ppo_state.msgpack (all of it), atomically."""
    save_expert(os.path.join(out, f'{card.get("body", "ant")}_expert.npz'), blob['params']['policy'], blob['norm'], card)
    atomic_write(os.path.join(out, 'ppo_state.msgpack'), serialization.to_bytes(blob))


def log_progress(csv_path: str, row: dict, header: list | None, log=print, echo: bool = True) -> list:
    """Append `row` to the progress CSV (header written once per file) and echo it; returns the header."""
    if echo:
        log(' '.join(f'{k}={v:.4g}' if isinstance(v, float) else f'{k}={v}' for k, v in row.items()))
    if header is None:
        header = list(row)
        if not os.path.isfile(csv_path):
            with open(csv_path, 'w') as f:
                f.write(','.join(header) + '\n')
        else:
            with open(csv_path) as f:
                had = f.readline().strip().split(',')
            if had != header:
                raise ValueError(f'{csv_path} holds the columns of another task ({", ".join(sorted(set(had) ^ set(header)))} '
                                 'differ): give this run another --out (with --init naming that run, to continue it)')
    with open(csv_path, 'a') as f:
        f.write(','.join(str(row[k]) for k in header) + '\n')
    return header


# On a 2-core CPU the humanoid's PPO hung at 64 envs (after 80 iterations) and at 256 (in its
# first chunk); the tests' 4 envs never have. Wider runs on a small CPU get a warning.
CPU_ENVS_WARN = 8


def train(cfg: ExpertTrainConfig, env=None, log=print) -> dict:
    """Run PPO on `env` (default: the ant's `DirectionEnv(cfg.env)`); returns the last
    chunk's metrics. Safe to interrupt at any point."""
    t_start = time.perf_counter()
    os.makedirs(cfg.out, exist_ok=True)
    env = env if env is not None else DirectionEnv(cfg.env)
    expert_file = os.path.join(cfg.out, f'{env.body}_expert.npz')
    ppo = PPO(env, cfg.ppo)
    ts = ppo.init(jax.random.PRNGKey(cfg.seed))
    state_path = os.path.join(cfg.out, 'ppo_state.msgpack')
    start = state_path if cfg.resume and os.path.isfile(state_path) else None
    if start is None and cfg.init:
        start = os.path.join(cfg.init, 'ppo_state.msgpack')
        if not os.path.isfile(start):
            raise ValueError(f'--init {cfg.init}: no ppo_state.msgpack there')
    if start is not None:
        with open(start, 'rb') as f:
            try:
                blob = serialization.from_bytes(_resume_blob(ts), f.read())
            except (ValueError, KeyError, TypeError) as e:
                raise ValueError(f'{start} does not fit this run (other networks or another body?): {e}') from e
        want = jax.tree.map(np.shape, _resume_blob(ts))
        if jax.tree.map(np.shape, blob) != want:
            raise ValueError(f'{start} does not fit this run: its networks or observation size differ '
                             f'(another body, or other --ppo.policy-hidden / --ppo.value-hidden?)')
        ts = ts.replace(**blob)
        log(f'resumed from {start} at iteration {int(ts.iteration)}')
    per_iter = cfg.ppo.num_envs * cfg.ppo.unroll_length
    csv_path = os.path.join(cfg.out, 'progress.csv')
    metrics, last_save, chunk_s, header = {}, time.perf_counter(), 0.0, None
    log(f'PPO on {jax.devices()[0].device_kind}: {cfg.ppo.num_envs} envs x {cfg.ppo.unroll_length} steps = '
        f'{per_iter:,} env steps per iteration, {cfg.chunk_iterations} iterations per line; '
        f'the first line waits for compilation (set up in {time.perf_counter() - t_start:.1f} s)')
    if jax.default_backend() == 'cpu' and cfg.ppo.num_envs > CPU_ENVS_WARN and (os.cpu_count() or 1) <= 4:
        log(f'warning: {cfg.ppo.num_envs} envs on a {os.cpu_count()}-core CPU: a run this wide has hung here for good '
            "in jaxlib's batched LAPACK Cholesky (MJX's solver), whose batch waits for XLA's CPU thread pool from "
            f"inside it; use {CPU_ENVS_WARN} envs or fewer on this machine, or a GPU. The humanoid's batched MJX "
            "step also hung from ~50 worlds in XLA's CPU runtime and ran with its YNNPACK fusions off, "
            'XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type= (not measured on PPO)')

    def save():
        it = int(ts.iteration)
        write_run(cfg.out, _resume_blob(ts), _card(cfg, env, it * per_iter, it, metrics))

    while int(ts.iteration) * per_iter < cfg.env_steps:
        elapsed = time.perf_counter() - t_start
        if cfg.time_budget_s and elapsed + 1.2 * chunk_s + 5.0 > cfg.time_budget_s:
            log(f'time budget: stopping at {elapsed:.0f} s')
            break
        t0 = time.perf_counter()
        ts, m = ppo.train_chunk(ts, cfg.chunk_iterations)
        metrics = {k: float(v) for k, v in jax.device_get(m).items()}
        secs = time.perf_counter() - t0
        chunk_s = secs if header is not None else 0.0  # the first chunk's time is mostly compilation
        if not np.isfinite(metrics['policy_loss']) or not np.isfinite(metrics['value_loss']):
            log('non-finite loss: stopping; the last saved policy is kept')
            return metrics
        it = int(ts.iteration)
        row = dict(iteration=it, env_steps=it * per_iter, seconds=round(time.perf_counter() - t_start, 1),
                   steps_per_s=round(cfg.chunk_iterations * per_iter / secs), **metrics)
        header = log_progress(csv_path, row, header, log)
        if time.perf_counter() - last_save >= cfg.save_every_s:
            save()
            last_save = time.perf_counter()
    save()
    log(f'wrote {expert_file} after {int(ts.iteration) * per_iter:,} env steps '
        f'in {time.perf_counter() - t_start:.0f} s')
    return metrics


def main(argv=None):
    import tyro

    cfg = tyro.cli(ExpertTrainConfig, args=argv)
    try:
        train(cfg, log=lambda s: print(s, flush=True))
    except ValueError as e:
        sys.exit(f'error: {e}')


if __name__ == '__main__':
    main()
