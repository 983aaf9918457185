"""Dataset generation speed: MJX collector (wall variants) vs the ogbench CPU env loop, and
collection at scale (chunks written to disk) vs the single compiled call.

  python bench/bench_collect.py [--dataset pointmaze-medium-navigate] [--ogbench-steps 20000]
  python bench/bench_collect.py --dataset antmaze-large-navigate --walls local --ogbench-steps 2000
  python bench/bench_collect.py --scale [--budget-s 560]    # one device command, table bench_collect_scale.md

The ogbench baseline steps its env (random actions, no policy) in a Python loop on one
core; its time for the whole dataset is extrapolated from --ogbench-steps steps. For the
ant the MJX collector also runs the expert network at every step.

--scale runs, each in its own process (so each peak memory is its own): the single
compiled call on --single-episodes episodes of --point (the baseline), then `write_dataset`
of --point-episodes of it (10x OGBench's pointmaze-medium-navigate by default) in chunks
written to disk, then --ant-episodes of --ant (10M transitions) with what is left of
--budget-s: stopped by SIGTERM at the budget, it reports the chunks it finished (the
largest collection that fit) and their rate. Rates count the recorded steps of the chunks
(validation and the last chunk's padding included), compilation excluded; peak device
memory is XLA's allocator peak, peak host memory the process's maximum resident set.
"""

import argparse
import dataclasses
import itertools
import json
import os
import resource
import shutil
import signal
import subprocess
import sys
import time

import jax
import numpy as np

from bench.common import ogbench_locomaze, table, timed
from mjx_gcrl import collect, collect_run
from mjx_gcrl.env import EnvConfig, make_env


def ogbench_steps_per_s(body, maze, steps):
    import gymnasium
    ogbench_locomaze()  # registers the envs
    env = gymnasium.make(f'{body}maze-{maze}-v0', terminate_at_goal=False, max_episode_steps=10**9).unwrapped
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    acts = np.clip(rng.normal(size=(steps, env.action_space.shape[0])), -1, 1)
    t0 = time.perf_counter()
    for a in acts:
        env.step(a)
    return steps / (time.perf_counter() - t0)


def _peaks() -> dict:
    stats = jax.local_devices()[0].memory_stats() or {}
    return dict(peak_device_gib=round(stats['peak_bytes_in_use'] / 2 ** 30, 2) if 'peak_bytes_in_use' in stats else None,
                peak_host_gib=round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 2 ** 30, 2))


def phase_single(dataset: str, episodes: int) -> dict:
    """The single compiled call (the collector before chunking): every episode at once, in memory."""
    recipe = collect.load_recipe(dataset)
    env = make_env(EnvConfig(body=recipe.body, maze=recipe.maze))
    idx = np.arange(episodes, dtype=np.int32)
    fn = jax.jit(lambda s, i: collect.make_collect_episodes(env, recipe)(collect.episode_keys(s, 0 * i, i)))
    t0 = time.perf_counter()
    compiled = fn.lower(np.int32(0), idx).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(np.int32(0), idx))
    t0 = time.perf_counter()
    out = jax.device_get(compiled(np.int32(1), idx))
    run_s = time.perf_counter() - t0
    return dict(episodes=episodes, transitions=episodes * recipe.episode_steps, compile_s=round(compile_s, 1),
                run_s=round(run_s, 2), rate=episodes * recipe.episode_steps / run_s, chunk_episodes=episodes,
                chunks=1, out_mib=round(sum(v.nbytes for v in out.values()) / 2 ** 20), **_peaks())


def phase_chunked(dataset: str, episodes: int, out_dir: str, chunk: int | None) -> dict:
    """write_dataset in chunks to disk; SIGTERM stops it after its last finished chunk."""
    shutil.rmtree(out_dir, ignore_errors=True)
    recipe = collect.load_recipe(dataset)
    times, compiled = [], []
    real_put = collect.chunkstore.ChunkStore.put

    def put(self, c, arrays):  # a chunk is on disk: its time
        digest = real_put(self, c, arrays)
        times.append(time.perf_counter())
        return digest
    collect.chunkstore.ChunkStore.put = put

    def log(msg):
        if msg.startswith('compiled'):
            compiled.append(time.perf_counter())
        print(msg, flush=True)
    t0 = time.perf_counter()
    info = dict(episodes=episodes)
    try:
        card = collect_run.write_dataset(dataset, out_dir, num_episodes=episodes, chunk_episodes=chunk, output='npz',
                                     log=log)
        ch = card['chunking']
        info.update(card['timing'], chunk_episodes=ch['chunk_episodes'], chunks=ch['num_chunks'],
                    estimate_gib=-(-ch['chunk_episodes'] // ch['devices']) * ch['episode_bytes'] / 2 ** 30)
    except KeyboardInterrupt:
        partial = collect.chunkstore.partial_dir(out_dir, collect.file_stem(dataset))
        info.update(stopped_at_budget=True, chunk_episodes=collect.chunkstore.read_manifest(partial)['chunk_episodes'],
                    chunks=len(list(partial.glob('chunk-*.sha256'))))  # on disk (the last one may be untimed)
        if compiled:
            info['compile_s'] = round(compiled[0] - t0, 1)
    rows = len(times) * info['chunk_episodes'] * recipe.episode_steps  # computed, padding included
    if times and compiled:
        info['collect_s'] = round(times[-1] - compiled[0], 1)
        info['rate'] = rows / (times[-1] - compiled[0])
    info['transitions'] = min(info['chunks'] * info['chunk_episodes'], episodes + max(1, episodes // 10)) \
        * recipe.episode_steps
    info['wall_s'] = round(time.perf_counter() - t0, 1)
    info.update(_peaks())
    return info


def _phase_main(argv):
    kind, dataset, episodes, out_dir, chunk = argv
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt('budget')))
    if kind == 'single':
        res = phase_single(dataset, int(episodes))
    else:
        res = phase_chunked(dataset, int(episodes), out_dir, int(chunk) or None)
    print('RESULT ' + json.dumps(res), flush=True)


def _run_phase(args, timeout_s):
    """Runs one phase in a child process; SIGTERM at timeout_s (a chunked phase then reports
    what it finished). Returns its result dict (None if it gave none)."""
    cmd = [sys.executable, os.path.abspath(__file__), '--phase', *map(str, args)]
    print('+', ' '.join(cmd[2:]), f'(budget {timeout_s:.0f} s)', flush=True)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONPATH=os.pathsep.join(
                                [os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                                 os.environ.get('PYTHONPATH', '')])))
    result, deadline, lines = None, time.time() + timeout_s, []
    import threading

    def read():
        for line in proc.stdout:
            lines.append(line)
            if 'warp' not in line.lower():
                print('   ', line.rstrip(), flush=True)
    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    while proc.poll() is None and time.time() < deadline:
        time.sleep(0.2)
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
    reader.join(timeout=10)
    for line in lines:
        if line.startswith('RESULT '):
            result = json.loads(line[len('RESULT '):])
    return result


def scale(a):
    t_start = time.time()
    out = a.out_dir
    rows = []
    single = _run_phase(['single', a.point, a.single_episodes, '-', 0], a.budget_s / 4)
    chunked = _run_phase(['chunked', a.point, a.point_episodes, os.path.join(out, 'point'), a.point_chunk or 0],
                         a.budget_s - (time.time() - t_start) - 60)
    left = a.budget_s - (time.time() - t_start)
    ant_res = _run_phase(['chunked', a.ant, a.ant_episodes, os.path.join(out, 'ant'), a.ant_chunk or 0], left)
    shutil.rmtree(out, ignore_errors=True)
    base = single['rate'] if single else None

    def row(name, r, vs_single):
        if r is None:
            return [name] + ['-'] * 8 + ['no result']
        collect_s = r.get('collect_s', r.get('run_s'))
        note = ('stopped at the budget' if r.get('stopped_at_budget') else
                f'files written in {r["finish_s"]:.1f} s' if 'finish_s' in r else 'in memory')
        if r.get('estimate_gib') is not None:
            note += f'; formula {r["estimate_gib"]:.3g} GiB a device'
        return [name, f'{r["transitions"]:,}', f'{r["chunk_episodes"]} x {r["chunks"]}',
                f'{r["compile_s"]:.0f}' if r.get('compile_s') is not None else '-',
                f'{collect_s:.1f}' if collect_s is not None else '-',
                f'{r["rate"]:,.0f}' if r.get('rate') else '-',
                f'{r["rate"] / base:.2f}x' if vs_single and base and r.get('rate') else '-',
                r['peak_device_gib'] if r['peak_device_gib'] is not None else '-', r['peak_host_gib'], note]
    rows.append(row(f'{a.point} single call (baseline)', single, True))
    rows.append(row(f'{a.point} chunks to disk', chunked, True))
    rows.append(row(f'{a.ant} chunks to disk', ant_res, False))
    table(f'Collection at scale on {jax.devices()[0].device_kind} ({time.time() - t_start:.0f} s)',
          ['collection', 'transitions', 'chunk x chunks', 'compile s', 'collect s', 'transitions/s', 'vs single',
           'peak device GiB', 'peak host GiB', 'note'], rows, 'bench_collect_scale.md')


def main():
    if sys.argv[1:2] == ['--phase']:
        return _phase_main(sys.argv[2:])
    p = argparse.ArgumentParser()
    p.add_argument('--dataset', default='pointmaze-medium-navigate')
    p.add_argument('--ogbench-steps', type=int, default=20000)
    p.add_argument('--walls', nargs='+', default=['local', 'cells'])
    p.add_argument('--integrators', nargs='+', default=['rk4'])
    p.add_argument('--episodes', type=int, default=None)
    p.add_argument('--repeats', type=int, default=2, help='timed runs after the first (compiling) one')
    p.add_argument('--steps', type=int, default=None, help='override the episode length (time scales linearly)')
    p.add_argument('--solvers', nargs='+', default=['default'],
                   help="MJX solver budgets 'iterations:ls_iterations' ('default': the body's; OGBench's XML: 100:50)")
    p.add_argument('--scale', action='store_true', help='collection at scale (see the docstring)')
    p.add_argument('--point', default='pointmaze-medium-navigate')
    p.add_argument('--single-episodes', type=int, default=1000, help='the single call (1M transitions)')
    p.add_argument('--point-episodes', type=int, default=10000, help='10x OGBench: 10M transitions (+1M val)')
    p.add_argument('--point-chunk', type=int, default=None, help='chunk size (default: the device-memory formula)')
    p.add_argument('--ant', default='antmaze-large-navigate')
    p.add_argument('--ant-episodes', type=int, default=10000, help='10M transitions (+1M val)')
    p.add_argument('--ant-chunk', type=int, default=None)
    p.add_argument('--budget-s', type=float, default=560)
    p.add_argument('--out-dir', default='/tmp/bench_collect_scale')
    a = p.parse_args()
    if a.scale:
        return scale(a)
    recipe = collect.load_recipe(a.dataset)
    if a.steps:
        recipe = dataclasses.replace(recipe, episode_steps=a.steps)
    n = a.episodes or recipe.num_episodes
    rows, sps = [], None
    if a.ogbench_steps:
        try:
            sps = ogbench_steps_per_s(recipe.body, recipe.maze, a.ogbench_steps)
            rows.append(['ogbench CPU env loop (1 core, baseline)', '-', '-', f'{n * recipe.episode_steps / sps:.1f} (est.)',
                         f'{sps:,.0f}', '1.0x'])
        except (ImportError, OSError) as e:  # ModuleNotFoundError is an ImportError
            print(f'ogbench baseline unavailable: {e}', flush=True)
            sps = None
    for walls, integ, solver in itertools.product(a.walls, a.integrators, a.solvers):
        it, ls = (None, None) if solver == 'default' else map(int, solver.split(':'))
        env = make_env(EnvConfig(body=recipe.body, maze=recipe.maze, walls=walls, integrator=integ,
                                 solver_iterations=it, ls_iterations=ls))
        fn = jax.jit(collect.make_collect_episodes(env, recipe))
        keys = jax.random.split(jax.random.PRNGKey(0), n)
        first, best, out = timed(fn, keys, repeats=a.repeats)
        tps = n * recipe.episode_steps / best
        name = f'MJX walls={walls} {integ} solver {env.mj_model.opt.iterations}/{env.mj_model.opt.ls_iterations}'
        rows.append([name, len(env.mj_model.geom_bodyid), f'{first - best:.1f}',
                     f'{best:.2f}', f'{tps:,.0f}', f'{tps / sps:.1f}x' if sps else '-'])
        print(rows[-1], flush=True)
    table(f'{a.dataset}: {n} episodes x {recipe.episode_steps} steps on {jax.devices()[0].device_kind}',
          ['collector', 'geoms', 'compile s', 'run s', 'transitions/s', 'vs ogbench'], rows, 'bench_collect.md')


if __name__ == '__main__':
    main()
