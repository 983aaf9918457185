"""How well a direction-following expert (the shipped ant's, or --body humanoid with its
file) follows a commanded direction: mean speed along the
direction (m/s) over N envs x 1000 steps, a new direction every 100 steps, with the
dataset recipes' action noise (0.2 navigate/stitch, 1.0 explore) and two baselines (zero
and uniformly random actions) measured in the same run; under the physics the expert was
trained with (the maze body's MJX solver budget) and under the model's own 100 / 50 iterations.
Falls: the ant's terminations (flipped, or its torso out of its height range); the
humanoid's head dropping through its fall height (`HumanoidDirectionConfig.fall_height`, 0.5 m,
whatever the file was trained with: a metric, not part of training; its episodes start lying
as often as its training's did, so the speed includes getting up). Reward: the training task's, per step.

  python bench/bench_expert.py [--envs 1024] [--steps 1000] [--expert PATH] [--physics train model]
  python bench/bench_expert.py --body humanoid --expert runs/humanoid_expert/humanoid_expert.npz
"""

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from bench.common import table, timed
from mjx_gcrl.expert import direction
from mjx_gcrl.expert import humanoid as humanoid_expert
from mjx_gcrl.expert import policy as expert_policy

TASKS = {'ant': (direction.DirectionEnvConfig, direction.DirectionEnv),
         'humanoid': (humanoid_expert.HumanoidDirectionConfig, humanoid_expert.HumanoidDirectionEnv)}

# name -> (expert weight, Gaussian noise std, uniform random actions)
POLICIES = {
    'expert (deterministic)': (1.0, 0.0, 0.0),
    'expert + N(0, 0.2) (navigate/stitch data)': (1.0, 0.2, 0.0),
    'expert + N(0, 1.0) (explore data)': (1.0, 1.0, 0.0),
    'zero actions (baseline)': (0.0, 0.0, 0.0),
    'uniform random actions (baseline)': (0.0, 0.0, 1.0),
}


def make_run(env, policy, steps):
    act_dim = env.act_dim
    # the humanoid's falls are a metric (it is never terminated); the ant's are its terminations
    falls = 'falls' in env.metric_names

    def run(key, w, noise, uniform):
        k_reset, k_run = jax.random.split(key)
        s = env.reset(k_reset)

        def one_step(s, k):
            k1, k2 = jax.random.split(k)
            a = w * policy(s.obs[:-2], s.obs[-2:]) + noise * jax.random.normal(k1, (act_dim,))
            a = a + uniform * jax.random.uniform(k2, (act_dim,), minval=-1.0, maxval=1.0)
            s = env.step(s, jnp.clip(a, -1.0, 1.0))
            return s, (s.metrics['speed'], s.metrics['falls'] if falls else s.terminated.astype(jnp.float32),
                       s.reward)

        _, (speed, fell, reward) = jax.lax.scan(one_step, s, jax.random.split(k_run, steps))
        return speed.mean(), fell.sum(), reward.mean()

    return jax.jit(jax.vmap(run, in_axes=(0, None, None, None)))


def main():
    p = argparse.ArgumentParser()
    p.add_argument('--envs', type=int, default=1024)
    p.add_argument('--steps', type=int, default=1000)
    p.add_argument('--body', default='ant', choices=list(TASKS))
    p.add_argument('--expert', default=None, help="expert .npz (default: the body's, policy.expert_path)")
    p.add_argument('--physics', nargs='+', default=['train', 'model'], choices=['train', 'model'],
                   help="train: the solver budget the expert was trained with; model: the model's own 100 / 50")
    p.add_argument('--policies', nargs='+', default=list(POLICIES), choices=list(POLICIES))
    a = p.parse_args()
    path = a.expert or expert_policy.expert_path(a.body)
    policy = expert_policy.load_expert(path, a.body)
    card = expert_policy.load_expert_file(path, a.body)[3]
    task_cfg, task = TASKS[a.body]
    trained = task_cfg(**{k: v for k, v in card.get('env', {}).items()
                          if k in {f.name for f in dataclasses.fields(task_cfg)} - {'fall_height'}})
    keys = jax.random.split(jax.random.PRNGKey(0), a.envs)
    rows = []
    for physics in a.physics:
        solver = card.get('solver', {})
        cfg = dataclasses.replace(trained, solver_iterations=solver.get('iterations'),
                                  ls_iterations=solver.get('ls_iterations'))
        if physics == 'model':
            cfg = dataclasses.replace(cfg, solver_iterations=100, ls_iterations=50)
        env = task(cfg)
        label = f'{physics} ({env.mj_model.opt.iterations}/{env.mj_model.opt.ls_iterations} iterations)'
        run = make_run(env, policy, a.steps)
        for i, name in enumerate(a.policies):
            first, best, (speed, fell, reward) = timed(run, keys, *POLICIES[name], repeats=0 if i else 1)
            secs = best if np.isfinite(best) else first
            speed, fell, reward = np.asarray(speed), np.asarray(fell), np.asarray(reward)
            rows.append([name, label, f'{speed.mean():.3f}', f'{speed.std():.3f}',
                         f'{fell.sum() / (a.envs * a.steps) * 1000:.2f}', f'{reward.mean():.3f}',
                         f'{a.envs * a.steps / secs:,.0f}'])
            print(rows[-1], flush=True)
    ft = card.get('finetune')
    steps = f'{card.get("env_steps", 0):,} open-floor' + (f' + {ft["env_steps"]:,} maze' if ft else '')
    table(f'{a.body} expert ({steps} training steps): {a.envs} envs x {a.steps} steps, '
          f'new direction every {trained.direction_every} on {jax.devices()[0].device_kind}',
          ['policy', 'physics', 'speed along direction m/s', 'std over envs', 'falls per 1000 steps',
           'reward per step (its training task)', 'env steps/s'],
          rows, 'bench_expert.md')


if __name__ == '__main__':
    main()
