"""Learning parity: this project's agents beside the reference implementations, same data,
same updates, same evaluation.

For each agent, N seeds of this project's agent are trained on one dataset (the Trainer's
compiled chunks, seeds vmapped), and N seeds of the reference implementation are trained on
the same file by its own update and sampler (`bench/reference_driver.py`, one process per
seed, the reference checkout on its sys.path). Both are then evaluated by the same protocol
in the `ogbench` package's env (deterministic actions, 5 tasks x --episodes); this
project's agent also in MJX. The table gives both success rates per seed and their mean
and spread.

  agent      reference
  hiql       OGBench impls/ agents/hiql.py        (--ogbench-impls: a checkout's impls/ directory)
  gcivl      OGBench impls/ agents/gcivl.py
  pi-hiql    Eik-HIQL agents/pi_hiql.py           (--eik-hiql: a checkout of the paper's repository)
  pi-gcivl   none published (its construction is this project's; only its own rows are printed)

The references are public repositories, fetched and run outside this project; their
dependencies (distrax, ml_collections, tfp-nightly with jax >= 0.10, ogbench) go in the
environment of --reference-python (default: this interpreter); of this project the driver
imports `bench/common.py` alone, so that environment does not need mujoco-mjx.

  python bench/bench_reference.py --env pointmaze-medium-navigate --agents hiql pi-hiql gcivl \
      --seeds 4 --steps 10000 --hidden 256 256 --batch 256 --episodes 10 \
      --ogbench-impls ~/src/ogbench/impls --eik-hiql ~/src/Eik-HIQL
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import os
import subprocess
import sys
import threading
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

# agent -> (which checkout, the reference's agent module)
REFERENCES = {'hiql': ('ogbench_impls', 'hiql'), 'gcivl': ('ogbench_impls', 'gcivl'),
              'pi-hiql': ('eik_hiql', 'pi_hiql')}
REPO_NAMES = {'ogbench_impls': 'OGBench impls', 'eik_hiql': 'Eik-HIQL'}


def reference_settings(env: str) -> list[str]:
    """The per-dataset flags of OGBench's hyperparameters for the reference's config
    (this project derives the same ones in `config.presets`)."""
    from mjx_gcrl.config import parse_env_name
    body, maze, kind = parse_env_name(env)
    out = []
    if kind == 'stitch':
        out += ['actor_p_trajgoal=0.5', 'actor_p_randomgoal=0.5']
    elif kind == 'explore':
        out += ['actor_p_trajgoal=0.0', 'actor_p_randomgoal=1.0']
    return out


def run_reference(args, agent: str, seed: int, dataset: str) -> dict:
    repo_key, module = REFERENCES[agent]
    repo = getattr(args, repo_key)
    from mjx_gcrl.config import TrainConfig, presets
    discount = presets(TrainConfig(env=args.env, agent=agent))[0].discount
    cmd = [args.reference_python, os.path.join(HERE, 'reference_driver.py'), '--repo', repo, '--agent', module,
           '--dataset', dataset, '--env', args.env + '-v0', '--seed', str(seed), '--steps', str(args.steps),
           '--batch', str(args.batch), '--episodes', str(args.episodes), '--discount', str(discount),
           '--hidden', *map(str, args.hidden)]
    settings = reference_settings(args.env)
    if agent.endswith('hiql') and args.env.endswith('explore'):
        settings += ['low_alpha=10.0', 'high_alpha=10.0']
    if settings:
        cmd += ['--set', *settings]
    env = dict(os.environ, XLA_PYTHON_CLIENT_PREALLOCATE='false')
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
    for line in proc.stdout.splitlines():
        if line.startswith('RESULT '):
            return json.loads(line[len('RESULT '):])
    raise RuntimeError(f'reference {agent} seed {seed} failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}')


def run_ours(args, agent: str, dataset_dir: str) -> dict:
    import jax

    from mjx_gcrl import data, sharding
    from mjx_gcrl.collect import file_stem
    from mjx_gcrl.config import TrainConfig
    from mjx_gcrl.evaluate_run import ogbench_env, ogbench_success
    from mjx_gcrl.trainer import Trainer, eval_keys, seed_keys

    chunk = min(args.chunk, args.steps)
    cfg = TrainConfig(env=args.env, agent=agent, seeds=args.seeds, seed=0, train_steps=args.steps,
                      eval_interval=args.steps, log_interval=chunk, eval_episodes=args.episodes,
                      batch_size=args.batch, hidden_dims=tuple(args.hidden), dataset_dir=dataset_dir,
                      dtype=args.dtype, progress=False)
    ds = data.load_dataset(os.path.join(dataset_dir, file_stem(args.env) + '.npz'))
    tr = Trainer(cfg, int(ds.observations.shape[-1]), int(ds.actions.shape[-1]))
    keys, ds = tr.place(seed_keys(cfg), ds)
    t0 = time.time()
    states = tr.init(keys, tr.geometry(ds))
    metrics = None
    for _ in range(args.steps // chunk):
        states, metrics = tr.run_chunk(states, ds)
    jax.block_until_ready(states)
    train_s = time.time() - t0
    mjx = sharding.to_host(tr.evaluate(states, eval_keys(keys, args.steps)))
    t1 = time.time()
    from bench.common import ogbench_locomaze
    ogbench_locomaze()  # the maze envs, also where the manipulation suite's dm_control is missing
    env = ogbench_env(args.env, tr.env.cfg.episode_length)
    per_task = [ogbench_success(env, jax.tree.map(lambda x: x[i], states.agent), tr.env.num_tasks, args.episodes)
                for i in range(args.seeds)]
    metrics = sharding.to_host(metrics)
    return dict(per_task=[list(map(float, p)) for p in per_task], success=[float(np.mean(p)) for p in per_task],
                mjx_success=[float(x) for x in mjx['success']], train_s=train_s, eval_s=time.time() - t1,
                final={k: [float(x) for x in np.atleast_1d(v)] for k, v in metrics.items() if k.endswith('loss')})


def pct(xs) -> str:
    xs = np.asarray(xs, float) * 100
    return f'{xs.mean():.1f} +- {xs.std():.1f}'


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--env', default='pointmaze-medium-navigate', help='dataset name (a card in datasets/)')
    p.add_argument('--dataset-dir', default='datasets', help='where the dataset is (generated there if missing)')
    p.add_argument('--agents', nargs='+', default=['hiql', 'pi-hiql', 'gcivl'])
    p.add_argument('--seeds', type=int, default=4)
    p.add_argument('--steps', type=int, default=10_000)
    p.add_argument('--hidden', type=int, nargs='+', default=[256, 256])
    p.add_argument('--batch', type=int, default=256)
    p.add_argument('--episodes', type=int, default=10, help='evaluation episodes per task')
    p.add_argument('--chunk', type=int, default=1000, help="this project's updates per compiled chunk")
    p.add_argument('--dtype', default='float32')
    p.add_argument('--ogbench-impls', default=None, help="OGBench checkout's impls/ directory")
    p.add_argument('--eik-hiql', default=None, help="Eik-HIQL checkout")
    p.add_argument('--reference-python', default=sys.executable)
    p.add_argument('--jobs', type=int, default=1, help='reference seeds trained at once (one process each)')
    p.add_argument('--only', choices=['ours', 'reference'], default=None, help='run one side only')
    p.add_argument('--out', default=None, help='also write every result as JSON here')
    args = p.parse_args(argv)

    from mjx_gcrl.collect import file_stem
    from mjx_gcrl.collect_run import write_dataset
    from mjx_gcrl.datafiles import atomic_write
    dataset = os.path.join(args.dataset_dir, file_stem(args.env) + '.npz')
    if not os.path.isfile(dataset):
        print(f'{dataset} not found: generating it with MJX', flush=True)
        write_dataset(args.env, args.dataset_dir)
    for agent in args.agents:
        if agent in REFERENCES and args.only != 'ours':
            repo_key = REFERENCES[agent][0]
            if getattr(args, repo_key) is None:
                p.error(f'{agent} needs --{repo_key.replace("_", "-")} (or --only ours)')

    results = {}
    out = os.environ.get('OUT')

    def save():
        text = json.dumps(dict(config=vars(args), results=results), indent=1)
        for path in [args.out] + ([os.path.join(out, 'bench_reference.json')] if out else []):
            if path:
                atomic_write(path, text)

    pool = concurrent.futures.ThreadPoolExecutor(max(1, args.jobs))
    lock = threading.Lock()

    def reference_seed(agent, seed):
        r = run_reference(args, agent, seed, dataset)
        with lock:  # each result is printed and saved as it ends
            results.setdefault(agent, {}).setdefault('reference', []).append(r)
            print(f'{agent} reference seed {seed}: {100 * r["success"]:.1f} %', flush=True)
            save()

    pending = [pool.submit(reference_seed, agent, s) for agent in args.agents if agent in REFERENCES
               for s in range(args.seeds)] if args.only != 'ours' else []
    for agent in args.agents:
        if args.only != 'reference':
            ours = run_ours(args, agent, args.dataset_dir)
            with lock:
                results.setdefault(agent, {})['ours'] = ours
                print(f'{agent} ours: {pct(ours["success"])} %', flush=True)
                save()
    for fut in pending:
        fut.result()
    for agent in results:
        results[agent].get('reference', []).sort(key=lambda r: r['seed'])

    from bench.common import table
    rows = []
    for agent in args.agents:
        ours, ref = results[agent].get('ours'), results[agent].get('reference')
        ref_label = (f'{REPO_NAMES[REFERENCES[agent][0]]} {REFERENCES[agent][1]}' if agent in REFERENCES
                     else 'none published')
        rows.append([agent, ref_label,
                     ' / '.join(f'{100 * r["success"]:.0f}' for r in ref) if ref else '-',
                     pct([r['success'] for r in ref]) if ref else '-',
                     ' / '.join(f'{100 * x:.0f}' for x in ours['success']) if ours else '-',
                     pct(ours['success']) if ours else '-',
                     pct(ours['mjx_success']) if ours else '-'])
    table(f'{args.env}: success % at {args.steps} updates (nets {"x".join(map(str, args.hidden))}, batch '
          f'{args.batch}, {args.dtype}, {args.seeds} seeds, 5 tasks x {args.episodes} episodes, ogbench env)',
          ['agent', 'reference', 'reference per seed', 'reference', 'mjx_gcrl per seed', 'mjx_gcrl',
           'mjx_gcrl in MJX'], rows, 'bench_reference.md')
    save()


if __name__ == '__main__':
    main()
