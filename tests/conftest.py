"""Test setup: CPU only, and a per-session compilation cache so identical programs built by
different tests (a resumed trainer, a second env object) compile once."""

import contextlib
import os
import tempfile

os.environ.setdefault('JAX_PLATFORMS', 'cpu')

import jax  # noqa: E402

_cache = os.environ.get('MJX_GCRL_TEST_CACHE') or os.path.join(tempfile.gettempdir(), 'mjx_gcrl_jax_cache')
jax.config.update('jax_compilation_cache_dir', _cache)
jax.config.update('jax_persistent_cache_min_compile_time_secs', 1.0)
jax.config.update('jax_persistent_cache_min_entry_size_bytes', 0)

import pytest  # noqa: E402


@pytest.fixture(scope='session')
def tiny_dataset_dir(tmp_path_factory):
    """pointmaze-tiny-navigate, 40 episodes x 201 steps, generated once per test session
    (shared by pytest-xdist workers through a lock in their common temp root)."""
    import fcntl

    from mjx_gcrl import collect_run

    # Under xdist every worker's basetemp sits in this session's own directory; without it
    # the parent is pytest's root shared by all sessions, where an old dataset would be reused.
    base = tmp_path_factory.getbasetemp()
    root = base.parent if os.environ.get('PYTEST_XDIST_WORKER') else base
    d = root / 'tiny_datasets'
    with open(root / 'tiny_datasets.lock', 'w') as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (d / 'pointmaze-tiny-navigate-v0.card.json').exists():
            d.mkdir(exist_ok=True)
            collect_run.write_dataset('pointmaze-tiny-navigate', str(d), num_episodes=40, log=lambda *_: None)
    return str(d)


def _cheap_make_evaluate(env, num_episodes, episode_length=None, mesh=None):
    """An evaluator without physics: each task scores 0.5 + 0.5 tanh(a . u), a the policy's
    action at the task's start and goal and u the unit vector from the start to the goal; a
    continuous function of the trained parameters, so equal numbers mean equal parameters."""
    import jax.numpy as jnp
    del num_episodes, episode_length, mesh

    def run(policy, key):
        init, goal = env.task_init, env.task_goal
        a = jax.vmap(policy)(init, goal, jax.random.split(key, env.num_tasks))
        u = (goal - init) / jnp.linalg.norm(goal - init, axis=-1, keepdims=True)
        per_task = 0.5 + 0.5 * jnp.tanh(jnp.sum(a * u, -1))
        return dict(success=per_task.mean(), per_task=per_task, steps=jnp.zeros(env.num_tasks))
    return run


@contextlib.contextmanager
def cheap_evaluation():
    """Trainers built inside get the evaluator without physics (nothing of MJX compiles).
    The Trainer cache is emptied before and after, so no other test gets these Trainers."""
    from mjx_gcrl import evaluate, trainer
    trainer._cached_trainer.cache_clear()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(evaluate, 'make_evaluate', _cheap_make_evaluate)
        yield
    trainer._cached_trainer.cache_clear()


@pytest.fixture
def cheap_eval():
    """The host-loop tests check chunks, checkpoints, resume and files, not rollouts, so the
    Trainers they build get an evaluator without physics (cheap_evaluation)."""
    with cheap_evaluation():
        yield


@pytest.fixture
def opened_checkpoints(monkeypatch):
    """Every checkpoint manager runner.train_run opens during the test, in order (so a test can
    check that each was closed on the way out)."""
    from mjx_gcrl import runner
    made = []

    class Recorded(runner.Checkpoints):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)
    monkeypatch.setattr(runner, 'Checkpoints', Recorded)
    return made


# The longest tests (half a minute to minutes each on a 2-core CI box, with no compilation cache)
# start first, so that with `-n 2 --maxschedchunk 1` the workers take the rest as they free up
# and end together. Tests that share a module-scoped fixture with others of their file stay in
# file order (moved apart, each worker would build the fixture again).
_LONGEST_FIRST = ('test_tiny_maze_learns_in_one_program', 'test_tiny_maze_trains_resumes_and_learns',
                  'test_four_devices_give_the_numbers_of_one', 'test_oracle_succeeds_alike_in_mjx_and_in_ogbench_env',
                  'test_trained_actor_follows_the_bfs_oracle', 'test_folded_layer_norm_is_the_same_network',
                  'test_tiny_antmaze_dataset_round_trips_and_the_expert_moves', 'test_resume_gives_the_same_numbers',
                  'test_interrupt_mid_chunk_saves_the_last_completed_chunk',
                  'test_timed_checkpoints_between_evaluations')


def pytest_collection_modifyitems(items):
    def rank(it):  # parametrised tests by their function's name
        name = getattr(it, 'originalname', it.name)
        return _LONGEST_FIRST.index(name) if name in _LONGEST_FIRST else len(_LONGEST_FIRST)
    items.sort(key=rank)
