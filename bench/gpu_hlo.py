"""The GPU program of a training update, compiled here without a GPU: kernels and bytes.

  pip install "jax[cuda12]"   # the CUDA plugin: XLA's GPU compiler, which needs no GPU to run
  JAX_SKIP_CUDA_CONSTRAINTS_CHECK=1 python bench/gpu_hlo.py [--configs bfloat16:8 bfloat16:8:compute]
                                                           [--agent pi-hiql] [--target bench/h100.txtpb]

XLA's CUDA backend compiles for a described GPU (`--target`, a GpuTargetConfig: the H100's
SM count, memory bandwidth, shared memory) through `jax.experimental.topologies`, with no
device attached. The optimized HLO is the program the GPU would run, except for choices
that need the device (GEMM autotuning: cuBLAS or Triton per matmul). Per scanned update
it reports the kernels (fusions, library calls and copies in the loop body) and the
bytes they move (every kernel's operands and outputs, as the HLO types them), the update's
memory-traffic floor at the target's bandwidth.

Calibration (session 11, pi-hiql, 8 bf16 seeds): 381 kernels and 10.5 GB here; the H200
profile of the same program had 383 kernels and 11.3 GB in its HLO, 397 launches and 4.1
ms busy per update. The update is memory-bound at about half the bandwidth, so cutting
bytes cuts time. This is a proxy for comparing variants, not a timing: timings come from
`bench_train.py` on a GPU.

--configs as bench_train.py: dtype:seeds[:compute][:flat][:dots][:unfold|:fold|:foldout][:xla|:pallas]
(`bench.common.train_config`). frozen_kernel 'auto' resolves as on the target GPU (the fused
frozen passes for bfloat16); ':xla' counts XLA's passes instead (10.31 GB per update against
6.65 GB, session 13).

`--program eval --budgets 4:8 4:3 4:3:unrolled` compiles `Trainer.evaluate` (one seed, 5
tasks x 50 episodes) under each MJX solver budget (iterations:ls_iterations; `:unrolled`:
the line search traced unrolled, `EnvConfig.unroll_line_search`) and counts the kernels
of one env step as A + B k, where k is the mean number of Newton iterations per constraint
solve (MJX's data-dependent while loop, which also costs a device-to-host copy per
iteration). An evaluation's steps are too small to fill the GPU: each kernel costs
about its launch latency, so the count is the proxy for an env step's time.
"""

import argparse
import os
import re
import time

import jax
import numpy as np

from bench.common import hlo_index, op_scope, table, train_config, trainer_on_env
from mjx_gcrl import collect, data, sharding
from mjx_gcrl.config import TrainConfig
from mjx_gcrl.trainer import Trainer, seed_keys

BYTES = dict(f64=8, s64=8, u64=8, f32=4, s32=4, u32=4, bf16=2, f16=2, s16=2, u16=2, s8=1, u8=1, pred=1)
KERNEL_OPS = ('fusion', 'custom-call', 'copy', 'fusion-start', 'all-reduce', 'all-gather', 'sort')


def nbytes(shape: str) -> int:
    """Bytes of an HLO type string: 'bf16[8,512]' or a tuple '(f32[2], s32[])'."""
    total = 0
    for dt, dims in re.findall(r'(\w+)\[([\d,]*)\]', shape):
        total += BYTES.get(dt, 4) * int(np.prod([int(d) for d in dims.split(',') if d]))
    return total


def loop_body_kernels(text: str):
    """[(bytes, name, op_name)] of the kernels in the largest while-loop body (the scan of updates)."""
    index, comps = hlo_index(text), computations(text)
    best = []
    for body in set(re.findall(r'body=%?([\w.\-]+)', text)):
        rows = []
        for line in comps.get(body, '').splitlines()[1:]:
            name = line.strip().removeprefix('ROOT ').split(' = ')[0].lstrip('%')
            ins = index.get(name)
            if ins and ins['op'] in KERNEL_OPS:
                b = nbytes(ins['shape']) + sum(nbytes(index[o]['shape']) for o in ins['operands'] if o in index)
                rows.append((b, name, ins['op_name']))
        if len(rows) > len(best):
            best = rows
    return best


def computations(text: str) -> dict:
    """{name: body text} of an HLO module's computations."""
    out = {}
    for m in re.finditer(r'\n(?:ENTRY )?%([\w.\-]+) \(.*?\n\}', text, re.S):
        out[m.group(1)] = m.group(0)
    return out


def step_cost(text: str, name: str, comps: dict | None = None):
    """(A, B, syncs_per_k): kernels that `name` launches, as A + B k, with k the trip count of
    every while loop whose trip count XLA does not know (MJX's solver loop)."""
    comps = comps if comps is not None else computations(text)
    a = b = sync = 0.0
    for line in comps.get(name, '').splitlines()[1:]:
        m = re.search(r' = (?:\(.*?\)|\S+) ([\w\-]+)\(', line)
        if not m:
            continue
        if m.group(1) in KERNEL_OPS:
            a += 1
        elif m.group(1) == 'while':
            body = re.search(r'body=%?([\w.\-]+)', line).group(1)
            cond = re.search(r'condition=%?([\w.\-]+)', line).group(1)
            trip = re.search(r'"known_trip_count":\{"n":"(\d+)"', line)
            ba, bb, bs = step_cost(text, body, comps)
            ca, cb, cs = step_cost(text, cond, comps)
            if trip:
                n = int(trip.group(1))
                a, b, sync = a + n * (ba + ca), b + n * (bb + cb), sync + n * (bs + cs)
            else:  # k trips of body + cond, one predicate copy each
                b, sync = b + ba + ca, sync + 1
    return a, b, sync


def compile_eval(cfg: TrainConfig, mesh, budget):
    """The optimized GPU HLO text of `Trainer.evaluate` for cfg under an MJX solver budget."""
    from mjx_gcrl.trainer import eval_keys
    it, ls, unroll = budget
    tr = trainer_on_env(cfg, solver_iterations=it, ls_iterations=ls, unroll_line_search=unroll)
    states = jax.eval_shape(tr.init, seed_keys(cfg), None)
    keys = jax.eval_shape(lambda k: eval_keys(k, 0), seed_keys(cfg))
    tr.mesh = mesh
    spread = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(sharding.AXIS))

    def spec(tree):
        return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=spread), tree)
    return jax.jit(tr._evaluate, out_shardings=spread).lower(spec(states), spec(keys)).compile().as_text()


def eval_main(a, mesh):
    rows = []
    cfg = TrainConfig(env=a.env, agent=a.agent, seeds=1, eval_episodes=50, progress=False)
    for spec in a.budgets:
        parts = spec.split(':')
        if len(parts) not in (2, 3) or parts[2:] not in ([], ['unrolled']):
            raise SystemExit(f'--budgets {spec}: expected iterations:ls_iterations[:unrolled]')
        text = compile_eval(cfg, mesh, (int(parts[0]), int(parts[1]), parts[2:] == ['unrolled']))
        comps = computations(text)
        # the rollout: the while loop over the episode's steps
        length = Trainer(cfg).env.cfg.episode_length
        rollout = [line for line in text.splitlines() if ' while(' in line and f'"n":"{length}"' in line]
        if not rollout:
            raise SystemExit(f'no while loop of {length} trips (the rollout) in the evaluation program')
        body = re.search(r'body=%?([\w.\-]+)', rollout[0]).group(1)
        A, B, S = step_cost(text, body, comps)
        rows.append([spec, f'{A:.0f}', f'{B:.0f}', f'{S:.0f}', f'{A + B:.0f}', f'{A + 2 * B:.0f}'])
        print(rows[-1], flush=True)
    table(f'kernels per env step of the evaluation program, compiled for {os.path.basename(a.target)} '
          f'without a GPU ({a.env}; k = Newton iterations per constraint solve)',
          ['solver iterations:line search[:unrolled]', 'A: kernels at k = 0', 'B: kernels per unit of k',
           'predicate copies per unit of k', 'k = 1', 'k = 2'], rows, 'gpu_hlo_eval.md')


def gpu_mesh(target_path: str):
    from jax.experimental import topologies
    with open(target_path) as f:
        target = f.read()
    topo = topologies.get_topology_desc('mjx_gcrl', 'cuda', target_config=target, topology='1x1x1')
    return jax.sharding.Mesh(np.asarray(topo.devices[:1]), (sharding.AXIS,))


def compile_update(cfg: TrainConfig, mesh, dataset):
    """The optimized GPU HLO text of `Trainer.run_chunk` for cfg, compiled for mesh's device."""
    tr = Trainer(cfg)
    states = jax.eval_shape(tr.init, seed_keys(cfg), tr.geometry(dataset))
    tr.mesh = mesh  # the chunk's sharding constraints name the compile-only device
    spread = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec(sharding.AXIS))
    repl = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())

    def spec(tree, s):
        return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=s), tree)
    return jax.jit(tr._run_chunk, out_shardings=spread).lower(spec(states, spread), spec(dataset, repl)).compile().as_text()


def main():
    p = argparse.ArgumentParser()
    p.add_argument('--env', default='pointmaze-medium-navigate')
    p.add_argument('--agent', default='pi-hiql')
    p.add_argument('--program', choices=['train', 'eval'], default='train')
    p.add_argument('--configs', nargs='+', default=['bfloat16:8'])
    p.add_argument('--budgets', nargs='+', default=['4:8', '4:3', '4:8:unrolled', '4:3:unrolled'],
                   help='--program eval: MJX solver budgets, iterations:ls_iterations[:unrolled]')
    p.add_argument('--target', default=os.path.join(os.path.dirname(__file__), 'h100.txtpb'))
    p.add_argument('--top', type=int, default=0, help='also list the N kernels that move the most bytes')
    p.add_argument('--bandwidth', type=float, default=3.35e12, help="bytes/s of the target's memory (H100 SXM)")
    a = p.parse_args()
    if jax.default_backend() != 'cpu':
        print(f'note: a {jax.default_backend()} device is attached; this still compiles for --target')
    mesh = gpu_mesh(a.target)
    from mjx_gcrl import config
    config._triton_gpu = lambda: True  # the program is compiled for --target's GPU, not this backend
    if a.program == 'eval':
        return eval_main(a, mesh)
    # the dataset's size changes no kernel of an update (sampling gathers B rows from it)
    ds = data.dataset_from_arrays(collect.collect(collect.load_recipe(a.env), num_episodes=2))
    base = TrainConfig(env=a.env, agent=a.agent, batch_size=1024, log_interval=100, eval_interval=100,
                       train_steps=100, progress=False)
    rows, base_bytes = [], None
    for spec in a.configs:
        cfg = train_config(base, spec)
        t0 = time.perf_counter()
        kernels = loop_body_kernels(compile_update(cfg, mesh, ds))
        total = sum(k[0] for k in kernels)
        base_bytes = base_bytes or total
        rows.append([a.agent, spec, len(kernels), f'{total / 1e9:.2f}', f'{total / a.bandwidth * 1e3:.2f}',
                     f'{total / base_bytes:.2f}', f'{time.perf_counter() - t0:.0f}'])
        print(rows[-1], flush=True)
        if a.top:
            by_scope = {}
            for b, _, op_name in kernels:
                by_scope[op_scope(op_name)] = by_scope.get(op_scope(op_name), 0) + b
            table(f'{spec}: bytes by JAX scope', ['scope', 'GB', '%'],
                  [[s or '(no metadata)', f'{b / 1e9:.2f}', f'{100 * b / total:.1f}']
                   for s, b in sorted(by_scope.items(), key=lambda kv: -kv[1])[:a.top]])
            table(f'{spec}: the {a.top} kernels that move the most bytes', ['kernel', 'MB', 'JAX op'],
                  [[n, f'{b / 1e6:.0f}', o[-90:]] for b, n, o in sorted(kernels, reverse=True)[:a.top]])
    table(f'one training update compiled for {os.path.basename(a.target)} without a GPU ({a.env}, batch 1024)',
          ['agent', 'config', 'kernels per update', 'GB moved per update', 'ms at the bandwidth', 'vs first row',
           'compile s'], rows, 'gpu_hlo.md')


if __name__ == '__main__':
    main()
