"""Fine-tune the ant expert in the mazes themselves, with MuJoCo's C engine on the CPU.

The open-floor expert (mjx_gcrl/expert/) never meets a wall while it trains, and in the
mazes it flips over when it runs into one. This continues its PPO run (the same networks,
optimiser state and observation statistics, from `ppo_state.msgpack`) on the maze ant,
commanded by the BFS oracle exactly as the dataset collector commands it:

- `num_envs` ants in the layouts `mazes`, each started in a random free cell, walking to a
  random vertex-cell goal; a new goal is drawn when one is reached (the navigate recipe);
- observation concat(qpos[2:], qvel, oracle direction), as the expert sees it in the maze;
- reward = velocity along the commanded direction + healthy bonus - control cost, as on the
  open floor, and termination when the torso flips or leaves its height range;
- physics: the C-engine model of build_ant_spec (OGBench's solver settings, per-cell walls),
  stepped from Python, which on a CPU is ~10x faster than MJX.

  python -m mjx_gcrl.expert.maze_finetune --init DIR --out DIR2 --time-budget-s 1800

DIR holds the PPO run to continue (ppo_state.msgpack + ant_expert.npz, as written by
`python -m mjx_gcrl.expert`), or only an ant_expert.npz (then a fresh value net starts
beside the policy; `--init mjx_gcrl/assets` fine-tunes the shipped expert). DIR2 gets
ant_expert.npz, ppo_state.msgpack and progress.csv, written atomically; a second run with
the same --out resumes from it.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import serialization

from mjx_gcrl.env import mazes
from mjx_gcrl.env.ant import build_ant_spec
from mjx_gcrl.expert.direction import DirectionEnv, DirectionEnvConfig
from mjx_gcrl.expert.policy import load_expert_file
from mjx_gcrl.expert.ppo import PPO, Normalizer, PPOConfig, Transition
from mjx_gcrl.expert.train import _resume_blob, log_progress, write_run


@dataclasses.dataclass(frozen=True)
class MazeFinetuneConfig:
    """Continue the ant expert's PPO run in the mazes (C engine, CPU)."""

    init: str = 'runs/ant_expert'
    """Directory of the PPO run to continue: ppo_state.msgpack and ant_expert.npz."""
    out: str = 'runs/ant_expert_maze'
    """Output directory: ant_expert.npz, ppo_state.msgpack, progress.csv."""
    mazes: tuple[str, ...] = ('medium', 'large', 'giant')
    """Layouts the envs are spread over (round robin)."""
    num_envs: int = 48
    unroll_length: int = 32
    num_minibatches: int = 8
    update_epochs: int = 4
    learning_rate: float = 1e-4
    """Smaller than the open-floor run's 3e-4: this starts from a walking policy."""
    episode_length: int = 1000
    time_budget_s: float = 0.0
    """Stop before this many seconds would pass; 0 = run `iterations`."""
    iterations: int = 1000
    save_every_s: float = 60.0
    seed: int = 0


class CMazes:
    """`n` C-engine ant mazes stepped in lock step; numpy in and out."""

    def __init__(self, layouts, n, episode_length, env_cfg: DirectionEnvConfig, rng):
        self.cfg, self.rng, self.T = env_cfg, rng, episode_length
        maze_list = [mazes.load_maze(m) for m in layouts]
        self.tables = [mazes.tables(m) for m in maze_list]
        self.models = [build_ant_spec(m, 'cells').compile() for m in maze_list]
        self.which = np.arange(n) % len(layouts)
        self.data = [mujoco.MjData(self.models[w]) for w in self.which]
        self.frame_skip = 5
        self.dt = float(self.models[0].opt.timestep) * self.frame_skip
        self.t = np.zeros(n, np.int64)
        self.goal_cell = np.zeros(n, np.int64)
        self.goal_xy = np.zeros((n, 2))
        def oracle(tb):
            def one(xy, g):
                return mazes.oracle_subgoal(tb, xy, g), mazes.cell_of(tb, xy) == g
            return jax.jit(jax.vmap(one))
        self._oracle = [oracle(t) for t in self.tables]
        for i in range(n):
            self.reset(i)

    def _new_goal(self, i):
        t = self.tables[self.which[i]]
        vert = np.flatnonzero(np.asarray(t.vertex))
        c = self.rng.choice(vert)
        self.goal_cell[i] = c
        self.goal_xy[i] = np.asarray(t.free_xy[c]) + self.rng.uniform(-1, 1, 2) * (mazes.MAZE_UNIT / 4)

    def reset(self, i):
        m, d = self.models[self.which[i]], self.data[i]
        t = self.tables[self.which[i]]
        mujoco.mj_resetData(m, d)
        d.qpos[:] = m.qpos0 + self.rng.uniform(-0.1, 0.1, m.nq)
        d.qvel[:] = 0.1 * self.rng.standard_normal(m.nv)
        start = self.rng.integers(len(t.free_xy))
        d.qpos[:2] = np.asarray(t.free_xy[start]) + self.rng.uniform(-1, 1, 2) * (mazes.MAZE_UNIT / 4)
        mujoco.mj_forward(m, d)
        self.t[i] = 0
        self._new_goal(i)

    def directions(self):
        xy = np.stack([d.qpos[:2] for d in self.data])
        out = np.zeros_like(xy)
        for w, orc in enumerate(self._oracle):
            idx = np.flatnonzero(self.which == w)
            if len(idx):
                sub, here = orc(jnp.asarray(xy[idx], jnp.float32), jnp.asarray(self.goal_cell[idx], jnp.int32))
                sub, here = np.asarray(sub), np.asarray(here)
                sub = np.where(here[:, None], self.goal_xy[idx], sub)
                v = sub - xy[idx]
                out[idx] = v / (np.linalg.norm(v, axis=1, keepdims=True) + 1e-6)
        return out

    def obs(self, direction):
        return np.stack([np.concatenate([d.qpos[2:], d.qvel, direction[i]]) for i, d in enumerate(self.data)])

    def healthy(self, qpos):
        up_z = 1.0 - 2.0 * (qpos[4] ** 2 + qpos[5] ** 2)
        return self.cfg.min_z <= qpos[2] <= self.cfg.max_z and up_z > 0.0

    def step(self, actions, direction):
        """-> reward, terminated, truncated, speed, reached-goal (all [n])."""
        n = len(self.data)
        out = np.zeros((5, n))
        for i, d in enumerate(self.data):
            m = self.models[self.which[i]]
            a = np.clip(actions[i], -1.0, 1.0)
            xy0 = d.qpos[:2].copy()
            d.ctrl[:] = a
            mujoco.mj_step(m, d, nstep=self.frame_skip)
            speed = float(np.dot(d.qpos[:2] - xy0, direction[i]) / self.dt)
            ok = self.healthy(d.qpos)
            reward = speed + self.cfg.healthy_reward * ok - self.cfg.ctrl_cost * float(np.sum(a * a))
            self.t[i] += 1
            reached = np.linalg.norm(d.qpos[:2] - self.goal_xy[i]) <= 0.5
            if reached:
                self._new_goal(i)
            out[:, i] = reward, not ok, ok and self.t[i] >= self.T, speed, reached
        return out


def _blob_from_policy(ppo: PPO, path: str, seed: int) -> dict:
    policy, mean, std, card = load_expert_file(path)
    x = jnp.zeros((1, ppo.env.obs_dim))
    value = ppo.value.init(jax.random.PRNGKey(seed), x)['params']
    count = jnp.float32(1e6)  # the statistics of a long run: they move little from here
    norm = Normalizer(count=count, mean=jnp.asarray(mean), m2=jnp.asarray(std) ** 2 * count)
    return dict(params=dict(policy=policy, value=value), opt_state=None, norm=norm,
                key=jax.random.PRNGKey(seed), iteration=jnp.asarray(card.get('iteration', 0), jnp.int32))


def finetune(cfg: MazeFinetuneConfig, log=print) -> dict:
    t_start = time.perf_counter()
    with open(os.path.join(cfg.init, 'ant_expert.npz'), 'rb') as f:
        card = json.loads(str(np.load(f, allow_pickle=False)['card']))
    env_cfg = DirectionEnvConfig(**{k: v for k, v in card['env'].items()
                                    if k in {f.name for f in dataclasses.fields(DirectionEnvConfig)}})
    ppo_cfg = dataclasses.replace(
        PPOConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in card['ppo'].items()}),
        num_envs=cfg.num_envs, unroll_length=cfg.unroll_length, num_minibatches=cfg.num_minibatches,
        update_epochs=cfg.update_epochs, learning_rate=cfg.learning_rate)
    ppo = PPO(DirectionEnv(env_cfg), ppo_cfg)
    template = jax.eval_shape(ppo._init, jax.random.PRNGKey(0))
    blob_t = _resume_blob(template)
    state_path = os.path.join(cfg.out, 'ppo_state.msgpack')
    src = state_path if os.path.isfile(state_path) else os.path.join(cfg.init, 'ppo_state.msgpack')
    if os.path.isfile(src):
        with open(src, 'rb') as f:
            blob = serialization.from_bytes(jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), blob_t), f.read())
        log(f'continuing {src} at iteration {int(blob["iteration"])}')
    else:  # only the policy file (e.g. the shipped one): a fresh value net learns alongside
        blob = _blob_from_policy(ppo, os.path.join(cfg.init, 'ant_expert.npz'), cfg.seed)
        log(f'starting from the policy in {cfg.init}/ant_expert.npz with a fresh value net')
    # A fresh optimiser at the new learning rate (the open-floor run's Adam moments would
    # scale the first steps for a different loss surface).
    params, norm = blob['params'], blob['norm']
    opt_state = blob['opt_state'] if src == state_path else {k: ppo.tx.init(v) for k, v in params.items()}
    os.makedirs(cfg.out, exist_ok=True)
    rng = np.random.default_rng(cfg.seed)
    env = CMazes(cfg.mazes, cfg.num_envs, cfg.episode_length, env_cfg, rng)
    dist = jax.jit(ppo._dist)
    learn = jax.jit(ppo.learn)
    key = jax.random.PRNGKey(cfg.seed)
    csv_path = os.path.join(cfg.out, 'progress.csv')
    header, last_save, it0 = None, time.perf_counter(), int(blob['iteration'])
    it, metrics, iter_s = it0, {}, 0.0

    def save():
        card_out = dict(card, finetune=dict(dataclasses.asdict(cfg), iterations=it - it0,
                                            env_steps=(it - it0) * cfg.num_envs * cfg.unroll_length))
        write_run(cfg.out, dict(params=params, opt_state=opt_state, norm=norm, key=key,
                                iteration=jnp.asarray(it, jnp.int32)), card_out)

    direction = env.directions()
    obs = env.obs(direction)
    while it - it0 < cfg.iterations:
        if cfg.time_budget_s and time.perf_counter() - t_start + 1.5 * iter_s + 5 > cfg.time_budget_s:
            log('time budget: stopping')
            break
        t0 = time.perf_counter()
        cols = {k: [] for k in ('obs', 'next_obs', 'u', 'log_prob', 'reward', 'terminated', 'done', 'speed',
                                'reached')}
        for _ in range(cfg.unroll_length):
            key, k = jax.random.split(key)
            mean, std = dist(params, norm, jnp.asarray(obs, jnp.float32))
            u = np.asarray(mean + std * jax.random.normal(k, mean.shape))
            mean, std = np.asarray(mean), np.asarray(std)
            logp = np.sum(-0.5 * ((u - mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi), axis=-1)
            reward, term, trunc, speed, reached = env.step(np.tanh(u), direction)
            direction = env.directions()
            nxt = env.obs(direction)
            for i in np.flatnonzero((term > 0) | (trunc > 0)):
                env.reset(i)
            if ((term > 0) | (trunc > 0)).any():
                direction = env.directions()
            cur = env.obs(direction)
            for name, v in (('obs', obs), ('next_obs', nxt), ('u', u), ('log_prob', logp), ('reward', reward),
                            ('terminated', term), ('done', np.maximum(term, trunc)), ('speed', speed),
                            ('reached', reached)):
                cols[name].append(v)
            obs = cur
        arr = {k: jnp.asarray(np.stack(v), jnp.float32) for k, v in cols.items()}
        traj = Transition(obs=arr['obs'], next_obs=arr['next_obs'], u=arr['u'], log_prob=arr['log_prob'],
                          reward=arr['reward'] * ppo_cfg.reward_scale, terminated=arr['terminated'],
                          done=arr['done'], metrics=dict(speed=arr['speed'], goals=arr['reached']))
        key, k = jax.random.split(key)
        params, opt_state, norm, m = learn(params, opt_state, norm, traj, k)
        metrics = {k2: float(v) for k2, v in jax.device_get(m).items()}
        it += 1
        iter_s = time.perf_counter() - t0
        if not np.isfinite(metrics['policy_loss']):
            log('non-finite loss: stopping; the last saved policy is kept')
            return metrics
        row = dict(iteration=it, seconds=round(time.perf_counter() - t_start, 1),
                   steps_per_s=round(cfg.num_envs * cfg.unroll_length / iter_s), **metrics)
        header = log_progress(csv_path, row, header, log, echo=(it - it0) % 10 == 0)
        if time.perf_counter() - last_save >= cfg.save_every_s:
            save()
            last_save = time.perf_counter()
    save()
    log(f'wrote {os.path.join(cfg.out, "ant_expert.npz")} after {it - it0} maze iterations')
    return metrics


def main(argv=None):
    import tyro

    cfg = tyro.cli(MazeFinetuneConfig, args=argv)
    try:
        finetune(cfg, log=lambda s: print(s, flush=True))
    except (ValueError, FileNotFoundError) as e:
        sys.exit(f'error: {e}')


if __name__ == '__main__':
    main()
