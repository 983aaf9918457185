"""The thin CLIs: --help documents every field; bad names exit with the valid ones listed."""

import dataclasses
import importlib.util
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


def _script(name):
    """A CLI script as a module, to call its main() in this process (no jax start-up)."""
    spec = importlib.util.spec_from_file_location(f'_cli_{name}', os.path.join(ROOT, f'{name}.py'))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize('make', ['missing', 'empty', 'logs only'])
def test_resume_of_a_directory_that_is_not_a_run(tmp_path, make):
    run = tmp_path / 'run'
    if make != 'missing':
        run.mkdir()
    if make == 'logs only':
        (run / 'metrics.csv').write_text('step,seed\n10,0\n')
    with pytest.raises(SystemExit) as exit_:
        _script('train').main(['--resume', str(run)])
    msg = str(exit_.value.code)
    assert msg.startswith('error: ') and str(run) in msg and 'not a run directory' in msg, msg
    if make == 'missing':  # nothing is created
        assert not run.exists()
    else:
        assert sorted(os.listdir(run)) == ([] if make == 'empty' else ['metrics.csv'])


def test_eikonal_flags_reach_the_agent_config(monkeypatch):
    """train.py's --eikonal-* flags become the agent's EikonalConfig (the one the Trainer
    builds agents from and config.json records); without them the agent's preset holds."""
    from mjx_gcrl import runner
    from mjx_gcrl.agents.eikonal import EikonalConfig
    from mjx_gcrl.trainer import Trainer

    seen = []

    def fake_run(cfg):
        seen.append(cfg)
        raise ValueError('stop here')
    monkeypatch.setattr(runner, 'train_run', fake_run)
    train = _script('train')
    common = ['--env', 'pointmaze-tiny-navigate', '--hidden-dims', '8']
    for args in (['--agent', 'pi-gcivl', '--eikonal-weight', '0.25', '--eikonal-speed', 'linear',
                  '--eikonal-variant', 'hjb', '--eikonal-obstacle', 'True'],
                 ['--agent', 'hiql', '--eikonal-weight', '0.5'],
                 ['--agent', 'pi-hiql']):
        with pytest.raises(SystemExit, match='stop here'):
            train.main(common + args)
    got = [Trainer(cfg).agent_cfg.eikonal for cfg in seen]
    default = EikonalConfig()
    assert got[0] == dataclasses.replace(default, weight=0.25, speed='linear', variant='hjb', obstacle=True)
    assert got[1] == dataclasses.replace(default, weight=0.5) and got[1].enabled
    assert got[2] == dataclasses.replace(default, weight=1.0, speed='constant') and got[2].enabled


def test_every_agent_is_a_train_py_choice(monkeypatch):
    """train.py --agent NAME takes every agent of the registry to a config that passes
    the checks (its presets built)."""
    from mjx_gcrl import config, runner
    from mjx_gcrl.agents import AGENTS

    seen = []

    def fake_run(cfg):
        seen.append(cfg)
        raise ValueError('stop here')
    monkeypatch.setattr(runner, 'train_run', fake_run)
    train = _script('train')
    for name in sorted(AGENTS):
        with pytest.raises(SystemExit, match='stop here'):
            train.main(['--agent', name, '--env', 'pointmaze-tiny-navigate'])
    assert [c.agent for c in seen] == sorted(AGENTS)
    for cfg in seen:
        assert type(config.presets(config.check(cfg))[0]) is type(AGENTS[cfg.agent][1])


def test_run_all_refuses_an_unknown_mode_and_names_missing_dependencies(tmp_path):
    """bench/run_all.sh: a misspelt mode exits 2 before anything runs (it used to fall through
    to the default set); a python without the project's dependencies is told which are missing."""
    env = dict(os.environ, OUT=str(tmp_path / 'out'))
    out = subprocess.run(['bash', 'bench/run_all.sh', 'protocl'], capture_output=True, text=True, cwd=ROOT,
                         env=env, timeout=60)
    assert out.returncode == 2 and "unknown mode 'protocl'" in out.stderr, (out.returncode, out.stderr)
    assert not (tmp_path / 'out').exists()  # refused before anything is made
    # a python3 that finds none of them: an empty site (-S -I: no site-packages, no PYTHONPATH)
    shim = tmp_path / 'bin'
    shim.mkdir()
    (shim / 'python3').write_text(f'#!/bin/sh\nexec {sys.executable} -S -I "$@"\n')
    (shim / 'python3').chmod(0o755)
    env['PATH'] = f'{shim}:{env["PATH"]}'
    out = subprocess.run(['bash', 'bench/run_all.sh', 'protocol'], capture_output=True, text=True, cwd=ROOT,
                         env=env, timeout=60)
    assert out.returncode == 1 and 'not installed: jax' in out.stderr and 'mujoco-mjx' in out.stderr, out.stderr
