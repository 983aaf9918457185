"""--dtype bfloat16: matmuls in bf16, parameters and losses in float32, close to float32."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_gcrl import agents


def _batch(key, b=64, d=2):
    ks = jax.random.split(key, 8)
    names = ['observations', 'next_observations', 'actions', 'value_goals', 'actor_goals', 'low_actor_goals',
             'high_actor_goals', 'high_actor_targets']
    batch = {n: jax.random.uniform(k, (b, d), minval=-4, maxval=4) for n, k in zip(names, ks)}
    batch['actions'] = jnp.clip(batch['actions'] / 4, -1, 1)
    batch['rewards'], batch['masks'] = -jnp.ones(b), jnp.ones(b)
    return batch


@pytest.mark.parametrize('norm_in_dtype', [False, True])
def test_bfloat16_update_matches_float32(norm_in_dtype):
    batch = _batch(jax.random.PRNGKey(1))
    infos, params = {}, {}
    for dtype in ('float32', 'bfloat16'):
        cfg = agents.agent_config('pi-hiql', value_hidden_dims=(32, 32), actor_hidden_dims=(32, 32), dtype=dtype,
                                  norm_in_dtype=norm_in_dtype and dtype == 'bfloat16')
        agent = agents.make_agent('pi-hiql', jax.random.PRNGKey(0), 2, 2, cfg)
        new, info = jax.jit(lambda a, b: a.update(b))(agent, batch)
        assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(new.params))
        infos[dtype] = {k: float(v) for k, v in info.items()}
        params[dtype] = new.params
    # the same parameter tree either way: checkpoints move between the settings
    assert jax.tree.structure(params['float32']) == jax.tree.structure(params['bfloat16'])
    for k in ('value/loss', 'eikonal/loss', 'low_actor/loss', 'high_actor/loss', 'grad_norm'):
        f32, bf16 = infos['float32'][k], infos['bfloat16'][k]
        assert np.isfinite(bf16)
        assert abs(bf16 - f32) <= 0.05 * abs(f32) + 1e-3, (k, f32, bf16)


def test_layer_norm_in_compute_dtype():
    """networks.LayerNorm: in float32 the function of flax's LayerNorm (values and input
    gradients, same parameters); in bfloat16 within a bfloat16 rounding of it, and its
    full-size tensors are mostly bfloat16 where flax's are float32."""
    import flax.linen as nn
    from mjx_gcrl.networks import LayerNorm
    x = jax.random.normal(jax.random.PRNGKey(0), (64, 128)) * 2 + 0.5
    ref_mod = nn.LayerNorm(param_dtype=jnp.float32)
    p = ref_mod.init(jax.random.PRNGKey(1), x)
    assert jax.tree.structure(p) == jax.tree.structure(LayerNorm().init(jax.random.PRNGKey(1), x))
    p = jax.tree.map(lambda u: u + 0.1 * jax.random.normal(jax.random.PRNGKey(2), u.shape), p)
    loss = lambda mod, dt: lambda v: jnp.sum(jnp.sin(mod.apply(p, v.astype(dt)).astype(jnp.float32)))
    ref, ref_g = nn.LayerNorm(param_dtype=jnp.float32).apply(p, x), jax.grad(loss(ref_mod, jnp.float32))(x)
    np.testing.assert_allclose(LayerNorm().apply(p, x), ref, atol=2e-6)
    np.testing.assert_allclose(jax.grad(loss(LayerNorm(), jnp.float32))(x), ref_g, atol=2e-6)
    bf = jnp.bfloat16
    y = LayerNorm(dtype=bf).apply(p, x.astype(bf))
    assert y.dtype == bf
    np.testing.assert_allclose(np.asarray(y, np.float32), ref, atol=0.05, rtol=0.02)
    g = jax.grad(loss(LayerNorm(dtype=bf), bf))(x)
    np.testing.assert_allclose(np.asarray(g, np.float32), ref_g, atol=0.05, rtol=0.05)

    def big_f32(mod):  # float32 arrays of the input's size in the forward + backward jaxpr
        jp = jax.make_jaxpr(jax.grad(loss(mod, bf)))(x)
        return sum(1 for e in jp.jaxpr.eqns for v in e.outvars
                   if v.aval.shape == x.shape and v.aval.dtype == jnp.float32)
    # 14 against 23 here (the loss itself adds 4 of each)
    assert big_f32(LayerNorm(dtype=bf)) < 0.7 * big_f32(nn.LayerNorm(dtype=bf, param_dtype=jnp.float32))


def test_folded_layer_norm_is_the_same_network():
    """MLP(fold_norm=...): each LayerNorm's scale and shift applied to the next Dense's
    weights ('weights'), and its normalisation to that Dense's matmul output as well
    ('output'). The same parameter tree and initial values as the unfolded network; in
    float32 the same values, input gradients and second-order parameter gradients (the
    Eikonal term's) to rounding; in bfloat16 no further from float32 than the unfolded
    network."""
    from mjx_gcrl.networks import GCValue, value_and_state_gradients
    s, g = (jax.random.normal(k, (64, 2)) for k in jax.random.split(jax.random.PRNGKey(0)))

    def run(dtype, fold, p=None):
        net = GCValue((48, 48, 48), rep_dim=10, dtype=dtype, fold_norm=fold)
        p = net.init(jax.random.PRNGKey(2), s, g)['params'] if p is None else p
        eik = lambda q: jnp.sum((jnp.linalg.norm(value_and_state_gradients(net, q, s, g)[1], axis=-1) - 1) ** 2)
        return p, value_and_state_gradients(net, p, s, g), jax.grad(eik)(p)

    p0, _, _ = run(jnp.float32, 'none')
    for fold in ('weights', 'output'):
        p1, _, _ = run(jnp.float32, fold)
        assert jax.tree.structure(p0) == jax.tree.structure(p1)
        jax.tree.map(np.testing.assert_array_equal, p0, p1)
    # away from the initial scale 1 / shift 0, so that folding them into the weights matters
    leaves, tree = jax.tree.flatten(p0)
    keys = jax.random.split(jax.random.PRNGKey(3), len(leaves))
    p = jax.tree.unflatten(tree, [x + 0.2 * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys)])
    _, (v, dv), gp = run(jnp.float32, 'none', p)
    scale = max(float(jnp.abs(x).max()) for x in jax.tree.leaves(gp))
    assert np.abs(gp['goal_rep']['MLP_0']['LayerNorm_1']['scale']).max() > 0  # the folded scale trains
    for fold in ('weights', 'output'):
        _, (vf, dvf), gpf = run(jnp.float32, fold, p)
        np.testing.assert_allclose(vf, v, rtol=1e-5, atol=1e-5, err_msg=fold)
        np.testing.assert_allclose(dvf, dv, rtol=1e-4, atol=1e-5, err_msg=fold)
        jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-4 * scale, err_msg=fold), gpf, gp)
    for fold in ('none', 'weights', 'output'):
        _, (vb, dvb), _ = run(jnp.bfloat16, fold, p)
        err = float(jnp.abs(vb - v).mean()), float(jnp.abs(dvb - dv).mean())
        if fold == 'none':
            ref = err
        assert err[0] < 2 * ref[0] + 1e-3 and err[1] < 2 * ref[1] + 1e-3, (fold, err, ref)
