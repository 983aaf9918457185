"""Scaling over the GPUs of one machine: the pointmaze protocol as one program (dataset
collection -> updates -> evaluation, as bench/protocol.py) for a fixed number of seeds on
1, 2, ... N devices of the same host, the 1-device run being the baseline.

  python bench/bench_scaling.py [--env pointmaze-medium-navigate] [--seeds 8] [--devices 1 2 8]
  XLA_FLAGS=--xla_force_host_platform_device_count=4 JAX_PLATFORMS=cpu python bench/bench_scaling.py \
      --env pointmaze-tiny-navigate --train-steps 200 --log-interval 100 --eval-episodes 2 \
      --eval-episode-length 50 --num-episodes 8 --hidden-dims 32 32 --batch-size 64   # CPU smoke run

Placement (mjx_gcrl.sharding): k devices hold seeds / k seeds each and train them with no
communication; collection splits its episodes over the k devices, then the dataset is
replicated (one all-gather). Efficiency = t(1 device) / (k * t(k devices)).

NVLink multicast stays off: NCCL_NVLS_ENABLE=0 is set unless the environment says
otherwise, because on shared multi-GPU hosts a program using multicast can take the
host's GPUs out of service. Writes bench_scaling.md / .json to $OUT when set.
"""

import os

os.environ.setdefault('NCCL_NVLS_ENABLE', '0')

import argparse  # noqa: E402
import time  # noqa: E402

import jax  # noqa: E402
import numpy as np  # noqa: E402

from bench.common import table  # noqa: E402
from mjx_gcrl.config import TrainConfig  # noqa: E402
from mjx_gcrl.trainer import make_train, seed_keys  # noqa: E402


def main():
    p = argparse.ArgumentParser()
    p.add_argument('--env', default='pointmaze-medium-navigate')
    p.add_argument('--agent', default='pi-hiql')
    p.add_argument('--seeds', type=int, default=8)
    p.add_argument('--devices', nargs='+', type=int, default=None,
                   help='device counts to time besides 1 (default: 2 and all visible; those that divide --seeds)')
    p.add_argument('--train-steps', type=int, default=100_000)
    p.add_argument('--eval-interval', type=int, default=None, help='default: --train-steps (one evaluation)')
    p.add_argument('--log-interval', type=int, default=10_000)
    p.add_argument('--eval-episodes', type=int, default=50)
    p.add_argument('--eval-episode-length', type=int, default=None)
    p.add_argument('--num-episodes', type=int, default=None, help='episodes collected (default: the card\'s)')
    p.add_argument('--batch-size', type=int, default=1024)
    p.add_argument('--hidden-dims', nargs='+', type=int, default=None)
    p.add_argument('--dtype', default='float32')
    a = p.parse_args()
    visible = jax.device_count()
    counts = a.devices or sorted({1, 2, visible})
    counts = sorted({1} | {k for k in counts if k <= visible and a.seeds % k == 0})  # 1: the baseline
    rows, base = [], None
    for k in counts:
        cfg = TrainConfig(env=a.env, agent=a.agent, seeds=a.seeds, devices=k, train_steps=a.train_steps,
                          eval_interval=a.eval_interval or a.train_steps, log_interval=a.log_interval,
                          eval_episodes=a.eval_episodes, eval_episode_length=a.eval_episode_length,
                          batch_size=a.batch_size, dtype=a.dtype, progress=False,
                          hidden_dims=tuple(a.hidden_dims) if a.hidden_dims else None)
        tr, train = make_train(cfg, num_episodes=a.num_episodes)
        keys = seed_keys(cfg)
        t0 = time.perf_counter()
        compiled = jax.jit(train).lower(keys).compile()
        comp = time.perf_counter() - t0
        t0 = time.perf_counter()
        states, evals, _ = jax.block_until_ready(compiled(keys))
        wall = time.perf_counter() - t0
        used = len(jax.tree.leaves(states)[0].sharding.device_set)
        assert used == k, f'the train state sits on {used} devices, expected {k}'
        base = wall if k == 1 else base
        speedup = base / wall
        final = np.asarray(evals['success'])[-1]  # [S]
        rows.append([k, a.seeds // k, f'{comp:.0f}', f'{wall:.1f}', f'{a.seeds * a.train_steps / wall:,.0f}',
                     f'{speedup:.2f}x', f'{100 * speedup / k:.0f}%',
                     f'{100 * final.mean():.1f} +- {100 * final.std():.1f}'])
        print(rows[-1], flush=True)
        del compiled, states, evals
    table(f'scaling over devices, {a.env} {a.agent}, {a.seeds} seeds, {a.train_steps} updates + collection + '
          f'evaluation in one program, on {jax.devices()[0].device_kind}',
          ['devices', 'seeds/device', 'compile s', 'run s', 'seed-upd/s', 'speedup', 'efficiency', 'final success %'],
          rows, 'bench_scaling.md')


if __name__ == '__main__':
    main()
