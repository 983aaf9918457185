"""Orbax checkpoints of the train state: every leaf back bit for bit, and clear errors."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_gcrl.agents import agent_config, make_agent
from mjx_gcrl.checkpoint import Checkpoints
from mjx_gcrl.trainer import TrainState

CFG = agent_config('pi-hiql', actor_hidden_dims=(8,), value_hidden_dims=(8,))


@jax.jit
def _states(key):
    """Two seeds' train state: float32 parameters, Adam moments and int32 counts, uint32
    PRNG keys, an int32 step; the keys and Adam state moved away from their initial values."""
    def one(k):
        k_agent, k_state = jax.random.split(k)
        agent = make_agent('pi-hiql', k_agent, 2, 2, CFG)
        opt = jax.tree.map(lambda x: x + 3 if x.dtype == jnp.int32 else x + 0.25 * jax.random.normal(k, x.shape),
                           agent.opt_state)
        return TrainState(agent=agent.replace(opt_state=opt), key=k_state, step=jnp.asarray(7, jnp.int32))
    return jax.vmap(one)(jax.random.split(key, 2))


def _leaves(tree):
    return jax.tree_util.tree_flatten_with_path(jax.device_get(tree))[0]


def test_restore_gives_every_leaf_back(tmp_path):
    saved = _states(jax.random.PRNGKey(0))
    template = _states(jax.random.PRNGKey(1))  # other values, same structure
    dtypes = {np.asarray(x).dtype for _, x in _leaves(saved)}
    assert {np.dtype('float32'), np.dtype('int32'), np.dtype('uint32')} <= dtypes
    ckpt = Checkpoints(str(tmp_path / 'ckpt'))
    ckpt.save(10, saved)
    ckpt.save(20, jax.tree.map(lambda x: x + 1, saved))
    restored, step = ckpt.restore(template)
    older, older_step = ckpt.restore(template, step=10)
    ckpt.close()
    assert (step, older_step) == (20, 10)
    assert jax.tree.structure(restored) == jax.tree.structure(saved) == jax.tree.structure(older)
    for want, got, newer in zip(_leaves(saved), _leaves(older), _leaves(restored)):
        (path, a), (path_b, b), (_, c) = want, got, newer
        assert path == path_b
        assert np.asarray(b).dtype == np.asarray(a).dtype and np.shape(b) == np.shape(a), jax.tree_util.keystr(path)
        np.testing.assert_array_equal(b, a, err_msg=jax.tree_util.keystr(path))
        np.testing.assert_array_equal(c, np.asarray(a) + 1, err_msg=jax.tree_util.keystr(path))
    # the template's values are not what came back
    assert any(not np.array_equal(a, t) for (_, a), (_, t) in zip(_leaves(saved), _leaves(template)))
    # a fresh manager on the same directory (a resumed process) sees the same checkpoints
    again = Checkpoints(str(tmp_path / 'ckpt'))
    assert again.latest_step() == 20 and list(again.manager.all_steps()) == [10, 20]
    for (_, a), (_, b) in zip(_leaves(again.restore(template)[0]), _leaves(restored)):
        np.testing.assert_array_equal(a, b)
    again.close()


def test_missing_checkpoint_is_a_clear_error(tmp_path):
    template = _states(jax.random.PRNGKey(1))
    empty = tmp_path / 'none'
    with pytest.raises(FileNotFoundError, match=f'no checkpoint in {empty}'):
        Checkpoints(str(empty)).restore(template)


def test_truncated_array_data_is_refused_naming_the_checkpoint(tmp_path):
    """A step whose array files were cut short (a full disk, an interrupted copy) is refused
    with an error that names the file in the checkpoint, not restored as garbage."""
    saved = _states(jax.random.PRNGKey(0))
    ckpt = Checkpoints(str(tmp_path / 'ckpt'))
    ckpt.save(10, saved)
    ckpt.close()
    data_files = [p for p in (tmp_path / 'ckpt' / '10').rglob('*') if p.is_file() and p.parent.name == 'd']
    assert data_files
    for p in data_files:
        p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    with pytest.raises(ValueError, match=str(tmp_path / 'ckpt' / '10')):
        Checkpoints(str(tmp_path / 'ckpt')).restore(_states(jax.random.PRNGKey(1)))
