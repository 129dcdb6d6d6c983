"""Lift-Splat-Shoot (Philion & Fidler 2020): panoramic view features -> one BEV tensor, on the agent frame and BEV
grid of `geometry`.

Cameras
-------
- Views: view k of K looks along yaw theta_k = 2*pi*k/K (view 0 straight ahead, agent frame), elevation 0. Pinhole
  camera with horizontal FOV `cfg.hfov_deg` and square pixels: f = (W/2) / tan(hfov/2), principal point at
  the image centre (W/2, H/2). Pixel (row v, column u) has its centre at image coordinates (u + 0.5, v + 0.5);
  columns grow to the camera's right, rows downwards. Depth is z-depth along the optical axis
  (`cfg.depth_type == "z"`, Habitat's convention) or range along the pixel ray ("range"); <= 0 means no return.

Lift and splat
--------------
Every feature pixel of every view is lifted to D frustum points at the depth-bin centres; point d carries
softmax(depth_logits)[d] * context (LSS). Points are splatted by summing them into their BEV cell
(`jax.ops.segment_sum`, LSS's sum pooling); points outside the grid are dropped. Height is collapsed (the
BEV is a pillar view), so with z-depth a point's cell does not depend on its image row, and the rows are
summed first. The frustum-to-cell table depends only on the config and the image size, so it is built in
float64 NumPy at trace time and enters the program as a constant.

Depth supervision: cross-entropy of the depth-bin logits against the bin of the depth sensor, downsampled to
the feature resolution by the minimum over valid pixels of each block (the nearest surface, as BEVDepth).
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from .config import ModelConfig
from .geometry import xy_to_cell


# -------------------------------------------------------------------------------------------- cameras
def focal_length(width: int, hfov_deg: float) -> float:
    """Pinhole focal length in pixels for an image `width` pixels wide with horizontal FOV `hfov_deg`."""
    if not 0.0 < hfov_deg < 180.0:
        raise ValueError(f"hfov_deg must be in (0, 180), got {hfov_deg}")
    return (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)


def view_yaws(num_views: int) -> np.ndarray:
    """(K,) float64 yaw of each view: 2*pi*k/K, counter-clockwise from straight ahead."""
    return 2.0 * np.pi * np.arange(num_views) / num_views


def depth_bin_edges(cfg: ModelConfig) -> np.ndarray:
    """(D + 1,) float64 edges of the uniform depth bins over [depth_min, depth_max)."""
    if cfg.depth_bins < 1 or not cfg.depth_max > cfg.depth_min >= 0.0:
        raise ValueError(f"need depth_bins >= 1 and 0 <= depth_min < depth_max, got {cfg.depth_bins}, "
                         f"{cfg.depth_min}, {cfg.depth_max}")
    return np.linspace(cfg.depth_min, cfg.depth_max, cfg.depth_bins + 1)


def depth_bin_centres(cfg: ModelConfig) -> np.ndarray:
    """(D,) float64 centre of every depth bin."""
    e = depth_bin_edges(cfg)
    return 0.5 * (e[:-1] + e[1:])


def feature_stride(image_hw: tuple[int, int], feat_hw: tuple[int, int]) -> int:
    """Integer downsampling factor between an image and its feature map (same for both axes)."""
    (hi, wi), (hf, wf) = image_hw, feat_hw
    if hi % hf or wi % wf or hi // hf != wi // wf:
        raise ValueError(f"image size {image_hw} must be the feature size {feat_hw} times one integer stride")
    return hi // hf


def frustum_points(cfg: ModelConfig, num_views: int, image_hw: tuple[int, int],
                   feat_hw: tuple[int, int]) -> np.ndarray:
    """(K, h, w, D, 2) float64 agent-frame (x, y) of every lifted frustum point (the feature pixel's centre
    ray at each depth-bin centre)."""
    (hi, wi), (hf, wf) = image_hw, feat_hw
    s = feature_stride(image_hw, feat_hw)
    f = focal_length(wi, cfg.hfov_deg)
    right = ((np.arange(wf) + 0.5) * s - wi / 2.0) / f                     # (w,) tan of the column's angle
    down = ((np.arange(hf) + 0.5) * s - hi / 2.0) / f                      # (h,)
    d = depth_bin_centres(cfg)                                             # (D,)
    r = right[None, :, None]
    if cfg.depth_type == "z":
        z = np.broadcast_to(d[None, None, :], (hf, wf, d.size))
    elif cfg.depth_type == "range":
        z = d[None, None, :] / np.sqrt(1.0 + r ** 2 + down[:, None, None] ** 2)
    else:
        raise ValueError(f"depth_type must be 'z' or 'range', got {cfg.depth_type!r}")
    yaw = view_yaws(num_views)[:, None, None, None]
    # Camera forward = (cos, sin), camera right = (sin, -cos) in the agent frame.
    x = z * np.cos(yaw) + r * z * np.sin(yaw)
    y = z * np.sin(yaw) - r * z * np.cos(yaw)
    return np.stack([x, y], -1)


def frustum_cells(cfg: ModelConfig, num_views: int, image_hw: tuple[int, int],
                  feat_hw: tuple[int, int]) -> np.ndarray:
    """(K, h, w, D) int32 flat BEV cell of every frustum point; S*S (a dump segment) when outside the grid."""
    idx, inside = xy_to_cell(frustum_points(cfg, num_views, image_hw, feat_hw), cfg.bev_size, cfg.bev_cell)
    return np.where(inside, idx, cfg.bev_size ** 2).astype(np.int32)


# ----------------------------------------------------------------------------------------------- splat
def splat(depth_logits: jax.Array, context: jax.Array, cfg: ModelConfig, image_hw: tuple[int, int]) -> jax.Array:
    """Lift (softmax depth x context) and sum-pool into the BEV grid.

    depth_logits (B, K, h, w, D); context (B, K, h, w, C); image_hw the (H, W) of the input images.
    Returns (B, S*S, C), row-major cells.
    """
    if depth_logits.ndim != 5 or context.ndim != 5 or depth_logits.shape[:4] != context.shape[:4]:
        raise ValueError(f"depth_logits must be (B, K, h, w, D) and context (B, K, h, w, C) with equal (B, K, h, w), "
                         f"got {depth_logits.shape} and {context.shape}")
    b, k, h, w, n_bins = depth_logits.shape
    if n_bins != cfg.depth_bins:
        raise ValueError(f"depth_logits last axis must be depth_bins={cfg.depth_bins}, got {n_bins}")
    c = context.shape[-1]
    n_cells = cfg.bev_size ** 2
    cells = frustum_cells(cfg, k, image_hw, (h, w))                        # (K, h, w, D) static
    probs = jax.nn.softmax(depth_logits, -1)
    if (cells == cells[:, :1]).all():
        # Cells independent of the row (z-depth): sum rows first, exactly the same total.
        pts = jnp.einsum("bkvud,bkvuc->kudbc", probs, context)             # (K, w, D, B, C)
        seg = cells[:, 0]
    else:
        pts = jnp.einsum("bkvud,bkvuc->kvudbc", probs, context)            # (K, h, w, D, B, C)
        seg = cells
    pts = pts.reshape(-1, b, c)
    bev = jax.ops.segment_sum(pts, jnp.asarray(seg.reshape(-1)), num_segments=n_cells + 1)
    return jnp.moveaxis(bev[:n_cells], 1, 0)                               # drop the outside segment


# ------------------------------------------------------------------------------------ depth supervision
def depth_targets(depth: jax.Array, cfg: ModelConfig, feat_hw: tuple[int, int]) -> tuple[jax.Array, jax.Array]:
    """Depth sensor (B, K, H, W) metres -> (bin (B, K, h, w) int32, valid (B, K, h, w) bool).

    Each feature pixel takes the minimum valid (> 0) depth of its image block; values beyond the last edge
    fall into the last bin, values below depth_min into the first. Blocks without a valid pixel are invalid.
    """
    if depth.ndim != 4:
        raise ValueError(f"depth must be (B, K, H, W), got {depth.shape}")
    b, k, hi, wi = depth.shape
    s = feature_stride((hi, wi), feat_hw)
    hf, wf = feat_hw
    blocks = depth.reshape(b, k, hf, s, wf, s)
    ok = blocks > 0
    near = jnp.where(ok, blocks, jnp.inf).min((3, 5))
    valid = ok.any((3, 5))
    width = (cfg.depth_max - cfg.depth_min) / cfg.depth_bins
    bins = jnp.floor((jnp.where(valid, near, cfg.depth_min) - cfg.depth_min) / width)
    return jnp.clip(bins, 0, cfg.depth_bins - 1).astype(jnp.int32), valid


def depth_loss(depth_logits: jax.Array, bins: jax.Array, valid: jax.Array) -> jax.Array:
    """Mean cross-entropy over valid feature pixels. logits (B, K, h, w, D); bins, valid (B, K, h, w)."""
    logp = jax.nn.log_softmax(depth_logits, -1)
    nll = -jnp.take_along_axis(logp, bins[..., None], -1)[..., 0]
    n = jnp.maximum(valid.sum(), 1)
    return jnp.where(valid, nll, 0.0).sum() / n
