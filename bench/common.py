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
        with open(os.path.join(out, out_name), 'w') as f:
            f.write(text + '\n')
        with open(os.path.join(out, out_name.replace('.md', '.json')), 'w') as f:
            json.dump(dict(title=title, header=header, rows=rows, device=str(jax.devices()[0])), f, indent=1)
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
