"""Basic layers as init/apply function pairs over nested-dict parameters (the `stax` style).

Every `*_init(key, ...)` returns a dict of arrays; the matching apply function takes that dict first.
Initialisers (documented once here, used everywhere):
- dense / conv kernels: LeCun-normal style truncated to plain normal with std = gain / sqrt(fan_in)
  (`init="lecun"`, gain 1), Glorot-uniform (`init="xavier"`, as in the transformer references), or zeros;
  biases start at zero.
- layer norm: scale 1, bias 0.
- embeddings: normal with std 0.02 (BERT).
Weight decay is applied to leaves of rank >= 2 only (kernels and embedding tables), see `optim`.
"""
from __future__ import annotations

import functools
import math
from typing import Callable, Sequence

import jax
import jax.numpy as jnp

Params = dict
Activation = Callable[[jax.Array], jax.Array]

# XLA's cheap code generation. An initialiser draws each leaf with its own threefry kernel, so as a program it
# compiles for far longer than it runs: tiny's `perception_init` on a 2-core CPU took 12.9 s to compile at XLA's
# default optimisation level, 4.2 s with these options, 16.0 s run op by op (each draw its own small compile), and
# milliseconds to run. The threefry bits are the same; a float transform of them may differ in the last bit.
CHEAP_CODEGEN = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}

# jax.jit with CHEAP_CODEGEN: for programs that run a few times (tests, initialisers), where compiling dominates.
cheap_jit = functools.partial(jax.jit, compiler_options=CHEAP_CODEGEN)


def init_program(fn: Callable | None = None, *, static_argnames: Sequence[str] = ("cfg",)) -> Callable:
    """`fn` as one jitted program compiled with CHEAP_CODEGEN, `static_argnames` static (the config), for the
    initialisers that take a whole config. Called inside another trace (an enclosing initialiser, eval_shape, a
    jitted step), `fn` itself runs: it becomes part of that program (XLA takes compile options only for a whole
    program)."""
    if fn is None:
        return lambda f: init_program(f, static_argnames=static_argnames)
    jitted = cheap_jit(fn, static_argnames=tuple(static_argnames))

    @functools.wraps(fn)
    def call(*args, **kwargs):
        traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves((args, kwargs)))
        return (fn if traced else jitted)(*args, **kwargs)
    return call


def _kernel(key, shape, fan_in: int, fan_out: int, init: str, gain: float) -> jax.Array:
    if init == "lecun":
        return gain * jax.random.normal(key, shape) / math.sqrt(fan_in)
    if init == "xavier":
        limit = gain * math.sqrt(6.0 / (fan_in + fan_out))
        return jax.random.uniform(key, shape, minval=-limit, maxval=limit)
    if init == "zeros":
        return jnp.zeros(shape)
    raise ValueError(f"init must be 'lecun', 'xavier' or 'zeros', got {init!r}")


# ------------------------------------------------------------------------------------------- precision
# Mixed precision (model.compute_dtype): the model entry points cast the matmul and convolution kernels (leaves
# named 'w' of rank >= 2) to the compute dtype once (`cast_kernels`); the primitives below then cast their
# activation input to the kernel's dtype and accumulate and return float32, so every other operation (biases,
# norms, softmax, the losses) and the parameters, gradients and optimiser state stay float32. float32 leaves
# the parameters and the primitives' arithmetic exactly as without it.
COMPUTE_DTYPES = ("float32", "bfloat16")


def check_compute_dtype(dtype: str) -> None:
    if dtype not in COMPUTE_DTYPES:
        raise ValueError(f"model.compute_dtype must be one of {COMPUTE_DTYPES}, got {dtype!r}")


def cast_kernels(params: Params, dtype: str) -> Params:
    """params with every floating leaf named 'w' of rank >= 2 cast to `dtype` (one of COMPUTE_DTYPES); the
    identity for float32. Differentiable: the gradient reaches the float32 leaves as float32."""
    check_compute_dtype(dtype)
    if dtype == "float32":
        return params
    target = jnp.dtype(dtype)

    def cast(path, x):
        named_w = bool(path) and getattr(path[-1], "key", None) == "w"
        floating = jnp.issubdtype(x.dtype, jnp.floating) and x.dtype != target
        return x.astype(target) if named_w and floating and x.ndim >= 2 else x
    return jax.tree_util.tree_map_with_path(cast, params)


def _low(dtype) -> bool:
    return jnp.dtype(dtype).itemsize < 4 and jnp.issubdtype(dtype, jnp.floating)


def mixed_einsum(spec: str, a: jax.Array, b: jax.Array, dtype) -> jax.Array:
    """einsum(spec, a, b) with both operands in `dtype` and float32 accumulation and result when `dtype` is a
    16-bit float; the plain einsum otherwise."""
    if _low(dtype):
        return jnp.einsum(spec, a.astype(dtype), b.astype(dtype), preferred_element_type=jnp.float32)
    return jnp.einsum(spec, a, b)


def kernel_einsum(spec: str, x: jax.Array, w: jax.Array) -> jax.Array:
    """einsum of an activation with a kernel, in the kernel's dtype (`cast_kernels`), accumulated in float32."""
    return mixed_einsum(spec, x, w, w.dtype)


def matmul(x: jax.Array, w: jax.Array) -> jax.Array:
    """x (..., d_in) @ w (d_in, d_out) in w's dtype, accumulated in float32 (`kernel_einsum`)."""
    if _low(w.dtype):
        return jnp.matmul(x.astype(w.dtype), w, preferred_element_type=jnp.float32)
    return x @ w


# ----------------------------------------------------------------------------------------------- dense
def dense_init(key, d_in: int, d_out: int, *, init: str = "lecun", gain: float = 1.0, bias: bool = True) -> Params:
    """Kernel (d_in, d_out) and bias (d_out,)."""
    p = {"w": _kernel(key, (d_in, d_out), d_in, d_out, init, gain)}
    if bias:
        p["b"] = jnp.zeros((d_out,))
    return p


def dense(params: Params, x: jax.Array) -> jax.Array:
    """(..., d_in) -> (..., d_out)."""
    y = matmul(x, params["w"])
    return y + params["b"] if "b" in params else y


# ------------------------------------------------------------------------------------------ layer norm
def layer_norm_init(d: int) -> Params:
    return {"scale": jnp.ones((d,)), "bias": jnp.zeros((d,))}


def layer_norm(params: Params, x: jax.Array, eps: float = 1e-5) -> jax.Array:
    """Normalise over the last axis (..., d)."""
    mean = x.mean(-1, keepdims=True)
    var = ((x - mean) ** 2).mean(-1, keepdims=True)
    return (x - mean) * jax.lax.rsqrt(var + eps) * params["scale"] + params["bias"]


# ------------------------------------------------------------------------------------------------ mlp
def mlp_init(key, sizes: Sequence[int], *, init: str = "lecun") -> Params:
    """sizes = (d_in, h_1, ..., d_out): len(sizes) - 1 dense layers named l0, l1, ..."""
    if len(sizes) < 2:
        raise ValueError(f"mlp sizes needs at least (d_in, d_out), got {tuple(sizes)}")
    keys = jax.random.split(key, len(sizes) - 1)
    return {f"l{i}": dense_init(k, a, b, init=init) for i, (k, a, b) in enumerate(zip(keys, sizes[:-1], sizes[1:]))}


def mlp(params: Params, x: jax.Array, act: Activation = jax.nn.relu) -> jax.Array:
    """Dense layers with `act` between them (none after the last). (..., d_in) -> (..., d_out)."""
    n = len(params)
    for i in range(n):
        x = dense(params[f"l{i}"], x)
        if i < n - 1:
            x = act(x)
    return x


# ------------------------------------------------------------------------------------------ embedding
def embedding_init(key, vocab: int, d: int, std: float = 0.02) -> Params:
    return {"table": std * jax.random.normal(key, (vocab, d))}


def embedding(params: Params, ids: jax.Array) -> jax.Array:
    """Integer ids (...) -> (..., d)."""
    return jnp.take(params["table"], ids, axis=0)


# -------------------------------------------------------------------------------------------- dropout
def split_key(key, n: int) -> tuple:
    """n keys from `key`, or n Nones when there is no key (a deterministic run: every `dropout` then takes None).
    The one way p3nav_jax splits an optional key, so that a call with key=None needs no branch of its own."""
    return (None,) * n if key is None else tuple(jax.random.split(key, n))


def dropout(key, x: jax.Array, rate: float, deterministic: bool) -> jax.Array:
    """Inverted dropout; identity when deterministic or rate == 0 (then `key` may be None)."""
    if deterministic or rate == 0.0:
        return x
    if not 0.0 <= rate < 1.0:
        raise ValueError(f"dropout rate must be in [0, 1), got {rate}")
    keep = jax.random.bernoulli(key, 1.0 - rate, x.shape)
    return jnp.where(keep, x / (1.0 - rate), 0.0)


# ---------------------------------------------------------------------------------------- convolution
_DIMS = ("NHWC", "HWIO", "NHWC")
# How the convolutions compute (model.conv_impl): "im2col" = shifted slices and one matmul, "lax" = XLA's
# convolution ops. Same function (float64-identical values and gradients, tested); they differ in speed. Why im2col
# is the default: XLA's CPU backend computes the KERNEL gradient of a convolution at about 1 GFLOP/s, and inside a
# `lax.scan` body (every training step scans its planning steps) slower still: the `paper` backbone's forward +
# backward at batch 12 takes 2.2 s on its own but 133 s inside a one-step scan, against 1.3 s as im2col matmuls
# (2-core CPU), and those kernel gradients were 84 of the 140 s of a one-step `paper` pretraining iteration.
# On a GPU (cuDNN) the lax ops may be the faster; `python -m experiments.bench perception --conv-impls
# im2col,lax` measures both.
CONV_IMPLS = ("im2col", "lax")


def _as_kernel(x: jax.Array, w: jax.Array) -> jax.Array:
    """x cast to a 16-bit kernel's dtype (XLA's convolutions take one operand dtype); unchanged otherwise."""
    return x.astype(w.dtype) if _low(w.dtype) else x


def _acc(w: jax.Array):
    """The convolutions' accumulation / result dtype: float32 for a 16-bit kernel, XLA's default otherwise."""
    return jnp.float32 if _low(w.dtype) else None


def _check_conv(impl: str, padding: str):
    if impl not in CONV_IMPLS:
        raise ValueError(f"convolution impl must be one of {CONV_IMPLS}, got {impl!r}")
    if padding not in ("SAME", "VALID"):
        raise ValueError(f"padding must be 'SAME' or 'VALID', got {padding!r}")


def _correlate(xp: jax.Array, w: jax.Array, out_hw: tuple[int, int], stride: int) -> jax.Array:
    """Cross-correlation of an already padded xp (N, Hp, Wp, Ci) with w (kh, kw, Ci, Co) at `stride`, output
    (N, oh, ow, Co): kh*kw strided slices concatenated on channels and one matmul (im2col), so both gradients
    are matmuls too."""
    kh, kw, ci, co = w.shape
    (oh, ow), s = out_hw, stride
    cols = jnp.concatenate([xp[:, i:i + (oh - 1) * s + 1:s, j:j + (ow - 1) * s + 1:s]
                            for i in range(kh) for j in range(kw)], -1)
    return kernel_einsum("nhwk,ko->nhwo", cols, w.reshape(kh * kw * ci, co))


def conv2d_init(key, kh: int, kw: int, c_in: int, c_out: int, *, init: str = "lecun", gain: float = 1.0) -> Params:
    """Kernel (kh, kw, c_in, c_out), bias (c_out,)."""
    fan_in, fan_out = kh * kw * c_in, kh * kw * c_out
    return {"w": _kernel(key, (kh, kw, c_in, c_out), fan_in, fan_out, init, gain), "b": jnp.zeros((c_out,))}


def conv2d(params: Params, x: jax.Array, stride: int = 1, padding: str = "SAME", impl: str = "im2col") -> jax.Array:
    """(N, H, W, C_in) -> (N, H', W', C_out): cross-correlation, H' = ceil(H / stride) with SAME padding (XLA's:
    total max((H' - 1) * stride + kh - H, 0), the smaller half first), (H - kh) // stride + 1 with VALID.
    impl: see CONV_IMPLS."""
    _check_conv(impl, padding)
    w = params["w"]
    if impl == "lax":
        return jax.lax.conv_general_dilated(_as_kernel(x, w), w, (stride, stride), padding, dimension_numbers=_DIMS,
                                            preferred_element_type=_acc(w)) + params["b"]
    (kh, kw), (h, wd) = w.shape[:2], x.shape[1:3]
    if padding == "SAME":
        oh, ow = -(-h // stride), -(-wd // stride)
        ph, pw = max((oh - 1) * stride + kh - h, 0), max((ow - 1) * stride + kw - wd, 0)
        x = jnp.pad(x, ((0, 0), (ph // 2, ph - ph // 2), (pw // 2, pw - pw // 2), (0, 0)))
    else:
        oh, ow = (h - kh) // stride + 1, (wd - kw) // stride + 1
        if oh < 1 or ow < 1:
            raise ValueError(f"VALID convolution: kernel ({kh}, {kw}) larger than the input ({h}, {wd})")
    return _correlate(x, w, (oh, ow), stride) + params["b"]


def conv_transpose2d_init(key, kh: int, kw: int, c_in: int, c_out: int, *, init: str = "lecun") -> Params:
    """Kernel (kh, kw, c_in, c_out) in the forward (scatter) orientation, bias (c_out,)."""
    return conv2d_init(key, kh, kw, c_in, c_out, init=init)


def conv_transpose2d(params: Params, x: jax.Array, stride: int = 2, padding: str = "SAME",
                     impl: str = "im2col") -> jax.Array:
    """(N, H, W, C_in) -> (N, H*stride, W*stride, C_out) with SAME padding (upsampling).

    Scatter form, per spatial axis: y[i*s + a - c] += x[i] @ w[a], outputs outside the result dropped,
    with c = max(k - s, 0) // 2 for SAME (the adjoint of `conv2d(., stride=s, padding="SAME")` with
    kernel w.transpose(0, 1, 3, 2)); VALID keeps everything (c = 0, size H*s + max(k - s, 0)).

    impl "lax": `lax.conv_transpose` (which correlates the dilated input with the kernel as given, hence the flip).
    impl "im2col": sub-pixel form. With a = s*q + r (the kernel zero-padded to m = ceil(k / s) taps per phase r),
    the uncropped output row j*s + r is sum_q x[j - q] @ w[s*q + r], so ONE stride-1 correlation of the input
    (padded by m - 1) with the phase-regrouped, flipped kernel yields all s*s phases as channels, and a
    depth-to-space interleaves them; the correlation is `_correlate` (the `paper` waypoint heatmap head: forward +
    backward 0.2 s against 4.3 s through lax on the CPU, `python -m experiments.bench upsample`).
    """
    _check_conv(impl, padding)
    w = params["w"]
    if impl == "lax":
        return jax.lax.conv_transpose(_as_kernel(x, w), w[::-1, ::-1], (stride, stride), padding,
                                      dimension_numbers=_DIMS, preferred_element_type=_acc(w)) + params["b"]
    kh, kw, ci, co = w.shape
    s = stride
    mh, mw = -(-kh // s), -(-kw // s)
    w = jnp.pad(w, ((0, mh * s - kh), (0, mw * s - kw), (0, 0), (0, 0)))
    k = w.reshape(mh, s, mw, s, ci, co)[::-1, :, ::-1]                       # (q, r, q, r, ci, co), q flipped
    k = k.transpose(0, 2, 4, 1, 3, 5).reshape(mh, mw, ci, s * s * co)
    n, h, wd = x.shape[:3]
    zh, zw = h + mh - 1, wd + mw - 1
    xp = jnp.pad(x, ((0, 0), (mh - 1, mh - 1), (mw - 1, mw - 1), (0, 0)))
    z = _correlate(xp, k, (zh, zw), 1)
    y = z.reshape(n, zh, zw, s, s, co).transpose(0, 1, 3, 2, 4, 5).reshape(n, zh * s, zw * s, co)
    if padding == "SAME":
        (ch, cw), (oh, ow) = (max(kh - s, 0) // 2, max(kw - s, 0) // 2), (h * s, wd * s)
    else:
        (ch, cw), (oh, ow) = (0, 0), (h * s + max(kh - s, 0), wd * s + max(kw - s, 0))
    return y[:, ch:ch + oh, cw:cw + ow] + params["b"]


# ------------------------------------------------------------------------------------------ layer stacks
def scan_layers(layer_fn: Callable, per_layer: Sequence, x):
    """x -> layer_fn(per_layer[n - 1], ... layer_fn(per_layer[0], x)) as ONE `lax.scan` over the stacked
    per-layer inputs (a layer's parameters, its dropout keys or noise; the same tree structure and shapes for
    every layer), so the compiled program holds one layer body instead of n.

    Why: XLA's compile time grows with the program, and compile time is what a short GPU run waits for (with
    default XLA flags an H100 had not finished compiling the `paper` pretraining step after 270 s). Scanning its
    26 layers takes the program from 108k to 99k StableHLO lines (CPU compile 95 s -> 86.5 s). The parameter trees stay
    {'l0', 'l1', ...} (checkpoints, MiniLM weight loading); the stacking is
    one concatenation per leaf inside the program and its gradient one slice. A single layer is applied
    directly (no scan), so one-layer stacks compile exactly as before."""
    if len(per_layer) == 0:
        return x
    if len(per_layer) == 1:
        return layer_fn(per_layer[0], x)
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *per_layer)
    return jax.lax.scan(lambda h, p: (layer_fn(p, h), None), x, stacked)[0]


def scan_layers_aux(layer_fn: Callable, per_layer: Sequence, x):
    """`scan_layers` for a layer_fn(p, x) -> (x, aux) that also returns something per layer: -> (x, aux of every
    layer stacked on a leading axis (n, ...)). x goes through the same ops as in `scan_layers` (one scan, a single
    layer applied directly). per_layer must not be empty."""
    if len(per_layer) == 0:
        raise ValueError("scan_layers_aux: no layers (nothing to return per layer)")
    if len(per_layer) == 1:
        x, aux = layer_fn(per_layer[0], x)
        return x, jax.tree_util.tree_map(lambda a: a[None], aux)
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *per_layer)
    return jax.lax.scan(lambda h, p: layer_fn(p, h), x, stacked)
