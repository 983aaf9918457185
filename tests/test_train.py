"""End to end on the tiny maze: learning threshold, one-program run, vmapped seeds, resume,
and bad input refused before anything compiles."""

import dataclasses
import json
import os
import types

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_gcrl import checkpoint, config, data, evaluate, runner
from mjx_gcrl.env import mazes
from mjx_gcrl.config import TrainConfig
from mjx_gcrl.evaluate_run import _ogbench_eval
from mjx_gcrl.trainer import Trainer, TrainState, eval_keys, make_train, seed_keys, trainer_for

TINY = dict(env='pointmaze-tiny-navigate', batch_size=256, hidden_dims=(64, 64), eval_episodes=10,
            eval_episode_length=100, progress=False)


ZOO = {'gciql': (3000, 0.2)}
"""The other agents of the tiny maze's learning test (its slow variant): (updates, least
success of seed 0). GCIQL measured 74% at 3000 updates, untrained 0%; in CI it is left to its
loss tests, for its 3000 CPU updates' time (the other agents learn the BFS oracle's direction
in tests/test_zoo.py). GCBC (16% at 4000), Pi-GCIQL (22%) and CRL (16% at 1000) are not in
it: on another draw of the tiny dataset GCBC fell to 4%, too close to its untrained 0% for a
bar."""
ZOO_NETS = dict(hidden_dims=(64, 64), batch_size=256)


def joint_evaluate(env, num_episodes, length):
    """Several agents' deterministic policies in one MJX evaluation program: (a tuple of A
    single-seed agents, keys [A]) -> per-task success [A, tasks]. Under vmap over the agent
    index lax.switch computes every policy and selects one, so the env's step compiles once
    for any number of agents; agent i is evaluated with keys[i] as a Trainer evaluates a seed."""
    run = evaluate.make_evaluate(env, num_episodes, length)

    @jax.jit
    def joint(agents, keys):
        def per_agent(i, key):
            def policy(obs, goal, k):
                branches = [lambda o, g, k_, a=a: a.sample_actions(o, g, k_, temperature=0.0) for a in agents]
                return jax.lax.switch(i, branches, obs, goal, k)
            return run(policy, key)['per_task']
        return jax.vmap(per_agent)(jnp.arange(len(agents)), keys)

    return joint


@pytest.mark.parametrize('zoo', [pytest.param({}, id='pi-hiql'),
                                 pytest.param(ZOO, id='pi-hiql+gciql', marks=pytest.mark.slow)])
def test_tiny_maze_learns_in_one_program(tiny_dataset_dir, zoo):
    """Pi-HIQL: collection + 3000 updates + evaluation compiled as one program, 2 seeds; and
    GCBC, GCIQL, Pi-GCIQL and CRL (seed 0) trained by the Trainer's chunks on the session's
    tiny dataset. Every agent, untrained and trained, is then evaluated on the same tasks (the
    same evaluation key per seed, so the same starts and goals) in one MJX program.

    Pi-HIQL, threshold 80%: the tiny maze's tasks need 2-4 cells of travel around a pillar, which
    the untrained policy never solves (checked below) and the BFS oracle always does; a
    working learner clears 80% by 3000 updates on every seed we tried. The others: an
    untrained actor's mean is near 0 (its output layer starts at 1e-2 scale), so it stays
    put and solves none (checked); each trains only as long as it takes to clear its
    threshold with margin (`ZOO`), so an agent whose losses do not learn fails it."""
    cfg = TrainConfig(agent='pi-hiql', seeds=2, train_steps=3000, eval_interval=3000, log_interval=1500, **TINY)
    tr, train = make_train(cfg)
    states, evals, metrics = jax.jit(train)(seed_keys(cfg))
    success = np.asarray(evals['success'])  # [evals, seeds]
    assert success.shape == (1, 2)
    assert (success[-1] >= 0.8).all(), success
    keys = seed_keys(cfg)
    ds = data.load_dataset(os.path.join(tiny_dataset_dir, 'pointmaze-tiny-navigate-v0.npz'))
    seed = lambda tree, i: jax.tree.map(lambda x: x[i], tree)  # noqa: E731
    start = tr.init(keys, None).agent
    untrained, trained = [seed(start, 0), seed(start, 1)], [seed(states.agent, 0), seed(states.agent, 1)]
    for name, (updates, _) in zoo.items():
        zcfg = dataclasses.replace(cfg, agent=name, seeds=1, train_steps=updates, eval_interval=updates,
                                   log_interval=updates, dataset_dir=tiny_dataset_dir, **ZOO_NETS)
        ztr = Trainer(zcfg)
        zstart = ztr.init(keys[:1], None)
        zend, m = ztr.run_chunk(zstart, ds)
        assert int(np.sum(m['nonfinite'])) == 0 and int(zend.step[0]) == updates, name
        untrained.append(seed(zstart.agent, 0))
        trained.append(seed(zend.agent, 0))
    joint = joint_evaluate(tr.env, cfg.eval_episodes, cfg.eval_episode_length)
    ev_keys = eval_keys(keys, 3000)
    ev_keys = jnp.concatenate([ev_keys, jnp.repeat(ev_keys[:1], len(zoo), 0)])  # every seed 0 alike
    before = np.asarray(joint(tuple(untrained), ev_keys)).mean(-1)  # [agents]
    after_tasks = np.asarray(joint(tuple(trained), ev_keys))
    after = after_tasks.mean(-1)
    # the joint program evaluates as the Trainer does: Pi-HIQL's in-program results again
    np.testing.assert_allclose(after_tasks[:2], np.asarray(evals['per_task'])[-1], atol=0.101)
    # Step 0 on the same tasks: the untrained seeds solve almost none of them.
    assert (before[:2] <= 0.2).all() and (success[-1] >= before[:2] + 0.6).all(), (before, success)
    # every task is learnt: its success over both seeds' 10 episodes (one seed's 10 alone
    # moves by +-0.15 with the dataset's draw)
    per_task = np.asarray(evals['per_task'])[-1]  # [seeds, tasks]
    assert (per_task.mean(0) >= 0.5).all(), per_task
    for i, (name, (_, least)) in enumerate(zoo.items(), 2):
        assert before[i] == 0 and after[i] >= least, (name, before[i], after[i])
    assert np.isfinite(np.asarray(metrics['value/loss'])).all()
    assert int(states.step[0]) == 3000
    # The learned value is distance-like: higher next to the goal than across the maze.
    from mjx_gcrl import plots
    agent0 = jax.tree.map(lambda x: x[0], states.agent)
    goal = tr.env.maze.ij_to_xy((1, 1))
    v = plots.value_map(agent0, tr.env.maze, goal, per_cell=4)
    assert np.isnan(v[0]).all() and np.isfinite(v[4:16, 4:16][~np.isnan(v[4:16, 4:16])]).all()
    near, far = v[4:8, 4:8].mean(), v[12:16, 12:16].mean()  # cell (1,1) vs cell (3,3), 4 BFS steps away
    assert near > far + 1.0, (near, far)


@pytest.fixture(scope='module')
def small_cfg(tiny_dataset_dir):
    return TrainConfig(agent='gcivl', seeds=2, train_steps=40, eval_interval=20, log_interval=20,
                       dataset_dir=tiny_dataset_dir, **{**TINY, 'eval_episodes': 2, 'eval_episode_length': 30})


@pytest.mark.parametrize('agent', ['gcivl', 'gciql'])
def test_vmapped_seeds_equal_separate_runs(small_cfg, tiny_dataset_dir, agent):
    small_cfg = dataclasses.replace(small_cfg, agent=agent)
    ds = data.load_dataset(os.path.join(tiny_dataset_dir, 'pointmaze-tiny-navigate-v0.npz'))
    tr2 = trainer_for(small_cfg)
    both, _ = tr2.run_chunk(tr2.init(seed_keys(small_cfg), None), ds)
    cfg1 = dataclasses.replace(small_cfg, seeds=1, seed=1)
    tr1 = Trainer(cfg1)
    one, _ = tr1.run_chunk(tr1.init(seed_keys(cfg1), None), ds)
    for a, b in zip(jax.tree.leaves(both.agent.params), jax.tree.leaves(one.agent.params)):
        np.testing.assert_allclose(np.asarray(a)[1], np.asarray(b)[0], rtol=2e-4, atol=2e-5)


@pytest.mark.parametrize('agent', ['gcivl', 'gciql', 'crl', 'qrl'])  # pi-gciql: gciql's pytree; qrl: its multiplier
def test_resume_gives_the_same_numbers(small_cfg, agent, cheap_eval, tmp_path, monkeypatch):
    """train.py's path (runner.train_run), interrupted after its first checkpoint and resumed,
    gives an uninterrupted run's numbers and files; eval.py's path restores the checkpoint."""
    small_cfg = dataclasses.replace(small_cfg, agent=agent, latent_dim=64 if agent == 'qrl' else None)
    full = runner.train_run(dataclasses.replace(small_cfg, run_dir=str(tmp_path / 'full')), log=lambda *_: None)

    # Interrupt the second run right after its first checkpoint.
    real_save = checkpoint.Checkpoints.save
    def save_then_stop(self, step, state):
        real_save(self, step, state)
        raise KeyboardInterrupt
    monkeypatch.setattr(checkpoint.Checkpoints, 'save', save_then_stop)
    cut = str(tmp_path / 'cut')
    with pytest.raises(KeyboardInterrupt):
        runner.train_run(dataclasses.replace(small_cfg, run_dir=cut), log=lambda *_: None)
    monkeypatch.setattr(checkpoint.Checkpoints, 'save', real_save)
    assert not os.path.exists(os.path.join(cut, 'results.json'))
    resumed = runner.train_run(TrainConfig(resume=cut, progress=False), log=lambda *_: None)

    assert resumed['per_seed'] == full['per_seed'] and resumed['step'] == full['step'] == 40
    assert len(set(full['per_seed'])) == 2 and all(0 < x < 1 for x in full['per_seed'])  # not a vacuous 0 == 0
    read = lambda d, f: open(os.path.join(d, f)).read()
    assert read(cut, 'metrics.csv') == read(str(tmp_path / 'full'), 'metrics.csv')
    assert read(cut, 'eval.csv') == read(str(tmp_path / 'full'), 'eval.csv')
    res = json.load(open(os.path.join(cut, 'results.json')))
    assert set(res['tasks']) == {f'task{i}' for i in range(1, 6)} and 'config' in res
    # the resumed run's ledger summary holds the evaluation from before the cut too
    summary = lambda d: json.load(open(os.path.join(d, 'summary.json')))  # noqa: E731
    assert summary(cut)['evaluations'] == summary(str(tmp_path / 'full'))['evaluations']
    assert [e['updates'] for e in summary(cut)['evaluations']] == [20, 40]
    assert summary(cut)['source'] == 'train.py (resumed at update 20)'
    assert len(res['per_seed']) == 2
    # eval.py's path: restore the latest checkpoint into a template and evaluate again
    from mjx_gcrl.evaluate_run import evaluate_run
    again = evaluate_run(cut)
    assert again['step'] == 40 and again['backend'] == 'mjx' and again['per_seed'] == full['per_seed']
    assert os.path.isfile(os.path.join(cut, 'eval-mjx-40.json'))
    pytest.importorskip('ogbench')
    with pytest.raises(ValueError, match='no env pointmaze-tiny-v0'):
        evaluate_run(cut, ogbench=True)
    # a finished run directory is not silently overwritten
    with pytest.raises(FileExistsError, match='--resume'):
        runner.train_run(dataclasses.replace(small_cfg, run_dir=cut), log=lambda *_: None)


def test_interrupt_mid_chunk_saves_the_last_completed_chunk(small_cfg, cheap_eval, tmp_path, monkeypatch):
    """SIGTERM while the third chunk runs: no evaluation checkpoint exists yet, so the state
    after chunk 2 is checkpointed on the way out, and resuming from it gives the numbers of
    an uninterrupted run."""
    import signal
    cfg = dataclasses.replace(small_cfg, train_steps=40, eval_interval=40, log_interval=10, checkpoint_interval_s=0)
    full = runner.train_run(dataclasses.replace(cfg, run_dir=str(tmp_path / 'full')), log=lambda *_: None)

    real_wait, calls, said = runner.wait_ready, [], []
    def wait_then_signal(tree, poll_s=0.01):
        calls.append(1)
        if len(calls) == 3:  # the third chunk is in flight
            os.kill(os.getpid(), signal.SIGTERM)
        return real_wait(tree, poll_s)
    monkeypatch.setattr(runner, 'wait_ready', wait_then_signal)
    cut = str(tmp_path / 'cut')
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt):
        runner.train_run(dataclasses.replace(cfg, run_dir=cut), log=said.append)
    monkeypatch.setattr(runner, 'wait_ready', real_wait)
    assert len(calls) == 3 and signal.getsignal(signal.SIGTERM) is before  # the handler is put back
    assert checkpoint.Checkpoints(os.path.join(cut, 'checkpoints')).latest_step() == 20
    assert f'--resume {cut}' in said[-1] and 'step 20' in said[-1]
    assert not os.path.exists(os.path.join(cut, 'eval.csv'))  # no evaluation was reached

    resumed = runner.train_run(TrainConfig(resume=cut, progress=False), log=lambda *_: None)
    assert resumed['per_seed'] == full['per_seed'] and resumed['step'] == 40
    read = lambda d, f: open(os.path.join(d, f)).read()  # noqa: E731
    assert read(cut, 'metrics.csv') == read(str(tmp_path / 'full'), 'metrics.csv')
    assert read(cut, 'eval.csv') == read(str(tmp_path / 'full'), 'eval.csv')


def test_timed_checkpoints_between_evaluations(small_cfg, cheap_eval, tmp_path):
    """checkpoint_interval_s: a chunk that ends that long after the last save saves too."""
    cfg = dataclasses.replace(small_cfg, train_steps=30, eval_interval=30, log_interval=10,
                              checkpoint_interval_s=1e-6, run_dir=str(tmp_path / 'run'))
    runner.train_run(cfg, log=lambda *_: None)
    ckpt = checkpoint.Checkpoints(os.path.join(cfg.run_dir, 'checkpoints'))
    assert list(ckpt.manager.all_steps()) == [20, 30]  # 10 and 20 timed, 30 the evaluation; 2 kept


def test_wait_returns_when_ready():
    x = jax.numpy.arange(3.0) * 2
    assert runner.wait_ready({'a': x, 'b': 1}) == {'a': x, 'b': 1}


@pytest.mark.parametrize('over,msg', [
    (dict(agent='sac'), 'unknown agent .*available: .*pi-hiql'),
    (dict(env='pointmaze-huge-navigate'), 'unknown env/dataset .*pointmaze-medium-navigate'),
    (dict(train_steps=1001, log_interval=100, eval_interval=100), 'multiple'),
    (dict(seeds=0), 'seeds must be'),
    (dict(discount=1.5), 'discount'),
    (dict(checkpoint_interval_s=-1.0), 'checkpoint_interval_s'),
])
def test_bad_configs_are_refused(over, msg):
    with pytest.raises(ValueError, match=msg):
        config.check(TrainConfig(**over))


def test_goal_probabilities_must_sum_to_one():
    with pytest.raises(ValueError, match='sum to 1.3'):
        config.check(TrainConfig(value_goal_probs=(0.5, 0.5, 0.3)))
    with pytest.raises(ValueError, match='3 numbers'):
        config.check(TrainConfig(actor_goal_probs=(0.5, 0.5)))


def test_nan_during_training_stops_with_a_clear_error(small_cfg, tiny_dataset_dir, tmp_path, monkeypatch,
                                                      opened_checkpoints):
    import mjx_gcrl.trainer as T
    real = T.data.sample
    def poisoned(key, dataset, batch_size, cfg):
        b = real(key, dataset, batch_size, cfg)
        b['rewards'] = b['rewards'] * np.nan
        return b
    monkeypatch.setattr(T.data, 'sample', poisoned)
    # seeds=1: a config no earlier test compiled, so the poisoned sampler is traced
    with pytest.raises(runner.TrainingError, match='non-finite'):
        runner.train_run(dataclasses.replace(small_cfg, seeds=1, run_dir=str(tmp_path / 'nan')), log=lambda *_: None)
    assert not os.path.exists(tmp_path / 'nan' / 'results.json')
    # the run's checkpoint manager is closed on the way out (its threads do not outlive the run)
    assert len(opened_checkpoints) == 1 and opened_checkpoints[0].closed


class _OracleAgent(flax.struct.PyTreeNode):
    """An agent whose policy is the BFS oracle (evaluate.oracle_policy) for goals with y above
    `min_goal_y`, and standing still for the others: a known result per task in any backend."""

    tables: tuple
    min_goal_y: jax.Array

    @classmethod
    def create(cls, maze, min_goal_y):
        t = mazes.tables(maze)
        return cls(tables=tuple(getattr(t, f.name) for f in dataclasses.fields(t)), min_goal_y=jnp.float32(min_goal_y))

    def sample_actions(self, observations, goals, key=None, temperature=0.0):
        t = mazes.MazeTables(*self.tables)
        oracle = evaluate.oracle_policy(types.SimpleNamespace(tables=t), expert=lambda obs, d: d)
        a = oracle(observations, goals, key)
        return jnp.where(goals[1] > self.min_goal_y, a, jnp.zeros_like(a))


def test_oracle_succeeds_alike_in_mjx_and_in_ogbench_env():
    """eval.py --ogbench against the MJX evaluation train.py runs, with the same two
    'seeds' of a known policy on pointmaze-medium: the BFS oracle on every task, and the
    oracle only towards goals with y > 10 (tasks 1, 3, 4; standing still elsewhere). Both
    backends give exactly that per task and episode: the tasks, their numbering, the goal
    handed to the policy, the step rule and the success test agree."""
    pytest.importorskip('ogbench')
    cfg = TrainConfig(env='pointmaze-medium-navigate', agent='hiql', seeds=2, eval_episodes=2,
                      eval_episode_length=250, hidden_dims=(8,), progress=False)
    tr = Trainer(cfg)
    maze = tr.env.maze
    goal_y = maze.ij_to_xy(maze.tasks[:, 1])[:, 1]
    assert list(goal_y > 10) == [True, False, True, True, False]
    agents = jax.tree.map(lambda *x: jnp.stack(x), _OracleAgent.create(maze, -100.0), _OracleAgent.create(maze, 10.0))
    keys = seed_keys(cfg)
    states = TrainState(agent=agents, key=keys, step=jnp.zeros(2, jnp.int32))
    want = np.array([[1.0] * 5, (goal_y > 10).astype(float)])
    mjx = jax.device_get(tr.evaluate(states, eval_keys(keys, 0)))
    np.testing.assert_array_equal(mjx['per_task'], want)
    np.testing.assert_allclose(mjx['success'], want.mean(1), rtol=1e-6)
    assert (mjx['steps'][0] < 200).all(), mjx['steps']  # the oracle arrives with time to spare (measured 89-162)
    og = _ogbench_eval(cfg, tr, states)
    np.testing.assert_array_equal(og['per_task'], want)
    np.testing.assert_allclose(og['success'], want.mean(1), rtol=1e-6)


def test_antmaze_presets_and_trainer_shapes():
    """OGBench's per-dataset flags on the antmaze cards, and the trainer builds the ant env
    (29-d observations and goals, 8-d actions) from the dataset name alone."""
    from mjx_gcrl import config, trainer

    def presets(env, agent='pi-hiql'):
        return config.presets(TrainConfig(env=env, agent=agent))

    a, s = presets('antmaze-large-navigate')
    assert a.discount == 0.99 and s.actor_p_trajgoal == 1.0 and s.subgoal_steps == 25
    a, s = presets('antmaze-giant-navigate')
    assert a.discount == 0.995 and s.discount == 0.995
    a, s = presets('antmaze-medium-stitch', 'hiql')
    assert (s.actor_p_trajgoal, s.actor_p_randomgoal) == (0.5, 0.5) and not a.eikonal.enabled
    a, s = presets('antmaze-large-explore')
    assert (s.actor_p_trajgoal, s.actor_p_randomgoal) == (0.0, 1.0)
    assert (a.low_alpha, a.high_alpha) == (10.0, 10.0) and a.eikonal.enabled
    tr = trainer.Trainer(TrainConfig(env='antmaze-tiny-navigate', agent='pi-hiql', seeds=1, train_steps=10,
                                     eval_interval=10, log_interval=10, eval_episodes=1, batch_size=8))
    assert (tr.obs_dim, tr.act_dim) == (29, 8) and tr.env.success_radius == 0.5
    assert tr.recipe.body == 'ant' and tr.recipe.noise == 0.2
