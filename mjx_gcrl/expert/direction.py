"""The open-floor task the ant's locomotion expert learns: walk along a commanded xy direction.

`DirectionEnv`: one ant on the open floor of `env.ant.build_ant_spec(maze=None)`, stepped
like the maze's ant (`mjx_gcrl.env.physics`: the C engine's RK4 and contact rules):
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
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import jax
import jax.numpy as jnp
from flax import struct
from mujoco import mjx

from mjx_gcrl.env import physics
from mjx_gcrl.env.ant import AntMazeEnv, build_ant_spec
from mjx_gcrl.env.maze import make_mjx_data, put_mjx_model

OBS_DIM, ACT_DIM = 29, 8


@dataclasses.dataclass(frozen=True)
class DirectionConfig:
    """What every body's open-floor direction task is configured by."""

    episode_length: int = 1000
    """Env steps before an episode is truncated (and the body reset)."""
    direction_every: int = 100
    """Env steps between new commanded directions (OGBench: 100)."""
    solver_iterations: Optional[int] = None
    """Newton iterations of the constraint solver (None: the maze body's budget, e.g.
    `AntMazeEnv.mjx_solver_iterations`, so the expert learns the physics it collects data in)."""
    ls_iterations: Optional[int] = None
    """Line-search iterations per Newton iteration (None: the maze body's, e.g. `AntMazeEnv.mjx_ls_iterations`)."""


@dataclasses.dataclass(frozen=True)
class DirectionEnvConfig(DirectionConfig):
    """The ant's open-floor direction-following task."""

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


def put_task_model(mj_model, cfg: DirectionConfig, maze_env_cls):
    """The MJX model of a direction task: cfg's solver budget, else the maze body's
    (`maze_env_cls.mjx_solver_iterations` / `mjx_ls_iterations`; None there: the model's own)."""
    return put_mjx_model(
        mj_model,
        cfg.solver_iterations if cfg.solver_iterations is not None else maze_env_cls.mjx_solver_iterations,
        cfg.ls_iterations if cfg.ls_iterations is not None else maze_env_cls.mjx_ls_iterations)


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
    goal: jax.Array        # the goal xy of tasks that have one (a maze's), else zeros


def random_direction(key):
    angle = jax.random.uniform(key, (), minval=0.0, maxval=2 * jnp.pi)
    return jnp.stack([jnp.cos(angle), jnp.sin(angle)])


def _quat_mul(a, b):
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return jnp.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                      w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


class DirectionTask:
    """What every body's open-floor direction task shares: the commanded direction (a new
    one every `cfg.direction_every` steps), truncation after `cfg.episode_length` steps,
    and the automatic reset. Pure reset/step (PPO's env protocol, see
    mjx_gcrl/expert/ppo.py). A body supplies `init_data` (an episode's first state),
    `physics`, `body_obs(data)` (the observation before the direction is appended),
    `reward(prev_state, data, body_obs(data), action) -> (reward, terminated, metrics)` and
    `metric_names`; `cfg` needs `episode_length` and `direction_every`. A task with goals
    overrides `first_command` and `next_command` (the direction, and the goal)."""

    body: str
    frame_skip = 5
    obs_dim: int
    act_dim: int
    metric_names: tuple[str, ...]

    def __init__(self, cfg, mj_model, model):
        self.cfg, self.mj_model, self.model = cfg, mj_model, model
        self.dt = float(mj_model.opt.timestep) * self.frame_skip
        self._data0 = make_mjx_data(model)
        self._frame_steps_jit = jax.jit(self._frame_steps)  # traced once per env (see MazeEnv._substeps)

    def _frame_steps(self, data):
        with jax.default_matmul_precision('highest'):  # no TF32 on GPUs (see MazeEnv._frame_steps)
            return jax.lax.fori_loop(0, self.frame_skip, lambda _, d: physics.step(self.model, d), data)

    def substeps(self, data, action):
        """ctrl = action, then frame_skip physics steps (mjx_gcrl.env.physics)."""
        return self._frame_steps_jit(data.replace(ctrl=jnp.clip(action, -1.0, 1.0)))

    def physics(self, data, action):
        return self.substeps(data, action)

    def get_obs(self, data, direction):
        return jnp.concatenate([self.body_obs(data), direction])

    def first_command(self, data, key):
        """(direction, goal) of a fresh episode: a uniform direction, no goal."""
        return random_direction(key), jnp.zeros(2)

    def next_command(self, s: DirState, data, t, key):
        """(direction, goal) after a step to `data` at episode step `t`: a new uniform
        direction every `cfg.direction_every` steps."""
        return jnp.where(t % self.cfg.direction_every == 0, random_direction(key), s.direction), s.goal

    def reset(self, key) -> DirState:
        k_data, k_dir, key = jax.random.split(key, 3)
        data = self.init_data(k_data)
        direction, goal = self.first_command(data, k_dir)
        obs = self.get_obs(data, direction)
        zero = jnp.zeros(())
        return DirState(data=data, obs=obs, direction=direction, key=key, t=jnp.zeros((), jnp.int32), reward=zero,
                        terminated=jnp.zeros((), bool), truncated=jnp.zeros((), bool), final_obs=obs,
                        metrics={k: zero for k in self.metric_names}, goal=goal)

    def first_reset(self, key) -> DirState:
        """reset(key) with the step counter drawn uniformly from [0, episode_length): a run's
        first episodes end at spread times, so a batch of envs is not truncated and restarted
        all in one step every episode_length steps (the humanoid's open floor, which has no
        termination, otherwise gave PPO an iteration of nothing but starts every 50). PPO
        starts its envs with it."""
        k_t, key = jax.random.split(key)
        return self.reset(key).replace(t=jax.random.randint(k_t, (), 0, self.cfg.episode_length))

    def step(self, s: DirState, action) -> DirState:
        cfg = self.cfg
        action = jnp.clip(action, -1.0, 1.0)
        data = self.physics(s.data, action)
        body = self.body_obs(data)
        reward, terminated, metrics = self.reward(s, data, body, action)
        key, k_dir, k_reset = jax.random.split(s.key, 3)
        t = s.t + 1
        direction, goal = self.next_command(s, data, t, k_dir)
        final_obs = jnp.concatenate([body, direction])
        truncated = ~terminated & (t >= cfg.episode_length)
        fresh = self.reset(k_reset)
        done = terminated | truncated
        pick = lambda a, b: jax.tree.map(lambda x, y: jnp.where(done, x, y), a, b)  # noqa: E731
        data, direction, t, obs, goal = pick((fresh.data, fresh.direction, fresh.t, fresh.obs, fresh.goal),
                                             (data, direction, t, final_obs, goal))
        return DirState(data=data, obs=obs, direction=direction, key=key, t=t,
                        reward=reward, terminated=terminated, truncated=truncated, final_obs=final_obs,
                        metrics=metrics, goal=goal)


class DirectionEnv(DirectionTask):
    """One ant on an open floor, commanded to walk along a direction (module docstring)."""

    body = 'ant'
    obs_dim, act_dim = OBS_DIM, ACT_DIM
    metric_names = ('speed', 'ctrl_cost')

    def __init__(self, cfg: DirectionEnvConfig = DirectionEnvConfig()):
        mj_model = build_ant_spec(maze=None, max_contacts=AntMazeEnv.mjx_max_contacts).compile()
        super().__init__(cfg, mj_model, put_task_model(mj_model, cfg, AntMazeEnv))
        self._qpos0 = jnp.asarray(self.mj_model.qpos0, jnp.float32)

    def body_obs(self, data):
        return jnp.concatenate([data.qpos[2:], data.qvel])

    def healthy(self, qpos):
        z_ok = (qpos[2] >= self.cfg.min_z) & (qpos[2] <= self.cfg.max_z)
        up_z = 1.0 - 2.0 * (qpos[4] ** 2 + qpos[5] ** 2)  # world z of the torso's z axis (unit quat)
        return z_ok & (up_z > 0.0) if self.cfg.terminate_flipped else z_ok

    def init_data(self, key):
        k_pos, k_vel, k_yaw = jax.random.split(key, 3)
        m = self.mj_model
        qpos = self._qpos0 + jax.random.uniform(k_pos, (m.nq,), minval=-0.1, maxval=0.1)
        if self.cfg.random_heading:
            qpos = qpos.at[3:7].set(with_yaw(qpos[3:7], jax.random.uniform(k_yaw, (), maxval=2 * jnp.pi)))
        return self._data0.replace(qpos=qpos, qvel=0.1 * jax.random.normal(k_vel, (m.nv,)))

    def reward(self, s: DirState, data, body_obs, action):
        cfg = self.cfg
        speed = jnp.dot(data.qpos[:2] - s.data.qpos[:2], s.direction) / self.dt
        healthy = self.healthy(data.qpos)
        ctrl = cfg.ctrl_cost * jnp.sum(action ** 2)
        return speed + cfg.healthy_reward * healthy - ctrl, ~healthy, dict(speed=speed, ctrl_cost=ctrl)


def with_yaw(quat, yaw):
    """`quat` turned by `yaw` about the world z axis (normalised)."""
    q = _quat_mul(jnp.stack([jnp.cos(yaw / 2), 0.0, 0.0, jnp.sin(yaw / 2)]), quat)
    return q / jnp.linalg.norm(q)
