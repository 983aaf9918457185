"""Fused forward passes of the value net's MLPs, for the passes no gradient goes through.

An update evaluates the value net without differentiating it three times: the target net's
V(s', g) and V(s, g) for the value loss, and the online net's values and representations
that the actors' AWR weights read (`HIQLAgent.actor_value_pass`). XLA runs each hidden
layer (Dense -> GELU -> LayerNorm) as a GEMM plus elementwise and reduction kernels that
write and re-read the full-size activations several times: in the GPU program of 8 bf16
Pi-HIQL seeds those passes move about 3.6 GB of the update's 10.3 GB.

Here each hidden layer is one Pallas (Triton) kernel. It reads the previous layer's output
once and writes its own once, with the LayerNorm folded into the matmul that follows it:

    LN(x) @ W + b = inv * (x @ W' - mean * 1^T W') + b',  W' = scale[:, None] * W,
                                                            b' = shift @ W + b,

so a layer's kernel also writes the row sums of x and x^2 of its output tile, from which
the next kernel forms mean and inv. The last hidden layer's kernel multiplies its tile by
the output layer's weights and writes only those partial products. Per MLP pass that is
about 4 activation-sized transfers instead of about 15.

The same function as `networks.MLP(layer_norm=True)` and the same parameters, with the same
float32 ends (the first layer's input and weights, the output layer's weights and
accumulation); the arithmetic differs only in rounding (the GEMM's float32 output is normalised before it is
rounded to the compute dtype). `mlp_reference` is the same computation in jax.numpy, which
the tests check the kernels against (in Pallas' interpreter on a CPU) and against the
flax modules. No derivative rules: `FrozenValue` stops gradients at the kernels' inputs,
as its passes need none.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl
from jax.experimental.pallas import triton as plgpu

from mjx_gcrl.agents.networks import GCValue, LengthNormalize, _out_dtype

EPS = 1e-6  # networks.LayerNorm's and flax's LayerNorm epsilon
_SQRT_2_OVER_PI = math.sqrt(2.0 / math.pi)


@dataclasses.dataclass(frozen=True)
class KernelConfig:
    """Tile sizes and Triton launch parameters of the fused layer kernels."""

    block_m: int = 128
    """Rows per program."""
    block_n: int = 128
    """Output columns per program; a hidden width must be a multiple of it."""
    block_k: int = 64
    """Columns of the input read per step of the matmul's loop."""
    num_warps: int = 8
    num_stages: int = 3
    norm: str = 'output'
    """Where a hidden layer's kernel applies the LayerNorm before its matmul: 'output', folded
    into the weights and applied to the matmul's float32 output (W' and c prepared by XLA);
    'input', applied to each input tile inside the matmul's loop, before it is rounded to the
    compute dtype (flax's order; the weights are only cast)."""
    tanh: str = 'approx'
    """The GELU's tanh in the kernels: 'approx' (the default: the GPU's tanh.approx.f32
    instruction, relative error about 2^-11, far below the bfloat16 rounding of the result)
    or 'exact' (libdevice's tanhf, a few dozen instructions). On an H200 'approx' made the
    actors' frozen pass 8% faster and the 8-seed update 2.3% faster, with the same error
    against float32 (docs/BENCHMARKS.md). Pallas' interpreter runs jnp.tanh either way."""

    def __post_init__(self):
        if self.norm not in ('output', 'input'):
            raise ValueError(f"KernelConfig.norm must be 'output' or 'input', got {self.norm!r}")
        if self.tanh not in ('exact', 'approx'):
            raise ValueError(f"KernelConfig.tanh must be 'exact' or 'approx', got {self.tanh!r}")

    @classmethod
    def parse(cls, spec: str) -> 'KernelConfig':
        """'block_m:block_n:block_k:num_warps:num_stages[:norm[:tanh]]', e.g. '128:128:64:8:3:output:approx'."""
        parts = spec.split(':')
        if len(parts) not in (5, 6, 7):
            raise ValueError(f'kernel tiles {spec!r}: expected '
                             'block_m:block_n:block_k:num_warps:num_stages[:norm[:tanh]]')
        try:
            return cls(*map(int, parts[:5]), *parts[5:])
        except ValueError as e:
            raise ValueError(f'kernel tiles {spec!r}: {e}') from None




def _gelu(x, tanh=jnp.tanh):
    """flax's nn.gelu (tanh approximation), in float32."""
    return 0.5 * x * (1.0 + tanh(_SQRT_2_OVER_PI * (x + 0.044715 * x * x * x)))


def _pad_to(n: int, m: int) -> int:
    return -(-n // m) * m


# ----------------------------------------------------------------------------------------
# Parameters: flax's MLP tree -> the folded per-layer operands.


def fold_mlp(params, dtype, norm: str = 'output'):
    """The operands of the fused passes from an `networks.MLP`'s parameters (layer_norm=True):
    ((W0, b0), [one tuple per later layer]). A later layer's tuple is (W', c, b'): the previous
    LayerNorm folded in, W' = scale[:, None] * W in `dtype`, c = 1^T W' of the rounded W',
    b' = shift @ W + b; with norm='input', a hidden layer's is (W in `dtype`, scale, shift, b)
    instead (the output layer's stays folded). The MLP's ends, W0 and the output layer's W',
    stay float32 (as `networks.MLP` keeps them); vectors float32."""
    n = sum(1 for k in params if k.startswith('Dense_'))
    if n < 2 or any(f'LayerNorm_{i}' not in params for i in range(n - 1)):
        raise ValueError(f'fold_mlp needs an MLP with LayerNorm after every hidden layer; got {sorted(params)}')
    wide = _out_dtype(dtype)
    first = (params['Dense_0']['kernel'].astype(wide), params['Dense_0']['bias'].astype(jnp.float32))
    later = []
    for i in range(1, n):
        ln, dense = params[f'LayerNorm_{i - 1}'], params[f'Dense_{i}']
        w = dense['kernel'].astype(jnp.float32)
        if norm == 'input' and i + 1 < n:
            later.append((w.astype(dtype), ln['scale'], ln['bias'], dense['bias']))
            continue
        w_fold = (ln['scale'][:, None] * w).astype(wide if i + 1 == n else dtype)
        later.append((w_fold, jnp.sum(w_fold.astype(jnp.float32), axis=0),
                      ln['bias'] @ w + dense['bias']))
    return first, later


def _stats(s1, s2, d):
    mean = s1 / d
    var = jnp.maximum(s2 / d - mean * mean, 0.0)
    return mean, jax.lax.rsqrt(var + EPS)


def mlp_reference(params, x, dtype=jnp.bfloat16, norm: str = 'output'):
    """The fused passes' arithmetic in jax.numpy: MLP(layer_norm=True)(x) for x [N, K]."""
    (w0, b0), later = fold_mlp(params, dtype, norm)
    f32, hi = jnp.float32, jax.lax.Precision.HIGHEST
    h = _gelu(jnp.dot(x.astype(w0.dtype), w0, precision=hi) + b0).astype(dtype)
    for i, (w, u, v, *b) in enumerate(later):
        hf = h.astype(f32)
        mean, inv = _stats(jnp.sum(hf, -1, keepdims=True), jnp.sum(hf * hf, -1, keepdims=True), h.shape[-1])
        if b:  # norm='input': (W, scale, shift, b)
            a = ((hf - mean) * inv * u + v).astype(dtype)
            y = jnp.dot(a, w, preferred_element_type=f32) + b[0]
        elif i + 1 == len(later):  # the output layer: float32 operands
            y = inv * (jnp.dot(h.astype(w.dtype), w, precision=hi) - mean * u) + v
        else:
            y = inv * (jnp.dot(h, w, preferred_element_type=f32) - mean * u) + v
        h = y if i + 1 == len(later) else _gelu(y).astype(dtype)
    return h


# ----------------------------------------------------------------------------------------
# The kernels. Activations [N, D] in the compute dtype; row sums [D / block_n, N] float32.


def _dot(a, b):
    """a @ b accumulated in float32; float32 operands at full precision (no TF32)."""
    return plgpu.dot(a, b, allow_tf32=False) if a.dtype == jnp.float32 else plgpu.dot(a, b)


def _store_tile(h, o_ref, s1_ref, s2_ref):
    if o_ref is not None:
        o_ref[...] = h
    hf = h.astype(jnp.float32)
    s1_ref[...] = jnp.sum(hf, axis=1)
    s2_ref[...] = jnp.sum(hf * hf, axis=1)


def _first_kernel(x_ref, w_ref, b_ref, o_ref, s1_ref, s2_ref, *, tanh):
    y = _dot(x_ref[...], w_ref[...]) + b_ref[...][None, :]
    _store_tile(_gelu(y, tanh).astype(o_ref.dtype), o_ref, s1_ref, s2_ref)


def _hidden_tile(x_ref, t1_ref, t2_ref, w_ref, u_ref, v_ref, b_ref, *, block_k, tanh):
    """GELU(LN(x) @ W + b) for this program's tile, float32 [block_m, block_n]. b_ref None:
    (u, v) = (c, b') of the weights with the LayerNorm folded in, applied to the matmul's
    output; else (u, v) = the LayerNorm's (scale, shift), applied to each input tile."""
    d_in = x_ref.shape[1]
    mean, inv = _stats(jnp.sum(t1_ref[...], axis=0), jnp.sum(t2_ref[...], axis=0), d_in)
    on_input = b_ref is not None

    def step(k, acc):
        cols = pl.ds(pl.multiple_of(k * block_k, block_k), block_k)
        a = x_ref[:, cols]
        if on_input:
            a = ((a.astype(jnp.float32) - mean[:, None]) * inv[:, None] * u_ref[cols][None, :]
                 + v_ref[cols][None, :]).astype(x_ref.dtype)
        return acc + _dot(a, w_ref[cols, :])

    acc = jax.lax.fori_loop(0, d_in // block_k, step,
                            jnp.zeros((x_ref.shape[0], w_ref.shape[1]), jnp.float32))
    if on_input:
        return _gelu(acc + b_ref[...][None, :], tanh)
    return _gelu(inv[:, None] * (acc - mean[:, None] * u_ref[...][None, :]) + v_ref[...][None, :], tanh)


def _hidden_kernel(*refs, block_k, on_input, tanh):
    ins, (o_ref, s1_ref, s2_ref) = refs[:-3], refs[-3:]
    x, t1, t2, w, u, v, *b = ins
    h = _hidden_tile(x, t1, t2, w, u, v, b[0] if on_input else None, block_k=block_k, tanh=tanh)
    _store_tile(h.astype(o_ref.dtype), o_ref, s1_ref, s2_ref)


def _last_kernel(*refs, block_k, on_input, tanh):
    ins, (p_ref, s1_ref, s2_ref) = refs[:-3], refs[-3:]
    x, t1, t2, w, u, v, *rest = ins
    b, wo = (rest[0], rest[1]) if on_input else (None, rest[0])
    h = _hidden_tile(x, t1, t2, w, u, v, b, block_k=block_k, tanh=tanh).astype(x.dtype)
    p_ref[...] = _dot(h.astype(wo.dtype), wo[...])  # the output layer in float32
    _store_tile(h, None, s1_ref, s2_ref)


def _compiler_params(kc: KernelConfig):
    params = getattr(plgpu, 'CompilerParams', None) or plgpu.TritonCompilerParams  # the name before jax 0.7
    return params(num_warps=kc.num_warps, num_stages=kc.num_stages)


def mlp_forward(params, x, dtype=jnp.bfloat16, kernel: KernelConfig | None = None, interpret: bool = False):
    """MLP(layer_norm=True)(x) of an `networks.MLP`'s parameters for x [N, K], as fused kernels:
    float32 [N, out]. Vmappable (over parameters and inputs). `kernel`: the tiles (None:
    `KernelConfig()`). `interpret`: Pallas' interpreter (any backend, slow), which the CPU
    tests use."""
    kernel = kernel or KernelConfig()
    on_input = kernel.norm == 'input'
    tanh = plgpu.approx_tanh if kernel.tanh == 'approx' and not interpret else jnp.tanh
    (w0, b0), later = fold_mlp(params, dtype, kernel.norm)
    hidden = [layer[0].shape[0] for layer in later]
    n, k0 = x.shape
    # tiles no larger than the arrays (small test networks); Triton needs powers of 2 >= 16
    bm = min(kernel.block_m, max(16, 1 << (n - 1).bit_length()))
    bn, bk = min(kernel.block_n, min(hidden)), min(kernel.block_k, min(hidden))
    if any(d % bn or d % bk for d in hidden):
        raise ValueError(f'fused MLP: needs hidden widths a multiple of block_n={bn} and '
                         f'block_k={bk}; got hidden widths {hidden}')
    n_pad, k_pad = _pad_to(n, bm), _pad_to(k0, 16)
    x = jnp.pad(x.astype(w0.dtype), ((0, n_pad - n), (0, k_pad - k0)))  # the input in float32
    w0 = jnp.pad(w0, ((0, k_pad - k0), (0, 0)))
    call = functools.partial(pl.pallas_call, compiler_params=None if interpret else _compiler_params(kernel),
                             interpret=interpret)
    f32 = jnp.float32

    def row_sums_spec():  # [d / bn, N]: this program's column block and rows
        return pl.BlockSpec((None, bm), lambda i, j: (j, i))

    def row_sums_in(d):  # every column block of the previous layer, this program's rows
        return pl.BlockSpec((d // bn, bm), lambda i, j: (0, i))

    def outputs(d, first):  # (the tile's output, its row sums of x and x^2): specs and shapes
        specs = [first[0], row_sums_spec(), row_sums_spec()]
        return dict(out_specs=specs, out_shape=[first[1]] + [jax.ShapeDtypeStruct((d // bn, n_pad), f32)] * 2)

    def activations(d):
        return pl.BlockSpec((bm, bn), lambda i, j: (i, j)), jax.ShapeDtypeStruct((n_pad, d), dtype)

    def layer_specs(d_in):  # x, its row sums, W's column block, then the layer's vectors
        vec_in, vec_out = pl.BlockSpec((d_in,), lambda i, j: (0,)), pl.BlockSpec((bn,), lambda i, j: (j,))
        return ([pl.BlockSpec((bm, d_in), lambda i, j: (i, 0)), row_sums_in(d_in), row_sums_in(d_in),
                 pl.BlockSpec((d_in, bn), lambda i, j: (0, j))]
                + ([vec_in, vec_in, vec_out] if on_input else [vec_out, vec_out]))

    d = w0.shape[1]
    grid = (n_pad // bm, d // bn)
    h, s1, s2 = call(
        functools.partial(_first_kernel, tanh=tanh), grid=grid,
        in_specs=[pl.BlockSpec((bm, k_pad), lambda i, j: (i, 0)), pl.BlockSpec((k_pad, bn), lambda i, j: (0, j)),
                  pl.BlockSpec((bn,), lambda i, j: (j,))],
        **outputs(d, activations(d)), name='fused_mlp_first')(x, w0, b0)
    for layer in later[:-2]:
        d_in, d = layer[0].shape
        h, s1, s2 = call(
            functools.partial(_hidden_kernel, block_k=bk, on_input=on_input, tanh=tanh), grid=(n_pad // bm, d // bn),
            in_specs=layer_specs(d_in),
            **outputs(d, activations(d)), name='fused_mlp_hidden')(h, s1, s2, *layer)
    wo, co, bo = later[-1]
    out = wo.shape[1]
    if len(later) == 1:  # one hidden layer: the output layer reads the first kernel's output
        mean, inv = _stats(jnp.sum(s1, 0)[:, None], jnp.sum(s2, 0)[:, None], d)
        return (inv * (jnp.dot(h.astype(wo.dtype), wo, precision=jax.lax.Precision.HIGHEST) - mean * co) + bo)[:n]
    # the last hidden layer with the output layer's partial products
    layer = later[-2]
    d_in, d = layer[0].shape
    o_pad = _pad_to(out, 16)
    wo_p = jnp.pad(wo, ((0, 0), (0, o_pad - out)))
    p, s1, s2 = call(
        functools.partial(_last_kernel, block_k=bk, on_input=on_input, tanh=tanh), grid=(n_pad // bm, d // bn),
        in_specs=layer_specs(d_in) + [pl.BlockSpec((bn, o_pad), lambda i, j: (j, 0))],
        **outputs(d, (pl.BlockSpec((None, bm, o_pad), lambda i, j: (j, i, 0)),
                      jax.ShapeDtypeStruct((d // bn, n_pad, o_pad), f32))),
        name='fused_mlp_last')(h, s1, s2, *layer, wo_p)
    mean, inv = _stats(jnp.sum(s1, 0)[:, None], jnp.sum(s2, 0)[:, None], d)
    y = inv * (jnp.sum(p, 0)[:, :out] - mean * co) + bo
    return y[:n]


# ----------------------------------------------------------------------------------------
# A networks.GCValue's frozen passes.

FROZEN_KERNELS = ('xla', 'pallas', 'interpret')
"""How the value net's frozen passes run: 'xla', the flax modules; 'pallas', the fused
kernels (a GPU); 'interpret', the fused kernels in Pallas' interpreter (any backend: tests)."""


def triton_widths(hidden_dims) -> bool:
    """Hidden widths the Triton kernels take: powers of two, at least 16 (their tile shapes)."""
    return all(w >= 16 and w & (w - 1) == 0 for w in hidden_dims)


def check_frozen_kernel(frozen_kernel: str, layer_norm: bool = True, hidden_dims=()):
    """Agent configs call this on construction: an unknown choice, fused kernels for a value
    net without LayerNorm (the kernels fold it), or Triton kernels for hidden widths their
    tiles cannot take, is refused before anything compiles."""
    if frozen_kernel not in FROZEN_KERNELS:
        raise ValueError(f'unknown frozen_kernel {frozen_kernel!r}; available: '
                         f'{", ".join(map(repr, FROZEN_KERNELS))}')
    if frozen_kernel != 'xla' and not layer_norm:
        raise ValueError(f"frozen_kernel={frozen_kernel!r} fuses the value net's LayerNorms; "
                         "it needs layer_norm=True (or frozen_kernel='xla')")
    if frozen_kernel == 'pallas' and not triton_widths(hidden_dims):
        raise ValueError(f"frozen_kernel='pallas' needs hidden widths that are powers of two >= 16 (the "
                         f"kernels' tiles); got {tuple(hidden_dims)}: use frozen_kernel='xla'")


class FrozenValue:
    """GCValue's `__call__`, `rep` and `from_rep` for passes no gradient goes through, run as
    the flax modules ('xla') or as the fused kernels ('pallas', 'interpret'). Outputs as the
    module's: values [H, N] and representations [N, rep_dim], float32."""

    def __init__(self, net, frozen_kernel: str = 'xla', kernel: KernelConfig | None = None):
        check_frozen_kernel(frozen_kernel, net.layer_norm, net.hidden_dims)
        self.net, self.mode, self.kernel = net, frozen_kernel, kernel or KernelConfig()

    def _mlp(self, params, x):
        params, x = jax.lax.stop_gradient((params, x))  # the kernels have no derivative rules
        return mlp_forward(params, x, self.net.dtype, self.kernel, interpret=self.mode == 'interpret')

    def rep(self, params, s, g):
        if self.mode == 'xla':
            return self.net.apply({'params': params}, s, g, method=GCValue.rep)
        return LengthNormalize().apply({}, self._mlp(params['goal_rep']['MLP_0'], jnp.concatenate([s, g], axis=-1)))

    def from_rep(self, params, s, z):
        if self.mode == 'xla':
            return self.net.apply({'params': params}, s, z, method=GCValue.from_rep)
        x = jnp.concatenate([s, z.astype(s.dtype)], axis=-1)
        v = jax.vmap(self._mlp, in_axes=(0, None))(params['heads'], x)
        return v[..., 0].astype(_out_dtype(self.net.dtype))

    def __call__(self, params, s, g):
        z = g if self.net.rep_dim is None else self.rep(params, s, g)
        return self.from_rep(params, s, z)
