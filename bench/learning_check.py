"""Every agent at equal updates on one dataset: the same file, seeds, sampler and MJX
evaluation for each, with published 1M-update figures beside (labelled as published).

  python bench/learning_check.py [--env pointmaze-medium-navigate] [--agents all] [--seeds 4]
                                 [--train-steps 50000] [--eval-episodes 50] [--dataset-dir /tmp/ds] [--gpus 1 2 3]

Each agent is one compiled program (`trainer.make_train` on the loaded dataset: the
updates, then the evaluation, 5 tasks x --eval-episodes per seed), run in its own process
pinned to one GPU (CUDA_VISIBLE_DEVICES), one agent per listed GPU at a time, the most
expensive agents first; `--gpus` defaults to every GPU `nvidia-smi -L` lists, and with
none (a CPU) the agents run one after another in this process. The table
(learning_check.md / .json in $OUT) is rewritten as each agent ends, so a call cut off at
its limit keeps the agents that finished.
"""

import argparse
import concurrent.futures
import json
import os
import subprocess
import sys
import tempfile
import time

from bench.common import table

PUBLISHED = {
    'pointmaze-medium-navigate': {
        'gcbc': (9, 'OGBench'), 'gcivl': (63, 'OGBench'), 'gciql': (53, 'OGBench'), 'qrl': (82, 'OGBench'),
        'crl': (29, 'OGBench'), 'hiql': (79, 'OGBench'), 'pi-hiql': (93, 'Eikonal paper'),
        'pi-gcivl': (90, 'Eikonal paper'),
    },
}
"""Published success % after 1M updates (8 seeds, 5 tasks x 50 episodes): OGBench's table,
and the Eikonal paper's as reported there."""


def cost(agent: str) -> int:
    """A rough order of the agents' update costs, for longest-first scheduling."""
    return (agent.startswith('pi-') * 4 + ('hi' in agent) * 2 + (agent in ('gciql', 'qrl', 'pi-qrl'))
            - 8 * (agent == 'gcbc'))


def run_agent(a, agent: str) -> dict:
    """Train `agent` for a.train_steps updates on the dataset file, then evaluate: one program."""
    import jax
    import numpy as np

    from mjx_gcrl import collect, data
    from mjx_gcrl.config import TrainConfig
    from mjx_gcrl.trainer import make_train, seed_keys

    cfg = TrainConfig(env=a.env, agent=agent, seeds=a.seeds, train_steps=a.train_steps,
                      eval_interval=a.train_steps, log_interval=a.train_steps, eval_episodes=a.eval_episodes,
                      batch_size=a.batch_size, dtype=a.dtype, progress=False,
                      hidden_dims=None if a.hidden_dims is None else tuple(a.hidden_dims))
    ds = data.load_dataset(os.path.join(a.dataset_dir, collect.file_stem(a.env) + '.npz'))
    tr, train = make_train(cfg, collect_dataset=False)
    keys = seed_keys(cfg)
    t0 = time.perf_counter()
    compiled = jax.jit(train).lower(keys, ds).compile()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    states, evals, metrics = jax.block_until_ready(compiled(keys, ds))
    run_s = time.perf_counter() - t0
    per_task = np.asarray(evals['per_task'])[-1]  # [seeds, tasks]
    if int(np.sum(np.asarray(metrics['nonfinite']))):
        raise FloatingPointError(f'{agent}: non-finite values during training')
    return dict(agent=agent, updates=int(np.asarray(states.step)[0]), per_task=per_task.tolist(),
                compile_s=compile_s, run_s=run_s, device=jax.devices()[0].device_kind)


def worker_args(argv):
    """The command line a worker gets: every option but the scheduling ones (and their values)."""
    skip = {'--agents', '--gpus', '--out-name', '--agent-timeout-s'}
    out, keep = [], True
    for tok in argv:
        if tok.startswith('--'):
            keep = tok.split('=')[0] not in skip
        if keep:
            out.append(tok)
    return out


def _visible_gpus():
    try:
        out = subprocess.run(['nvidia-smi', '-L'], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        return []
    return [str(i) for i, line in enumerate(out.splitlines()) if line.startswith('GPU ')]


def _in_process(a, agent, gpu):
    del gpu
    return run_agent(a, agent)


def _subprocess(a, agent, gpu):
    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, 'result.json')
        args = [sys.executable, os.path.abspath(__file__), '--worker', agent, '--result', out] + a.passthrough
        root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
        path = os.pathsep.join(x for x in (root, os.environ.get('PYTHONPATH')) if x)
        env = {**os.environ, 'CUDA_VISIBLE_DEVICES': gpu, 'PYTHONPATH': path}
        env.pop('OUT', None)  # the parent writes the tables
        proc = subprocess.run(args, env=env, capture_output=True, text=True, timeout=a.agent_timeout_s)
        if proc.returncode:
            raise RuntimeError(f'{agent} on GPU {gpu} exited {proc.returncode}: {proc.stderr[-3000:]}')
        with open(out) as f:
            return json.load(f)


def _row(a, r):
    import numpy as np
    per_task = np.asarray(r['per_task'])
    per_seed = per_task.mean(1)
    pub = PUBLISHED.get(a.env, {}).get(r['agent'])
    return [r['agent'], r['updates'], f'{100 * per_seed.mean():.1f} +- {100 * per_seed.std():.1f}',
            ' '.join(f'{100 * x:.0f}' for x in per_task.mean(0)), ' '.join(f'{100 * x:.0f}' for x in per_seed),
            f'{pub[0]} ({pub[1]})' if pub else '-', f"{r['compile_s']:.0f}", f"{r['run_s']:.0f}",
            f"{a.seeds * r['updates'] / r['run_s']:,.0f}"]


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument('--env', default='pointmaze-medium-navigate')
    p.add_argument('--agents', nargs='+', default=['all'], help="agent names, or 'all' (the registry)")
    p.add_argument('--seeds', type=int, default=4)
    p.add_argument('--train-steps', type=int, default=50_000)
    p.add_argument('--eval-episodes', type=int, default=50)
    p.add_argument('--batch-size', type=int, default=1024)
    p.add_argument('--hidden-dims', type=int, nargs='+', default=None, help='every MLP (default: 512 512 512)')
    p.add_argument('--dtype', default='float32')
    p.add_argument('--dataset-dir', default='datasets')
    p.add_argument('--gpus', nargs='*', default=None, help='GPU ids to spread the agents over (default: all visible; '
                   'none: in this process, one agent after another)')
    p.add_argument('--agent-timeout-s', type=float, default=580.0)
    p.add_argument('--out-name', default='learning_check.md')
    p.add_argument('--worker', default=None, help=argparse.SUPPRESS)
    p.add_argument('--result', default=None, help=argparse.SUPPRESS)
    argv = sys.argv[1:] if argv is None else argv
    a = p.parse_args(argv)
    if a.worker:
        res = run_agent(a, a.worker)
        with open(a.result, 'w') as f:
            json.dump(res, f)
        return res
    from mjx_gcrl.agents import AGENTS
    names = sorted(AGENTS) if a.agents == ['all'] else a.agents
    unknown = sorted(set(names) - set(AGENTS))
    if unknown:
        raise SystemExit(f'unknown agent(s) {unknown}; valid: {", ".join(sorted(AGENTS))}')
    names = sorted(names, key=cost, reverse=True)
    gpus = _visible_gpus() if a.gpus is None else a.gpus
    a.passthrough = worker_args(argv)
    results, rows = {}, []

    def record(r):
        results[r['agent']] = r
        rows[:] = [_row(a, results[n]) for n in names if n in results]
        print(rows[-1] if rows else '', flush=True)
        table(f'{a.env}: every agent at {a.train_steps:,} updates, {a.seeds} seeds, {a.dtype}, evaluated in MJX '
              f'({a.eval_episodes} episodes x 5 tasks per seed) on {r["device"]}; published figures are after 1M '
              'updates', ['agent', 'updates', 'success % (mean +- std over seeds)', 'per task %', 'per seed %',
                          'published % (1M updates)', 'compile s', 'run s', 'seed-upd/s (incl. eval)'],
              rows, a.out_name)

    if not gpus:
        for n in names:
            record(_in_process(a, n, None))
        return results
    free = list(gpus)
    with concurrent.futures.ThreadPoolExecutor(len(gpus)) as pool:
        pending, queue = {}, list(names)
        while queue or pending:
            while queue and free:
                n, gpu = queue.pop(0), free.pop(0)
                pending[pool.submit(_subprocess, a, n, gpu)] = (n, gpu)
            done, _ = concurrent.futures.wait(pending, return_when=concurrent.futures.FIRST_COMPLETED)
            for fut in done:
                n, gpu = pending.pop(fut)
                free.append(gpu)
                try:
                    record(fut.result())
                except Exception as e:  # noqa: BLE001  (one agent's failure leaves the others' rows)
                    print(f'{n}: {e}', flush=True)
    return results


if __name__ == '__main__':
    main()
