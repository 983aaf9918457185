"""The results ledger: the summary a finished run writes, the protocol runner, and the report
(table arithmetic, curves, merging of seeds, refusal of bad input)."""

import copy
import csv
import dataclasses
import importlib.util
import json
import os
import re
import shutil
import sys

import jax
import numpy as np
import pytest

from bench import protocol
from conftest import cheap_evaluation
from mjx_gcrl import ledger, report
from mjx_gcrl.config import TrainConfig
from mjx_gcrl.ledger import LedgerError

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# test_train.py's small_cfg, so both files' programs are the same ones (the compilation cache)
SMALL = ['--seeds', '2', '--train-steps', '40', '--eval-interval', '20', '--log-interval', '20', '--eval-episodes', '2',
         '--eval-episode-length', '30', '--hidden-dims', '64', '64', '--batch-size', '256']


@pytest.fixture(scope='module')
def runs(tiny_dataset_dir, tmp_path_factory):
    """bench/protocol.py pairing gcivl and pi-gcivl on the tiny maze, then train.py with
    gcivl's settings (the same Trainer: nothing compiles again), both with the evaluator
    without physics (tests/conftest.py), whose numbers differ per seed, task and update."""
    tmp = tmp_path_factory.mktemp('ledger')
    out, work = str(tmp / 'out'), str(tmp / 'work')
    args = ['--env', 'pointmaze-tiny-navigate', '--protocol', 'custom', '--dataset-dir', tiny_dataset_dir,
            '--work-dir', work] + SMALL
    with cheap_evaluation(), pytest.MonkeyPatch.context() as mp:
        mp.setenv('OUT', out)
        rows = protocol.main(args + ['--agents', 'gcivl', 'pi-gcivl', '--value-maps'], log=lambda *_: None)
        spec = importlib.util.spec_from_file_location('_train_cli', os.path.join(ROOT, 'train.py'))
        train_cli = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(train_cli)
        run_dir = str(tmp / 'train_run')
        train_cli.main(['--env', 'pointmaze-tiny-navigate', '--agent', 'gcivl', '--dataset-dir', tiny_dataset_dir,
                        '--run-dir', run_dir, '--no-progress', '--seeds', '2', '--train-steps', '40',
                        '--eval-interval', '20', '--log-interval', '20', '--eval-episodes', '2',
                        '--eval-episode-length', '30', '--hidden-dims', '64', '64', '--batch-size', '256'])
    return dict(out=out, work=work, rows=rows, run_dir=run_dir, args=args, tmp=tmp)


def _eval_csv(run_dir):
    """{step: success [seeds, tasks]} as the run logged it."""
    with open(os.path.join(run_dir, 'eval.csv')) as f:
        rows = list(csv.DictReader(f))
    steps = sorted({int(r['step']) for r in rows})
    return {s: np.array([[float(r[f'task{t}']) for t in range(1, 6)]
                         for r in sorted((r for r in rows if int(r['step']) == s), key=lambda r: int(r['seed']))])
            for s in steps}


def test_train_py_writes_a_summary_of_its_logged_evaluations(runs):
    run_dir = runs['run_dir']
    s = ledger.load_summary(os.path.join(run_dir, 'summary.json'))
    logged = _eval_csv(run_dir)
    assert [e['updates'] for e in s['evaluations']] == sorted(logged) == [20, 40] and s['updates'] == 40
    for e in s['evaluations']:
        np.testing.assert_allclose(e['success'], logged[e['updates']], atol=1e-6)
    # ... and the run's in-memory evaluation (results.json), per seed and per task
    res = json.load(open(os.path.join(run_dir, 'results.json')))
    final = np.array(s['evaluations'][-1]['success'])
    np.testing.assert_allclose(final.mean(1), res['per_seed'], atol=1e-4)
    np.testing.assert_allclose(final.mean(0), [res['tasks'][f'task{t}']['mean'] for t in range(1, 6)], atol=1e-4)
    # not vacuous: seeds, tasks and evaluations all differ
    assert len({tuple(r) for r in final}) == 2 and len(set(final[0])) > 1
    assert not np.allclose(s['evaluations'][0]['success'], final)
    assert s['seeds'] == [0, 1] and s['dataset'] == 'pointmaze-tiny-navigate' and s['agent'] == 'gcivl'
    assert s['protocol'] == 'custom' and s['dtype'] == 'float32' and s['eval_episodes'] == 2
    assert s['source'] == 'train.py' and s['dataset_transitions'] == 40 * 200  # the fixture's file
    ch = s['config_changes']
    assert ch['train'] == dict(train_steps=40, eval_interval=20, eval_episodes=2, eval_episode_length=30,
                               log_interval=20, batch_size=256, hidden_dims=[64, 64])
    assert ch['agent']['value_hidden_dims'] == [64, 64] and 'discount' not in ch['agent']
    assert ch['sampler'] == {}
    assert s['device'] == dict(kind=jax.devices()[0].device_kind, platform='cpu', count=1)
    assert s['packages']['jax'] == jax.__version__ and set(s['packages']) >= {'mujoco', 'mujoco-mjx', 'flax', 'optax'}
    assert s['commit'] is None or re.fullmatch('[0-9a-f]{40}', s['commit'])
    w = s['wall_clock_s']
    assert w['total'] >= w['train'] > 0 and w['eval'] > 0 and set(w) == {'total', 'compile', 'train', 'eval'}


def test_protocol_runner_pairs_the_agents_and_goes_on_where_it_ended(runs, tiny_dataset_dir):
    out = runs['out']
    files = sorted(os.listdir(os.path.join(out, 'ledger')))
    assert files == ['custom_pointmaze-tiny-navigate_gcivl_seeds0-1.json',
                     'custom_pointmaze-tiny-navigate_pi-gcivl_seeds0-1.json']
    got = {f: ledger.load_summary(os.path.join(out, 'ledger', f)) for f in files}
    g, p = got[files[0]], got[files[1]]
    assert (g['agent'], p['agent']) == ('gcivl', 'pi-gcivl') and g['source'] == 'bench/protocol.py'
    assert p['config_changes'] == g['config_changes']  # pi-gcivl's registry config has the Eikonal term
    assert not np.allclose(g['evaluations'][-1]['success'], p['evaluations'][-1]['success'])
    # the summary in $OUT is the run directory's
    assert g == ledger.load_summary(os.path.join(runs['work'], 'custom_pointmaze-tiny-navigate_gcivl_seeds0-1',
                                                 'summary.json'))
    table = open(os.path.join(out, 'protocol.md')).read()
    final = np.array(g['evaluations'][-1]['success']).mean(1)
    assert f'{100 * final.mean():.1f} +- {100 * final.std():.1f}' in table
    assert [r[1] for r in runs['rows']] == ['gcivl', 'pi-gcivl'] and all(r[-1] == 'done' for r in runs['rows'])
    # again with those summaries as done: nothing trains; with a budget no job fits: nothing trains
    again = protocol.main(runs['args'] + ['--agents', 'gcivl', 'pi-gcivl', '--done', os.path.join(out, 'ledger')],
                          log=lambda *_: None)
    assert [r[-1] for r in again] == [f'done before (in {os.path.join(out, "ledger")})'] * 2
    elsewhere = [os.path.join(runs['tmp'], 'empty') if x == runs['work'] else x for x in runs['args']]
    later = protocol.main(elsewhere + ['--agents', 'pi-gcivl', '--seeds-per-job', '1', '--time-budget-s', '1'],
                          log=lambda *_: None)
    assert [r[2] for r in later] == ['0-0', '1-1'] and all(r[-1].startswith('left for a later call') for r in later)
    # seeds 0-1 done, then a call of 4 seeds in one job: it plans seeds 2-3 alone, never seed 0 twice
    part = protocol.main(runs['args'] + ['--agents', 'gcivl', '--seeds', '4', '--seeds-per-job', '4',
                                         '--time-budget-s', '1', '--done', os.path.join(out, 'ledger')],
                         log=lambda *_: None)
    assert [r[2] for r in part] == ['2-3'] and part[0][-1].startswith('left for a later call')


def test_protocol_takes_or_resumes_what_an_earlier_call_left_in_its_work_dir(runs, tmp_path, monkeypatch):
    """A warm device machine keeps the work dir between calls: a finished run there is taken as
    it is (neither trained nor evaluated again), one cut off after a checkpoint resumes from it,
    and one of other settings starts over."""
    work = str(tmp_path / 'work')
    shutil.copytree(runs['work'], work)
    g_dir, p_dir = (os.path.join(work, f'custom_pointmaze-tiny-navigate_{a}_seeds0-1') for a in ('gcivl', 'pi-gcivl'))
    assert os.listdir(os.path.join(p_dir, 'checkpoints'))
    kept = {d: open(os.path.join(d, 'summary.json')).read() for d in (g_dir, p_dir)}
    os.remove(os.path.join(p_dir, 'summary.json'))  # pi-gcivl as if the call's limit cut it off
    calls = []

    def fake_train_run(cfg, log, source):
        calls.append(cfg)
        os.makedirs(cfg.run_dir, exist_ok=True)
        with open(os.path.join(cfg.run_dir, 'summary.json'), 'w') as f:
            f.write(kept[cfg.run_dir])

    monkeypatch.setattr(protocol, 'train_run', fake_train_run)
    args = [work if x == runs['work'] else x for x in runs['args']] + ['--agents', 'gcivl', 'pi-gcivl']
    # a budget that a fresh job's estimate (its compiles and 2 evaluations) is over, but not a resumed
    # one's: the run has its checkpoint at its last update, so only the compiles are left
    assert protocol.estimate_s(protocol.Job('pointmaze-tiny-navigate', 'pi-gcivl', 0, 2),
                               TrainConfig(train_steps=40, eval_interval=20), True, False) > 120
    rows = protocol.main(args + ['--time-budget-s', '120'], log=lambda *_: None)
    assert [(c.run_dir, c.resume) for c in calls] == [(p_dir, p_dir)]
    assert [r[:5] for r in rows] == [r[:5] for r in runs['rows']]
    assert [r[-1] for r in rows] == [f'done in an earlier call on this machine (in {work})', 'done']
    # the same directories under other settings (more updates): both start over, from nothing
    calls.clear()
    i = args.index('--train-steps')
    protocol.main(args[:i + 1] + ['60'] + args[i + 2:], log=lambda *_: None)
    assert [(c.run_dir, c.resume, c.train_steps) for c in calls] == [(g_dir, None, 60), (p_dir, None, 60)]
    assert not os.path.exists(os.path.join(g_dir, 'checkpoints'))


def test_protocol_counts_an_earlier_calls_finished_runs_whatever_this_calls_split(runs, tmp_path, monkeypatch):
    """An earlier call on this machine ran seeds 0-1 as one job, and its summaries have not reached
    --done; a call that plans 1-seed jobs trains none of those seeds again (the report would refuse
    seed 0 twice), and sends the earlier summaries back in $OUT/ledger/; with 4 seeds it plans 2 and 3."""
    work, out = str(tmp_path / 'work'), str(tmp_path / 'out')
    shutil.copytree(runs['work'], work)
    calls = []
    monkeypatch.setattr(protocol, 'train_run', lambda cfg, log, source: calls.append(cfg))
    monkeypatch.setenv('OUT', out)
    args = [work if x == runs['work'] else x for x in runs['args']] + ['--agents', 'gcivl', 'pi-gcivl']
    rows = protocol.main(args + ['--seeds-per-job', '1'], log=lambda *_: None)
    assert calls == [] and [r[:5] for r in rows] == [r[:5] for r in runs['rows']]
    assert all(r[-1] == f'done in an earlier call on this machine (in {work})' for r in rows)
    names = ['custom_pointmaze-tiny-navigate_gcivl_seeds0-1.json', 'custom_pointmaze-tiny-navigate_pi-gcivl_seeds0-1.json']
    assert sorted(os.listdir(os.path.join(out, 'ledger'))) == names
    for name in names:
        assert ledger.load_summary(os.path.join(out, 'ledger', name)) == \
            ledger.load_summary(os.path.join(runs['out'], 'ledger', name))
    i = args.index('--seeds')
    more = protocol.main(args[:i + 1] + ['4'] + args[i + 2:] + ['--seeds-per-job', '1', '--time-budget-s', '1'],
                         log=lambda *_: None)
    assert calls == [] and [(r[1], r[2]) for r in more if r[-1].startswith('left for a later call')] == \
        [('gcivl', '2-2'), ('pi-gcivl', '2-2'), ('gcivl', '3-3'), ('pi-gcivl', '3-3')]
    # an earlier run of other settings (here: another update count) is not taken for this call's
    j = args.index('--train-steps')
    other = protocol.main(args[:j + 1] + ['60'] + args[j + 2:] + ['--time-budget-s', '1'], log=lambda *_: None)
    assert all(r[-1].startswith('left for a later call') for r in other)


def test_protocol_auto_sizes_a_job_without_its_collection_where_the_dataset_is_on_disk(runs, tmp_path, monkeypatch):
    """--seeds-per-job auto on a machine that has the dataset (warm from the call that collected
    it): a budget that fits 2 seeds' compiles, training and evaluations, but not the collection
    too, starts a 2-seed job (a plan as on a fresh machine gives 1-seed jobs)."""
    class Started(Exception):
        pass

    def started(cfg, log, source):
        raise Started(cfg.seeds)
    monkeypatch.setattr(protocol, 'train_run', started)
    empty = [str(tmp_path / 'empty') if x == runs['work'] else x for x in runs['args']]
    k = empty.index('--train-steps')
    small = TrainConfig(train_steps=int(empty[k + 1]), eval_interval=int(empty[empty.index('--eval-interval') + 1]))
    budget = protocol.estimate_s(protocol.Job('pointmaze-tiny-navigate', 'pi-gcivl', 0, 2), small, True, False) + 5
    assert budget < protocol.estimate_s(protocol.Job('pointmaze-tiny-navigate', 'pi-gcivl', 0, 2), small, False, False)
    with pytest.raises(Started) as got:
        protocol.main(empty + ['--agents', 'pi-gcivl', '--seeds-per-job', 'auto', '--time-budget-s', str(budget)],
                      log=lambda *_: None)
    assert got.value.args == (2,)


def test_protocol_plans_only_the_seeds_not_done():
    job = protocol.Job('pointmaze-medium-navigate', 'hiql', 0, 8)
    done = [dict(dataset=job.dataset, agent='hiql', seeds=[0, 1]), dict(dataset=job.dataset, agent='hiql', seeds=[3]),
            dict(dataset=job.dataset, agent='pi-hiql', seeds=[2, 4]),          # another agent's seeds
            dict(dataset='pointmaze-large-stitch', agent='hiql', seeds=[4])]   # another dataset's
    assert protocol.remaining(job, done) == [protocol.Job(job.dataset, 'hiql', 2, 1),
                                             protocol.Job(job.dataset, 'hiql', 4, 4)]
    assert protocol.remaining(protocol.Job(job.dataset, 'hiql', 0, 2), done) == []
    assert protocol.remaining(job, []) == [job]


def test_protocol_value_maps_are_the_runs_and_drawn_side_by_side(runs, tmp_path):
    """--value-maps: seed 0's maps of each job, every task's goal, equal to V of the run's
    restored checkpoint, and the pair drawn into one figure; the plots CLI refuses bad files."""
    from mjx_gcrl import plots
    from mjx_gcrl.evaluate_run import restore_run

    folder = os.path.join(runs['out'], 'value_maps')
    files = [os.path.join(folder, f'custom_pointmaze-tiny-navigate_{a}.npz') for a in ('gcivl', 'pi-gcivl')]
    grids = [plots.load_value_grids(f) for f in files]
    for agent, g in zip(('gcivl', 'pi-gcivl'), grids):
        cfg, tr, states, step, _ = restore_run(os.path.join(runs['work'], f'custom_pointmaze-tiny-navigate_{agent}_seeds0-1'))
        assert step == 40 and g['label'] == f'{agent} (seed 0, 40 updates)' and g['maze'] == tr.env.maze.name
        goals = np.asarray(tr.env.task_goal)
        np.testing.assert_allclose(g['goals'], goals, atol=1e-6)
        seed0 = jax.tree.map(lambda x: x[0], states.agent)
        assert g['values'].shape[0] == 5
        for t in (0, 4):  # each task's own goal, seed 0's net (not seed 1's)
            want = plots.value_map(seed0, tr.env.maze, goals[t])
            np.testing.assert_allclose(g['values'][t], want, rtol=1e-5, atol=1e-5)
        seed1 = plots.value_map(jax.tree.map(lambda x: x[1], states.agent), tr.env.maze, goals[0])
        assert not np.allclose(np.nan_to_num(g['values'][0]), np.nan_to_num(seed1), atol=1e-4)
        assert not np.allclose(np.nan_to_num(g['values'][0]), np.nan_to_num(g['values'][4]), atol=1e-4)
        assert np.isnan(g['values'][0][0]).all()  # the outer wall
    # eval.py's path: the same grids in the run directory, and one image per task
    from mjx_gcrl.evaluate_run import evaluate_run
    run_dir = os.path.join(runs['work'], 'custom_pointmaze-tiny-navigate_gcivl_seeds0-1')
    with cheap_evaluation():
        evaluate_run(run_dir, value_maps=True)
    again = plots.load_value_grids(os.path.join(run_dir, 'value-maps-40.npz'))
    np.testing.assert_array_equal(again['values'], grids[0]['values'])
    for t in range(1, 6):
        with open(os.path.join(run_dir, f'value-task{t}-40.png'), 'rb') as f:
            assert f.read(8) == b'\x89PNG\r\n\x1a\n'
    png = os.path.join(runs['out'], 'value_maps_pointmaze-tiny-navigate.png')
    from PIL import Image
    with Image.open(png) as im:
        w1, h1 = im.size
    out = str(tmp_path / 'two_rows.png')
    plots.main(files + ['--out', out, '--tasks', '1', '5'])
    with Image.open(out) as im:  # two rows of two panels against the pair's one row
        assert abs(im.size[0] - w1) < 20 and im.size[1] > 1.7 * h1, (im.size, (w1, h1))
    bad = tmp_path / 'bad.npz'
    np.savez(bad, values=np.zeros((5, 3, 3)))
    with pytest.raises(SystemExit, match='not a value-maps file'):
        plots.main([str(bad), '--out', out])
    with pytest.raises(SystemExit, match='tasks 1-5, not'):
        plots.main(files + ['--out', out, '--tasks', '6'])
    with pytest.raises(SystemExit, match='no such file'):
        plots.main([str(tmp_path / 'none.npz'), '--out', out])


def test_value_maps_pair_with_an_earlier_calls_committed_file(runs, tmp_path):
    """A later call holding one agent's seed 0 draws the pair with the other agent's grids
    committed under --done (an earlier call's); without them it draws nothing."""
    from PIL import Image
    pairs = [('pointmaze-tiny-navigate', ('gcivl', 'pi-gcivl'))]
    job = protocol.Job('pointmaze-tiny-navigate', 'pi-gcivl', 0, 2)
    run_dir = os.path.join(runs['work'], 'custom_pointmaze-tiny-navigate_pi-gcivl_seeds0-1')
    with Image.open(os.path.join(runs['out'], 'value_maps_pointmaze-tiny-navigate.png')) as im:
        pair_size = im.size  # the first call's figure, both agents
    lines = []
    protocol.value_maps(job, run_dir, str(tmp_path / 'alone'), pairs, 'custom', lines.append, str(tmp_path / 'none'))
    assert not os.path.exists(tmp_path / 'alone' / 'value_maps_pointmaze-tiny-navigate.png') and not lines
    done = tmp_path / 'results' / 'custom' / 'value_maps'
    done.mkdir(parents=True)
    name = 'custom_pointmaze-tiny-navigate_gcivl.npz'
    with open(os.path.join(runs['out'], 'value_maps', name), 'rb') as f:
        (done / name).write_bytes(f.read())
    protocol.value_maps(job, run_dir, str(tmp_path / 'later'), pairs, 'custom', lines.append, str(tmp_path / 'results'))
    assert lines and 'gcivl, pi-gcivl' in lines[0]
    with Image.open(tmp_path / 'later' / 'value_maps_pointmaze-tiny-navigate.png') as im:
        assert abs(im.size[0] - pair_size[0]) < 20 and abs(im.size[1] - pair_size[1]) < 20, (im.size, pair_size)
    # a dataset of two comparisons (row 3's kind): one figure each, neither drawn over the other
    two = [('pointmaze-tiny-navigate', ('gcivl', 'pi-gcivl')), ('pointmaze-tiny-navigate', ('pi-gcivl',))]
    protocol.value_maps(job, run_dir, str(tmp_path / 'two'), two, 'custom', lines.append, str(tmp_path / 'results'))
    assert sorted(f for f in os.listdir(tmp_path / 'two') if f.endswith('.png')) == [
        'value_maps_pointmaze-tiny-navigate_gcivl-pi-gcivl.png', 'value_maps_pointmaze-tiny-navigate_pi-gcivl.png']
    # a bfloat16 job's maps and figure named apart from float32's
    protocol.value_maps(job, run_dir, str(tmp_path / 'bf16'), pairs, 'custom', lines.append, str(tmp_path / 'results'),
                        dtype='bfloat16')
    assert os.listdir(tmp_path / 'bf16' / 'value_maps') == ['custom_pointmaze-tiny-navigate_pi-gcivl_bfloat16.npz']
    assert not any(f.endswith('.png') for f in os.listdir(tmp_path / 'bf16'))  # no bfloat16 gcivl to pair with


def test_jobs_order_and_estimates():
    jobs = protocol.jobs_for([('pointmaze-medium-navigate', ('hiql', 'pi-hiql'))], 8, 4)
    assert [(j.agent, j.seed, j.seeds) for j in jobs] == [('hiql', 0, 4), ('pi-hiql', 0, 4), ('hiql', 4, 4),
                                                          ('pi-hiql', 4, 4)]
    cfg = TrainConfig(train_steps=100_000, eval_interval=25_000)  # 4 evaluations
    est = protocol.estimate_s(jobs[1], cfg, collected=False, compiled=False)
    e = protocol.ESTIMATE
    assert est == pytest.approx(e['collect_s']['point'] + e['compile_s']['point'] + 4e5 / e['rate']['pi-hiql']
                                + 4 * e['eval_s']['point'])
    assert protocol.estimate_s(jobs[1], cfg, True, True) == pytest.approx(est - e['collect_s']['point']
                                                                         - e['compile_s']['point'])
    # 4 seeds over 4 devices: one seed's work each, an update's fixed part and one seed's part
    share = e['fixed_share']['pi-hiql']
    one = 4e5 / e['rate']['pi-hiql'] * (share + (1 - share) / 4)
    assert protocol.estimate_s(jobs[1], cfg, True, True, devices=4) == pytest.approx(
        one + 4 * e['eval_s']['point'] * 0.5)
    # ...as one seed's job on one device; a seed's time is under 4 seeds' but over a quarter of it
    single = protocol.Job('pointmaze-medium-navigate', 'pi-hiql', 0, 1)
    assert protocol.estimate_s(single, cfg, True, True) == protocol.estimate_s(jobs[1], cfg, True, True, devices=4)
    assert 1e5 / e['rate']['pi-hiql'] < one < 4e5 / e['rate']['pi-hiql']
    # the measured 100k updates on an H100 (HIQL 4 seeds 328 s, 2 seeds 228 s; Pi-HIQL 441 s, 275-288 s)
    # within 10 % of the model
    for agent, seeds, measured in (('hiql', 4, 328), ('hiql', 2, 228), ('pi-hiql', 4, 441), ('pi-hiql', 2, 282)):
        job = protocol.Job('pointmaze-medium-navigate', agent, 0, seeds)
        train = protocol.estimate_s(job, cfg, True, True) - 4 * e['eval_s']['point'] * max(seeds / 4, 0.5)
        assert abs(train / measured - 1) < 0.1, (agent, seeds, train)
    assert set(e['fixed_share']) == set(e['rate'])
    # bfloat16: an agent at its own bfloat16 rate; GCIVL, without one, at float32's
    bf16 = dataclasses.replace(cfg, dtype='bfloat16')
    assert protocol.estimate_s(jobs[1], bf16, True, True) == pytest.approx(
        4e5 / e['rate_bfloat16']['pi-hiql'] + 4 * e['eval_s']['point'])
    assert e['rate_bfloat16']['pi-hiql'] > 1.3 * e['rate']['pi-hiql'] and 'gcivl' not in e['rate_bfloat16']
    gcivl = protocol.Job('pointmaze-large-stitch', 'gcivl', 0, 4)
    assert protocol.estimate_s(gcivl, bf16, True, True) == protocol.estimate_s(gcivl, cfg, True, True)
    # auto's job size: the dataset already on disk (a warm machine) leaves room for more seeds
    ant = dict(dataset='antmaze-large-navigate', agent='pi-hiql', cfg=cfg, seeds=4)
    fresh = protocol.estimate_s(protocol.Job('antmaze-large-navigate', 'pi-hiql', 0, 2), cfg, False, False)
    budget = fresh - e['collect_s']['ant'] / 2
    assert protocol.fitting_seeds(**ant, budget_s=budget) == 1
    assert protocol.fitting_seeds(**ant, budget_s=budget, collected=True) == 2
    # a call's measured / estimated ratios scale later estimates up, never down
    assert protocol.scaled_estimate(300.0, []) == 300.0
    assert protocol.scaled_estimate(300.0, [0.64]) == 300.0
    assert protocol.scaled_estimate(300.0, [0.64, 1.2, 1.1]) == pytest.approx(360.0)
    # a bfloat16 job's files beside float32's of the same seeds; float32's names as committed
    assert protocol.stem('100k', jobs[0].name, 'float32') == '100k_pointmaze-medium-navigate_hiql_seeds0-3'
    assert protocol.stem('100k', jobs[0].name, 'bfloat16') == '100k_pointmaze-medium-navigate_hiql_seeds0-3_bfloat16'
    assert os.path.isfile(os.path.join(ROOT, 'results', '100k', protocol.stem('100k', jobs[0].name, 'float32')
                                       + '.json'))
    with pytest.raises(SystemExit, match='must divide'):
        protocol.jobs_for([('pointmaze-medium-navigate', ('hiql',))], 8, 3)
    rows = [pair for r in (1, 2, 3) for pair in protocol.ROWS[r]]
    assert rows[0] == ('pointmaze-medium-navigate', ('hiql', 'pi-hiql')) and len(rows) == 4


def test_report_of_a_run_directory(runs, tmp_path):
    md, png = report.report([runs['run_dir']], str(tmp_path / 'rep'))
    final = _eval_csv(runs['run_dir'])[40]  # [seeds, tasks], computed here from the run's log
    per_seed = final.mean(1)
    text = open(md).read()
    line = next(ln for ln in text.splitlines() if ln.startswith('| gcivl |'))
    cells = [c.strip() for c in line.strip('|').split('|')]
    assert cells[:5] == ['gcivl', 'custom', 'float32', '2 (0-1)', '40']
    assert cells[5] == f'{100 * per_seed.mean():.1f} +- {100 * per_seed.std():.1f}'
    assert cells[6] == ' '.join(f'{100 * x:.0f}' for x in final.mean(0))
    assert cells[7] == '-'  # nothing published on the tiny maze
    with open(png, 'rb') as f:
        assert f.read(8) == b'\x89PNG\r\n\x1a\n'
    from PIL import Image
    with Image.open(png) as im:
        im.verify()
        assert im.size[0] > 100 and im.size[1] > 100


def _summary(dataset, agent, seeds, finals, updates=(1000, 2000), protocol_='cpu-smoke'):
    """A hand-written valid summary: success [seeds, tasks] `finals` at the last evaluation,
    half of it at the one before."""
    finals = np.asarray(finals, float)
    evs = [dict(updates=u, success=(finals * (i + 1) / len(updates)).tolist()) for i, u in enumerate(updates)]
    return dict(ledger_version=1, protocol=protocol_, dataset=dataset, dataset_transitions=1000, agent=agent,
                seeds=list(seeds),
                updates=updates[-1], eval_episodes=20, dtype='float32', config_changes=dict(train={}, agent={}),
                evaluations=evs, device=dict(kind='cpu', platform='cpu', count=1),
                wall_clock_s=dict(total=1.0, compile=None), commit=None, dirty=None, packages={}, source='by hand')


def _write(path, d):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, 'w') as f:
        json.dump(d, f)
    return path


def test_report_arithmetic_agents_share_a_panel_and_split_seeds_merge(tmp_path):
    rng = np.random.default_rng(0)
    hiql = rng.uniform(size=(4, 5)).round(2)
    pi = rng.uniform(size=(3, 5)).round(2)
    ds = 'pointmaze-medium-navigate'
    d = tmp_path / 'results'
    _write(str(d / 'a' / 'h01.json'), _summary(ds, 'hiql', [0, 1], hiql[:2]))
    h23 = _summary(ds, 'hiql', [2, 3], hiql[2:])
    h23['device'] = dict(kind='gpu-b', platform='gpu', count=1)
    _write(str(d / 'b' / 'h23.json'), h23)
    resumed = _summary(ds, 'pi-hiql', [0, 1, 2], pi)
    resumed['source'] = 'bench/protocol.py (resumed at update 1000)'
    _write(str(d / 'pi.json'), resumed)
    _write(str(d / 'tiny.json'), _summary('pointmaze-tiny-navigate', 'pi-hiql', [0], hiql[:1]))
    _write(str(d / 'table.json'), dict(title='a bench table, not a summary'))  # skipped in a directory
    bf16 = _summary(ds, 'pi-hiql', [0], pi[:1] / 2)
    bf16['dtype'] = 'bfloat16'
    _write(str(d / 'pi_bf16.json'), bf16)  # a row of its own, never merged into float32's
    rows = report.merge(report.load([str(d)]))
    text = report.table_md(rows)
    assert text.count(f'## {ds}') == 1 and text.count('## pointmaze-tiny-navigate') == 1
    # provenance: one line per summary, its seeds, device and wall-clock side by side; a resumed
    # run's wall-clock says from which update it counts
    prov = sorted(tuple(c.strip() for c in ln.split('|')[2:9])
                  for ln in text.split('## Provenance')[1].splitlines() if ln.startswith(f'| {ds} '))
    assert prov == [('hiql', 'cpu-smoke', 'float32', '0-1', 'cpu x1', '1.0 / -', 'unknown'),
                    ('hiql', 'cpu-smoke', 'float32', '2-3', 'gpu-b x1', '1.0 / -', 'unknown'),
                    ('pi-hiql', 'cpu-smoke', 'bfloat16', '0', 'cpu x1', '1.0 / -', 'unknown'),
                    ('pi-hiql', 'cpu-smoke', 'float32', '0-2', 'cpu x1', '1.0 / - (from update 1,000)', 'unknown')]
    section = text.split(f'## {ds}')[1].split('## ')[0]
    lines = {(c[0], c[2]): c for c in ([x.strip() for x in ln.strip('|').split('|')] for ln in section.splitlines()
                                       if ln.startswith('| ') and not ln.startswith('| agent'))}
    assert set(lines) == {('hiql', 'float32'), ('pi-hiql', 'float32'), ('pi-hiql', 'bfloat16')}
    assert lines[('pi-hiql', 'bfloat16')][3] == '1 (0)'
    lines = {agent: lines[(agent, 'float32')] for agent in ('hiql', 'pi-hiql')}
    for agent, table, n in (('hiql', hiql, '4 (0-3)'), ('pi-hiql', pi, '3 (0-2)')):
        per_seed = table.mean(1)
        assert lines[agent][3] == n and lines[agent][4] == '2,000'
        assert lines[agent][5] == f'{100 * per_seed.mean():.1f} +- {100 * per_seed.std():.1f}'
        assert lines[agent][6] == ' '.join(f'{100 * x:.0f}' for x in table.mean(0))
    assert lines['hiql'][7] == '79 at 1M (OGBench paper)' and lines['pi-hiql'][7] == '93 at 1M (Pi-HIQL paper)'
    # the curves: one panel per dataset, both agents in medium's, at the means computed here
    pytest.importorskip('matplotlib')
    fig, panels = report.curves_figure(rows)
    assert list(panels) == [ds, 'pointmaze-tiny-navigate']
    got = {ln.get_label(): ln for ln in panels[ds].get_lines()}
    assert set(got) == {'hiql (cpu-smoke, 4 seeds)', 'pi-hiql (cpu-smoke, 3 seeds)',
                        'pi-hiql (cpu-smoke, bfloat16, 1 seeds)'}, 'a curve names its dtype where not float32'
    np.testing.assert_allclose(got.pop('pi-hiql (cpu-smoke, bfloat16, 1 seeds)').get_ydata()[-1], 50 * pi[0].mean())
    got = {label.split(' ')[0]: ln for label, ln in got.items()}
    np.testing.assert_allclose(got['hiql'].get_xdata(), [1000, 2000])
    np.testing.assert_allclose(got['hiql'].get_ydata(), [50 * hiql.mean(), 100 * hiql.mean()])
    np.testing.assert_allclose(got['pi-hiql'].get_ydata()[-1], 100 * pi.mean())
    # an agent keeps its colour in every panel (pi-hiql is alone in the tiny maze's), and a
    # bfloat16 curve is its agent's colour, dashed
    tiny, = panels['pointmaze-tiny-navigate'].get_lines()
    bf16 = next(ln for ln in panels[ds].get_lines() if 'bfloat16' in ln.get_label())
    assert tiny.get_color() == got['pi-hiql'].get_color() == bf16.get_color() != got['hiql'].get_color()
    assert got['pi-hiql'].get_linestyle() == '-' and bf16.get_linestyle() == '--'
    import matplotlib.pyplot as plt
    plt.close(fig)
    # the same seed in two files is refused, naming both
    _write(str(d / 'again.json'), _summary(ds, 'hiql', [3], hiql[3:]))
    with pytest.raises(LedgerError, match=r'seed 3 .*h23\.json.*again\.json|seed 3 .*again\.json.*h23\.json'):
        report.merge(report.load([str(d)]))


def _broken(key, value):
    s = _summary('pointmaze-medium-navigate', 'hiql', [0, 1], np.full((2, 5), 0.5))
    s = copy.deepcopy(s)
    if value is KeyError:
        del s[key]
    elif key == 'success':
        s['evaluations'][-1]['success'] = value
    else:
        s[key] = value
    return s


@pytest.mark.parametrize('key,value,msg', [
    ('agent', KeyError, "missing field 'agent'"),
    ('ledger_version', 2, 'ledger_version 2'),
    ('seeds', [0, 0], 'distinct'),
    ('success', [[0.5] * 5], r'shape \[1, 5\], expected \[2 seeds'),
    ('success', [[0.5] * 5, [1.5] * 5], r'\[0, 1\]'),
    ('updates', 1000, "not the last evaluation"),
    ('evaluations', [], 'no evaluations'),
])
def test_malformed_summaries_are_refused_by_name(tmp_path, key, value, msg):
    path = _write(str(tmp_path / 'bad.json'), _broken(key, value))
    with pytest.raises(LedgerError, match=re.escape(path) + '.*' + msg):
        report.load([path])
    # inside a directory too: a file that claims to be a summary must be one
    with pytest.raises(LedgerError, match=re.escape(path)):
        report.load([str(tmp_path)])


def test_paths_that_are_no_run_nor_summary_are_refused_by_name(tmp_path, capsys):
    (tmp_path / 'empty').mkdir()
    (tmp_path / 'notes').mkdir()
    (tmp_path / 'notes' / 'x.json').write_text('{"title": "not a summary"}')
    (tmp_path / 'unfinished').mkdir()
    (tmp_path / 'unfinished' / 'config.json').write_text('{}')
    (tmp_path / 'trunc.json').write_text('{"ledger_version": 1, "dat')
    (tmp_path / 'table.json').write_text('{"title": "a table"}')
    for name, msg in (('empty', 'no ledger summary below it'), ('notes', 'no ledger summary below it'),
                      ('unfinished', 'has not finished'), ('missing', 'no such file'),
                      ('trunc.json', 'not JSON'), ('table.json', 'no ledger_version')):
        path = str(tmp_path / name)
        with pytest.raises(LedgerError, match=re.escape(path) + '.*' + msg):
            report.load([path])
    with pytest.raises(SystemExit, match=re.escape(str(tmp_path / 'empty'))):
        report.main([str(tmp_path / 'empty'), '--out', str(tmp_path / 'rep')])
    with pytest.raises(SystemExit, match='no paths given'):
        report.main(['--out', str(tmp_path / 'rep')])
    assert not (tmp_path / 'rep').exists()


def test_curves_need_matplotlib_and_say_so(tmp_path, monkeypatch):
    path = _write(str(tmp_path / 's.json'), _summary('pointmaze-medium-navigate', 'hiql', [0], np.full((1, 5), 0.5)))
    monkeypatch.setitem(sys.modules, 'matplotlib', None)  # import matplotlib raises ImportError
    with pytest.raises(LedgerError, match=re.escape('pip install -e ".[plots]"')):
        report.report([path], str(tmp_path / 'rep'))
    assert (tmp_path / 'rep' / 'results.md').is_file()  # the table is written first


def test_protocols_are_checked_before_anything_runs(monkeypatch, tmp_path):
    ok = TrainConfig(protocol='100k', train_steps=100_000, eval_interval=25_000, seeds=4, seed=4)
    assert ledger.check_protocol(ok) is ok
    with pytest.raises(ValueError, match=r"protocol '100k'.*train_steps=1000 \(the protocol has 100000\)"):
        ledger.check_protocol(TrainConfig(protocol='100k', train_steps=1000, eval_interval=25_000))
    with pytest.raises(ValueError, match=r'hidden_dims=\(64,\).*seeds 6\.\.9'):
        ledger.check_protocol(TrainConfig(protocol='100k', train_steps=100_000, eval_interval=25_000,
                                          hidden_dims=(64,), seed=6, seeds=4))
    with pytest.raises(ValueError, match='unknown protocol .nope.; known: 100k, cpu-smoke, custom'):
        ledger.check_protocol(TrainConfig(protocol='nope'))
    from mjx_gcrl import runner

    def no_dataset(*a, **k):
        raise AssertionError('train_run reached the dataset before checking the protocol')
    monkeypatch.setattr(runner, 'ensure_dataset', no_dataset)
    with pytest.raises(ValueError, match="protocol 'cpu-smoke'"):  # refused before any dataset or compile
        runner.train_run(TrainConfig(env='pointmaze-tiny-navigate', protocol='cpu-smoke', run_dir=str(tmp_path / 'r'),
                                     dataset_dir=str(tmp_path / 'ds')))
    assert not (tmp_path / 'r').exists()


def test_protocol_refuses_unknown_names_and_agents_without_an_estimate(tmp_path):
    """bench/protocol.py: a misspelt agent or dataset, or a time budget for an agent that
    ESTIMATE has no rate for, is a message naming it, before anything is collected (they were
    a KeyError from the estimate)."""
    base = ['--dataset-dir', str(tmp_path / 'ds'), '--work-dir', str(tmp_path / 'w')]
    with pytest.raises(SystemExit, match="unknown agent 'hiqll'; available: .*pi-hiql"):
        protocol.main(base + ['--agents', 'hiql', 'hiqll', '--seeds-per-job', 'auto', '--time-budget-s', '500'])
    with pytest.raises(SystemExit, match="unknown env/dataset 'pointmaze-meduim-navigate'"):
        protocol.main(base + ['--env', 'pointmaze-meduim-navigate', '--seeds-per-job', 'auto', '--time-budget-s', '500'])
    with pytest.raises(SystemExit, match='no time estimate for qrl on pointmaze-medium-navigate'):
        protocol.main(base + ['--agents', 'qrl', '--seeds-per-job', 'auto', '--time-budget-s', '500'])
    with pytest.raises(SystemExit, match='no time estimate for hiql on humanoidmaze-medium-navigate'):
        protocol.main(base + ['--env', 'humanoidmaze-medium-navigate', '--seeds-per-job', '4', '--time-budget-s', '500'])
    assert not (tmp_path / 'ds').exists() and not (tmp_path / 'w').exists()


def test_commit_when_git_is_missing_or_named(monkeypatch):
    import subprocess

    def no_git(*a, **k):
        raise FileNotFoundError('git')
    monkeypatch.delenv('MJX_GCRL_COMMIT', raising=False)
    monkeypatch.setattr(subprocess, 'run', no_git)
    assert ledger.git_commit() == (None, None)
    monkeypatch.setenv('MJX_GCRL_COMMIT', 'abc123')
    assert ledger.git_commit() == ('abc123', None)


def test_committed_summaries_make_the_docs_table(monkeypatch):
    """The summaries committed under results/ load and merge (no seed twice), every one of
    protocol 100k holds its protocol's evaluations, and docs/results/results.md is the table
    they make: a summary committed without regenerating the docs fails here."""
    monkeypatch.chdir(ROOT)  # the table names its files as the command was given them
    loaded = report.load(['results'])
    hundred_k = [s for _, s in loaded if s['protocol'] == '100k']
    assert hundred_k, 'no protocol-100k summary under results/'
    for s in hundred_k:
        assert [e['updates'] for e in s['evaluations']] == [25_000, 50_000, 75_000, 100_000], s['dataset']
        assert s['eval_episodes'] == 50 and s['dtype'] in ('float32', 'bfloat16')
        # the dataset's preset (e.g. giant's discount 0.995), nothing else but the dtype and, in
        # bfloat16, how the frozen passes run
        want = ledger.config_changes(TrainConfig(env=s['dataset'], agent=s['agent']))
        changed = dict(s['config_changes']['agent'])
        assert changed.pop('dtype', 'float32') == s['dtype'], changed
        if s['dtype'] == 'bfloat16':
            changed.pop('frozen_kernel', None)
        assert changed == want['agent'] and s['config_changes']['sampler'] == want['sampler'], (s['dataset'], changed)
        assert all(np.shape(e['success']) == (len(s['seeds']), 5) for e in s['evaluations'])
    with open(os.path.join('docs', 'results', 'results.md')) as f:
        docs = f.read()
    assert report.table_md(report.merge(loaded)) == docs, \
        'docs/results/results.md is stale: python -m mjx_gcrl.report results/ --out docs/results'


def test_antmaze_train_writes_one_summary_per_agent_at_its_updates(tmp_path, monkeypatch):
    """bench/antmaze_train.py --ledger: a time-budgeted comparison's summary names the updates
    the agent reached (not TrainConfig's 1M) as its only evaluation, is protocol custom, and
    loads into the report's row with the seeds' success as given."""
    from bench.antmaze_train import write_summary
    monkeypatch.setenv('OUT', str(tmp_path))
    cfg = TrainConfig(env='humanoidmaze-medium-navigate', agent='pi-hiql', seeds=2, eval_interval=1000,
                      log_interval=1000, protocol='100k')
    per_task = np.array([[0.2, 0.4, 0.6, 0.8, 1.0], [0.0, 0.2, 0.2, 0.4, 0.2]])
    write_summary(cfg, 7000, per_task, 2_002_000, dict(total=500.0, compile=30.0, train=250.0, eval=60.0))
    path = tmp_path / 'ledger' / 'custom_humanoidmaze-medium-navigate_pi-hiql_seeds0-1.json'
    s = ledger.load_summary(str(path))
    assert s['protocol'] == 'custom' and s['updates'] == 7000 and s['seeds'] == [0, 1]
    assert s['config_changes']['train']['train_steps'] == 7000
    assert s['config_changes']['train']['eval_interval'] == 7000
    assert [e['updates'] for e in s['evaluations']] == [7000]
    assert np.allclose(s['evaluations'][0]['success'], per_task)
    assert s['dataset_transitions'] == 2_002_000 and s['source'] == 'bench/antmaze_train.py'
    (row,) = report.merge(report.load([str(tmp_path / 'ledger')]))
    assert np.isclose(row.final.mean(), per_task.mean())
    # its curve is one point, drawn from no updates, its seeds' spread a bar at that point
    pytest.importorskip('matplotlib')
    fig, panels = report.curves_figure([row])
    ax = panels['humanoidmaze-medium-navigate']
    (line,) = ax.get_lines()
    np.testing.assert_allclose(line.get_xdata(), [7000])
    np.testing.assert_allclose(line.get_ydata(), [100 * per_task.mean()])
    assert ax.get_xlim()[0] == 0
    per_seed = 100 * per_task.mean(1)
    (bar,) = ax.collections
    np.testing.assert_allclose(bar.get_segments()[0], [[7000, per_seed.mean() - per_seed.std()],
                                                       [7000, per_seed.mean() + per_seed.std()]])
    import matplotlib.pyplot as plt
    plt.close(fig)
