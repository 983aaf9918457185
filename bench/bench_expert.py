"""How well the shipped ant expert follows a commanded direction: mean speed along the
direction (m/s) over N envs x 1000 steps, a new direction every 100 steps, with the
dataset recipes' action noise (0.2 navigate/stitch, 1.0 explore) and two baselines (zero
and uniformly random actions) measured in the same run; under the physics the expert was
trained with (the maze ant's MJX solver budget) and under the model's own 100 / 50 iterations.

  python bench/bench_expert.py [--envs 1024] [--steps 1000] [--expert PATH] [--physics train model]
"""

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from bench.common import table, timed
from mjx_gcrl.expert import direction
from mjx_gcrl.expert import policy as expert_policy

# name -> (expert weight, Gaussian noise std, uniform random actions)
POLICIES = {
    'expert (deterministic)': (1.0, 0.0, 0.0),
    'expert + N(0, 0.2) (navigate/stitch data)': (1.0, 0.2, 0.0),
    'expert + N(0, 1.0) (explore data)': (1.0, 1.0, 0.0),
    'zero actions (baseline)': (0.0, 0.0, 0.0),
    'uniform random actions (baseline)': (0.0, 0.0, 1.0),
}


def make_run(env, policy, steps):
    def run(key, w, noise, uniform):
        k_reset, k_run = jax.random.split(key)
        s = env.reset(k_reset)

        def body(s, k):
            k1, k2 = jax.random.split(k)
            a = w * policy(s.obs[:-2], s.obs[-2:]) + noise * jax.random.normal(k1, (direction.ACT_DIM,))
            a = a + uniform * jax.random.uniform(k2, (direction.ACT_DIM,), minval=-1.0, maxval=1.0)
            s = env.step(s, jnp.clip(a, -1.0, 1.0))
            return s, (s.metrics['speed'], s.terminated)

        _, (speed, fell) = jax.lax.scan(body, s, jax.random.split(k_run, steps))
        return speed.mean(), fell.sum()

    return jax.jit(jax.vmap(run, in_axes=(0, None, None, None)))


def main():
    p = argparse.ArgumentParser()
    p.add_argument('--envs', type=int, default=1024)
    p.add_argument('--steps', type=int, default=1000)
    p.add_argument('--expert', default=None, help='expert .npz (default: the shipped one)')
    p.add_argument('--physics', nargs='+', default=['train', 'model'], choices=['train', 'model'],
                   help="train: the solver budget the expert was trained with; model: the model's own 100 / 50")
    p.add_argument('--policies', nargs='+', default=list(POLICIES), choices=list(POLICIES))
    a = p.parse_args()
    policy = expert_policy.load_expert(a.expert)
    card = expert_policy.load_expert_file(a.expert)[3]
    trained = direction.DirectionEnvConfig(**{k: v for k, v in card.get('env', {}).items()
                                           if k in {f.name for f in dataclasses.fields(direction.DirectionEnvConfig)}})
    keys = jax.random.split(jax.random.PRNGKey(0), a.envs)
    rows = []
    for physics in a.physics:
        solver = card.get('solver', {})
        cfg = dataclasses.replace(trained, solver_iterations=solver.get('iterations'),
                                  ls_iterations=solver.get('ls_iterations'))
        if physics == 'model':
            cfg = dataclasses.replace(cfg, solver_iterations=100, ls_iterations=50)
        env = direction.DirectionEnv(cfg)
        label = f'{physics} ({env.mj_model.opt.iterations}/{env.mj_model.opt.ls_iterations} iterations)'
        run = make_run(env, policy, a.steps)
        for i, name in enumerate(a.policies):
            first, best, (speed, fell) = timed(run, keys, *POLICIES[name], repeats=0 if i else 1)
            secs = best if np.isfinite(best) else first
            speed, fell = np.asarray(speed), np.asarray(fell)
            rows.append([name, label, f'{speed.mean():.3f}', f'{speed.std():.3f}',
                         f'{fell.sum() / (a.envs * a.steps) * 1000:.2f}', f'{a.envs * a.steps / secs:,.0f}'])
            print(rows[-1], flush=True)
    ft = card.get('finetune')
    steps = f'{card.get("env_steps", 0):,} open-floor' + (f' + {ft["env_steps"]:,} maze' if ft else '')
    table(f'ant expert ({steps} training steps): {a.envs} envs x {a.steps} steps, '
          f'new direction every {trained.direction_every} on {jax.devices()[0].device_kind}',
          ['policy', 'physics', 'speed along direction m/s', 'std over envs', 'falls per 1000 steps', 'env steps/s'],
          rows, 'bench_expert.md')


if __name__ == '__main__':
    main()
