"""Multi-scale deformable attention (Deformable DETR, Zhu et al. 2021), computed by gathers.

`ms_deform_attn_core` is the **contract** kernel: the same function as the reference
`ms_deform_attn_core_pytorch` (bilinear `grid_sample`, zero padding, align_corners=False), but each
sample reads its 4 neighbouring pixels with one gather over the flattened multi-level value instead of
calling `grid_sample` level by level. Out-of-map neighbours get zero weight, which is exactly zero
padding.

`msda_init` / `msda` wrap it in the reference `MSDeformAttn` module (value, offset, attention-weight and
output projections with the reference initialisation, docs/reference.md "Deformable attention").

Coordinates: normalised (x, y) in [0, 1] over a level's map, x along the width; pixel (i, j) (row i,
column j) has its centre at ((j + 0.5) / W, (i + 0.5) / H).
"""
from __future__ import annotations

import math
from typing import Optional, Sequence, Tuple

import jax
import jax.numpy as jnp
import numpy as np

from p3nav_jax.layers import Params, dense, dense_init

SpatialShapes = Tuple[Tuple[int, int], ...]


def _check_shapes(spatial_shapes: Sequence[Sequence[int]]) -> SpatialShapes:
    try:
        shapes = tuple((int(h), int(w)) for h, w in spatial_shapes)
    except (TypeError, ValueError) as e:
        raise ValueError(f"spatial_shapes must be a static tuple of (H_l, W_l) int pairs, "
                         f"got {spatial_shapes!r}") from e
    if not shapes or any(h <= 0 or w <= 0 for h, w in shapes):
        raise ValueError(f"spatial_shapes must be a non-empty tuple of positive (H_l, W_l), got {shapes}")
    return shapes


# ------------------------------------------------------------------------------------------- kernel
def ms_deform_attn_core(value: jax.Array, spatial_shapes: Sequence[Sequence[int]], sampling_locations: jax.Array,
                        attention_weights: jax.Array) -> jax.Array:
    """Weighted sum of bilinear samples from a multi-level value map.

    value (N, S, M, D), S = sum_l H_l * W_l (level-major, row-major inside a level);
    spatial_shapes static ((H_0, W_0), ...); sampling_locations (N, Lq, M, L, P, 2) normalised (x, y),
    may lie outside [0, 1]; attention_weights (N, Lq, M, L, P). Returns (N, Lq, M * D), head-major.
    """
    shapes = _check_shapes(spatial_shapes)
    if value.ndim != 4:
        raise ValueError(f"value must be (N, S, M, D), got shape {value.shape}")
    n, s, m, d = value.shape
    n_levels = len(shapes)
    if s != sum(h * w for h, w in shapes):
        raise ValueError(f"value S={s} must equal sum of H_l*W_l = {sum(h * w for h, w in shapes)} for {shapes}")
    if sampling_locations.ndim != 6 or sampling_locations.shape[0] != n or sampling_locations.shape[2] != m \
            or sampling_locations.shape[3] != n_levels or sampling_locations.shape[5] != 2:
        raise ValueError(f"sampling_locations must be (N={n}, Lq, M={m}, L={n_levels}, P, 2), "
                         f"got {sampling_locations.shape}")
    lq, n_points = sampling_locations.shape[1], sampling_locations.shape[4]
    if attention_weights.shape != sampling_locations.shape[:-1]:
        raise ValueError(f"attention_weights must be (N, Lq, M, L, P) = {sampling_locations.shape[:-1]}, "
                         f"got {attention_weights.shape}")

    dtype = jnp.result_type(value.dtype, sampling_locations.dtype, attention_weights.dtype)
    # Per-level constants broadcast against the (N, Lq, M, L, P) sample axes.
    hs = np.array([h for h, _ in shapes])[:, None]
    ws = np.array([w for _, w in shapes])[:, None]
    starts = np.concatenate([[0], np.cumsum([h * w for h, w in shapes])[:-1]])[:, None]

    # align_corners=False: pixel coordinate = loc * size - 0.5.
    px = sampling_locations[..., 0].astype(dtype) * ws.astype(dtype) - 0.5
    py = sampling_locations[..., 1].astype(dtype) * hs.astype(dtype) - 0.5
    x0f, y0f = jnp.floor(px), jnp.floor(py)
    fx, fy = px - x0f, py - y0f            # carries the gradient w.r.t. the locations
    x0, y0 = x0f.astype(jnp.int32), y0f.astype(jnp.int32)

    idx, wts = [], []
    for dy, wy in ((0, 1.0 - fy), (1, fy)):
        for dx, wx in ((0, 1.0 - fx), (1, fx)):
            xi, yi = x0 + dx, y0 + dy
            valid = (xi >= 0) & (xi < ws) & (yi >= 0) & (yi < hs)
            flat = starts + jnp.clip(yi, 0, hs - 1) * ws + jnp.clip(xi, 0, ws - 1)
            idx.append(flat)
            wts.append(jnp.where(valid, wx * wy, 0.0) * attention_weights.astype(dtype))
    idx = jnp.stack(idx, -1)               # (N, Lq, M, L, P, 4)
    wts = jnp.stack(wts, -1)

    k = n_levels * n_points * 4
    # (N, M, Lq*K) indices into the per-head value (N, M, S, D).
    idx = jnp.moveaxis(idx, 2, 1).reshape(n, m, lq * k)
    wts = jnp.moveaxis(wts, 2, 1).reshape(n, m, lq, k)
    v = jnp.moveaxis(value.astype(dtype), 2, 1)
    gathered = jax.vmap(jax.vmap(lambda vv, ii: jnp.take(vv, ii, axis=0)))(v, idx).reshape(n, m, lq, k, d)
    out = jnp.einsum("nmqk,nmqkd->nqmd", wts, gathered)
    return out.reshape(n, lq, m * d)


# ------------------------------------------------------------------------------------------- module
def grid_reference_points(h: int, w: int) -> jax.Array:
    """Normalised (x, y) centres of an (h, w) grid, row-major: (h * w, 2)."""
    ys, xs = jnp.meshgrid((jnp.arange(h) + 0.5) / h, (jnp.arange(w) + 0.5) / w, indexing="ij")
    return jnp.stack([xs.reshape(-1), ys.reshape(-1)], -1)


def _offset_bias(n_heads: int, n_levels: int, n_points: int) -> np.ndarray:
    """Reference init: head h looks along angle 2*pi*h/n_heads (scaled to max |.| = 1), point p at p + 1 pixels."""
    thetas = np.arange(n_heads) * (2.0 * math.pi / n_heads)
    grid = np.stack([np.cos(thetas), np.sin(thetas)], -1)
    grid = grid / np.abs(grid).max(-1, keepdims=True)
    grid = np.tile(grid[:, None, None, :], (1, n_levels, n_points, 1))
    grid = grid * (np.arange(n_points) + 1)[None, None, :, None]
    return grid.reshape(-1).astype(np.float32)       # (M * L * P * 2), layout (M, L, P, 2)


def msda_init(key, d_model: int, n_heads: int, n_levels: int, n_points: int) -> Params:
    """Params {'value_proj', 'sampling_offsets', 'attention_weights', 'output_proj'}, each a dense {'w', 'b'}.

    Offsets: (d_model, M*L*P*2) with zero weight and the direction bias; attention weights:
    (d_model, M*L*P) all zero (uniform softmax at init); value/output projections Xavier-uniform, zero bias.
    """
    if d_model % n_heads:
        raise ValueError(f"d_model ({d_model}) must be divisible by n_heads ({n_heads})")
    if min(n_heads, n_levels, n_points) < 1:
        raise ValueError(f"n_heads, n_levels, n_points must be >= 1, got {(n_heads, n_levels, n_points)}")
    k_val, k_out = jax.random.split(key)
    offsets = dense_init(None, d_model, n_heads * n_levels * n_points * 2, init="zeros")
    offsets["b"] = jnp.asarray(_offset_bias(n_heads, n_levels, n_points))
    return {
        "value_proj": dense_init(k_val, d_model, d_model, init="xavier"),
        "sampling_offsets": offsets,
        "attention_weights": dense_init(None, d_model, n_heads * n_levels * n_points, init="zeros"),
        "output_proj": dense_init(k_out, d_model, d_model, init="xavier"),
    }


def msda(params: Params, query: jax.Array, reference_points: jax.Array, value_in: jax.Array,
         spatial_shapes: Sequence[Sequence[int]], n_heads: int, n_levels: int, n_points: int,
         value_mask: Optional[jax.Array] = None) -> jax.Array:
    """Multi-scale deformable attention layer (reference `MSDeformAttn.forward`, 2-d reference points).

    query (N, Lq, C); reference_points (N, Lq, L, 2) or (N, Lq, 2) (same point on every level),
    normalised (x, y); value_in (N, S, C); value_mask (N, S) bool, True = valid (the reference's
    padding mask negated): invalid values are zeroed before sampling. Returns (N, Lq, C).
    """
    shapes = _check_shapes(spatial_shapes)
    if len(shapes) != n_levels:
        raise ValueError(f"spatial_shapes has {len(shapes)} levels, n_levels is {n_levels}")
    if query.ndim != 3 or value_in.ndim != 3 or query.shape[0] != value_in.shape[0]:
        raise ValueError(f"query must be (N, Lq, C) and value_in (N, S, C), got {query.shape} and {value_in.shape}")
    n, lq, c = query.shape
    s = value_in.shape[1]
    if reference_points.shape == (n, lq, 2):
        reference_points = jnp.broadcast_to(reference_points[:, :, None, :], (n, lq, n_levels, 2))
    elif reference_points.shape != (n, lq, n_levels, 2):
        raise ValueError(f"reference_points must be (N, Lq, L, 2) = {(n, lq, n_levels, 2)} or (N, Lq, 2), "
                         f"got {reference_points.shape}")

    value = dense(params["value_proj"], value_in)
    if value_mask is not None:
        if value_mask.shape != (n, s):
            raise ValueError(f"value_mask must be (N, S) = {(n, s)}, got {value_mask.shape}")
        value = jnp.where(value_mask[..., None], value, 0.0)
    value = value.reshape(n, s, n_heads, c // n_heads)

    offsets = dense(params["sampling_offsets"], query).reshape(n, lq, n_heads, n_levels, n_points, 2)
    logits = dense(params["attention_weights"], query).reshape(n, lq, n_heads, n_levels * n_points)
    weights = jax.nn.softmax(logits, -1).reshape(n, lq, n_heads, n_levels, n_points)
    # Offsets are in pixels of their level: divide by (W_l, H_l) to move in normalised units.
    normalizer = jnp.asarray([[w, h] for h, w in shapes], dtype=offsets.dtype)
    locations = reference_points[:, :, None, :, None, :] + offsets / normalizer[None, None, None, :, None, :]
    out = ms_deform_attn_core(value, shapes, locations, weights)
    return dense(params["output_proj"], out)
