"""Test setup: CPU only, and a per-session compilation cache so identical programs built by
different tests (a resumed trainer, a second env object) compile once."""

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

    from mjx_gcrl import collect

    # Under xdist every worker's basetemp sits in this session's own directory; without it
    # the parent is pytest's root shared by all sessions, where an old dataset would be reused.
    base = tmp_path_factory.getbasetemp()
    root = base.parent if os.environ.get('PYTEST_XDIST_WORKER') else base
    d = root / 'tiny_datasets'
    with open(root / 'tiny_datasets.lock', 'w') as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not (d / 'pointmaze-tiny-navigate-v0.card.json').exists():
            d.mkdir(exist_ok=True)
            collect.write_dataset('pointmaze-tiny-navigate', str(d), num_episodes=40, log=lambda *_: None)
    return str(d)


# The longest tests (minutes each on a 2-core CI box) start first, so that with
# `-n 2 --maxschedchunk 1` the workers take the rest as they free up (longest first).
_LONGEST_FIRST = ('test_tiny_maze_learns_in_one_program', 'test_tiny_maze_trains_resumes_and_learns',
                  'test_resume_gives_the_same_numbers',
                  'test_interrupt_mid_chunk_saves_the_last_completed_chunk',
                  'test_timed_checkpoints_between_evaluations',
                  'test_four_devices_give_the_numbers_of_one')


def pytest_collection_modifyitems(items):
    items.sort(key=lambda it: _LONGEST_FIRST.index(it.name) if it.name in _LONGEST_FIRST else len(_LONGEST_FIRST))
