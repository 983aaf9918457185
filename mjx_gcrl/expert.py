"""The ant's locomotion expert: walk along a commanded xy direction (OGBench's data expert).

OGBench collects ant data with a policy that takes (observation without xy, direction);
its weights are not public, so we train our own with PPO (mjx_gcrl/ppo.py) on an
open-floor MJX env, and ship the policy in mjx_gcrl/assets/ant_expert.npz.

The env (`DirectionEnv`), one ant on the open floor of `ant.build_ant_spec(maze=None)`,
stepped like the maze's ant (`mjx_gcrl.physics`: the C engine's RK4 and contact rules):
- observation: concat(qpos[2:], qvel, direction) = 13 + 14 + 2 = 29, i.e. the maze env's
  observation without its xy, plus the commanded unit direction;
- action: the 8 motor controls in [-1, 1] (the policy emits tanh(.));
- reward = speed + healthy_reward * healthy - ctrl_cost * |a|^2, where speed is the torso's
  displacement along the direction over the env step divided by its duration (0.1 s), i.e.
  the torso's xy velocity along the direction averaged over the step (OGBench's reward);
  the healthy bonus is Gym/Brax Ant's (1.0: falling ends the reward stream), the control
  cost a tenth of theirs (0.05), which keeps the gait smooth without making standing
  still the first thing PPO learns;
- a new uniform direction every `direction_every` steps (OGBench: 100);
- termination (automatic reset) when the torso z leaves [min_z, max_z] or the torso is
  upside down; truncation after `episode_length` steps (1000); each reset draws OGBench's
  qpos/qvel noise and a random heading, so the policy sees every heading/direction pair.

Training: `python -m mjx_gcrl.expert --out DIR [--time-budget-s S]` writes DIR/ant_expert.npz
(the policy: weights, observation statistics and a JSON card) every `save_every_s` and at
the end, DIR/ppo_state.msgpack (to resume), DIR/progress.csv, all by write-then-rename.
`load_expert()` returns a jit/vmap-friendly `policy(obs_without_xy, direction) -> action`
(the deterministic tanh(mean); the dataset recipe's noise is the collector's business).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization, struct
from mujoco import mjx

from mjx_gcrl import physics
from mjx_gcrl.ppo import PPO, Normalizer, PPOConfig, TanhGaussianPolicy

ASSET_PATH = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'assets', 'ant_expert.npz')
OBS_DIM, ACT_DIM = 29, 8


@dataclasses.dataclass(frozen=True)
class DirectionEnvConfig:
    """The open-floor direction-following task."""

    episode_length: int = 1000
    """Env steps before an episode is truncated (and the ant reset)."""
    direction_every: int = 100
    """Env steps between new commanded directions (OGBench: 100)."""
    healthy_reward: float = 1.0
    """Reward per step for ending the step healthy."""
    ctrl_cost: float = 0.05
    """Weight of the control cost |a|^2 (a in [-1, 1]^8). Gym's 0.5 makes "hold still" PPO's
    first optimum here: the policy shrinks its actions and its std before any gait appears."""
    min_z: float = 0.2
    """Terminate when the torso z drops below this."""
    max_z: float = 1.0
    """Terminate when the torso z rises above this."""
    terminate_flipped: bool = True
    """Also terminate when the torso is upside down (its z axis points down)."""
    random_heading: bool = True
    """Start each episode with a uniformly random yaw (else OGBench's fixed heading)."""
    solver_iterations: Optional[int] = None
    """Newton iterations of the constraint solver (None: the maze ant's budget,
    `AntMazeEnv.mjx_solver_iterations`, so the expert learns the physics it collects data in)."""
    ls_iterations: Optional[int] = None
    """Line-search iterations per Newton iteration (None: `AntMazeEnv.mjx_ls_iterations`)."""


@struct.dataclass
class DirState:
    data: mjx.Data
    obs: jax.Array
    direction: jax.Array
    key: jax.Array
    t: jax.Array
    reward: jax.Array
    terminated: jax.Array
    truncated: jax.Array
    final_obs: jax.Array   # observation reached by the last step, before an automatic reset
    metrics: dict


def random_direction(key):
    angle = jax.random.uniform(key, (), minval=0.0, maxval=2 * jnp.pi)
    return jnp.stack([jnp.cos(angle), jnp.sin(angle)])


def _quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return jnp.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                      w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


class DirectionEnv:
    """One ant on an open floor, commanded to walk along a direction. Pure reset/step (PPO's
    env protocol, see mjx_gcrl/ppo.py); the env resets itself when an episode ends."""

    frame_skip = 5
    obs_dim, act_dim = OBS_DIM, ACT_DIM

    def __init__(self, cfg: DirectionEnvConfig = DirectionEnvConfig()):
        from mjx_gcrl.ant import AntMazeEnv, build_ant_spec
        from mjx_gcrl.env import make_mjx_data, put_mjx_model

        self.cfg = cfg
        self.mj_model = build_ant_spec(maze=None, max_contacts=AntMazeEnv.mjx_max_contacts).compile()
        # The maze ant's MJX budget unless told otherwise (None there: the model's 100 / 50).
        self.model = put_mjx_model(
            self.mj_model,
            cfg.solver_iterations if cfg.solver_iterations is not None else AntMazeEnv.mjx_solver_iterations,
            cfg.ls_iterations if cfg.ls_iterations is not None else AntMazeEnv.mjx_ls_iterations)
        self.dt = float(self.mj_model.opt.timestep) * self.frame_skip
        self._data0 = make_mjx_data(self.model)
        self._qpos0 = jnp.asarray(self.mj_model.qpos0, jnp.float32)

    def get_obs(self, data, direction):
        return jnp.concatenate([data.qpos[2:], data.qvel, direction])

    def physics(self, data, action):
        """The maze ant's step (ctrl = action, then frame_skip steps of mjx_gcrl.physics)."""
        data = data.replace(ctrl=jnp.clip(action, -1.0, 1.0))
        with jax.default_matmul_precision('highest'):  # no TF32 on GPUs (see MazeEnv._substeps)
            return jax.lax.fori_loop(0, self.frame_skip, lambda _, d: physics.step(self.model, d),
                                     data)

    def healthy(self, qpos):
        z_ok = (qpos[2] >= self.cfg.min_z) & (qpos[2] <= self.cfg.max_z)
        up_z = 1.0 - 2.0 * (qpos[4] ** 2 + qpos[5] ** 2)  # world z of the torso's z axis (unit quat)
        return z_ok & (up_z > 0.0) if self.cfg.terminate_flipped else z_ok

    def reset(self, key) -> DirState:
        k_pos, k_vel, k_yaw, k_dir, key = jax.random.split(key, 5)
        m = self.mj_model
        qpos = self._qpos0 + jax.random.uniform(k_pos, (m.nq,), minval=-0.1, maxval=0.1)
        if self.cfg.random_heading:
            yaw = jax.random.uniform(k_yaw, (), minval=0.0, maxval=2 * jnp.pi)
            q = _quat_mul(jnp.stack([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)]), qpos[3:7])
            qpos = qpos.at[3:7].set(q / jnp.linalg.norm(q))
        data = self._data0.replace(qpos=qpos, qvel=0.1 * jax.random.normal(k_vel, (m.nv,)))
        direction = random_direction(k_dir)
        obs = self.get_obs(data, direction)
        zero = jnp.zeros(())
        return DirState(data=data, obs=obs, direction=direction, key=key, t=jnp.zeros((), jnp.int32), reward=zero,
                        terminated=jnp.zeros((), bool), truncated=jnp.zeros((), bool), final_obs=obs,
                        metrics=dict(speed=zero, ctrl_cost=zero))

    def step(self, s: DirState, action) -> DirState:
        cfg = self.cfg
        action = jnp.clip(action, -1.0, 1.0)
        data = self.physics(s.data, action)
        speed = jnp.dot(data.qpos[:2] - s.data.qpos[:2], s.direction) / self.dt
        healthy = self.healthy(data.qpos)
        ctrl = cfg.ctrl_cost * jnp.sum(action ** 2)
        reward = speed + cfg.healthy_reward * healthy - ctrl
        key, k_dir, k_reset = jax.random.split(s.key, 3)
        t = s.t + 1
        direction = jnp.where(t % cfg.direction_every == 0, random_direction(k_dir), s.direction)
        final_obs = self.get_obs(data, direction)
        terminated, truncated = ~healthy, healthy & (t >= cfg.episode_length)
        fresh = self.reset(k_reset)
        done = terminated | truncated
        pick = lambda a, b: jax.tree.map(lambda x, y: jnp.where(done, x, y), a, b)  # noqa: E731
        data, direction, t = pick((fresh.data, fresh.direction, fresh.t), (data, direction, t))
        return DirState(data=data, obs=self.get_obs(data, direction), direction=direction, key=key, t=t,
                        reward=reward, terminated=terminated, truncated=truncated, final_obs=final_obs,
                        metrics=dict(speed=speed, ctrl_cost=ctrl))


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
    tmp = f'{path}.tmp{os.getpid()}.npz'
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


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
    env: DirectionEnvConfig = DirectionEnvConfig()
    """The task."""
    ppo: PPOConfig = PPOConfig()
    """PPO hyperparameters."""


def _card(cfg: ExpertTrainConfig, env, env_steps: int, iteration: int, metrics: dict) -> dict:
    opt = env.mj_model.opt
    return dict(policy_hidden=list(cfg.ppo.policy_hidden), min_std=cfg.ppo.min_std,
                solver=dict(iterations=int(opt.iterations), ls_iterations=int(opt.ls_iterations)),
                normalize_obs=cfg.ppo.normalize_obs, obs='concat(qpos[2:], qvel, direction)',
                env_steps=env_steps, iteration=iteration, train_speed=metrics.get('env/speed'),
                env=dataclasses.asdict(cfg.env), ppo=dataclasses.asdict(cfg.ppo), seed=cfg.seed)


def _resume_blob(ts):
    return dict(params=ts.params, opt_state=ts.opt_state, norm=ts.norm, key=ts.key, iteration=ts.iteration)


def write_run(out: str, blob: dict, card: dict) -> None:
    """OUT/ant_expert.npz (the policy of `blob`) and OUT/ppo_state.msgpack (all of it), atomically."""
    save_expert(os.path.join(out, 'ant_expert.npz'), blob['params']['policy'], blob['norm'], card)
    path = os.path.join(out, 'ppo_state.msgpack')
    tmp = f'{path}.tmp{os.getpid()}'
    with open(tmp, 'wb') as f:
        f.write(serialization.to_bytes(blob))
    os.replace(tmp, path)


def log_progress(csv_path: str, row: dict, header: list | None, log=print, echo: bool = True) -> list:
    """Append `row` to the progress CSV (header written once per file) and echo it; returns the header."""
    if echo:
        log(' '.join(f'{k}={v:.4g}' if isinstance(v, float) else f'{k}={v}' for k, v in row.items()))
    if header is None:
        header = list(row)
        if not os.path.isfile(csv_path):
            with open(csv_path, 'w') as f:
                f.write(','.join(header) + '\n')
    with open(csv_path, 'a') as f:
        f.write(','.join(str(row[k]) for k in header) + '\n')
    return header


def train(cfg: ExpertTrainConfig, log=print) -> dict:
    """Run PPO; returns the last chunk's metrics. Safe to interrupt at any point."""
    t_start = time.perf_counter()
    os.makedirs(cfg.out, exist_ok=True)
    env = DirectionEnv(cfg.env)
    ppo = PPO(env, cfg.ppo)
    ts = ppo.init(jax.random.PRNGKey(cfg.seed))
    state_path = os.path.join(cfg.out, 'ppo_state.msgpack')
    if cfg.resume and os.path.isfile(state_path):
        with open(state_path, 'rb') as f:
            blob = serialization.from_bytes(_resume_blob(ts), f.read())
        ts = ts.replace(**blob)
        log(f'resumed from {state_path} at iteration {int(ts.iteration)}')
    per_iter = cfg.ppo.num_envs * cfg.ppo.unroll_length
    csv_path = os.path.join(cfg.out, 'progress.csv')
    metrics, last_save, chunk_s, header = {}, time.perf_counter(), 0.0, None
    log(f'PPO on {jax.devices()[0].device_kind}: {cfg.ppo.num_envs} envs x {cfg.ppo.unroll_length} steps = '
        f'{per_iter:,} env steps per iteration, {cfg.chunk_iterations} iterations per line; '
        f'the first line waits for compilation')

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
    log(f'wrote {os.path.join(cfg.out, "ant_expert.npz")} after {int(ts.iteration) * per_iter:,} env steps '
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
