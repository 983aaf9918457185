"""Training throughput: scanned, device-sampled, vmapped updates vs a host-loop baseline.

The baseline is the pattern of the reference implementation: numpy goal relabelling on
the host for every update, then one jitted update call per batch.

  python bench/bench_train.py [--env pointmaze-medium-navigate] [--agents pi-hiql hiql]
  python bench/bench_train.py --agents hiql gcbc gciql pi-gciql crl --configs bfloat16:8 --host-updates 0
"""

import argparse
import dataclasses
import os
import time

import jax
import numpy as np

from bench.common import table, train_config
from mjx_gcrl import collect, data
from mjx_gcrl.agents import AGENTS
from mjx_gcrl.config import TrainConfig, resolve_frozen_kernel
from mjx_gcrl.trainer import Trainer, seed_keys


def host_sample(rng, d, batch, c):
    """numpy goal relabelling with the same semantics as mjx_gcrl.data.sample."""
    n = d['observations'].shape[0]
    idx = rng.integers(0, n, batch)
    final = d['traj_end'][idx]

    def goals(p_cur, p_traj, geom):
        rand = rng.integers(0, n, batch)
        if geom:
            mid = np.minimum(idx + rng.geometric(1 - c.discount, batch), final)
        else:
            u = rng.random(batch)
            mid = np.round(np.minimum(idx + 1, final) * u + final * (1 - u)).astype(int)
        g = np.where(rng.random(batch) < p_traj / (1 - p_cur + 1e-6), mid, rand)
        return np.where(rng.random(batch) < p_cur, idx, g)

    vg = goals(c.value_p_curgoal, c.value_p_trajgoal, c.value_geom_sample)
    ag = goals(c.actor_p_curgoal, c.actor_p_trajgoal, c.actor_geom_sample)
    u = rng.random(batch)
    hg = np.round(np.minimum(idx + 1, final) * u + final * (1 - u)).astype(int)
    ht = np.minimum(idx + c.subgoal_steps, hg)
    obs = d['observations']
    succ = (idx == vg).astype(np.float32)
    return dict(observations=obs[idx], next_observations=d['next_observations'][idx], actions=d['actions'][idx],
                value_goals=obs[vg], rewards=succ - 1.0, masks=1.0 - succ, actor_goals=obs[ag],
                low_actor_goals=obs[np.minimum(idx + c.subgoal_steps, final)], high_actor_goals=obs[hg],
                high_actor_targets=obs[ht])


def main():
    p = argparse.ArgumentParser()
    p.add_argument('--env', default='pointmaze-medium-navigate')
    p.add_argument('--agents', nargs='+', default=['pi-hiql', 'hiql'], help="agent names, or 'all' (the registry)")
    p.add_argument('--chunk', type=int, default=1000)
    p.add_argument('--host-updates', type=int, default=300)
    p.add_argument('--dataset-dir', default='datasets')
    p.add_argument('--num-episodes', type=int, default=200)
    p.add_argument('--configs', nargs='+', default=['float32:1', 'float32:8', 'bfloat16:8'],
                   help='dtype:seeds[:unfold|:fold|:foldout][:xla|:pallas|:auto], e.g. bfloat16:8:unfold '
                        '(unfold / fold / foldout: TrainConfig.fold_norm none / weights (default) / output; '
                        'xla / pallas / auto: TrainConfig.frozen_kernel, default auto: pallas on a GPU in bfloat16)')
    p.add_argument('--hidden-dims', type=int, nargs='+', default=None, help='every MLP (default: 512 512 512)')
    p.add_argument('--batch-size', type=int, default=1024)
    p.add_argument('--label', default='', help='what differs in this run (e.g. its XLA_FLAGS), for the table')
    p.add_argument('--out-name', default='bench_train.md')
    a = p.parse_args()
    if a.host_updates < 0:
        raise SystemExit('--host-updates must be >= 0 (0 skips the host-loop baseline)')
    path = os.path.join(a.dataset_dir, collect.file_stem(a.env) + '.npz')
    if os.path.isfile(path):
        ds = data.load_dataset(path)
    else:  # throughput barely depends on the dataset size: generate a small one in memory
        ds = data.dataset_from_arrays(collect.collect(collect.load_recipe(a.env), num_episodes=a.num_episodes))
    host = {k: np.asarray(v) for k, v in dataclasses.asdict(ds).items()}
    rows = []
    for agent in (sorted(AGENTS) if a.agents == ['all'] else a.agents):
        cfg = TrainConfig(env=a.env, agent=agent, seeds=1, log_interval=a.chunk, eval_interval=a.chunk,
                          train_steps=a.chunk, batch_size=a.batch_size,
                          hidden_dims=None if a.hidden_dims is None else tuple(a.hidden_dims), progress=False)
        base = None
        if a.host_updates:  # (no compile of the host loop's update without it)
            tr = Trainer(cfg)
            st = tr.init(seed_keys(cfg), tr.geometry(ds))
            one = jax.tree.map(lambda x: x[0], st.agent)
            upd = jax.jit(lambda ag, b: ag.update(b))
            rng = np.random.default_rng(0)
            one, _ = upd(one, host_sample(rng, host, cfg.batch_size, tr.sampler_cfg))
            jax.block_until_ready(one)
            t0 = time.perf_counter()
            for _ in range(a.host_updates):
                one, info = upd(one, host_sample(rng, host, cfg.batch_size, tr.sampler_cfg))
            jax.block_until_ready(one)
            base = a.host_updates / (time.perf_counter() - t0)
            rows.append([agent, 'host loop (baseline)', 'float32', 1, f'{base:,.0f}', f'{base:,.0f}', '1.0x', '-', '-'])
            print(rows[-1], flush=True)
        for spec in a.configs:
                cfg = train_config(cfg, spec)
                dtype, s = cfg.dtype, cfg.seeds
                tr = Trainer(cfg)
                st = tr.init(seed_keys(cfg), tr.geometry(ds))
                t0 = time.perf_counter()
                st, m = tr.run_chunk(st, ds)
                jax.block_until_ready(st)
                comp = time.perf_counter() - t0
                t0 = time.perf_counter()
                st, m = tr.run_chunk(st, ds)
                jax.block_until_ready(st)
                ups = a.chunk / (time.perf_counter() - t0)
                rows.append([agent, f'scan x{a.chunk} (compile {comp:.0f} s)',
                             dtype + f' (LayerNorm fold: {cfg.fold_norm})'
                             + (' (frozen passes: pallas)'
                                if resolve_frozen_kernel(cfg) == 'pallas' else '')
                             + (' (frozen passes: interpreted kernels)' if cfg.frozen_kernel == 'interpret' else ''),
                             s, f'{ups:,.0f}',
                             f'{ups * s:,.0f}', f'{ups * s / base:.1f}x' if base else '-',
                             # the same seeds and batches in every config: what it computes, side by side
                             f"{float(np.mean(m['value/loss'])):.4f}" if 'value/loss' in m else '-',  # GCBC, CRL: no V
                             f"{float(np.mean(m['total_loss'])):.4f}"])
                print(rows[-1], flush=True)
    label = f' ({a.label})' if a.label else ''
    table(f'training throughput{label}, {a.env}, batch {a.batch_size}, on {jax.devices()[0].device_kind}',
          ['agent', 'loop', 'dtype', 'seeds', 'updates/s', 'seed-updates/s', 'vs host loop',
           f'value loss, updates {a.chunk + 1}-{2 * a.chunk}', 'total loss'], rows, a.out_name)


if __name__ == '__main__':
    main()
