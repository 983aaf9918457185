"""--dtype bfloat16: matmuls in bf16, parameters, losses and the networks' ends in float32."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mjx_gcrl import agents
from mjx_gcrl.agents.fused import FrozenValue
from mjx_gcrl.agents.networks import GCValue, value_and_state_gradients


TRAINED = (256, 256)


def _fit_value(rep_dim, steps=600):
    """A value net (`rep_dim` 10: HIQL's, with phi; None: GCIVL's) fitted in float32 to
    V*(s, g) = -(60 + 5 |s - g|) for s, g in [20, 40]^2: the scale of a trained point-maze
    value (|V| 65-200 at |xy| 20-40, about 0.15 change over 0.05 of motion)."""
    net = GCValue(TRAINED, rep_dim=rep_dim)
    z = jnp.zeros((1, 2))
    params = net.init(jax.random.PRNGKey(0), z, z)['params']
    tx = optax.adam(3e-3)

    def step(carry, key):
        p, opt = carry
        s, g = jax.random.uniform(key, (2, 512, 2), minval=20, maxval=40)
        target = -(60.0 + 5.0 * jnp.linalg.norm(s - g, axis=-1))
        grad = jax.grad(lambda q: jnp.mean((net.apply({'params': q}, s, g) - target) ** 2))(p)
        upd, opt = tx.update(grad, opt, p)
        return (optax.apply_updates(p, upd), opt), None

    (params, _), _ = jax.jit(lambda p: jax.lax.scan(step, (p, tx.init(p)), jax.random.split(jax.random.PRNGKey(1),
                                                                                             steps)))(params)
    return params


@pytest.fixture(scope='module', params=[10, None], ids=['hiql', 'gcivl'])
def fitted(request):
    return request.param, _fit_value(request.param)


@pytest.mark.parametrize('fold', ['none', 'weights', 'output'])
def test_bfloat16_values_track_float32_at_trained_scale(fitted, fold):
    """Under bfloat16 the value net keeps float32 ends (the first layer's input, the output
    layer's accumulation and result), so V differences between states 0.05 apart track
    float32's at trained scale: within 0.11 on average (the differences themselves are about
    0.15; one env step of the point moves up to 0.2), through the flax modules with every
    LayerNorm fold (the same parameters; 'weights' is the default, its 99th percentile within
    twice the unfolded network's) and the fused kernels alike; the input gradients the
    Eikonal term reads stay within 1%. Rounding the input to bfloat16 alone costs twice that."""
    rep_dim, params = fitted
    ks = jax.random.split(jax.random.PRNGKey(9), 3)
    s, g = (jax.random.uniform(k, (1024, 2), minval=20, maxval=40) for k in ks[:2])
    ang = jax.random.uniform(ks[2], (1024,), maxval=2 * np.pi)
    s2 = s + 0.05 * jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1)

    def values(dtype, mode, inputs=(s, s2, g), fold_norm='none'):
        f = FrozenValue(GCValue(TRAINED, rep_dim=rep_dim, dtype=dtype, fold_norm=fold_norm), mode)
        a, b, goal = inputs
        v = jax.jit(lambda x, y: f(params, x, y))
        return np.asarray(v(a, goal)), np.asarray(v(b, goal))

    v, v2 = values(jnp.float32, 'xla')
    assert 55 < np.abs(v).min() and np.abs(v).max() < 220  # trained scale
    d = v2 - v
    assert np.abs(d).mean() > 0.1

    def errors(mode, fold_norm):
        b, b2 = values(jnp.bfloat16, mode, fold_norm=fold_norm)
        assert b.dtype == np.float32
        assert np.abs(b - v).mean() < 0.5, (mode, np.abs(b - v).mean())  # the values themselves (|V| 65-200)
        return np.abs((b2 - b) - d)

    unfolded = errors('xla', 'none')
    assert unfolded.mean() < 0.11 and np.quantile(unfolded, 0.99) < 0.45, (unfolded.mean(), np.quantile(unfolded, 0.99))
    if fold == 'none':  # the fused kernels fold the LayerNorms themselves: flax's fold_norm is not theirs
        err = errors('interpret', 'none')
        assert err.mean() < 0.11 and np.quantile(err, 0.99) < 0.45, (err.mean(), np.quantile(err, 0.99))
    else:  # a fold: within the same mean, and a tail no more than twice the unfolded network's
        err = errors('xla', fold)
        assert err.mean() < 0.11, err.mean()
        assert np.quantile(err, 0.99) < 2 * np.quantile(unfolded, 0.99), (np.quantile(err, 0.99),
                                                                          np.quantile(unfolded, 0.99))
    # the Eikonal term's input gradients (|grad V| about 5): within 1% (measured 0.2%)
    grads = {dt: np.asarray(jax.jit(lambda x, y, dt=dt: value_and_state_gradients(
        GCValue(TRAINED, rep_dim=rep_dim, dtype=dt, fold_norm=fold), params, x, y)[1])(s, g))
        for dt in (jnp.float32, jnp.bfloat16)}
    scale = np.linalg.norm(grads[jnp.float32], axis=-1).mean()
    assert 4 < scale < 6
    assert np.abs(grads[jnp.bfloat16] - grads[jnp.float32]).mean() < 0.01 * scale
    # what the first layer reading bfloat16 inputs would cost: the bar above can fail
    rounded = tuple(x.astype(jnp.bfloat16).astype(jnp.float32) for x in (s, s2, g))
    r, r2 = values(jnp.float32, 'xla', rounded)
    assert np.abs((r2 - r) - d).mean() > 0.2


def test_bfloat16_update_keeps_float32_parameters():
    """One bfloat16 update: parameters stay float32 in the float32 tree (checkpoints move
    between the settings), and every loss is finite."""
    batch = _batch(jax.random.PRNGKey(1))
    trees = {}
    for dtype in ('float32', 'bfloat16'):
        cfg = agents.agent_config('pi-hiql', value_hidden_dims=(32, 32), actor_hidden_dims=(32, 32), dtype=dtype)
        agent = agents.make_agent('pi-hiql', jax.random.PRNGKey(0), 2, 2, cfg)
        new, info = jax.jit(lambda a, b: a.update(b))(agent, batch)
        assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(new.params))
        assert all(np.isfinite(float(v)) for v in info.values())
        trees[dtype] = jax.tree.structure(new.params)
    assert trees['float32'] == trees['bfloat16']


def _batch(key, b=64, d=2):
    ks = jax.random.split(key, 8)
    names = ['observations', 'next_observations', 'actions', 'value_goals', 'actor_goals', 'low_actor_goals',
             'high_actor_goals', 'high_actor_targets']
    batch = {n: jax.random.uniform(k, (b, d), minval=-4, maxval=4) for n, k in zip(names, ks)}
    batch['actions'] = jnp.clip(batch['actions'] / 4, -1, 1)
    batch['rewards'], batch['masks'] = -jnp.ones(b), jnp.ones(b)
    return batch


def test_folded_layer_norm_is_the_same_network():
    """MLP(fold_norm=...): each LayerNorm's scale and shift applied to the next Dense's
    weights ('weights'), and its normalisation to that Dense's matmul output as well
    ('output'). The same parameter tree and initial values as the unfolded network; in
    float32 the same values, input gradients and second-order parameter gradients (the
    Eikonal term's) to rounding. (bfloat16 is checked at trained scale, where rounding
    matters: test_bfloat16_values_track_float32_at_trained_scale.)"""
    from mjx_gcrl.agents.networks import GCValue, value_and_state_gradients
    s, g = (jax.random.normal(k, (64, 2)) for k in jax.random.split(jax.random.PRNGKey(0)))

    net = lambda fold: GCValue((48, 48, 48), rep_dim=10, dtype=jnp.float32, fold_norm=fold)  # noqa: E731

    @functools.partial(jax.jit, static_argnums=0)  # op by op, the second-order gradient took most of a minute
    def run(fold, p):
        eik = lambda q: jnp.sum((jnp.linalg.norm(value_and_state_gradients(net(fold), q, s, g)[1], axis=-1) - 1) ** 2)
        return value_and_state_gradients(net(fold), p, s, g), jax.grad(eik)(p)

    p0 = net('none').init(jax.random.PRNGKey(2), s, g)['params']
    for fold in ('weights', 'output'):
        p1 = net(fold).init(jax.random.PRNGKey(2), s, g)['params']
        assert jax.tree.structure(p0) == jax.tree.structure(p1)
        jax.tree.map(np.testing.assert_array_equal, p0, p1)
    # away from the initial scale 1 / shift 0, so that folding them into the weights matters
    leaves, tree = jax.tree.flatten(p0)
    keys = jax.random.split(jax.random.PRNGKey(3), len(leaves))
    p = jax.tree.unflatten(tree, [x + 0.2 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys)])
    (v, dv), gp = run('none', p)
    scale = max(float(jnp.abs(x).max()) for x in jax.tree.leaves(gp))
    assert np.abs(gp['goal_rep']['MLP_0']['LayerNorm_1']['scale']).max() > 0  # the folded scale trains
    for fold in ('weights', 'output'):
        (vf, dvf), gpf = run(fold, p)
        np.testing.assert_allclose(vf, v, rtol=1e-5, atol=1e-5, err_msg=fold)
        np.testing.assert_allclose(dvf, dv, rtol=1e-4, atol=1e-5, err_msg=fold)
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-4 * scale, err_msg=fold), gpf, gp)
