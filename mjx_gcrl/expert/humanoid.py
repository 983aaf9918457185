"""The humanoid's direction-following expert: its open-floor task, the maze fine-tune, and
the PPO run of either.

  python -m mjx_gcrl.expert.humanoid --out DIR [--time-budget-s S]          # open floor
  python -m mjx_gcrl.expert.humanoid --maze giant --init DIR --out DIR2     # then in a maze

writes DIR/humanoid_expert.npz (the policy the humanoidmaze collector drives),
DIR/ppo_state.msgpack (to resume: a second run with the same --out continues it, which is
how a run longer than one device command is made) and DIR/progress.csv, atomically.

`HumanoidDirectionEnv`: one humanoid on the open floor of
`env.humanoid.build_humanoid_spec(maze=None)`, with the maze env's MJX physics (8 / 4
solver iterations, the 32 deepest contacts):
- observation: the maze env's 69-d observation without its xy (67) plus the commanded unit
  direction (2) = 69, as the expert sees it in the maze;
- action: the 21 motor controls in [-1, 1];
- episode start: with probability `standing_frac`, the model's upright pose (torso at 1.5,
  the feet 0.2 above the floor) turned to a random heading; otherwise one of `reset_pool`
  states made as the maze env makes them (OGBench's random orientation and joint angles,
  then 40 random actions: the humanoid lies on the floor), so the policy learns to get up,
  which every humanoidmaze episode starts with;
- reward (dm_control's humanoid walk, with the velocity taken along the command and a wider
  standing term; each term a `tolerance` in [0, 1]): standing(head height >= 1.4, linear
  margin 1.4: from 0 on the floor) * upright(torso z axis >= 0.9, linear margin 1.9) *
  (4 + mean control tolerance) / 5 * (5 * move + 1) / 6, where
  move = tolerance(speed along the direction >= `target_speed`, linear margin
  `target_speed`) * tolerance(head height >= 1.4, dm_control's gaussian margin
  `move_stand_margin`), so speed pays only on the feet (a lunge that dives along the
  command, the head between the floor and 1.2 m, earns less than standing still), and speed
  is the torso's xy displacement along the direction over the env step (0.025 s) divided by
  its duration;
- no termination (a fallen humanoid has to get up, as in the maze; ending the episode when
  the head dropped through 1 m taught PPO to hold a crouch below 1 m, not moving, where
  nothing ends it); truncation after `episode_length` steps; a new uniform direction every
  `direction_every` steps (OGBench: 100).
- metrics: speed along the command, head height, and falls (steps where the head drops
  through `fall_height`), per step.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time

import jax
import jax.numpy as jnp

from mjx_gcrl.env import humanoid as body
from mjx_gcrl.env import mazes
from mjx_gcrl.env.humanoid import HumanoidMazeEnv, build_humanoid_spec
from mjx_gcrl.env.maze import EnvConfig
from mjx_gcrl.expert.direction import DirectionConfig, DirectionTask, DirState, put_task_model, with_yaw
from mjx_gcrl.expert.ppo import PPOConfig
from mjx_gcrl.expert.train import ExpertTrainConfig, train

OBS_DIM, ACT_DIM = 67 + 2, HumanoidMazeEnv.act_dim
# Indices into the observation without xy (env.humanoid.observe, from qpos[7:] on).
HEAD_Z, UP_Z = 21, 36


@dataclasses.dataclass(frozen=True)
class HumanoidDirectionConfig(DirectionConfig):
    """The humanoid's open-floor direction-following task (module docstring)."""

    target_speed: float = 3.0
    """Speed along the command (m/s) from which the move term is full. A humanoidmaze episode
    is 2,000 steps of 0.025 s (50 s): medium's longest task (10 cells, 40 m) needs 0.8 m/s on
    average, large's (19 cells, 76 m) 1.52 m/s, getting up and turns included, so the term
    has to keep paying for speed past 1.5 m/s."""
    stand_height: float = 1.4
    """Head height from which the standing term is full (dm_control's)."""
    stand_margin: float = 1.4
    """Linear margin of the standing term below stand_height: it rises from 0 with the head
    from the floor. dm_control's walk has a gaussian margin of 0.35, which gives a lying
    humanoid (head at ~0.15) a reward of ~1e-12, no signal to get up, and every
    humanoidmaze episode starts lying."""
    move_stand_margin: float = 0.35
    """Gaussian margin (value 0.1 at one margin) of the head height below stand_height by
    which the move term counts. Without it (speed paying at any height) PPO found a lunge:
    the head between 0.1 and 1.2 m, a fall every ~50 steps, 0.5 m/s, and more reward than
    standing still, since the wide standing margin pays a crouch half of standing."""
    fall_height: float = 0.5
    """A fall is counted when the head drops below this. The walking gaits PPO finds here dip
    the head to 0.65-0.8 m every stride (a fall line at 1 m counted each stride as a fall);
    a fall takes it to ~0.1 m."""
    standing_frac: float = 0.5
    """Share of episodes that start upright (the rest start lying, as in the maze)."""
    reset_pool: int = 4096
    """Lying start states made once when the env is built (the maze reset, 40 random actions)."""


def tolerance(x, lower, upper, margin, sigmoid='gaussian', value_at_margin=0.1):
    """dm_control's `rewards.tolerance`: 1 inside [lower, upper]; outside it falls with the
    distance d / margin to `value_at_margin` at one margin, along a gaussian (exp(-(d s)^2 / 2)),
    a linear (1 - d (1 - v), floored at 0) or a quadratic (1 - d^2 (1 - v), floored at 0)."""
    inside = (x >= lower) & (x <= upper)
    d = jnp.where(x < lower, lower - x, x - upper) / margin
    if sigmoid == 'gaussian':
        scale = math.sqrt(-2.0 * math.log(value_at_margin))
        out = jnp.exp(-0.5 * (d * scale) ** 2)
    elif sigmoid == 'linear':
        out = jnp.maximum(1.0 - d * (1.0 - value_at_margin), 0.0)
    elif sigmoid == 'quadratic':
        out = jnp.maximum(1.0 - d * d * (1.0 - value_at_margin), 0.0)
    else:
        raise ValueError(f'unknown sigmoid {sigmoid!r}')
    return jnp.where(inside, 1.0, out)


def walk_reward(head_z, up_z, action, speed, cfg: HumanoidDirectionConfig):
    """The task's reward and its terms (module docstring), from the state's head height, the
    torso's z axis z component, the action and the speed along the command."""
    standing = tolerance(head_z, cfg.stand_height, jnp.inf, cfg.stand_margin, 'linear', 0.0)
    upright = tolerance(up_z, 0.9, jnp.inf, 1.9, 'linear', 0.0)
    control = (4.0 + tolerance(action, 0.0, 0.0, 1.0, 'quadratic', 0.0).mean()) / 5.0
    on_feet = tolerance(head_z, cfg.stand_height, jnp.inf, cfg.move_stand_margin)
    move = (5.0 * tolerance(speed, cfg.target_speed, jnp.inf, cfg.target_speed, 'linear', 0.0) * on_feet + 1.0) / 6.0
    return standing * upright * control * move, dict(standing=standing, upright=upright, move=move)


class HumanoidDirectionEnv(DirectionTask):
    """One humanoid on an open floor, commanded to walk along a direction (module docstring)."""

    body = 'humanoid'
    frame_skip = HumanoidMazeEnv.frame_skip
    obs_dim, act_dim = OBS_DIM, ACT_DIM
    metric_names = ('speed', 'head_height', 'falls', 'standing', 'upright', 'move')
    obs_desc = 'concat(humanoid observation without xy (67), direction)'

    def __init__(self, cfg: HumanoidDirectionConfig = HumanoidDirectionConfig(), pool_batch: int | None = None):
        mj_model = build_humanoid_spec(None, max_contacts=HumanoidMazeEnv.mjx_max_contacts).compile()
        super().__init__(cfg, mj_model, put_task_model(mj_model, cfg, HumanoidMazeEnv))
        self._qpos0 = jnp.asarray(mj_model.qpos0, jnp.float32)
        self.pool_qpos, self.pool_qvel = self._lying_pool(cfg.reset_pool, pool_batch)

    def _lying_pool(self, n, batch):
        """n states of the maze reset (random pose, 40 random actions), in batches (XLA's CPU
        runtime stalled on a 48-world batch of the pose draw's while loop; 8 runs)."""
        batch = batch or (8 if jax.default_backend() == 'cpu' else 512)
        steps = HumanoidMazeEnv.num_random_reset_steps

        @jax.jit
        def make(keys):
            def one(key):
                k_pose, k_act = jax.random.split(key)
                data = body.random_pose(self.model, self.mj_model, k_pose)
                acts = jax.random.uniform(k_act, (steps, self.act_dim), minval=-1.0, maxval=1.0)
                data = jax.lax.scan(lambda d, a: (self.substeps(d, a), None), data, acts)[0]
                return data.qpos.at[:2].set(0.0), data.qvel
            return jax.vmap(one)(keys)

        keys = jax.random.split(jax.random.PRNGKey(12345), -(-n // batch) * batch).reshape(-1, batch, 2)
        parts = [make(k) for k in keys]
        return (jnp.concatenate([p[0] for p in parts])[:n], jnp.concatenate([p[1] for p in parts])[:n])

    def body_obs(self, data):
        return body.observe(self.model, data)[2:]

    def init_data(self, key):
        k_up, k_yaw, k_pick, k_vel = jax.random.split(key, 4)
        upright = self._qpos0.at[3:7].set(with_yaw(self._qpos0[3:7], jax.random.uniform(k_yaw, (), maxval=2 * jnp.pi)))
        i = jax.random.randint(k_pick, (), 0, self.pool_qpos.shape[0])
        up = jax.random.uniform(k_up) < self.cfg.standing_frac
        qpos = jnp.where(up, upright, self.pool_qpos[i])
        qvel = jnp.where(up, 0.1 * jax.random.normal(k_vel, (self.mj_model.nv,)), self.pool_qvel[i])
        return self._data0.replace(qpos=qpos, qvel=qvel)

    def reward(self, s: DirState, data, obs, action):
        cfg = self.cfg
        speed = jnp.dot(data.qpos[:2] - s.data.qpos[:2], s.direction) / self.dt
        reward, terms = walk_reward(obs[HEAD_Z], obs[UP_Z], action, speed, cfg)
        falls = (s.obs[HEAD_Z] >= cfg.fall_height) & (obs[HEAD_Z] < cfg.fall_height)
        return reward, jnp.zeros((), bool), dict(speed=speed, head_height=obs[HEAD_Z], falls=falls.astype(jnp.float32),
                                                 **terms)


class HumanoidMazeTask(HumanoidDirectionEnv):
    """The maze fine-tune: the same task in a maze (the maze env's model and physics, walls
    placed around the torso's cell), commanded by the BFS oracle as the navigate collector
    commands it: each episode starts in a uniform free cell (OGBench's start noise) with a
    uniform vertex-cell goal, a new one whenever the torso comes within the success radius;
    the command is the unit direction to the oracle's subgoal (the goal itself in its cell).
    Starts, reward and metrics as on the open floor (the lying pool is made there), plus
    `goals`: goals reached per step."""

    metric_names = HumanoidDirectionEnv.metric_names + ('goals',)

    def __init__(self, cfg: HumanoidDirectionConfig, maze: str, pool_batch: int | None = None):
        floor = HumanoidDirectionEnv(cfg, pool_batch)
        self.maze_env = HumanoidMazeEnv(EnvConfig(body='humanoid', maze=maze, solver_iterations=cfg.solver_iterations,
                                                  ls_iterations=cfg.ls_iterations))
        DirectionTask.__init__(self, cfg, self.maze_env.mj_model, self.maze_env.model)
        self._qpos0 = floor._qpos0
        self.pool_qpos, self.pool_qvel = floor.pool_qpos, floor.pool_qvel
        self.tables = self.maze_env.tables

    def physics(self, data, action):
        return self.maze_env.physics(data, action)

    def init_data(self, key):
        k_pose, k_cell, k_noise = jax.random.split(key, 3)
        data = super().init_data(k_pose)
        cell = jax.random.randint(k_cell, (), 0, self.tables.free_xy.shape[0])
        return self.maze_env.set_xy(data, self.maze_env.noise_xy(k_noise, self.tables.free_xy[cell]))

    def _goal(self, key):
        k_cell, k_noise = jax.random.split(key)
        cell = jax.random.categorical(k_cell, jnp.where(self.tables.vertex, 0.0, -jnp.inf))
        return self.maze_env.noise_xy(k_noise, self.tables.free_xy[cell])

    def _oracle(self, xy, goal):
        goal_cell = jnp.maximum(mazes.cell_of(self.tables, goal), 0)
        sub = jnp.where(mazes.cell_of(self.tables, xy) == goal_cell, goal, mazes.oracle_subgoal(self.tables, xy, goal_cell))
        return (sub - xy) / (jnp.linalg.norm(sub - xy) + 1e-6)

    def first_command(self, data, key):
        goal = self._goal(key)
        return self._oracle(data.qpos[:2], goal), goal

    def next_command(self, s: DirState, data, t, key):
        xy = data.qpos[:2]
        reached = jnp.linalg.norm(xy - s.goal) <= self.maze_env.success_radius
        goal = jnp.where(reached, self._goal(key), s.goal)
        return self._oracle(xy, goal), goal

    def reward(self, s: DirState, data, obs, action):
        reward, terminated, metrics = super().reward(s, data, obs, action)
        reached = jnp.linalg.norm(data.qpos[:2] - s.goal) <= self.maze_env.success_radius
        return reward, terminated, dict(metrics, goals=reached.astype(jnp.float32))


@dataclasses.dataclass(frozen=True)
class HumanoidExpertConfig(ExpertTrainConfig):
    """Train the humanoid's direction-following expert with PPO on the open-floor MJX env."""

    out: str = 'runs/humanoid_expert'
    """Output directory: humanoid_expert.npz (the policy), ppo_state.msgpack, progress.csv."""
    env: HumanoidDirectionConfig = HumanoidDirectionConfig()
    """The task."""
    ppo: PPOConfig = PPOConfig(num_envs=8192, unroll_length=20, num_minibatches=16, discount=0.98,
                               entropy_coef=1e-3, policy_hidden=(256, 256), value_hidden=(512, 256, 256))
    """PPO hyperparameters (a 40 Hz body: a longer unroll and horizon than the ant's)."""
    maze: str | None = None
    """None: the open floor. A layout (e.g. giant): the maze fine-tune (`HumanoidMazeTask`),
    usually with --init naming the open-floor run."""


def make_task(cfg: HumanoidExpertConfig, pool_batch: int | None = None) -> HumanoidDirectionEnv:
    """The open-floor task, or the maze fine-tune when `cfg.maze` names a layout."""
    if cfg.maze is None:
        return HumanoidDirectionEnv(cfg.env, pool_batch)
    return HumanoidMazeTask(cfg.env, cfg.maze, pool_batch)


def main(argv=None):
    import tyro

    cfg = tyro.cli(HumanoidExpertConfig, args=argv)
    try:
        t0 = time.perf_counter()
        task = make_task(cfg)
        print(f'built the task (its model and {cfg.env.reset_pool} lying starts) in {time.perf_counter() - t0:.1f} s',
              flush=True)
        train(cfg, task, log=lambda s: print(s, flush=True))
    except ValueError as e:
        sys.exit(f'error: {e}')


if __name__ == '__main__':
    main()
