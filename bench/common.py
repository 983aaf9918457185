"""Shared helpers for the bench/ scripts: timing and table printing."""

import json
import os
import time

import jax


def timed(fn, *args, repeats=1):
    """(first_call_seconds incl. compile, best steady-state seconds, result)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    best = float('inf')
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return first, best, out


def table(title, header, rows, out_name=None):
    widths = [max(len(str(h)), *(len(str(r[i])) for r in rows)) for i, h in enumerate(header)]
    lines = [f'## {title}', '| ' + ' | '.join(str(h).ljust(w) for h, w in zip(header, widths)) + ' |',
             '|' + '|'.join('-' * (w + 2) for w in widths) + '|']
    lines += ['| ' + ' | '.join(str(c).ljust(w) for c, w in zip(r, widths)) + ' |' for r in rows]
    text = '\n'.join(lines)
    print(text, flush=True)
    out = os.environ.get('OUT')
    if out and out_name:
        os.makedirs(out, exist_ok=True)
        # atomic: a run killed at its time limit leaves the previous table whole, never half of one
        from mjx_gcrl.runner import atomic_write  # here: reference_driver.py imports bench.common alone
        atomic_write(os.path.join(out, out_name), text + '\n')
        atomic_write(os.path.join(out, out_name.replace('.md', '.json')),
                     json.dumps(dict(title=title, header=header, rows=rows, device=str(jax.devices()[0])), indent=1))
    return text


def ogbench_locomaze():
    """Register the `ogbench` maze envs for a CPU baseline, on machines without dm_control.

    `import ogbench` also imports its manipulation suite, which needs dm_control; the maze
    envs do not. If the full import fails for that reason, load `ogbench.locomaze` alone.
    """
    import importlib
    import importlib.util
    import sys
    import types
    try:
        import ogbench  # noqa: F401
        return importlib.import_module('ogbench.locomaze')
    except ImportError as e:
        spec = importlib.util.find_spec('ogbench')
        if spec is None or not spec.submodule_search_locations:
            raise
        print(f'note: full `import ogbench` failed ({e}); loading ogbench.locomaze alone', flush=True)
        for name in [m for m in sys.modules if m == 'ogbench' or m.startswith('ogbench.')]:
            del sys.modules[name]
        pkg = types.ModuleType('ogbench')
        pkg.__path__ = list(spec.submodule_search_locations)
        sys.modules['ogbench'] = pkg
        return importlib.import_module('ogbench.locomaze')


def _split_shape(rest):
    """'(f32[2], s32[]) fusion(...)' -> ('(f32[2], s32[])', 'fusion(...)'); 'f32[3]{0} add(..' likewise."""
    if rest.startswith('('):
        depth = 0
        for i, c in enumerate(rest):
            depth += (c == '(') - (c == ')')
            if depth == 0:
                return rest[:i + 1], rest[i + 1:].lstrip()
    shape, _, tail = rest.partition(' ')
    return shape, tail


def hlo_index(text):
    """Instructions of an optimized HLO module's text: {name: dict(shape, op, operands, op_name, source)}.

    `shape` strips layouts ({1,0}); `operands` are the operand names; `op_name` and `source`
    (file basename:line) come from the instruction's metadata, which says which JAX
    operation (and which line of our code) the kernel was made from. A profiler trace names
    fusion kernels and the "XLA Ops" line by these instruction names.
    """
    import re
    index = {}
    for line in text.splitlines():
        line = line.strip()
        if line.startswith('ROOT '):
            line = line[5:]
        name, sep, rest = line.partition(' = ')
        if not sep or ' ' in name or not rest:
            continue
        shape, tail = _split_shape(rest)
        op, paren, args = tail.partition('(')
        if not paren or not op or ' ' in op:
            continue
        depth, end = 1, 0
        for end, c in enumerate(args):
            depth += (c == '(') - (c == ')')
            if depth == 0:
                break
        operands = [a.strip().split(' ')[-1].lstrip('%') for a in args[:end].split(',') if a.strip()]
        meta = re.search(r'op_name="([^"]*)"', tail)
        src = re.search(r'source_file="([^"]*)"\s+source_line=(\d+)', tail)
        index[name.lstrip('%')] = dict(
            shape=re.sub(r'\{[^}]*\}', '', shape), op=op, operands=operands,
            op_name=meta.group(1) if meta else '',
            source=f'{os.path.basename(src.group(1))}:{src.group(2)}' if src else '')
    # GPU kernels are named after their fusion with '.' turned into '_' (the instruction
    # input_add_reduce_fusion.8 runs as the kernel input_add_reduce_fusion_8)
    for name in list(index):
        index.setdefault(name.replace('.', '_'), index[name])
    return index


def describe_op(index, name, width=60):
    """One line for a kernel / HLO op name: 'out <- operand shapes ; jax op path tail ; file:line'."""
    ins = index.get(name)
    if ins is None:
        return ''
    ops = [index[o]['shape'] for o in ins['operands'] if o in index]
    shapes = f"{ins['shape']} <- {', '.join(ops[:3])}{' ...' if len(ops) > 3 else ''}"
    path = '/'.join(ins['op_name'].split('/')[-3:])[-width:]
    return ' ; '.join(x for x in (shapes, path, ins['source']) if x)


def op_scope(op_name):
    """The part of an HLO op's JAX path that says what it belongs to, e.g.
    'transpose(jvp(GCActor))' (the actor's backward pass) or 'jvp(GCValue.rep)': the first
    component after the jit / vmap / scan-loop wrappers. '' when the op has no metadata."""
    def wrapper(p):
        return p in ('vmap()', 'while', 'body', 'closed_call', 'eval_jaxpr', 'cond') or p.startswith(('jit(', 'branch'))
    return next((p for p in op_name.split('/') if p and not wrapper(p)), '')


def train_config(base, spec: str):
    """base (a TrainConfig) with a --configs spec applied:
    dtype:seeds[:unfold|:fold|:foldout][:xla|:pallas|:auto|:interpret]
    (fold_norm 'none', 'weights' or 'output', frozen_kernel; a choice left out is
    TrainConfig's default)."""
    import dataclasses

    from mjx_gcrl.config import TrainConfig
    dtype, seeds, *opts = spec.split(':')
    folds = {'unfold': 'none', 'fold': 'weights', 'foldout': 'output'}
    kernels = ('xla', 'pallas', 'auto', 'interpret')
    if set(opts) - {*folds, *kernels} or len(set(opts) & set(folds)) > 1 or len(set(opts) & set(kernels)) > 1:
        raise SystemExit(f'--configs {spec}: options after dtype:seeds are one of unfold, fold, foldout and one '
                         'of xla, pallas, auto, interpret')
    return dataclasses.replace(base, seeds=int(seeds), dtype=dtype,
                               fold_norm=next((folds[o] for o in opts if o in folds), TrainConfig.fold_norm),
                               frozen_kernel=next((o for o in opts if o in kernels), TrainConfig.frozen_kernel))
