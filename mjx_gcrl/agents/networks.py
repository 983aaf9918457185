"""Small generic flax modules shared by the agents (OGBench-style MLPs, ensembles, actors).

Every module has a `dtype` field: the compute dtype of its matmuls and layer norms
(e.g. bfloat16). Parameters always stay float32. An MLP's ends stay float32 whatever the
compute dtype: the first layer reads the input in float32, and the output layer (an MLP
without a final activation, or an actor's mean layer) accumulates and returns float32, both
at full matmul precision. In bfloat16 a maze position of 20-40 would round to 0.125-0.25
(the point moves at most 0.2 a step) and a value of 64-128 to 0.5, coarser than the one-step
advantages AWR weighs; those two small matmuls cost little in float32. Only the hidden
activations are rounded to `dtype`.
"""

from __future__ import annotations

import math
from typing import Any, Optional, Sequence

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp

Dtype = Any


def _out_dtype(dtype):
    # bfloat16 compute -> float32 outputs; float64 (tests under x64) stays float64.
    return jnp.promote_types(dtype, jnp.float32)


END_PRECISION = jax.lax.Precision.HIGHEST
"""The precision of an MLP's first and output layers (full float32: no TF32 on a GPU)."""


def default_init(scale: float = 1.0):
    return nn.initializers.variance_scaling(scale, 'fan_avg', 'uniform')


def ensemblize(cls, num: int, in_axes=None, out_axes=0):
    """`num` independent copies of `cls` stacked on a leading axis (params split per copy)."""
    return nn.vmap(cls, variable_axes={'params': 0}, split_rngs={'params': True},
                   in_axes=in_axes, out_axes=out_axes, axis_size=num)


FOLD_NORMS = ('none', 'weights', 'output')
"""How an MLP's LayerNorm shares its work with the Dense after it (`MLP.fold_norm`)."""


def check_fold_norm(fold_norm: str) -> None:
    """Agent configs call this on construction: an unknown fold is refused before anything compiles."""
    if fold_norm not in FOLD_NORMS:
        raise ValueError(f'unknown fold_norm {fold_norm!r}; available: {", ".join(map(repr, FOLD_NORMS))}')


class LayerNorm(nn.Module):
    """A LayerNorm that leaves part of its work to the Dense after it (`MLP.fold_norm`).

    The statistics are accumulated in float32 (mean and E[x^2] of the float32-cast input,
    as flax's fast variance). `fold='weights'` returns (x_hat, (scale, bias)): the
    normalised input (normalised in float32, returned in `dtype`) without the affine step,
    which the next layer applies to its weights instead (`Dense(x_hat, pre=...)`).
    `fold='output'` returns (x, (scale, bias, mean, inv)): the input itself, with the
    normalisation also left to the next layer, which applies it to its matmul's output.
    The parameters are flax's LayerNorm's ('scale', 'bias', float32).
    """

    epsilon: float = 1e-6
    dtype: Dtype = jnp.float32
    fold: str = 'weights'

    @nn.compact
    def __call__(self, x):
        d = x.shape[-1]
        scale = self.param('scale', nn.initializers.ones, (d,), jnp.float32)
        bias = self.param('bias', nn.initializers.zeros, (d,), jnp.float32)
        acc = jnp.promote_types(x.dtype, jnp.float32)
        xa = x.astype(acc)
        mean = jnp.mean(xa, axis=-1, keepdims=True)
        var = jnp.maximum(jnp.mean(xa * xa, axis=-1, keepdims=True) - mean * mean, 0.0)
        inv = jax.lax.rsqrt(var + self.epsilon)
        if self.fold == 'output':
            return x.astype(self.dtype), (scale, bias, mean, inv)
        if self.fold == 'weights':
            return ((xa - mean) * inv).astype(self.dtype), (scale, bias)
        raise ValueError(f"LayerNorm.fold must be 'weights' or 'output', got {self.fold!r}")


class Dense(nn.Module):
    """`flax.linen.Dense`'s parameters ('kernel' [in, out], 'bias' [out], float32, the same
    initialisation and module name) and function, plus an optional LayerNorm step on its
    input folded into the layer (`MLP(fold_norm=...)`):

    - `pre=(scale, shift)`: returns (x * scale + shift) @ W + b, computed as
      x @ (scale[:, None] * W) + (shift @ W + b). The LayerNorm never multiplies its
      full-size output by the scale, and the scale's and shift's gradients come from the
      kernel's [in, out] gradient instead of column sums over the batch (reductions a GPU
      runs at a fraction of its memory bandwidth, in every pass of a second-order backward).
    - `pre=(scale, shift, mean, inv)` (x not yet normalised; mean and inv per row): returns
      ((x - mean) * inv * scale + shift) @ W + b, computed as
      inv * (x @ W' - mean * 1^T W') + (shift @ W + b) with W' = scale[:, None] * W, in
      float32 after the matmul: the normalised tensor is never written, and the
      normalisation runs in the elementwise pass that reads the matmul's output anyway.
    """

    features: int
    dtype: Dtype = jnp.float32
    precision: Any = None

    @nn.compact
    def __call__(self, x, pre=None):
        kernel = self.param('kernel', default_init(), (x.shape[-1], self.features), jnp.float32)
        bias = self.param('bias', nn.initializers.zeros, (self.features,), jnp.float32)
        stats = None
        if pre is not None:
            scale, shift, *stats = pre
            bias = bias + shift @ kernel
            kernel = scale[:, None] * kernel
        dt = self.dtype
        y = jax.lax.dot_general(x.astype(dt), kernel.astype(dt), (((x.ndim - 1,), (0,)), ((), ())),
                                precision=self.precision)
        if stats:
            mean, inv = stats
            acc = jnp.promote_types(dt, jnp.float32)
            return ((y.astype(acc) - mean * jnp.sum(kernel, axis=0)) * inv + bias).astype(dt)
        return y + bias.astype(dt)


class MLP(nn.Module):
    """Dense -> GELU -> LayerNorm per hidden layer; `hidden_dims` includes the output size.

    The first Dense reads the input in float32 and, without `activate_final`, the last one
    returns float32 (module docstring); the hidden activations are in `dtype`.

    `fold_norm`: a LayerNorm followed by a Dense leaves part of its work to that Dense
    (`Dense(pre=...)`): 'weights', its scale and shift, applied to the weights; 'output',
    its normalisation as well, applied to the matmul's output; 'none': flax's order. The
    same function and parameters either way (float32 results agree to rounding), with fewer
    full-size passes over the activations."""

    hidden_dims: Sequence[int]
    activate_final: bool = False
    layer_norm: bool = False
    dtype: Dtype = jnp.float32
    fold_norm: str = 'none'

    @nn.compact
    def __call__(self, x):
        pre = None  # what a folded LayerNorm leaves to the next Dense: (scale, shift[, mean, inv])
        n = len(self.hidden_dims)
        for i, size in enumerate(self.hidden_dims):
            end = i == 0 or (i + 1 == n and not self.activate_final)
            dt, precision = (_out_dtype(self.dtype), END_PRECISION) if end else (self.dtype, None)
            if pre is None:
                x = nn.Dense(size, kernel_init=default_init(), dtype=dt, param_dtype=jnp.float32,
                             precision=precision)(x)
            else:
                x, pre = Dense(size, dtype=dt, precision=precision)(x, pre), None
            if i + 1 < n or self.activate_final:
                x = nn.gelu(x.astype(self.dtype))
                if self.layer_norm and self.fold_norm != 'none' and i + 1 < n:
                    x, pre = LayerNorm(dtype=self.dtype, fold=self.fold_norm)(x)
                elif self.layer_norm:
                    x = nn.LayerNorm(dtype=self.dtype, param_dtype=jnp.float32)(x)
        return x


class LengthNormalize(nn.Module):
    """Project onto the sphere of radius sqrt(dim) (computed in at least float32)."""

    @nn.compact
    def __call__(self, x):
        x = x.astype(_out_dtype(x.dtype))
        return x / jnp.linalg.norm(x, axis=-1, keepdims=True) * math.sqrt(x.shape[-1])


class GoalRep(nn.Module):
    """phi(x): MLP to `rep_dim`, then length-normalised. HIQL feeds it concat(s, g)."""

    hidden_dims: Sequence[int]
    rep_dim: int
    layer_norm: bool = True
    dtype: Dtype = jnp.float32
    fold_norm: str = 'none'

    @nn.compact
    def __call__(self, x):
        x = MLP((*self.hidden_dims, self.rep_dim), activate_final=False, layer_norm=self.layer_norm,
                dtype=self.dtype, fold_norm=self.fold_norm)(x)
        return LengthNormalize()(x)


class GCValue(nn.Module):
    """Ensemble of value heads V_h(s, z) with z = phi([s; g]) if `rep_dim` is set, else z = g.

    `__call__(s, g)` returns [num_heads, ...] (at least float32); `rep(s, g)` returns phi([s; g]).
    With a representation, the MLP of phi uses `hidden_dims` too (as OGBench's HIQL).
    """

    hidden_dims: Sequence[int]
    rep_dim: Optional[int] = None
    num_heads: int = 2
    layer_norm: bool = True
    dtype: Dtype = jnp.float32
    fold_norm: str = 'none'

    def setup(self):
        if self.rep_dim is not None:
            self.goal_rep = GoalRep(self.hidden_dims, self.rep_dim, layer_norm=self.layer_norm, dtype=self.dtype,
                                    fold_norm=self.fold_norm)
        # Each head reads its own copy of the input (in_axes=0): the same values as one shared
        # input, and the input gradient of every head comes out of one reverse pass.
        heads = ensemblize(MLP, self.num_heads, in_axes=0)
        self.heads = heads((*self.hidden_dims, 1), activate_final=False, layer_norm=self.layer_norm,
                           dtype=self.dtype, fold_norm=self.fold_norm)

    def rep(self, observations, goals):
        return self.goal_rep(jnp.concatenate([observations, goals], axis=-1))

    def head_inputs(self, observations, z):
        """concat(s, z) as one copy per head: [num_heads, ..., d + dim z]."""
        x = jnp.concatenate([observations, z.astype(observations.dtype)], axis=-1)
        return jnp.broadcast_to(x, (self.num_heads, *x.shape))

    def heads_on(self, inputs):
        """V_h of per-head inputs [num_heads, ..., D] (as `head_inputs` makes): [num_heads, ...]."""
        return self.heads(inputs)[..., 0].astype(_out_dtype(self.dtype))

    def from_rep(self, observations, z):
        """The heads on concat(s, z) for a given goal input z (phi([s; g]), or g without phi)."""
        return self.heads_on(self.head_inputs(observations, z))

    def __call__(self, observations, goals):
        z = goals if self.rep_dim is None else self.rep(observations, goals)
        return self.from_rep(observations, z)


def value_and_state_gradients(net: GCValue, params, observations, goals):
    """(V_h(s, g) [H, B], grad_s V_h(s, g) [H, B, d]) of a GCValue, by reverse passes without waste.

    `jax.jacrev` over the H heads would send each head's one-hot cotangent through all H
    heads. Here each head reads its own copy of concat(s, phi([s; g])), so one reverse pass
    with cotangent 1 gives every head's input gradient; phi then runs one reverse pass per
    head (its input gradient differs per head). Same result as `jax.jacrev`.
    """
    def apply(method, *args):
        return net.apply({'params': params}, *args, method=method)

    if net.rep_dim is None:
        z, rep_vjp = goals, None
    else:
        z, rep_vjp = jax.vjp(lambda s: apply(GCValue.rep, s, goals), observations)
    v, heads_vjp = jax.vjp(lambda x: apply(GCValue.heads_on, x), apply(GCValue.head_inputs, observations, z))
    (dx,) = heads_vjp(jnp.ones_like(v))
    d = observations.shape[-1]
    grads = dx[..., :d].astype(observations.dtype)
    if rep_vjp is not None:
        grads = grads + jax.vmap(lambda c: rep_vjp(c.astype(z.dtype))[0])(dx[..., d:])
    return v, grads


class Gaussian(flax.struct.PyTreeNode):
    """Diagonal Gaussian over the last axis."""

    mean: jnp.ndarray
    log_std: jnp.ndarray

    def log_prob(self, x):
        z = (x - self.mean) * jnp.exp(-self.log_std)
        return jnp.sum(-0.5 * z * z - self.log_std - 0.5 * math.log(2 * math.pi), axis=-1)

    def mode(self):
        return self.mean

    def sample(self, key, temperature=1.0):
        """mean + temperature * std * eps; temperature 0 gives the mode (key may then be None).
        A Python 0 draws no noise at all: evaluation rollouts then generate no random
        numbers for the policy (mean + 0 * std * eps is the mean exactly)."""
        if key is None or (isinstance(temperature, (int, float)) and temperature == 0):
            return self.mean
        eps = jax.random.normal(key, self.mean.shape, self.mean.dtype)
        return self.mean + temperature * jnp.exp(self.log_std) * eps


class GCActor(nn.Module):
    """Gaussian actor with constant std 1 (log_std = 0): mean = Dense(MLP(x)).

    `__call__(x)` takes the already assembled input (e.g. concat(s, g)) and returns a
    `Gaussian`. The output layer uses a 1e-2 init scale, as OGBench's.
    """

    hidden_dims: Sequence[int]
    action_dim: int
    layer_norm: bool = False
    final_init_scale: float = 1e-2
    dtype: Dtype = jnp.float32
    fold_norm: str = 'none'

    @nn.compact
    def __call__(self, x):
        h = MLP(self.hidden_dims, activate_final=True, layer_norm=self.layer_norm, dtype=self.dtype,
                fold_norm=self.fold_norm)(x)
        mean = nn.Dense(self.action_dim, kernel_init=default_init(self.final_init_scale),
                        dtype=_out_dtype(self.dtype), param_dtype=jnp.float32, precision=END_PRECISION)(h)
        return Gaussian(mean=mean, log_std=jnp.zeros_like(mean))
