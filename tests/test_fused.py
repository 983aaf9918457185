"""The fused frozen passes of the value net (`mjx_gcrl.agents.fused`), in Pallas' interpreter on the CPU."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_gcrl.agents import fused
from mjx_gcrl.agents.networks import MLP, GCValue


def _perturb_norms(params, key):
    """LayerNorm scale and shift away from 1 and 0, so the fold into the next matmul matters."""
    leaves, tree = jax.tree_util.tree_flatten_with_path(params)
    keys = jax.random.split(key, len(leaves))
    return jax.tree_util.tree_unflatten(tree, [
        v + 0.3 * jax.random.normal(k, v.shape) if 'LayerNorm' in jax.tree_util.keystr(path) else v
        for (path, v), k in zip(leaves, keys)])


@pytest.mark.parametrize('hidden', [(64, 64, 64), (32,)])
def test_fused_mlp_is_the_flax_mlp(hidden):
    """float32: the kernels give flax's MLP to rounding, with 2 tiles of rows (one padded) and
    2 column blocks per layer; bfloat16: no further from float32 than flax's bfloat16 MLP."""
    out = 10
    x = 3 * jax.random.normal(jax.random.PRNGKey(1), (40, 4))
    net = MLP((*hidden, out), layer_norm=True)
    params = _perturb_norms(net.init(jax.random.PRNGKey(0), x)['params'], jax.random.PRNGKey(2))
    kc = fused.KernelConfig(block_m=32, block_n=hidden[0] // 2, block_k=16)
    want = net.apply({'params': params}, x)
    got = fused.mlp_forward(params, x, jnp.float32, kc, interpret=True)
    assert got.shape == (40, out) and got.dtype == jnp.float32
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(fused.mlp_reference(params, x, jnp.float32), want, rtol=1e-4, atol=1e-4)
    err_kernel = np.abs(fused.mlp_forward(params, x, jnp.bfloat16, kc, interpret=True) - want).max()
    flax_bf16 = MLP((*hidden, out), layer_norm=True, dtype=jnp.bfloat16).apply({'params': params}, x)
    err_flax = np.abs(flax_bf16.astype(jnp.float32) - want).max()
    assert 0 < err_kernel <= 1.5 * err_flax, (err_kernel, err_flax)
    # the comparison can fail: a LayerNorm shift 0.5 off (what a shift left out of the folded
    # bias would do) moves the output far beyond the tolerance
    bad = jax.tree.map(lambda v: v, params)
    bad['LayerNorm_0']['bias'] = bad['LayerNorm_0']['bias'] + 0.5
    assert np.abs(fused.mlp_forward(bad, x, jnp.float32, kc, interpret=True) - want).max() > 1e-2


@pytest.mark.parametrize('rep_dim', [10, None])
def test_frozen_value_is_gcvalue(rep_dim):
    """FrozenValue's __call__, rep and from_rep give GCValue's, vmapped over seeds as the trainer does."""
    net = GCValue((32, 32), rep_dim=rep_dim)
    s = 5 * jax.random.normal(jax.random.PRNGKey(1), (3, 24, 2))
    g = 5 * jax.random.normal(jax.random.PRNGKey(2), (3, 24, 2))
    params = jax.vmap(lambda k: _perturb_norms(net.init(k, s[0], g[0])['params'], k))(
        jax.random.split(jax.random.PRNGKey(0), 3))
    xla, kern = fused.FrozenValue(net, 'xla'), fused.FrozenValue(net, 'interpret')
    want = jax.vmap(xla)(params, s, g)
    got = jax.vmap(kern)(params, s, g)
    assert got.shape == want.shape == (3, 2, 24)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
    assert np.abs(want[:, 0] - want[:, 1]).max() > 1e-3  # two different heads
    if rep_dim:
        np.testing.assert_allclose(jax.vmap(kern.rep)(params, s, g), jax.vmap(xla.rep)(params, s, g), rtol=1e-4,
                                   atol=1e-4)


def test_frozen_kernel_refusals():
    with pytest.raises(ValueError, match="unknown frozen_kernel 'cuda'"):
        fused.check_frozen_kernel('cuda')
    with pytest.raises(ValueError, match='needs layer_norm=True'):
        fused.FrozenValue(GCValue((32,), layer_norm=False), 'pallas')
    with pytest.raises(ValueError, match=r'powers of two >= 16.*\(384, 384\)'):
        fused.FrozenValue(GCValue((384, 384)), 'pallas')
    fused.FrozenValue(GCValue((384, 384)), 'interpret')  # the interpreter takes any width
    net = MLP((32, 4), layer_norm=False)
    with pytest.raises(ValueError, match='LayerNorm after every hidden layer'):
        fused.fold_mlp(net.init(jax.random.PRNGKey(0), jnp.zeros((1, 2)))['params'], jnp.float32)
    params = MLP((48, 4), layer_norm=True).init(jax.random.PRNGKey(0), jnp.zeros((1, 2)))['params']
    with pytest.raises(ValueError, match='multiple of block_n=32'):
        fused.mlp_forward(params, jnp.zeros((4, 2)), jnp.float32, fused.KernelConfig(block_n=32), interpret=True)


def test_kernel_specs_parse_and_refuse():
    """Kernel tile specs (bench_fused.py --tiles): the GELU's tanh.approx unless ':exact' is asked for; malformed
    specs are refused with the expected form."""
    assert fused.KernelConfig.parse('64:128:32:4:2') == fused.KernelConfig(64, 128, 32, 4, 2, 'output', 'approx')
    assert fused.KernelConfig.parse('128:128:64:8:3') == fused.KernelConfig()
    assert fused.KernelConfig.parse('128:128:64:8:3:input:exact').tanh == 'exact'
    for bad, why in [('128:128', 'expected block_m:block_n'), ('a:128:64:8:3', 'kernel tiles'),
                     ('128:128:64:8:3:diag', "norm must be 'output' or 'input'"),
                     ('128:128:64:8:3:output:fast', "tanh must be 'exact' or 'approx'")]:
        with pytest.raises(ValueError, match=why):
            fused.KernelConfig.parse(bad)


def test_auto_picks_the_kernels_for_bfloat16_on_a_gpu(monkeypatch):
    from mjx_gcrl.config import TrainConfig, presets, resolve_frozen_kernel
    assert resolve_frozen_kernel(TrainConfig(dtype='bfloat16')) == 'xla'  # this CPU
    with pytest.raises(ValueError, match="NVIDIA GPU.*backend is cpu.*interpret"):
        resolve_frozen_kernel(TrainConfig(dtype='bfloat16', frozen_kernel='pallas'))
    assert presets(TrainConfig(dtype='bfloat16'))[0].frozen_kernel == 'xla'
    monkeypatch.setattr(jax, 'default_backend', lambda: 'gpu')
    monkeypatch.setattr(jax, 'devices', lambda: [type('Dev', (), {'compute_capability': '7.5'})()])
    assert resolve_frozen_kernel(TrainConfig(dtype='bfloat16')) == 'xla'  # no bfloat16 Triton matmuls
    monkeypatch.setattr(jax, 'devices', lambda: [type('Dev', (), {})()])  # not CUDA
    assert resolve_frozen_kernel(TrainConfig(dtype='bfloat16')) == 'xla'
    monkeypatch.setattr(jax, 'devices', lambda: [type('Dev', (), {'compute_capability': '9.0'})()])
    assert resolve_frozen_kernel(TrainConfig(dtype='bfloat16')) == 'pallas'
    assert presets(TrainConfig(dtype='bfloat16', agent='pi-gcivl'))[0].frozen_kernel == 'pallas'
    assert resolve_frozen_kernel(TrainConfig(dtype='float32')) == 'xla'
    assert resolve_frozen_kernel(TrainConfig(dtype='bfloat16', frozen_kernel='xla')) == 'xla'
    assert resolve_frozen_kernel(TrainConfig(dtype='bfloat16', hidden_dims=(256, 256))) == 'pallas'
    assert resolve_frozen_kernel(TrainConfig(dtype='bfloat16', hidden_dims=(384, 384))) == 'xla'  # not a tile


def test_pallas_is_refused_over_several_devices(monkeypatch):
    """XLA cannot partition a Pallas call over the seed mesh: 'auto' keeps XLA's passes there,
    and an explicit 'pallas' is refused with the way out."""
    from mjx_gcrl.config import TrainConfig, resolve_frozen_kernel
    monkeypatch.setattr(jax, 'default_backend', lambda: 'gpu')
    monkeypatch.setattr(jax, 'devices', lambda: [type('Dev', (), {'compute_capability': '9.0'})()] * 2)
    monkeypatch.setattr(jax, 'device_count', lambda: 2)
    assert resolve_frozen_kernel(TrainConfig(dtype='bfloat16', seeds=8)) == 'xla'
    assert resolve_frozen_kernel(TrainConfig(dtype='bfloat16', seeds=8, devices=1)) == 'pallas'
    with pytest.raises(ValueError, match='runs on one device.*spreads its seeds over 2'):
        resolve_frozen_kernel(TrainConfig(dtype='bfloat16', seeds=8, frozen_kernel='pallas'))


def test_frozen_value_passes_no_gradient():
    """The fused passes are frozen: a gradient through them is zero (XLA's passes would give one)."""
    net = GCValue((32, 32), rep_dim=4)
    s, g = jnp.ones((8, 2)), jnp.zeros((8, 2))
    params = net.init(jax.random.PRNGKey(0), s, g)['params']
    grads = jax.grad(lambda p: fused.FrozenValue(net, 'interpret')(p, s, g).sum())(params)
    assert max(float(jnp.abs(x).max()) for x in jax.tree.leaves(grads)) == 0.0
    grads = jax.grad(lambda p: fused.FrozenValue(net, 'xla')(p, s, g).sum())(params)
    assert max(float(jnp.abs(x).max()) for x in jax.tree.leaves(grads)) > 0.0
