"""The host loop: dataset on disk -> chunks of compiled updates -> logs, checkpoints, results.

Run directory layout: config.json, metrics.csv (one row per chunk and seed), eval.csv (one
row per evaluation and seed), tb/ (TensorBoard events, seed means), checkpoints/ (orbax),
results.json (final success per task: mean and std over seeds, with the config) and
summary.json (the results ledger's summary: every evaluation per seed and task, the device,
wall-clock, commit and package versions; mjx_gcrl.ledger).
Checkpoints are written at every evaluation and, between them, after the first chunk that
ends `checkpoint_interval_s` after the last one. Interrupting a run (Ctrl-C, or SIGTERM
from a scheduler) takes effect within a fraction of a second, even while the device is
busy: the loop polls the chunk in flight instead of blocking on it. The state after the
last completed chunk is then checkpointed (if the last checkpoint is older), so
`train.py --resume` continues from there, with the same numbers as an uninterrupted run.
Under --shard-rotation the dataset's shard groups take turns on the device
(mjx_gcrl.rotation) and each checkpoint records the rotation's position.
With several hosts (train.py --distributed) every process runs this loop on its share of
the devices and process 0 alone writes the files (checkpoints are written by all, via orbax).
"""

from __future__ import annotations

import csv
import dataclasses
import json
import os
import time

import jax
import numpy as np

from mjx_gcrl import collect, collect_run, config, data, datafiles, ledger, rotation, sharding
from mjx_gcrl.checkpoint import Checkpoints
from mjx_gcrl.config import TrainConfig
from mjx_gcrl.interrupts import sigterm_interrupts, wait_ready
from mjx_gcrl.trainer import eval_keys, seed_keys, trainer_for


class TrainingError(RuntimeError):
    """Training cannot continue (e.g. non-finite losses); the last checkpoint is kept."""




def _writes() -> bool:
    """Only process 0 writes run files (every process holds the same host values)."""
    return jax.process_index() == 0


def atomic_write(path: str, text: str) -> None:
    """datafiles.atomic_write, on process 0 only."""
    if _writes():
        datafiles.atomic_write(path, text)


def ensure_dataset(cfg: TrainConfig, log=print) -> str:
    """The training file (NAME-v0.npz, or the shard index NAME-v0.index.json) in
    cfg.dataset_dir, generated there first if neither exists."""
    path = collect_run.dataset_path(cfg.dataset_dir, cfg.env)
    if path is None:
        path = os.path.join(cfg.dataset_dir, collect.file_stem(cfg.env) + '.npz')
        if jax.process_count() > 1:
            raise FileNotFoundError(f'{path} not found; with several hosts generate it first (python collect.py '
                                    f'--dataset {cfg.env} --out-dir {cfg.dataset_dir}) where every host can read it')
        log(f'{path} not found: generating it with MJX (collect.py --dataset {cfg.env})')
        collect_run.write_dataset(cfg.env, cfg.dataset_dir, num_episodes=cfg.num_episodes, log=log, devices=cfg.devices,
                                  output='auto' if cfg.shard_rotation is None else 'shards')
        path = collect_run.dataset_path(cfg.dataset_dir, cfg.env)
    return str(path)


def check_dataset_fits(path: str, log=print, plan: rotation.Plan | None = None) -> dict:
    """Refuses (DatasetError, with the figures) a dataset whose transitions do not fit every
    device's memory (data.max_transitions), before anything is loaded or compiled; under a
    rotation `plan`, the groups it holds on the device at a time."""
    size = datafiles.dataset_size(path)
    device_bytes = sharding.device_memory()
    if plan is not None:
        plan.check_fits(device_bytes)
        log(f'{path}: {size["transitions"]:,} transitions in rotation, {plan.describe()} (of '
            f'{device_bytes / 2 ** 30:.1f} GiB)')
        return size
    data.check_fits_device(size['transitions'], size['obs_dim'], size['act_dim'], device_bytes, path)
    per = data.bytes_per_transition(size['obs_dim'], size['act_dim'])
    log(f'{path}: {size["transitions"]:,} transitions x {per} B = {size["transitions"] * per / 2 ** 30:.2f} GiB '
        f'on each device (of {device_bytes / 2 ** 30:.1f} GiB)')
    return size


def _truncate_csv(path: str, max_step: int) -> None:
    """On resume, drop rows written after the checkpoint we restart from."""
    if not _writes() or not os.path.isfile(path):
        return
    with open(path) as f:
        rows = list(csv.reader(f))
    if not rows:
        return
    keep = [rows[0]] + [r for r in rows[1:] if int(r[0]) <= max_step]
    atomic_write(path, ''.join(','.join(r) + '\n' for r in keep))


def _append_rows(path: str, header: list[str], rows: list[list]) -> None:
    if not _writes():
        return
    new = not os.path.isfile(path)
    with open(path, 'a') as f:
        if new:
            f.write(','.join(header) + '\n')
        for r in rows:
            f.write(','.join(str(x) for x in r) + '\n')


def summarize(cfg: TrainConfig, ev: dict, step: int, num_tasks: int) -> dict:
    per_task = np.asarray(ev['per_task'])  # [S, T]
    overall = per_task.mean(axis=1)
    return dict(
        env=cfg.env, agent=cfg.agent, step=int(step), seeds=cfg.seeds,
        success_mean=float(overall.mean()), success_std=float(overall.std()),
        per_seed=[float(x) for x in overall],
        tasks={f'task{t + 1}': dict(mean=float(per_task[:, t].mean()), std=float(per_task[:, t].std()))
               for t in range(num_tasks)},
        config=json.loads(config.to_json(cfg)))


def _evaluations(path: str, cfg: TrainConfig) -> list[tuple[int, np.ndarray]]:
    """eval.csv -> [(step, success [seeds, tasks])] in step order: the run's logged evaluations,
    the ones before a resume included."""
    with open(path) as f:
        rows = list(csv.reader(f))[1:]
    by_step: dict = {}
    for r in rows:
        by_step.setdefault(int(r[0]), {})[int(r[1])] = [float(x) for x in r[3:]]
    seeds = range(cfg.seed, cfg.seed + cfg.seeds)
    return [(step, np.array([per_seed[s] for s in seeds])) for step, per_seed in sorted(by_step.items())]


def _compile_s(first: list[float], rest: list[float]):
    """Seconds the first call of each program took above its steady calls (its compile), or
    None where a program ran only once in this process."""
    if any(not r for r in rest):
        return None
    return sum(f - float(np.median(r)) for f, r in zip(first, rest))


def write_summary(cfg: TrainConfig, run_dir: str, dataset_transitions: int, num_devices: int, wall_clock_s: dict,
                  source: str, commit: tuple | None = None) -> dict:
    """The run's ledger summary, from its eval.csv, into run_dir/summary.json (atomically)."""
    summary = ledger.make_summary(cfg, _evaluations(os.path.join(run_dir, 'eval.csv'), cfg),
                                  dataset_transitions=dataset_transitions, num_devices=num_devices,
                                  wall_clock_s=wall_clock_s, source=source, commit=commit)
    path = os.path.join(run_dir, ledger.SUMMARY_FILE)
    atomic_write(path, ledger.dumps(summary, path))
    return summary


def train_run(cfg: TrainConfig, log=print, source: str = 'train.py') -> dict:
    """Train (or resume) the run of cfg; returns results.json's content. `source` names the
    program in the run's ledger summary."""
    resuming = cfg.resume is not None
    if resuming:
        run_dir = cfg.resume
        cfg_path = os.path.join(run_dir, 'config.json')
        if not os.path.isfile(cfg_path):
            raise FileNotFoundError(f'--resume {run_dir}: no config.json there, so it is not a run directory')
        with open(cfg_path) as f:
            # devices / distributed describe the machine, not the run: take them from this command
            cfg = dataclasses.replace(config.from_json(f.read(), cfg_path), resume=None, progress=cfg.progress,
                                      devices=cfg.devices, distributed=cfg.distributed)
    else:
        config.check(cfg)
        run_dir = cfg.run_dir or os.path.join('runs', f'{cfg.env}-{cfg.agent}-{time.strftime("%Y%m%d-%H%M%S")}')
        if os.path.isdir(os.path.join(run_dir, 'checkpoints')) and os.listdir(os.path.join(run_dir, 'checkpoints')):
            raise FileExistsError(f'{run_dir} already holds a run; continue it with --resume {run_dir} '
                                  'or choose another --run-dir')
    ledger.check_protocol(cfg)  # a protocol's settings, before anything is written or compiles
    commit = ledger.git_commit() if _writes() else None  # the code that runs, before the tree can change
    os.makedirs(run_dir, exist_ok=True)
    cfg = dataclasses.replace(cfg, run_dir=run_dir)

    path = ensure_dataset(cfg, log)
    plan = None if cfg.shard_rotation is None else rotation.make_plan(path, cfg)  # refuses a single .npz
    size = check_dataset_fits(path, log, plan)
    ds = None if plan else data.load_dataset(path)
    tr = trainer_for(cfg, size['obs_dim'], size['act_dim'])
    if not resuming:
        atomic_write(os.path.join(run_dir, 'config.json'), json.dumps(dict(
            train=json.loads(config.to_json(cfg)), agent=json.loads(config.to_json(tr.agent_cfg)),
            sampler=json.loads(config.to_json(tr.sampler_cfg))), indent=1))
    log(f'{cfg.seeds} seed(s) on {tr.mesh.size} of {jax.device_count()} device(s) ({jax.devices()[0].device_kind}, '
        f'{jax.process_count()} process(es))')
    ckpt = Checkpoints(os.path.join(run_dir, 'checkpoints'))
    step, pos, rot = 0, None, None
    try:
        latest = ckpt.latest_step() if resuming else None
        if plan is None:
            keys, ds = tr.place(seed_keys(cfg), ds)
        else:  # the first group (the checkpoint's) is read and copied while the agents are built
            pos = plan.position(0) if latest is None else plan.resume(ckpt.metadata(latest), latest)
            keys = sharding.put_spread(seed_keys(cfg), tr.mesh)
            rot = rotation.ShardRotation(plan, tr, cfg.train_steps, latest or 0, pos, log)
        geometry = tr.geometry(ds) if rot is None else rot.geometry(template=latest is not None)
        states = tr.init(keys, geometry)
        if latest is not None:
            states, step = ckpt.restore(states, latest)
            log(f'resumed {run_dir} at step {step}')
    except BaseException:
        rot and rot.close()
        ckpt.close()
        raise

    def save(step, states, pos):
        ckpt.save(step, states, **({} if plan is None else dict(metadata=plan.metadata(pos))))
    for name in ('metrics.csv', 'eval.csv'):
        _truncate_csv(os.path.join(run_dir, name), step)

    tb = _tensorboard(run_dir)
    bar = _progress(cfg, step)
    t0, summary = time.perf_counter(), None
    chunk_s, eval_s = [], []  # seconds of every chunk and evaluation in this process (the first ones compile)
    start_step = step
    metric_names = None
    done = (step, states, pos)  # (step, state, rotation position) up to which every file is written
    last_save = time.perf_counter()
    timed_saves = cfg.checkpoint_interval_s > 0 and jax.process_count() == 1
    try:
        with sigterm_interrupts():
            while step < cfg.train_steps:
                t1 = time.perf_counter()
                if rot is None:
                    states, metrics = wait_ready(tr.run_chunk(states, ds))
                else:
                    states, metrics, pos = wait_ready(rot.run_chunk(states, pos, step))
                chunk_s.append(time.perf_counter() - t1)
                metrics = sharding.to_host(metrics)
                step += tr.chunk
                if int(np.sum(metrics['nonfinite'])):
                    raise TrainingError(
                        f'non-finite losses in the chunk ending at step {step} (seeds '
                        f'{np.nonzero(metrics["nonfinite"])[0].tolist()}); nothing of this chunk was saved, '
                        f'the last checkpoint ({ckpt.latest_step()}) is intact in {run_dir}/checkpoints. '
                        'Lower the learning rate or check the dataset.')
                metric_names = metric_names or sorted(k for k in metrics if k != 'nonfinite')
                _append_rows(os.path.join(run_dir, 'metrics.csv'), ['step', 'seed'] + metric_names,
                             [[step, cfg.seed + s] + [f'{float(metrics[k][s]):.6g}' for k in metric_names]
                              for s in range(cfg.seeds)])
                for k in metric_names:
                    tb and tb.add_scalar(k, float(np.mean(metrics[k])), step)
                if step % cfg.eval_interval == 0 or step == cfg.train_steps:
                    t1 = time.perf_counter()
                    ev = sharding.to_host(wait_ready(tr.evaluate(states, eval_keys(keys, step))))
                    eval_s.append(time.perf_counter() - t1)
                    summary = summarize(cfg, ev, step, tr.env.num_tasks)
                    _append_rows(os.path.join(run_dir, 'eval.csv'),
                                 ['step', 'seed', 'success'] + [f'task{t + 1}' for t in range(tr.env.num_tasks)],
                                 [[step, cfg.seed + s, f'{float(ev["success"][s]):.4f}']
                                  + [f'{float(x):.4f}' for x in ev['per_task'][s]] for s in range(cfg.seeds)])
                    tb and tb.add_scalar('eval/success', summary['success_mean'], step)
                    save(step, states, pos)
                    last_save = time.perf_counter()
                    log(f'step {step}: success {100 * summary["success_mean"]:.1f} +- '
                        f'{100 * summary["success_std"]:.1f} % ({time.perf_counter() - t0:.0f} s)')
                elif timed_saves and time.perf_counter() - last_save >= cfg.checkpoint_interval_s:
                    save(step, states, pos)
                    last_save = time.perf_counter()
                bar and bar.update(tr.chunk)
                done = (step, states, pos)  # every file is written up to here
    except KeyboardInterrupt:
        bar and bar.close()
        tb and tb.close()
        _checkpoint_on_interrupt(ckpt, save, done, run_dir, log)
        raise
    finally:  # on every way out: a non-finite loss, an interrupt (its checkpoint is written above), an error
        rot and rot.close()
        ckpt.close()
    bar and bar.close()
    tb and tb.close()
    if summary is None:  # resumed a finished run: evaluate the final state again
        summary = summarize(cfg, sharding.to_host(tr.evaluate(states, eval_keys(keys, step))), step, tr.env.num_tasks)
    summary['wall_clock_s'] = round(time.perf_counter() - t0, 1)
    atomic_write(os.path.join(run_dir, 'results.json'), json.dumps(summary, indent=1))
    if _writes():
        compile_s = _compile_s([chunk_s[0], eval_s[0]], [chunk_s[1:], eval_s[1:]]) if chunk_s and eval_s else None
        wall = dict(total=summary['wall_clock_s'], compile=compile_s, train=sum(chunk_s), eval=sum(eval_s))
        write_summary(cfg, run_dir, size['transitions'], tr.mesh.size, wall,
                      source=source + (f' (resumed at update {start_step})' if start_step else ''), commit=commit)
    return summary


def _checkpoint_on_interrupt(ckpt: Checkpoints, save, done, run_dir: str, log) -> None:
    """Save (`save(step, states, pos)`) the state after the last completed chunk unless a
    checkpoint already holds it. Not with several processes: orbax saves are collective, and
    a signal reaches one host."""
    step, states, pos = done
    latest = ckpt.latest_step()
    if step > (latest if latest is not None else 0) and jax.process_count() == 1:
        save(step, states, pos)
        latest = step
    ckpt.close()
    where = f'the checkpoint at step {latest}' if latest is not None else 'no checkpoint (nothing completed)'
    log(f'interrupted: {run_dir} holds {where}; continue with: python train.py --resume {run_dir}')


def _tensorboard(run_dir):
    if not _writes():
        return None
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(os.path.join(run_dir, 'tb'))


def _progress(cfg, step):
    if not cfg.progress or not _writes():
        return None
    from tqdm import tqdm
    return tqdm(total=cfg.train_steps, initial=step, unit='upd', dynamic_ncols=True)
