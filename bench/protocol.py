"""The results ledger's protocol runs: the agents of a comparison on one dataset, one
ledger summary per agent under $OUT/ledger/ as each finishes, and a table.

  python bench/protocol.py --env pointmaze-medium-navigate --agents hiql pi-hiql     # protocol 100k, 8 seeds
  python bench/protocol.py --rows 1 2 3 --seeds-per-job auto --time-budget-s 540 --done results

Each agent is a train.py run (runner.train_run: the same program, evaluation and summary),
its run directory under --work-dir (checkpoints stay there, off $OUT). The agents of a pair
share one dataset, collected once on the device into --dataset-dir if it is missing.

--rows runs the issue's comparisons (ROWS) in order. With --seeds-per-job 4, a row's 8 seeds
run as two jobs per agent (seeds 0-3, then 4-7; seed k trains as a single-seed run of seed k
would), and the report merges them into one 8-seed row; `auto` gives each agent the most
seeds whose job fits the budget alone (without its collection where the dataset is already in
--dataset-dir, as on a machine warm from the call that collected it). An agent's later jobs of the same size in one call
reuse its compiled programs. --done DIR skips the seeds whose
summaries are already under DIR (results/), so a later call goes on where the last one ended:
a job whose seeds are partly done (an earlier call ran a smaller job) trains only the rest.
--time-budget-s starts a job only if its estimate (ESTIMATE: measured H100 rates) fits what
is left; the jobs that do not fit are listed in the table as left for a later call. Once a job
has finished, later estimates are scaled by the largest ratio of measured to estimated time of
this call's jobs, so a faster device (an H200) fits more jobs and a slower one fewer. A job's
seeds split over the visible GPUs (TrainConfig.devices 0), and the estimate divides them likewise.

A warm device machine keeps --work-dir between calls. A run there that finished, with this
call's settings, counts as done like a summary under --done (its summary had not reached
--done): its seeds are not trained again, whatever this call's split of them (a job of seeds
0-1 there, a plan of 1-seed jobs here), and its summary goes to $OUT/ledger/ again. A job whose
run directory holds a run of its settings cut off by a call's limit resumes from its last
checkpoint; a run directory of other settings is started over.

--value-maps: on a point maze, each job holding seed 0 of an agent with a state-value net
also writes that seed's value maps (every task's goal) to $OUT/value_maps/ once it ends, and
once every agent of the comparison has them (this call's, or an earlier call's committed
under --done, e.g. results/100k/value_maps/), draws them side by side, task 1, into
$OUT/value_maps_DATASET.png (`python -m mjx_gcrl.plots` draws them again from the files).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import shutil
import time

from bench.common import table
from mjx_gcrl import collect, config, ledger, sharding
from mjx_gcrl.config import TrainConfig
from mjx_gcrl.runner import atomic_write, train_run

# The rows: (dataset, agents of the comparison). Row 7 is row 1 with --dtype bfloat16.
ROWS = {
    1: [('pointmaze-medium-navigate', ('hiql', 'pi-hiql'))],
    2: [('pointmaze-large-stitch', ('gcivl', 'pi-gcivl'))],
    3: [('pointmaze-giant-navigate', ('gcivl', 'pi-gcivl')), ('pointmaze-giant-navigate', ('hiql', 'pi-hiql'))],
    4: [('antmaze-giant-navigate', ('hiql', 'pi-hiql'))],
    5: [('antmaze-large-navigate', ('hiql', 'pi-hiql')), ('antmaze-medium-stitch', ('hiql', 'pi-hiql'))],
    6: [('pointmaze-teleport-stitch', ('hiql', 'pi-hiql')), ('pointmaze-medium-stitch', ('hiql', 'pi-hiql'))],
}

# For --time-budget-s, on one NVIDIA H100, float32 (docs/BENCHMARKS.md): seed-updates/s of
# 4-seed HIQL and Pi-HIQL (antmaze training; the nets are the same size on the point mazes),
# GCIVL's and Pi-GCIVL's below; seconds of one evaluation of 4 seeds (5 tasks x 50 episodes of
# up to 1000 steps), of an agent's compiles (once per process: its later jobs reuse them) and of
# a collection.
# Fewer seeds: an update's time is a fixed part (fixed_share of 4 seeds' time) and a part per
# seed, the share fitted to each agent's 4- and 2-seed float32 times on an H100. HIQL's 100k
# updates took 328 s with 4 seeds and 228 s with 2 (pointmaze-medium, antmaze-giant), and on an
# H200 185 s with 2 and 164 s with 1 (antmaze-large): 0.4 gives 4 / 2 / 1 seeds 308 / 215 /
# 169 s on an H100. Pi-HIQL's took 441 s with 4 seeds (907 seed-updates/s) and 275-288 s with 2
# (pointmaze-medium, -giant, antmaze-giant): 0.27. GCIVL and Pi-GCIVL have only 4-seed jobs
# measured and take HIQL's share. (A rate x (seeds/4)^0.3, before, gave HIQL's 1 seed 117 s,
# and a 1-seed HIQL job on the H200 ran 26 % over its estimate.)
# A point evaluation as one whose episodes mostly run their 1000 steps (an agent that fails:
# 4-seed HIQL on pointmaze-giant-navigate at 0-8 % success took 63 s an evaluation on an H200;
# Pi-HIQL's 2 seeds there at 69 %, 41 s). Succeeding episodes end early, so medium's took 23-30 s
# on an H100; the estimate is the failing one's, so that no job is cut off at the call's limit.
# An ant evaluation likewise: 4 seeds' 1000 episodes at their full 1000 steps are 1M ant steps,
# 34 s at the 29,436 env steps/s of 1024 ant worlds on an H100 (docs/BENCHMARKS.md), then the policy.
# Row 4's 2-seed jobs on an H100 took 22-28 s an evaluation (the estimate's 25 s for 2 seeds).
# The ant collection as row 4's took it: 107 s for antmaze-giant-navigate's 1.1M transitions (41 s of
# compiles), on a fresh machine; antmaze-large-navigate's took 103 s on an H200. An ant job's compiles
# (the evaluator's ant physics most of them) took 106-127 s where no cached program loaded
# (HIQL, 1-2 seeds, H100 and H200), 55 s where they did.
# Compiles and the point collection as the ledger's first jobs measured them (results/100k: 83 s
# and 95 s of compiles, 45 s for the 1M-transition collection with its own compile); with them
# and the 12 s evaluation of then, those jobs' estimates were 491 s (HIQL, 4 seeds, collection
# included: measured 491 s) and 388 s (Pi-HIQL, 2 seeds: measured 408 s).
# GCIVL and Pi-GCIVL: as rows 2-3's 4-seed H100 jobs measured them (2,474-2,609 and 1,910-1,912;
# the rates first taken from HIQL's by the bytes per update gave those jobs 360-405 s, where they
# took 254-287).
# bfloat16 (--dtype bfloat16, row 7's): as row 7's jobs measured them, HIQL's 1,931 on 4 H100
# seeds, Pi-HIQL's 1,190 on 2 H200 seeds taken to an H100 (the H200 ran float32 Pi-HIQL 1.14x
# faster) and to 4 seeds by the same (seeds/4)^0.3; the agents without a bfloat16 figure keep
# their float32 rate.
ESTIMATE = dict(rate={'hiql': 1300, 'pi-hiql': 900, 'gcivl': 2500, 'pi-gcivl': 1900},
                rate_bfloat16={'hiql': 1930, 'pi-hiql': 1280},
                fixed_share={'hiql': 0.4, 'pi-hiql': 0.27, 'gcivl': 0.4, 'pi-gcivl': 0.4},
                eval_s={'point': 80, 'ant': 50}, compile_s={'point': 90, 'ant': 120},
                collect_s={'point': 45, 'ant': 110})


@dataclasses.dataclass(frozen=True)
class Job:
    dataset: str
    agent: str
    seed: int
    seeds: int

    @property
    def name(self) -> str:
        return f'{self.dataset}_{self.agent}_seeds{self.seed}-{self.seed + self.seeds - 1}'


def jobs_for(pairs, seeds: int, seeds_per_job=None) -> list[Job]:
    """Jobs in order: per (dataset, agents), by first seed, then agent (a comparison's first
    seeds are both trained before its later ones). seeds_per_job: a number dividing seeds,
    None (all seeds in one job), or a function (dataset, agent) -> such a number."""
    jobs = []
    for dataset, agents in pairs:
        group = []
        for i, agent in enumerate(agents):
            per = (seeds_per_job(dataset, agent) if callable(seeds_per_job) else seeds_per_job) or seeds
            if per < 1 or seeds % per:
                raise SystemExit(f'--seeds-per-job {per} must divide --seeds {seeds}')
            group += [(first, i, Job(dataset, agent, first, per)) for first in range(0, seeds, per)]
        jobs += [job for _, _, job in sorted(group, key=lambda g: g[:2])]
    return jobs


def fitting_seeds(dataset: str, agent: str, cfg: TrainConfig, seeds: int, budget_s: float,
                  collected: bool = False) -> int:
    """The most seeds, a divisor of seeds, whose job fits budget_s alone in a call (its compiles
    included, and its collection unless collected: the dataset is on disk, as on a machine still
    warm from the call that collected it), by its estimate; 1 where none does."""
    for n in sorted((d for d in range(1, seeds + 1) if seeds % d == 0), reverse=True):
        devices = sharding.mesh_size(cfg.devices, n)
        if estimate_s(Job(dataset, agent, 0, n), cfg, collected=collected, compiled=False,
                      devices=devices) <= budget_s:
            return n
    return 1


def estimate_s(job: Job, cfg: TrainConfig, collected: bool, compiled: bool, devices: int = 1) -> float:
    """Seconds job is expected to take on `devices` H100s (ESTIMATE): its seeds split evenly
    over them, each device at the rate of its share."""
    body = job.dataset.split('maze-')[0]
    n_evals = -(-cfg.train_steps // cfg.eval_interval)
    per_device = job.seeds / devices
    rates = ESTIMATE['rate'] | (ESTIMATE['rate_bfloat16'] if cfg.dtype == 'bfloat16' else {})
    if job.agent not in rates or body not in ESTIMATE['eval_s']:
        raise SystemExit(f'bench/protocol.py: no time estimate for {job.agent} on {job.dataset} (ESTIMATE has '
                         f'{", ".join(sorted(rates))} on {", ".join(sorted(ESTIMATE["eval_s"]))} mazes): run it '
                         'without --time-budget-s, with a number for --seeds-per-job')
    fixed = ESTIMATE['fixed_share'][job.agent]
    update_s = 4 / rates[job.agent] * (fixed + (1 - fixed) * per_device / 4)  # one update of per_device seeds
    return (0 if collected else ESTIMATE['collect_s'][body]) + (0 if compiled else ESTIMATE['compile_s'][body]) \
        + cfg.train_steps * update_s + n_evals * ESTIMATE['eval_s'][body] * max(per_device / 4, 0.5)


def stem(protocol_name: str, name: str, dtype: str) -> str:
    """A job's file and folder name: protocol, then name, then the dtype where it is not float32
    (a bfloat16 job's summary and maps beside float32's of the same seeds, never over them)."""
    return f'{protocol_name}_{name}' + ('' if dtype == 'float32' else f'_{dtype}')


def scaled_estimate(est_h100: float, ratios: list[float]) -> float:
    """est_h100 times the largest measured / estimated ratio of this call's jobs, never less than
    1: a slow machine slows every job, but one agent's fast job says nothing of another's (a
    bfloat16 HIQL job takes 0.64 of an estimate at its float32 rate; that ratio would put a
    Pi-HIQL job's estimate far below its time, and the call's limit would cut the job off)."""
    return est_h100 * max([1.0] + list(ratios))


def done_jobs(done_dir: str | None, cfg: TrainConfig) -> list[dict]:
    """Summaries under done_dir of this protocol, dtype and update count."""
    if not done_dir or not os.path.isdir(done_dir):
        return []
    from mjx_gcrl.report import find_summaries
    try:
        files = find_summaries(done_dir, note=lambda *_: None)
    except ledger.LedgerError:
        return []
    found = [ledger.load_summary(f) for f in files]
    return [s for s in found if s['protocol'] == cfg.protocol and s['dtype'] == cfg.dtype
            and s['updates'] == cfg.train_steps]


def finished_here(work_dir: str, base: TrainConfig, pairs, seeds: int, done: list[dict]) -> list[tuple[Job, str]]:
    """(job, run directory) of each run under work_dir (an earlier call's, on a warm machine)
    that finished with the settings this call gives that job: an agent of pairs on its dataset,
    seeds within this call's and none of them done already (the report refuses a seed twice)."""
    found = []
    for name in sorted(os.listdir(work_dir)) if os.path.isdir(work_dir) else ():
        run_dir = os.path.join(work_dir, name)
        try:
            s = ledger.load_summary(os.path.join(run_dir, ledger.SUMMARY_FILE))
        except (OSError, ledger.LedgerError):
            continue  # not finished, or not a run
        ids = sorted(s['seeds'])
        if not ids or ids != list(range(ids[0], ids[0] + len(ids))) or ids[-1] >= seeds:
            continue
        job = Job(s['dataset'], s['agent'], ids[0], len(ids))
        if not any(job.dataset == d and job.agent in agents for d, agents in pairs) \
                or remaining(job, done) != [job] or any(job.dataset == j.dataset and job.agent == j.agent
                                                        and set(ids) & set(range(j.seed, j.seed + j.seeds))
                                                        for j, _ in found):
            continue
        cfg = dataclasses.replace(base, env=job.dataset, agent=job.agent, seed=job.seed, seeds=job.seeds,
                                  run_dir=run_dir)
        if same_run(cfg):
            found.append((job, run_dir))
    return found


def remaining(job: Job, done: list[dict]) -> list[Job]:
    """The seeds of job that no summary in done has (for its dataset and agent, over all of
    them), as jobs of consecutive seeds; [] when every seed is done. A call short of time that
    ran seeds 0-1 leaves a later call's job of seeds 0-3 with seeds 2-3, never a second seed 0
    (the report refuses a seed twice)."""
    have = set()
    for s in done:
        if s['dataset'] == job.dataset and s['agent'] == job.agent:
            have |= set(s['seeds'])
    runs = []
    for k in range(job.seed, job.seed + job.seeds):
        if k in have:
            continue
        if runs and runs[-1][-1] == k - 1:
            runs[-1].append(k)
        else:
            runs.append([k])
    return [Job(job.dataset, job.agent, r[0], len(r)) for r in runs]


def _committed_file(done_dir: str | None, filename: str) -> str | None:
    """done_dir's file of that name, at any depth (results/100k/value_maps/...), or None."""
    for root, dirs, files in os.walk(done_dir) if done_dir and os.path.isdir(done_dir) else ():
        dirs.sort()
        if filename in files:
            return os.path.join(root, filename)
    return None


def value_maps(job: Job, run_dir: str, out: str, pairs, protocol_name: str, log, done_dir: str | None = None,
               dtype: str = 'float32') -> None:
    """Seed 0's value maps of a finished job into out/value_maps/; the pair's figure once
    every agent of job's comparison has its file, in out/value_maps/ or committed under
    done_dir (an earlier call's). Skipped, with a line, where there is no map to draw (not a
    point maze, no value net) or no matplotlib."""
    from mjx_gcrl import plots
    from mjx_gcrl.evaluate_run import value_grids_of_run

    folder = os.path.join(out, 'value_maps')
    os.makedirs(folder, exist_ok=True)
    filename = lambda agent: stem(protocol_name, f'{job.dataset}_{agent}', dtype) + '.npz'  # noqa: E731
    try:
        value_grids_of_run(run_dir, os.path.join(folder, filename(job.agent)))
    except ValueError as e:
        log(f'{job.name}: no value maps ({e})')
        return

    def find(agent):
        here = os.path.join(folder, filename(agent))
        return here if os.path.isfile(here) else _committed_file(done_dir, filename(agent))

    for dataset, agents in pairs:
        files = [find(agent) for agent in agents]
        if dataset == job.dataset and job.agent in agents and all(files):
            # a dataset of several comparisons (row 3) draws one figure for each, named by its agents
            several = sum(d == dataset for d, _ in pairs) > 1
            name = f'{dataset}_{"-".join(agents)}' if several else dataset
            try:
                path = plots.draw_value_maps(files, os.path.join(out, stem('value_maps', name, dtype) + '.png'))
                log(f'{job.name}: value maps of {", ".join(agents)} drawn in {path}')
            except ImportError:
                log(f'{job.name}: no matplotlib here: draw the maps with python -m mjx_gcrl.plots {" ".join(files)}')


def same_run(cfg: TrainConfig) -> bool:
    """Whether cfg.run_dir holds a run of cfg's settings (its config.json), so that what an
    earlier call left there (a warm machine keeps /tmp) is this job's to take or resume."""
    try:
        with open(os.path.join(cfg.run_dir, 'config.json')) as f:
            theirs = config.from_json(f.read())
    except (OSError, ValueError):
        return False
    return dataclasses.replace(theirs, progress=cfg.progress, run_dir=cfg.run_dir) == cfg  # a moved directory too


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('--env', default='pointmaze-medium-navigate', help='dataset of the comparison (without --rows)')
    p.add_argument('--agents', nargs='+', default=['hiql', 'pi-hiql'])
    p.add_argument('--rows', nargs='+', type=int, choices=sorted(ROWS), help="the issue's rows, in order (ROWS)")
    p.add_argument('--protocol', default='100k', choices=sorted(ledger.PROTOCOLS))
    p.add_argument('--seeds', type=int, default=8)
    p.add_argument('--seeds-per-job', default=None,
                   help="split each agent's seeds into jobs of this many; auto: per agent, the most that fit "
                        '--time-budget-s alone (by the estimate)')
    p.add_argument('--train-steps', type=int, default=100_000)
    p.add_argument('--eval-interval', type=int, default=25_000)
    p.add_argument('--eval-episodes', type=int, default=50)
    p.add_argument('--log-interval', type=int, default=5000, help='updates per compiled chunk')
    p.add_argument('--dtype', default='float32', choices=['float32', 'bfloat16'])
    p.add_argument('--time-budget-s', type=float, default=None, help='start a job only if its estimate fits')
    p.add_argument('--done', default=None, help='skip jobs whose summaries are under this directory (results/)')
    p.add_argument('--value-maps', action='store_true',
                   help="write seed 0's value maps of each point-maze job to $OUT/value_maps/, and draw each pair's")
    p.add_argument('--dataset-dir', default='datasets')
    p.add_argument('--work-dir', default='/tmp/protocol_runs', help='run directories (with their checkpoints)')
    # sizes for a CPU test (a protocol other than custom refuses them)
    p.add_argument('--hidden-dims', nargs='+', type=int, default=None)
    p.add_argument('--batch-size', type=int, default=1024)
    p.add_argument('--eval-episode-length', type=int, default=None)
    p.add_argument('--num-episodes', type=int, default=None, help='episodes to collect (default: the card\'s)')
    return p.parse_args(argv)


def main(argv=None, log=print):
    a = parse(argv)
    pairs = [pair for r in a.rows for pair in ROWS[r]] if a.rows else [(a.env, tuple(a.agents))]
    base = TrainConfig(
        seeds=a.seeds, train_steps=a.train_steps, eval_interval=a.eval_interval, eval_episodes=a.eval_episodes,
        log_interval=a.log_interval, dtype=a.dtype, protocol=a.protocol, dataset_dir=a.dataset_dir,
        progress=False, checkpoint_interval_s=0, batch_size=a.batch_size, num_episodes=a.num_episodes,
        hidden_dims=tuple(a.hidden_dims) if a.hidden_dims else None, eval_episode_length=a.eval_episode_length)
    for dataset, agents in pairs:  # the names first: a clear message before an estimate reads them
        for agent in agents:
            try:
                config.check(dataclasses.replace(base, env=dataset, agent=agent))
            except ValueError as e:
                raise SystemExit(f'bench/protocol.py: {e}') from None
    if a.seeds_per_job == 'auto':
        if a.time_budget_s is None:
            raise SystemExit('--seeds-per-job auto sizes jobs to --time-budget-s: give one')
        on_disk = lambda dataset: os.path.isfile(  # noqa: E731
            os.path.join(a.dataset_dir, collect.file_stem(dataset) + '.npz'))
        per = lambda dataset, agent: fitting_seeds(dataset, agent, base, a.seeds, a.time_budget_s,  # noqa: E731
                                                   collected=on_disk(dataset))
    else:
        per = int(a.seeds_per_job) if a.seeds_per_job else None
    jobs = jobs_for(pairs, a.seeds, per)
    for job in jobs:  # every job's settings against the protocol before anything runs
        ledger.check_protocol(dataclasses.replace(base, env=job.dataset, agent=job.agent, seed=job.seed,
                                                  seeds=job.seeds))
    done = done_jobs(a.done, base)
    out = os.environ.get('OUT')
    t_start, collected, compiled, rows = time.perf_counter(), set(), set(), []
    ratios = []  # measured / estimated seconds of this call's finished jobs

    def write_table():
        table(f'protocol {a.protocol}: {a.train_steps:,} updates, evaluation every {a.eval_interval:,} '
              f'({a.eval_episodes} episodes x 5 tasks), {a.dtype}; one ledger summary per job in $OUT/ledger/',
              ['dataset', 'agent', 'seeds', 'updates', 'success % (mean +- std over seeds)', 'per task %',
               'curve % (every evaluation)', 'wall s (compile)', 'seed-upd/s', 'status'], rows, 'protocol.md')

    def finished(job: Job, run_dir: str, status: str):
        """job's summary to $OUT/ledger/ (and seed 0's value maps), and its row."""
        summary = ledger.load_summary(os.path.join(run_dir, ledger.SUMMARY_FILE))
        if out:
            os.makedirs(os.path.join(out, 'ledger'), exist_ok=True)
            path = os.path.join(out, 'ledger', stem(a.protocol, job.name, a.dtype) + '.json')
            atomic_write(path, ledger.dumps(summary, path))
        if out and a.value_maps and job.seed == 0:
            value_maps(job, run_dir, out, pairs, a.protocol, log, a.done, a.dtype)
        updates, success = ledger.success_table(summary)
        final = success[-1].mean(-1)
        wall = summary['wall_clock_s']
        rate = job.seeds * a.train_steps / wall['train'] if wall.get('train') else float('nan')
        rows.append([job.dataset, job.agent, f'{job.seed}-{job.seed + job.seeds - 1}', f'{int(updates[-1]):,}',
                     f'{100 * final.mean():.1f} +- {100 * final.std():.1f}',
                     ' '.join(f'{100 * x:.0f}' for x in success[-1].mean(0)),
                     ' '.join(f'{100 * x:.0f}' for x in success.mean((1, 2))),
                     f'{wall["total"]:.0f} ({wall["compile"] if wall["compile"] is not None else "-"})',
                     f'{rate:,.0f}', status])
        write_table()  # after every job: a call cut off at its limit keeps the jobs that finished
        return summary

    # finished in an earlier call on this machine (a warm one keeps /tmp) whose summary is not in --done
    taken = set()  # (dataset, agent, seed) of those
    for job, run_dir in finished_here(a.work_dir, base, pairs, a.seeds, done):
        log(f'{job.name}: finished in an earlier call; {run_dir} taken as it is')
        done.append(finished(job, run_dir, f'done in an earlier call on this machine (in {a.work_dir})'))
        taken |= {(job.dataset, job.agent, k) for k in range(job.seed, job.seed + job.seeds)}

    for planned in jobs:
        todo = remaining(planned, done)
        seeds = {(planned.dataset, planned.agent, k) for k in range(planned.seed, planned.seed + planned.seeds)}
        if not todo and not seeds <= taken:  # (the taken ones have their rows)
            rows.append([planned.dataset, planned.agent, f'{planned.seed}-{planned.seed + planned.seeds - 1}',
                         '', '', '', '', '', '', f'done before (in {a.done}' + (f' and {a.work_dir})' if seeds & taken
                                                                                 else ')')])
        for job in todo:
            cfg = dataclasses.replace(base, env=job.dataset, agent=job.agent, seed=job.seed, seeds=job.seeds,
                                      run_dir=os.path.join(a.work_dir, stem(a.protocol, job.name, a.dtype)))
            have_data = job.dataset in collected or os.path.isfile(
                os.path.join(a.dataset_dir, collect.file_stem(job.dataset) + '.npz'))
            programs = (job.dataset, job.agent, job.seeds)  # what a Trainer compiles for (runner.trainer_for)
            seeds_txt = f'{job.seed}-{job.seed + job.seeds - 1}'
            same = same_run(cfg)
            # cut off by an earlier call's limit (a warm machine keeps /tmp): on from its last checkpoint,
            # and only what is left of it is estimated
            ckpts = os.path.join(cfg.run_dir, 'checkpoints')
            saved = [int(d) for d in os.listdir(ckpts) if d.isdigit()] if same and os.path.isdir(ckpts) else []
            resume_at = max(saved, default=None)
            left_cfg = dataclasses.replace(cfg, train_steps=cfg.train_steps - (resume_at or 0))
            est_h100 = estimate_s(job, left_cfg, have_data, programs in compiled,
                                  sharding.mesh_size(cfg.devices, job.seeds))
            est = scaled_estimate(est_h100, ratios)
            left = None if a.time_budget_s is None else a.time_budget_s - (time.perf_counter() - t_start)
            if left is not None and est > left:
                rows.append([job.dataset, job.agent, seeds_txt, '', '', '', '', '', '',
                             f'left for a later call (estimate {est:.0f} s, {max(left, 0):.0f} s left)'])
                log(f'{job.name}: estimate {est:.0f} s > {left:.0f} s left; left for a later call')
                continue
            if resume_at is not None:
                cfg = dataclasses.replace(cfg, resume=cfg.run_dir)
                log(f'{job.name}: resuming {cfg.run_dir} from its checkpoint at update {resume_at:,}')
            elif os.path.isdir(cfg.run_dir):
                shutil.rmtree(cfg.run_dir)  # cut off before its first checkpoint, or another run: start again
            log(f'{job.name}: starting' + ('' if left is None else f' (estimate {est:.0f} s, {left:.0f} s left)'))
            t_job = time.perf_counter()
            train_run(cfg, log=lambda msg, n=job.name: log(f'{n}: {msg}'), source='bench/protocol.py')
            ratios.append((time.perf_counter() - t_job) / est_h100)
            compiled.add(programs)
            collected.add(job.dataset)
            finished(job, cfg.run_dir, 'done')
    write_table()
    return rows


if __name__ == '__main__':
    main()
