"""Where one training update's device time goes: the kernels of a profiled scanned chunk.

  python bench/profile_train.py [--agent pi-hiql] [--seeds 8] [--dtype bfloat16] [--chunk 100] [--top 25]

Runs `Trainer.run_chunk` (the same scanned, seed-vmapped program `train.py` runs) twice to
compile and warm up, then once under `jax.profiler.trace`, and sums the device events of
the trace by kernel name. Printed per update: wall time, device busy time (the union of
kernel intervals, so idle gaps between launches show as wall - busy), kernel launches,
and the top kernels by time, each with what the optimized HLO says it is (output and operand
shapes, the JAX operation and source line it came from; the whole HLO goes to
$OUT/profile_train_hlo.txt.gz). With --trace-dir the trace itself is kept for TensorBoard /
Perfetto.
"""

import argparse
import collections
import dataclasses
import glob
import gzip
import json
import os
import tempfile
import time

import jax

from bench.common import describe_op, hlo_index, op_scope, table, train_config
from mjx_gcrl import collect, data
from mjx_gcrl.config import TrainConfig
from mjx_gcrl.trainer import Trainer, seed_keys


def device_events(trace_path):
    """Complete events on the device tracks of a Perfetto trace, split by what the track holds.

    Returns (kernels, ops, track names): kernels are the (name, start_us, duration_us) of the
    GPU stream lines; ops those of the derived "XLA Ops" line (HLO op names), if present.
    """
    with gzip.open(trace_path, 'rt') as f:
        trace = json.load(f)
    events = trace['traceEvents'] if isinstance(trace, dict) else trace
    procs = {e['pid']: e.get('args', {}).get('name', '') for e in events
             if e.get('ph') == 'M' and e.get('name') == 'process_name'}
    threads = {(e['pid'], e.get('tid')): e.get('args', {}).get('name', '') for e in events
               if e.get('ph') == 'M' and e.get('name') == 'thread_name'}
    device = {pid for pid, n in procs.items() if '/device:' in n and 'CPU' not in n.upper()}

    def line(e):
        return threads.get((e['pid'], e.get('tid')), '')

    dev = [e for e in events if e.get('ph') == 'X' and e.get('pid') in device]
    streams = [e for e in dev if 'stream' in line(e).lower()]
    if not streams:  # no stream-named lines: every line that is not a derived summary line
        streams = [e for e in dev if not any(w in line(e) for w in ('XLA', 'Steps', 'Framework', 'Source'))]
    ops = [e for e in dev if line(e) == 'XLA Ops']

    def rows(es):
        return [(e['name'], float(e['ts']), float(e.get('dur', 0.0))) for e in es]
    names = sorted({procs.get(pid, '') + ' / ' + n for (pid, _), n in threads.items() if pid in device}
                   or set(procs.values()))
    return rows(streams), rows(ops), names


def busy_time(events):
    """Length of the union of the event intervals (streams overlap; count overlapping time once)."""
    total, end = 0.0, -float('inf')
    for _, start, dur in sorted(events, key=lambda e: e[1]):
        stop = start + dur
        if start > end:
            total += dur
        elif stop > end:
            total += stop - end
        end = max(end, stop)
    return total


CONTROL_OPS = ('while', 'conditional', 'call')  # their own trace events span the ops inside them


def report(events, ops, tracks, index, n, wall, title, seeds, top_n):
    """The summary, kernel, HLO-op and scope tables of one profiled chunk of n updates."""
    per = collections.defaultdict(lambda: [0.0, 0])
    for name, _, dur in events:
        per[name][0] += dur
        per[name][1] += 1
    busy = busy_time(events)
    kernel_sum = sum(v[0] for v in per.values())
    summary = [['wall per update (ms)', f'{wall / n * 1e3:.3f}'],
               ['device busy per update (ms)', f'{busy / n / 1e3:.3f}'],
               ['kernel time per update (ms, summed)', f'{kernel_sum / n / 1e3:.3f}'],
               ['kernel launches per update', f'{len(events) / n:.0f}'],
               ['distinct kernels', f'{len(per)}'],
               ['seed-updates/s', f'{seeds * n / wall:,.0f}']]
    table(title, ['quantity', 'value'], summary, 'profile_train_summary.md')
    top = sorted(per.items(), key=lambda kv: -kv[1][0])[:top_n]
    rows = [[name[:70], f'{t / n:.1f}', f'{100 * t / kernel_sum:.1f}', f'{c / n:.1f}', describe_op(index, name)]
            for name, (t, c) in top]
    table(f'top kernels, {title}', ['kernel', 'us per update', '% of kernel time', 'launches per update',
                                    'HLO: out <- operands ; JAX op ; line'],
          rows, 'profile_train_kernels.md')
    print('device tracks:', tracks)
    if ops:  # the same time by HLO op (fusion names map back to the optimized HLO)
        per_op = collections.defaultdict(lambda: [0.0, 0])
        for name, _, dur in ops:
            if index.get(name, {}).get('op') in CONTROL_OPS:
                continue
            per_op[name][0] += dur
            per_op[name][1] += 1
        op_sum = sum(v[0] for v in per_op.values())
        top = sorted(per_op.items(), key=lambda kv: -kv[1][0])[:top_n]
        table(f'top HLO ops, {title}', ['op', 'us per update', '% of op time', 'runs per update',
                                        'HLO: out <- operands ; JAX op ; line'],
              [[k[:70], f'{t / n:.1f}', f'{100 * t / op_sum:.1f}', f'{c / n:.1f}', describe_op(index, k)]
               for k, (t, c) in top],
              'profile_train_ops.md')
    # Time by what it belongs to (the JAX path's first component: which network, which
    # method, forward or backward), from the HLO ops where the trace has them.
    named = ops if ops else events
    per_scope = collections.defaultdict(float)
    for name, _, dur in named:
        ins = index.get(name)
        if ins and ins['op'] in CONTROL_OPS:
            continue
        per_scope[op_scope(ins['op_name']) if ins else '(not in the HLO: library kernel)'] += dur
    scope_sum = sum(per_scope.values())
    table(f'time by JAX scope, {title}', ['scope', 'us per update', '%'],
          [[k or '(no metadata)', f'{t / n:.1f}', f'{100 * t / scope_sum:.1f}']
           for k, t in sorted(per_scope.items(), key=lambda kv: -kv[1])[:30]], 'profile_train_scopes.md')
    return per, busy


def remap(kernels_md, hlo_gz):
    """A kernel table of an earlier run with its HLO column (re)filled from the HLO it saved."""
    with gzip.open(hlo_gz, 'rt') as f:
        index = hlo_index(f.read())
    lines = open(kernels_md).read().splitlines()
    title, header = lines[0].removeprefix('## '), [c.strip() for c in lines[1].strip('|').split('|')]
    rows = []
    for line in lines[3:]:
        cells = [c.strip() for c in line.strip('|').split('|')]
        if len(cells) >= 4:
            ins = index.get(cells[0])
            rows.append(cells[:4] + [describe_op(index, cells[0], width=90)]
                        + [op_scope(ins['op_name']) if ins else '(library kernel)'])
    table(title, header[:5] + ['scope'], rows)


def main():
    p = argparse.ArgumentParser()
    p.add_argument('--env', default='pointmaze-medium-navigate')
    p.add_argument('--agent', default='pi-hiql')
    p.add_argument('--seeds', type=int, default=8)
    p.add_argument('--dtype', default='bfloat16')
    p.add_argument('--chunk', type=int, default=100)
    p.add_argument('--options', default='', help="bench_train's --configs options, e.g. 'unfold' or 'foldout:xla'")
    p.add_argument('--batch-size', type=int, default=1024)
    p.add_argument('--num-episodes', type=int, default=100, help='episodes of the in-memory dataset')
    p.add_argument('--top', type=int, default=25)
    p.add_argument('--trace-dir', default=None, help='keep the profiler trace here (default: a temporary folder)')
    p.add_argument('--remap', nargs=2, metavar=('KERNELS_MD', 'HLO_TXT_GZ'), default=None,
                   help='no profiling: fill the HLO column of a kernel table written by an earlier run '
                        'from the optimized HLO it saved beside it, and print it')
    a = p.parse_args()
    if a.remap:
        return remap(*a.remap)
    out = os.environ.get('OUT') or 'bench/out'
    os.makedirs(out, exist_ok=True)
    ds = data.dataset_from_arrays(collect.collect(collect.load_recipe(a.env), num_episodes=a.num_episodes))
    cfg = TrainConfig(env=a.env, agent=a.agent, seeds=a.seeds, dtype=a.dtype, batch_size=a.batch_size,
                      log_interval=a.chunk, eval_interval=a.chunk, train_steps=a.chunk, progress=False)
    cfg = train_config(cfg, ':'.join([a.dtype, str(a.seeds)] + ([a.options] if a.options else [])))
    tr = Trainer(cfg)
    st = tr.init(seed_keys(cfg), tr.geometry(ds))
    # Compile once, explicitly, to keep the optimized HLO: the trace names kernels and HLO ops
    # by its instruction names, and their metadata says which JAX operation made each.
    t0 = time.perf_counter()
    compiled = tr.run_chunk.lower(st, ds).compile()
    print(f'compile {time.perf_counter() - t0:.1f} s', flush=True)
    hlo = compiled.as_text()
    index = hlo_index(hlo)
    with gzip.open(os.path.join(out, 'profile_train_hlo.txt.gz'), 'wt') as f:
        f.write(hlo)
    for _ in range(2):  # one warm-up chunk, then a second one to be sure
        st, _ = compiled(st, ds)
        jax.block_until_ready(st)
    # The profiler writes a deep tree of files; the device tool brings back only a few, so
    # the trace stays outside $OUT unless --trace-dir says where to keep it.
    trace_dir = a.trace_dir or tempfile.mkdtemp(prefix='trace_train_')
    with jax.profiler.trace(trace_dir, create_perfetto_trace=True):
        t0 = time.perf_counter()
        st, _ = compiled(st, ds)
        jax.block_until_ready(st)
        wall = time.perf_counter() - t0
    paths = sorted(glob.glob(os.path.join(trace_dir, '**', '*perfetto_trace.json.gz'), recursive=True))
    if not paths:
        raise SystemExit(f'no perfetto trace was written under {trace_dir}')
    events, ops, tracks = device_events(paths[-1])
    n = a.chunk
    title = (f'{a.agent}, {a.seeds} seeds, {a.dtype}{":" + a.options if a.options else ""}, batch {a.batch_size}, {n} scanned updates, '
             f'on {jax.devices()[0].device_kind}')
    if not events:
        print(f'{title}: {wall / n * 1e3:.3f} ms per update; the trace has no device tracks '
              f'(tracks: {tracks}), so there are no kernels to sum (a CPU backend runs no device kernels).')
        return
    per, busy = report(events, ops, tracks, index, n, wall, title, a.seeds, a.top)
    with open(os.path.join(out, 'profile_train.json'), 'w') as f:
        json.dump(dict(config=dataclasses.asdict(cfg), wall_s=wall, updates=n, busy_us=busy,
                       kernels={k: v for k, v in per.items()}), f, indent=1)


if __name__ == '__main__':
    main()
