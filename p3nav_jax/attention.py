"""Multi-head attention and post-norm transformer layers as init/apply function pairs.

Parameter layout (nested dicts, names chosen to map one-to-one onto BERT / MiniLM checkpoints):
- mha:     {'q', 'k', 'v', 'o'}, each a `layers.dense` dict {'w': (d_in, d_model), 'b': (d_model,)}
- ffn:     {'l0': dense (d_model, d_ff), 'l1': dense (d_ff, d_model)} (the `layers.mlp` naming)
- encoder: {'attn': mha, 'ln1', 'ffn', 'ln2'}
- decoder: {'self_attn': mha, 'ln1', 'cross_attn': mha, 'ln2', 'ffn', 'ln3'}
All kernels use Xavier (Glorot) uniform init and zero biases, as the DETR / Deformable DETR transformers
do (`_reset_parameters` applies xavier_uniform_ to every matrix).

Masking semantics (all of `mha`, `encoder_layer`, `decoder_layer`):
- `key_mask` (..., Lk) bool, True = attend. Masked logits are replaced by a large negative finite number
  and their softmax weights are then multiplied by the mask, so masked keys get weight exactly 0 and
  their contents can never reach the output.
- A query whose keys are ALL masked gets an attention output of exactly zero before the output
  projection (so `mha` returns the output-projection bias there), never NaN; its gradients are finite.
- `bias` is added to the logits per head, (..., n_heads, Lq, Lk) or anything broadcastable to it
  (graph distance biases, causal masks as large negative values). Use finite values: a large negative
  bias acts like masking that key, but only `key_mask` gives the exact-zero all-masked behaviour.

The key-projection bias 'k.b' has no effect on any output (it shifts every logit of a query by the
same amount, which softmax ignores), so its gradient is always zero; it is kept so that BERT-style
checkpoints load without renaming.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .layers import (Params, dense, dense_init, dropout as _dropout, layer_norm, layer_norm_init, mixed_einsum,
                     split_key)

# Large but finite: exp(NEG - max) underflows to exactly 0 in float32, and NEG - NEG = 0 stays finite
# for rows whose keys are all masked (no inf - inf = NaN).
_NEG = -1e30


def _check_heads(d_model: int, n_heads: int) -> int:
    if n_heads < 1 or d_model % n_heads:
        raise ValueError(f"n_heads must be a positive divisor of d_model={d_model}, got n_heads={n_heads}")
    return d_model // n_heads


def _need_key(key, dropout: float, deterministic: bool, n: int):
    """`n` dropout keys, or Nones when dropout is off."""
    if deterministic or dropout == 0.0:
        return (None,) * n
    if key is None:
        raise ValueError("key must be a jax.random key when dropout > 0 and deterministic=False")
    return split_key(key, n)


# -------------------------------------------------------------------------------------- attention
def mha_init(key, d_model: int, n_heads: int, d_kv: int | None = None) -> Params:
    """q/o projections (d_model -> d_model), k/v projections (d_kv -> d_model); d_kv defaults to d_model."""
    _check_heads(d_model, n_heads)
    d_kv = d_model if d_kv is None else d_kv
    kq, kk, kv, ko = jax.random.split(key, 4)
    return {
        "q": dense_init(kq, d_model, d_model, init="xavier"),
        "k": dense_init(kk, d_kv, d_model, init="xavier"),
        "v": dense_init(kv, d_kv, d_model, init="xavier"),
        "o": dense_init(ko, d_model, d_model, init="xavier"),
    }


def _split_heads(x: jax.Array, n_heads: int) -> jax.Array:
    """(..., L, d_model) -> (..., L, n_heads, d_head)."""
    return x.reshape(*x.shape[:-1], n_heads, x.shape[-1] // n_heads)


def mha(params: Params, q: jax.Array, kv: jax.Array, n_heads: int, key_mask: jax.Array | None = None,
        bias: jax.Array | None = None, *, key=None, dropout: float = 0.0, deterministic: bool = True,
        return_weights: bool = False):
    """Scaled dot-product multi-head attention of queries `q` over keys/values `kv`.

    q (..., Lq, d_model); kv (..., Lk, d_kv); key_mask (..., Lk) bool, True = attend; bias additive
    logits broadcastable to (..., n_heads, Lq, Lk). Leading dims of q, kv, key_mask and bias broadcast.
    Dropout (BERT: on the attention probabilities) needs `key` when active. Returns (..., Lq, d_model);
    with return_weights also the attention probabilities (..., n_heads, Lq, Lk) before dropout (each row sums to 1
    over the unmasked keys, exactly 0 on masked ones; an all-masked row is all 0), the very values the output was
    computed from (the output itself is computed as without the flag).
    See the module docstring for the masking guarantees.
    """
    d_model = params["q"]["w"].shape[1]
    d_head = _check_heads(d_model, n_heads)
    if q.shape[-1] != params["q"]["w"].shape[0]:
        raise ValueError(f"q must be (..., Lq, {params['q']['w'].shape[0]}), got {q.shape}")
    if kv.shape[-1] != params["k"]["w"].shape[0]:
        raise ValueError(f"kv must be (..., Lk, {params['k']['w'].shape[0]}), got {kv.shape}")
    if key_mask is not None and key_mask.shape[-1] != kv.shape[-2]:
        raise ValueError(f"key_mask must be (..., Lk={kv.shape[-2]}), got {key_mask.shape}")
    (k_drop,) = _need_key(key, dropout, deterministic, 1)

    qh = _split_heads(dense(params["q"], q), n_heads) * (d_head ** -0.5)   # (..., Lq, H, dh)
    kh = _split_heads(dense(params["k"], kv), n_heads)                      # (..., Lk, H, dh)
    vh = _split_heads(dense(params["v"], kv), n_heads)                      # (..., Lk, H, dh)

    # Softmax in at least float32 whatever the activation dtype (bf16 logits lose the masking margin).
    f32 = jnp.promote_types(qh.dtype, jnp.float32)
    cdt = params["q"]["w"].dtype                                            # compute dtype (layers.cast_kernels)
    logits = mixed_einsum("...qhd,...khd->...hqk", qh, kh, cdt).astype(f32)  # (..., H, Lq, Lk)
    if bias is not None:
        # Clamp so that a -inf bias cannot create an all -inf row (softmax of that is NaN).
        logits = jnp.maximum(logits + bias.astype(f32), _NEG)
    if key_mask is not None:
        m = key_mask[..., None, None, :].astype(bool)                       # (..., 1, 1, Lk)
        logits = jnp.where(m, logits, _NEG)
        # For a row with some valid key the masked weights are already exactly 0; for an all-masked
        # row softmax is uniform and this product makes it exactly 0.
        probs = jax.nn.softmax(logits, axis=-1) * m
    else:
        probs = jax.nn.softmax(logits, axis=-1)
    weights = probs
    probs = _dropout(k_drop, probs, dropout, deterministic)

    out = mixed_einsum("...hqk,...khd->...qhd", probs.astype(vh.dtype), vh, cdt)   # (..., Lq, H, dh)
    out = dense(params["o"], out.reshape(*out.shape[:-2], d_model))
    return (out, weights) if return_weights else out


def self_attention(params: Params, x: jax.Array, n_heads: int, key_mask: jax.Array | None = None,
                   bias: jax.Array | None = None, **kw) -> jax.Array:
    """`mha(params, x, x, ...)`: x (..., L, d_model) -> (..., L, d_model)."""
    return mha(params, x, x, n_heads, key_mask, bias, **kw)


# -------------------------------------------------------------------------------------------- ffn
def ffn_init(key, d_model: int, d_ff: int) -> Params:
    """Position-wise feed-forward: dense d_model -> d_ff, activation, dense d_ff -> d_model."""
    k0, k1 = jax.random.split(key)
    return {"l0": dense_init(k0, d_model, d_ff, init="xavier"), "l1": dense_init(k1, d_ff, d_model, init="xavier")}


def ffn(params: Params, x: jax.Array, act=lambda h: jax.nn.gelu(h, approximate=False)) -> jax.Array:
    """(..., d_model) -> (..., d_model). Default activation: exact (erf) GELU, as in BERT."""
    return dense(params["l1"], act(dense(params["l0"], x)))


# -------------------------------------------------------------------------------- transformer layers
def _ln_init(d_model: int, n: int) -> Params:
    return {f"ln{i}": layer_norm_init(d_model) for i in range(1, n + 1)}


def encoder_layer_init(key, d_model: int, n_heads: int, d_ff: int) -> Params:
    ka, kf = jax.random.split(key)
    return {"attn": mha_init(ka, d_model, n_heads), "ffn": ffn_init(kf, d_model, d_ff), **_ln_init(d_model, 2)}


def encoder_layer(params: Params, x: jax.Array, n_heads: int, key_mask: jax.Array | None = None,
                  bias: jax.Array | None = None, *, key=None, dropout: float = 0.0, deterministic: bool = True,
                  ln_eps: float = 1e-5) -> jax.Array:
    """Post-norm (BERT) layer: x = LN(x + MHA(x)); x = LN(x + FFN(x)). x (..., L, d_model) -> same.

    Dropout as in BERT: on attention probabilities and on each sub-layer's output before the residual.
    `ln_eps`: 1e-5 by default; BERT / MiniLM checkpoints use 1e-12.
    """
    k_att, k_res1, k_res2 = _need_key(key, dropout, deterministic, 3)
    drop = dict(dropout=dropout, deterministic=deterministic)
    h = mha(params["attn"], x, x, n_heads, key_mask, bias, key=k_att, **drop)
    x = layer_norm(params["ln1"], x + _dropout(k_res1, h, dropout, deterministic), ln_eps)
    h = ffn(params["ffn"], x)
    return layer_norm(params["ln2"], x + _dropout(k_res2, h, dropout, deterministic), ln_eps)


def decoder_layer_init(key, d_model: int, n_heads: int, d_ff: int, d_mem: int | None = None) -> Params:
    """d_mem: width of the memory (cross-attention keys/values), default d_model."""
    ks, kc, kf = jax.random.split(key, 3)
    return {"self_attn": mha_init(ks, d_model, n_heads), "cross_attn": mha_init(kc, d_model, n_heads, d_mem),
            "ffn": ffn_init(kf, d_model, d_ff), **_ln_init(d_model, 3)}


def decoder_layer(params: Params, x: jax.Array, memory: jax.Array, n_heads: int,
                  self_mask: jax.Array | None = None, mem_mask: jax.Array | None = None,
                  self_bias: jax.Array | None = None, mem_bias: jax.Array | None = None, *, key=None,
                  dropout: float = 0.0, deterministic: bool = True, ln_eps: float = 1e-5) -> jax.Array:
    """Post-norm decoder layer: self-attention, cross-attention to `memory`, FFN, each followed by
    residual + LN. x (..., Lq, d_model); memory (..., Lm, d_mem); self_mask (..., Lq); mem_mask (..., Lm);
    self_bias (..., n_heads, Lq, Lq) and mem_bias (..., n_heads, Lq, Lm), broadcastable.
    Returns (..., Lq, d_model).
    """
    ks = _need_key(key, dropout, deterministic, 5)
    drop = dict(dropout=dropout, deterministic=deterministic)
    h = mha(params["self_attn"], x, x, n_heads, self_mask, self_bias, key=ks[0], **drop)
    x = layer_norm(params["ln1"], x + _dropout(ks[1], h, dropout, deterministic), ln_eps)
    h = mha(params["cross_attn"], x, memory, n_heads, mem_mask, mem_bias, key=ks[2], **drop)
    x = layer_norm(params["ln2"], x + _dropout(ks[3], h, dropout, deterministic), ln_eps)
    h = ffn(params["ffn"], x)
    return layer_norm(params["ln3"], x + _dropout(ks[4], h, dropout, deterministic), ln_eps)
