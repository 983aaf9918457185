"""HIQL beside Pi-HIQL on one dataset, in one process on one device, as many updates as a time budget allows.

  python bench/antmaze_train.py --env antmaze-large-navigate --seeds 4 --time-budget-s 300

The dataset is generated once on the device (the MJX collector with the shipped expert,
timed: the 1M-transition collection figure; with --ogbench-steps, tabled beside that many
steps of ogbench's own env loop on one core) and shared by both agents. The agents then
train in alternating chunks of `--chunk` scanned, seed-vmapped updates until the budget
is spent, so both end at the same number of updates; then they are evaluated (5 tasks x
--eval-episodes episodes per seed, OGBench's episode length (1000 steps; the humanoid's 2000,
giant 4000), in MJX). Rows are written to $OUT after
every phase, so a run cut short still leaves its collection and training figures.

Compile time is hidden where the program allows: the agents' training chunks compile in
parallel threads, and the evaluation compiles in a thread while the agents train. Agents
with the same networks (HIQL and Pi-HIQL differ only in their loss) are evaluated as one
program: their parameters stacked along the seed axis, one rollout of every episode of
both, one compile instead of two.

--ledger writes each agent's results-ledger summary (protocol custom: the updates it reached,
one evaluation at the end) to $OUT/ledger/; committed under results/custom/, the report
(python -m mjx_gcrl.report results/) gives the comparison its row.
"""

import argparse
import concurrent.futures
import dataclasses
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from bench.bench_collect import ogbench_steps_per_s
from bench.common import table
from bench.protocol import Job, stem
from mjx_gcrl import collect, ledger
from mjx_gcrl.config import TrainConfig
from mjx_gcrl.runner import atomic_write
from mjx_gcrl.trainer import Trainer, dataset_from_episodes, eval_keys, seed_keys


def _save(name, obj):
    out = os.environ.get('OUT')
    if out:
        atomic_write(os.path.join(out, name), json.dumps(obj, indent=1))


def abstract(tree):
    """ShapeDtypeStructs (with shardings) of a pytree of arrays, for ahead-of-time compiles."""
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), tree)


def aot(fn, *args):
    """(compiled fn, compile seconds) of jitted fn for args (arrays or ShapeDtypeStructs)."""
    t0 = time.perf_counter()
    return fn.lower(*args).compile(), time.perf_counter() - t0


def evaluation_states(states):
    """{agent: states} -> one TrainState stack of every agent's seeds (agents in dict order)
    for a single evaluation program, or None when the agents' policies differ in structure.
    The policy reads only the parameters and the (static) networks, so the optimiser state
    is dropped and the first agent's static fields stand for all."""
    first = next(iter(states.values())).agent
    rep_dim = lambda a: getattr(a.config, 'rep_dim', None)  # noqa: E731  (HIQL's; other agents have none)
    same = all(type(s.agent) is type(first) and s.agent.nets == first.nets and rep_dim(s.agent) == rep_dim(first)
               for s in states.values())
    if not same:
        return None
    trees = [s.replace(agent=s.agent.replace(opt_state=None, config=first.config, nets=first.nets))
             for s in states.values()]
    try:
        return jax.tree.map(lambda *xs: jnp.concatenate(xs), *trees)
    except ValueError:  # pytree structures differ (e.g. one agent carries wall geometry)
        return None


def write_summary(cfg, updates, per_task, transitions, wall_clock_s):
    """One agent's ledger summary (protocol custom: `updates` updates, evaluated once at the
    end; per_task [seeds, tasks]) into $OUT/ledger/, named as bench/protocol.py names its jobs'."""
    cfg = dataclasses.replace(cfg, train_steps=updates, eval_interval=updates, protocol='custom')
    summary = ledger.make_summary(cfg, [(updates, per_task)], dataset_transitions=transitions, num_devices=1,
                                  wall_clock_s=wall_clock_s, source='bench/antmaze_train.py')
    name = stem('custom', Job(cfg.env, cfg.agent, cfg.seed, cfg.seeds).name, cfg.dtype)
    path = os.path.join(os.environ['OUT'], 'ledger', name + '.json')
    os.makedirs(os.path.dirname(path), exist_ok=True)
    atomic_write(path, ledger.dumps(summary, path))
    print(f'ledger summary: {path}', flush=True)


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
    p.add_argument('--ogbench-steps', type=int, default=0,
                   help="time this many steps of ogbench's own env (its C engine, a Python loop on one core, random "
                        'actions) and table the collection beside that loop (0: not)')
    p.add_argument('--ledger', action='store_true',
                   help="write each agent's ledger summary (protocol custom: its updates, one evaluation at the "
                        'end) to $OUT/ledger/, to commit under results/custom/')
    a = p.parse_args()
    if a.ledger and not os.environ.get('OUT'):
        p.error('--ledger writes its summaries to $OUT/ledger/: set OUT')
    t_call = time.perf_counter()
    dev = jax.devices()[0].device_kind
    log = dict(env=a.env, device=dev, seeds=a.seeds, dtype=a.dtype, chunk=a.chunk)

    trainers = {ag: Trainer(TrainConfig(env=a.env, agent=ag, seeds=a.seeds, eval_episodes=a.eval_episodes,
                                        dtype=a.dtype, log_interval=a.chunk, eval_interval=a.chunk,
                                        progress=False)) for ag in a.agents}
    tr0 = next(iter(trainers.values()))
    recipe = tr0.recipe
    n_eps = a.num_episodes or recipe.num_episodes
    collector = jax.jit(collect.make_collect(tr0.env, recipe, tr0.mesh))
    idx = jnp.arange(n_eps, dtype=jnp.int32)  # the episodes of the dataset file (collect.episode_keys)
    ckeys = collect.episode_keys(recipe.seed, jnp.zeros_like(idx), idx)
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
    try:
        sps = a.ogbench_steps and ogbench_steps_per_s(recipe.body, recipe.maze, a.ogbench_steps)
    except (ImportError, OSError) as e:  # no ogbench here: the run goes on without its baseline
        print(f'ogbench baseline unavailable: {e}', flush=True)
        sps = None
    if sps:
        log['collect']['ogbench_steps_per_s'] = sps
        table(f'{a.env}: {n_eps} episodes x {recipe.episode_steps} steps on {dev}',
              ['collector', 'compile s', 'run s', 'transitions/s', 'vs ogbench'],
              [[f'ogbench CPU env loop (1 core, random actions, {a.ogbench_steps} steps timed; baseline)', '-',
                f'{n_tr / sps:.1f} (est.)', f'{sps:,.0f}', '1.0x'],
               ['MJX collector (the expert, one call)', f'{t_comp:.1f}', f'{t_run:.1f}', f'{n_tr / t_run:,.0f}',
                f'{n_tr / t_run / sps:.1f}x']], f'collect_{a.env}.md')
    _save('antmaze_train.json', log)

    keys = seed_keys(tr0.cfg)
    states = {ag: jax.block_until_ready(tr.init(keys, tr.geometry(dataset))) for ag, tr in trainers.items()}
    pool = concurrent.futures.ThreadPoolExecutor(max(len(trainers), 1))
    t0 = time.perf_counter()
    futures = {ag: pool.submit(aot, tr.run_chunk, abstract(states[ag]), abstract(dataset))
               for ag, tr in trainers.items()}
    chunk_fn, comp = {}, {}
    for ag, fut in futures.items():
        chunk_fn[ag], comp[ag] = fut.result()
    t_par = time.perf_counter() - t0
    print('training chunks compiled in parallel in {:.0f} s ({})'.format(
        t_par, ', '.join(f'{ag} {c:.0f} s' for ag, c in comp.items())), flush=True)
    for ag in trainers:
        states[ag], m = jax.block_until_ready(chunk_fn[ag](states[ag], dataset))
        print(f'{ag}: first chunk {dict((k, float(np.mean(v))) for k, v in m.items())}', flush=True)
    log['compile_parallel_s'] = t_par
    # The evaluation compiles while the agents train.
    joint = evaluation_states(states)
    ev_keys = eval_keys(keys, 0)
    if joint is not None:
        ev_future = pool.submit(aot, tr0.evaluate, abstract(joint), abstract(jnp.concatenate([ev_keys] * len(states))))
    else:
        ev_future = {ag: pool.submit(aot, tr.evaluate, abstract(states[ag]), abstract(ev_keys))
                     for ag, tr in trainers.items()}
    steps = a.chunk
    train_s = {ag: 0.0 for ag in trainers}
    last = {}
    t_start = time.perf_counter()
    while steps + a.chunk <= a.max_steps and time.perf_counter() - t_start < a.time_budget_s:
        for ag, tr in trainers.items():
            t0 = time.perf_counter()
            states[ag], m = jax.block_until_ready(chunk_fn[ag](states[ag], dataset))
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
    ev_keys = eval_keys(keys, steps)
    t0 = time.perf_counter()
    if joint is not None:
        ev_fn, ev_comp = ev_future.result()
        t_wait = time.perf_counter() - t0
        joint = evaluation_states(states)
        ev = jax.block_until_ready(ev_fn(joint, jnp.concatenate([ev_keys] * len(states))))
        per_task_all = np.asarray(ev['per_task']).reshape(len(states), a.seeds, -1)  # [A, S, T]
        t_ev = time.perf_counter() - t0
        results = {ag: (per_task_all[i], t_ev) for i, ag in enumerate(states)}
        log['eval_program'] = dict(joint=True, compile_s=ev_comp, wait_s=t_wait, run_s=t_ev - t_wait)
        print(f'joint evaluation of {", ".join(states)}: compile {ev_comp:.0f} s (in the background), '
              f'waited {t_wait:.0f} s, rollout {t_ev - t_wait:.0f} s', flush=True)
    else:
        results = {}
        for ag in trainers:
            t1 = time.perf_counter()
            ev_fn, _ = ev_future[ag].result()
            ev = jax.block_until_ready(ev_fn(states[ag], ev_keys))
            results[ag] = (np.asarray(ev['per_task']), time.perf_counter() - t1)
        log['eval_program'] = dict(joint=False)
    for ag in trainers:
        per_task, t_ev = results[ag]  # [S, T]
        per_seed = per_task.mean(-1)
        log['eval'][ag] = dict(per_task=per_task.tolist(), eval_s=t_ev)
        _save('antmaze_train.json', log)
        if a.ledger:
            write_summary(trainers[ag].cfg, steps, per_task, n_tr, dict(
                total=time.perf_counter() - t_call, compile=comp[ag], train=train_s[ag], eval=t_ev))
        rows.append([ag, a.seeds, steps, f'{a.seeds * timed_updates / max(train_s[ag], 1e-9):,.0f}',
                     f'{100 * per_seed.mean():.1f} +- {100 * per_seed.std():.1f}',
                     ' '.join(f'{100 * x:.0f}' for x in per_task.mean(0)), f'{t_ev:.0f}'])
        print(rows[-1], flush=True)
    table(f'{a.env} on {dev}: dataset {n_tr:,} transitions collected in {t_run:.1f} s; both agents '
          f'{steps:,} updates ({a.dtype}), eval {a.eval_episodes} episodes x 5 tasks per seed',
          ['agent', 'seeds', 'updates', 'seed-upd/s', 'success % (mean +- std over seeds)', 'per task %',
           'eval s (after training)'], rows, f'antmaze_train_{a.env}.md')


if __name__ == '__main__':
    main()
