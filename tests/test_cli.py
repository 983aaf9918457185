"""The thin CLIs: --help documents every field; bad names exit with the valid ones listed."""

import os
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.mark.parametrize('script,fields', [
    ('train.py', ['--env', '--agent', '--seeds', '--train-steps', '--eval-interval', '--eval-episodes',
                  '--dataset-dir', '--run-dir', '--resume', '--eikonal-speed']),
    ('collect.py', ['--dataset', '--num-episodes', '--out-dir']),
    ('eval.py', ['--run-dir', '--eval-episodes', '--ogbench']),
])
def test_help_lists_every_field(script, fields):
    out = subprocess.run([sys.executable, os.path.join(ROOT, script), '--help'], capture_output=True, text=True,
                         cwd=ROOT, timeout=120)
    assert out.returncode == 0, out.stderr
    for f in fields:
        assert f in out.stdout, f
    assert 'Gradient updates per seed' in out.stdout or script != 'train.py'  # field docstrings are shown
    # deleted options (no measured gain)
    flags = {'--flat-optimizer', '--remat', '--norm-dtype', '--solver-loop', '--unroll-substeps', '--unroll-line-search'}
    assert not flags & set(out.stdout.split()), flags & set(out.stdout.split())


@pytest.mark.parametrize('script,args,msg', [
    ('train.py', ['--agent', 'sac'], 'unknown agent'),
    ('train.py', ['--env', 'pointmaze-huge-navigate'], 'pointmaze-medium-navigate'),
    ('collect.py', ['--dataset', 'pointmaze-huge-navigate'], 'available: '),
    ('eval.py', ['--run-dir', '/nonexistent'], 'not a run directory'),
])
def test_bad_names_exit_with_a_message(script, args, msg):
    out = subprocess.run([sys.executable, os.path.join(ROOT, script)] + args, capture_output=True, text=True,
                         cwd=ROOT, timeout=300, env={**os.environ, 'JAX_PLATFORMS': 'cpu'})
    assert out.returncode != 0
    assert msg in out.stderr, out.stderr[-2000:]
    # MJX's note about its optional Warp backend, printed at import, is not shown to users
    assert 'warp' not in (out.stdout + out.stderr).lower(), out.stdout[-2000:]
