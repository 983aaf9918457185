"""HIQL beside Pi-HIQL on one dataset, in one process on one device, as many updates as a time budget allows.

  python bench/antmaze_train.py --env antmaze-large-navigate --seeds 4 --time-budget-s 300

The dataset is generated once on the device (the MJX collector with the shipped expert,
timed: the 1M-transition collection figure) and shared by both agents. The agents then
train in alternating chunks of `--chunk` scanned, seed-vmapped updates until the budget
is spent, so both end at the same number of updates; then each is evaluated (5 tasks x
--eval-episodes episodes per seed, 1000 steps, in MJX). Rows are written to $OUT after
every phase, so a run cut short still leaves its collection and training figures.
"""

import argparse
import json
import os
import time

import jax
import numpy as np

from bench.common import table
from mjx_gcrl import collect
from mjx_gcrl.config import TrainConfig
from mjx_gcrl.trainer import Trainer, dataset_from_episodes, eval_keys, seed_keys


def _save(name, obj):
    out = os.environ.get('OUT')
    if out:
        tmp = os.path.join(out, name + '.tmp')
        with open(tmp, 'w') as f:
            json.dump(obj, f, indent=1)
        os.replace(tmp, os.path.join(out, name))


def main():
    p = argparse.ArgumentParser()
    p.add_argument('--env', default='antmaze-large-navigate')
    p.add_argument('--agents', nargs='+', default=['hiql', 'pi-hiql'])
    p.add_argument('--seeds', type=int, default=4)
    p.add_argument('--chunk', type=int, default=1000)
    p.add_argument('--time-budget-s', type=float, default=300.0, help='wall-clock for the training phase')
    p.add_argument('--max-steps', type=int, default=1_000_000)
    p.add_argument('--eval-episodes', type=int, default=50)
    p.add_argument('--dtype', default='float32')
    p.add_argument('--num-episodes', type=int, default=None, help='dataset size override (default: the card)')
    a = p.parse_args()
    dev = jax.devices()[0].device_kind
    log = dict(env=a.env, device=dev, seeds=a.seeds, dtype=a.dtype, chunk=a.chunk)

    trainers = {ag: Trainer(TrainConfig(env=a.env, agent=ag, seeds=a.seeds, eval_episodes=a.eval_episodes,
                                        dtype=a.dtype, log_interval=a.chunk, eval_interval=a.chunk,
                                        progress=False)) for ag in a.agents}
    tr0 = next(iter(trainers.values()))
    recipe = tr0.recipe
    n_eps = a.num_episodes or recipe.num_episodes
    collector = jax.jit(collect.make_collect(tr0.env, recipe, tr0.mesh))
    ckeys = jax.random.split(jax.random.PRNGKey(recipe.seed), n_eps)
    t0 = time.perf_counter()
    compiled = collector.lower(ckeys).compile()
    t_comp = time.perf_counter() - t0
    t0 = time.perf_counter()
    rec = jax.block_until_ready(compiled(ckeys))
    t_run = time.perf_counter() - t0
    dataset = jax.block_until_ready(dataset_from_episodes(jax.tree.map(lambda x: x[:n_eps], rec)))
    del rec
    n_tr = n_eps * recipe.episode_steps
    log['collect'] = dict(episodes=n_eps, transitions=n_tr, compile_s=t_comp, run_s=t_run, per_s=n_tr / t_run)
    print(f'collect {a.env}: {n_tr:,} transitions in {t_run:.1f} s ({n_tr / t_run:,.0f}/s), compile {t_comp:.0f} s',
          flush=True)
    _save('antmaze_train.json', log)

    keys = seed_keys(tr0.cfg)
    states, comp = {}, {}
    for ag, tr in trainers.items():
        t0 = time.perf_counter()
        s = tr.init(keys, tr.geometry(dataset))
        s, m = jax.block_until_ready(tr.run_chunk(s, dataset))  # compiles
        comp[ag] = time.perf_counter() - t0
        states[ag] = s
        print(f'{ag}: init + first chunk (compile) {comp[ag]:.0f} s; {dict((k, float(np.mean(v))) for k, v in m.items())}',
              flush=True)
    steps = a.chunk
    train_s = {ag: 0.0 for ag in trainers}
    last = {}
    t_start = time.perf_counter()
    while steps + a.chunk <= a.max_steps and time.perf_counter() - t_start < a.time_budget_s:
        for ag, tr in trainers.items():
            t0 = time.perf_counter()
            states[ag], m = jax.block_until_ready(tr.run_chunk(states[ag], dataset))
            train_s[ag] += time.perf_counter() - t0
            last[ag] = {k: float(np.mean(v)) for k, v in m.items()}
            if last[ag]['nonfinite']:
                raise FloatingPointError(f'{ag}: non-finite values at update {steps + a.chunk}')
        steps += a.chunk
        log['train'] = dict(updates=steps, seconds=train_s, compile_s=comp, metrics=last)
        _save('antmaze_train.json', log)
    timed_updates = steps - a.chunk
    print(f'trained {steps} updates per seed; ' + ', '.join(
        f'{ag} {a.seeds * timed_updates / max(train_s[ag], 1e-9):,.0f} seed-upd/s' for ag in trainers), flush=True)

    rows = []
    log['eval'] = {}
    for ag, tr in trainers.items():
        t0 = time.perf_counter()
        ev = jax.block_until_ready(tr.evaluate(states[ag], eval_keys(keys, steps)))
        t_ev = time.perf_counter() - t0
        per_task = np.asarray(ev['per_task'])  # [S, T]
        per_seed = per_task.mean(-1)
        log['eval'][ag] = dict(per_task=per_task.tolist(), eval_s=t_ev)
        _save('antmaze_train.json', log)
        rows.append([ag, a.seeds, steps, f'{a.seeds * timed_updates / max(train_s[ag], 1e-9):,.0f}',
                     f'{100 * per_seed.mean():.1f} +- {100 * per_seed.std():.1f}',
                     ' '.join(f'{100 * x:.0f}' for x in per_task.mean(0)), f'{t_ev:.0f}'])
        print(rows[-1], flush=True)
    table(f'{a.env} on {dev}: dataset {n_tr:,} transitions collected in {t_run:.1f} s; both agents '
          f'{steps:,} updates ({a.dtype}), eval {a.eval_episodes} episodes x 5 tasks per seed',
          ['agent', 'seeds', 'updates', 'seed-upd/s', 'success % (mean +- std over seeds)', 'per task %',
           'eval s (incl. compile)'], rows, f'antmaze_train_{a.env}.md')


if __name__ == '__main__':
    main()
