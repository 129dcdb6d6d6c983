"""Waypoint decoder (multi-attention deformable decoder), heatmap head, targets and decoding.

Decoder: a learned S x S x C query. Per layer (post-norm): deformable self-attention over the grid; then three
parallel cross-attentions of the query against B (deformable, from the cell centre), O (full attention over the
N_o object features) and M (deformable, from the cell centre); [query, ctx_B, ctx_O, ctx_M] is concatenated and
fused by one Linear (4C -> C) into the refined query (then LN); FFN. L_w layers -> W (B, S*S, C).

Heatmap: log2(U) stride-2 transposed convolutions (kernel 4, ReLU, channel width halved each time, at least 8)
upsample W to (S*U) x (S*U), and a per-pixel MLP gives the heatmap in the BEV frame (same cell convention as `geometry`,
cells of bev_cell / U). Training (BridgeGap, docs/reference.md): MSE of the raw heatmap against a target that is
a sum of Gaussians at the GT waypoints (sigma `waypoint_sigma` metres), normalised by its max, times 10,
optionally times an open-space mask (`heatmap_target`).

Decoding (`decode_waypoints`): greedy NMS (at most P = num_waypoints peaks; a peak suppresses every pixel within
`waypoint_nms_radius` metres; peaks at or below `waypoint_peak_threshold` are invalid) then depth-aware filtering:
a peak is dropped when it lies farther than the observed depth along its bearing (`depth_filter`: bearing -> the
nearest view centre -> image column; that column's max (or median) depth over rows is the free distance) or, if
an occupancy grid is given, when its cell is occupied (`occupancy_filter`).
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from .attention import ffn, ffn_init, mha, mha_init
from .blocks import check_bev, grid_msda, grid_msda_init, grid_refs, residual_norm
from .config import ModelConfig
from .geometry import cell_centres_xy, xy_to_cell
from .layers import (Params, conv_transpose2d, conv_transpose2d_init, dense, dense_init, init_program, layer_norm,
                     layer_norm_init, mlp, mlp_init, scan_layers, split_key)
from .lss import focal_length, view_yaws
from .target_encoding import HEATMAP_PEAK


# --------------------------------------------------------------------------------------------- sizes
def upsample_layers(cfg: ModelConfig) -> int:
    u = cfg.waypoint_upsample
    if u < 1 or u & (u - 1):
        raise ValueError(f"waypoint_upsample must be a power of 2 (1, 2, 4, ...), got {u}")
    return int(round(math.log2(u)))


def heatmap_grid(cfg: ModelConfig) -> tuple[int, float]:
    """(side in pixels, pixel size in metres) of the waypoint heatmap."""
    return cfg.bev_size * cfg.waypoint_upsample, cfg.bev_cell / cfg.waypoint_upsample


def _up_widths(cfg: ModelConfig) -> list[int]:
    return [max(cfg.d_model // 2 ** (i + 1), 8) for i in range(upsample_layers(cfg))]


# ------------------------------------------------------------------------------------------- decoder
@init_program
def waypoint_decoder_init(key, cfg: ModelConfig) -> Params:
    kq, kp, kl, ku, kh = jax.random.split(key, 5)
    c, s2 = cfg.d_model, cfg.bev_size ** 2
    layers = {}
    for i, k in enumerate(jax.random.split(kl, max(cfg.waypoint_layers, 1))[:cfg.waypoint_layers]):
        ks, kb, ko, km, kfu, kf = jax.random.split(k, 6)
        layers[f"l{i}"] = {"self_attn": grid_msda_init(ks, cfg), "ln1": layer_norm_init(c),
                           "cross_b": grid_msda_init(kb, cfg), "cross_o": mha_init(ko, c, cfg.n_heads),
                           "cross_m": grid_msda_init(km, cfg), "fuse": dense_init(kfu, 4 * c, c, init="xavier"),
                           "ln2": layer_norm_init(c), "ffn": ffn_init(kf, c, cfg.ffn_dim), "ln3": layer_norm_init(c)}
    widths = _up_widths(cfg)
    up, c_in = {}, c
    for i, (k, w) in enumerate(zip(jax.random.split(ku, max(len(widths), 1)), widths)):
        up[f"t{i}"] = conv_transpose2d_init(k, 4, 4, c_in, w)
        up[f"n{i}"] = layer_norm_init(w)
        c_in = w
    return {"query": jax.random.normal(kq, (s2, c)), "pos": jax.random.normal(kp, (s2, c)), "layers": layers,
            "up": up, "head": mlp_init(kh, (c_in, cfg.waypoint_head_hidden, 1))}


def waypoint_decoder(params: Params, bev: jax.Array, obj: jax.Array, mapf: jax.Array, cfg: ModelConfig, *,
                     key=None, train: bool = False) -> tuple[jax.Array, jax.Array]:
    """B (B, S*S, C), O (B, N_o, C), M (B, S*S, C) -> (W (B, S*S, C), heatmap (B, S*U, S*U))."""
    check_bev(bev, cfg)
    check_bev(mapf, cfg, "map features")
    if obj.ndim != 3 or obj.shape[0] != bev.shape[0] or obj.shape[2] != cfg.d_model:
        raise ValueError(f"object features must be (B, N_o, {cfg.d_model}), got {obj.shape}")
    b = bev.shape[0]
    refs = grid_refs(cfg, b)
    pos = params["pos"]
    x = jnp.broadcast_to(params["query"], bev.shape)
    keys = split_key(key, 4 * max(cfg.waypoint_layers, 1))
    drop = dict(dropout=cfg.dropout, deterministic=not train)

    def layer(p, x):
        lp, k = p
        x = residual_norm(lp["ln1"], x, grid_msda(lp["self_attn"], x + pos, refs, x, cfg), k[0], cfg, train)
        q = x + pos
        ctx_b = grid_msda(lp["cross_b"], q, refs, bev, cfg)
        ctx_o = mha(lp["cross_o"], q, obj, cfg.n_heads, key=k[1], **drop)
        ctx_m = grid_msda(lp["cross_m"], q, refs, mapf, cfg)
        x = layer_norm(lp["ln2"], dense(lp["fuse"], jnp.concatenate([x, ctx_b, ctx_o, ctx_m], -1)))
        return residual_norm(lp["ln3"], x, ffn(lp["ffn"], x, jax.nn.relu), k[3], cfg, train)
    x = scan_layers(layer, [(params["layers"][f"l{i}"], keys[4 * i:4 * i + 4]) for i in range(cfg.waypoint_layers)],
                    x)
    return x, heatmap_head(params, x, cfg)


def heatmap_head(params: Params, w: jax.Array, cfg: ModelConfig) -> jax.Array:
    """W (B, S*S, C) -> heatmap (B, S*U, S*U): the transposed convolutions (params['up'], cfg.conv_impl) and the
    per-pixel MLP (params['head'])."""
    s = cfg.bev_size
    y = w.reshape(w.shape[0], s, s, w.shape[-1])
    for i in range(upsample_layers(cfg)):
        y = conv_transpose2d(params["up"][f"t{i}"], y, 2, impl=cfg.conv_impl)
        y = jax.nn.relu(layer_norm(params["up"][f"n{i}"], y))
    return mlp(params["head"], y)[..., 0]


# ------------------------------------------------------------------------------------- target, loss
def heatmap_target(wp_pos: jax.Array, wp_mask: jax.Array, cfg: ModelConfig,
                   open_mask: jax.Array | None = None) -> jax.Array:
    """GT waypoints (B, Pg, 2) agent-frame metres, mask (B, Pg) -> target heatmap (B, Hh, Wh).

    Sum of Gaussians (sigma cfg.waypoint_sigma) at the valid waypoints, normalised by its maximum and scaled by
    10 (BridgeGap); zero where there is no valid waypoint; times `open_mask` (B, Hh, Wh) when given.
    """
    size, cell = heatmap_grid(cfg)
    if wp_pos.ndim != 3 or wp_pos.shape[-1] != 2 or wp_mask.shape != wp_pos.shape[:2]:
        raise ValueError(f"wp_pos must be (B, Pg, 2) and wp_mask (B, Pg), got {wp_pos.shape}, {wp_mask.shape}")
    centres = jnp.asarray(cell_centres_xy(size, cell), wp_pos.dtype)                 # (N, 2)
    d2 = ((wp_pos[:, :, None, :] - centres[None, None]) ** 2).sum(-1)               # (B, Pg, N)
    g = (jnp.exp(-d2 / (2.0 * cfg.waypoint_sigma ** 2)) * wp_mask[..., None]).sum(1)
    peak = g.max(-1, keepdims=True)
    g = jnp.where(peak > 0, HEATMAP_PEAK * g / jnp.maximum(peak, 1e-30), 0.0).reshape(-1, size, size)
    if open_mask is not None:
        if open_mask.shape != g.shape:
            raise ValueError(f"open_mask must be (B, {size}, {size}), got {open_mask.shape}")
        g = g * open_mask
    return g


def heatmap_loss(heatmap: jax.Array, target: jax.Array) -> jax.Array:
    """MSE of the raw heatmap (B, Hh, Wh) against the target (BridgeGap)."""
    if heatmap.shape != target.shape:
        raise ValueError(f"wp_heatmap target must be {heatmap.shape}, got {target.shape}")
    return jnp.mean((heatmap - target) ** 2)


# ------------------------------------------------------------------------------------------ decoding
def nms_peaks(heatmap: jax.Array, cfg: ModelConfig) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Greedy NMS: heatmap (B, Hh, Wh) -> (positions (B, P, 2) metres, scores (B, P), valid (B, P)).

    Repeatedly take the highest remaining pixel (the first in row-major order on ties) and suppress every pixel
    whose centre lies within waypoint_nms_radius of it (itself included). Peaks are in decreasing score order;
    a peak is valid when its score exceeds waypoint_peak_threshold (and is finite).
    """
    size, cell = heatmap_grid(cfg)
    if heatmap.ndim != 3 or heatmap.shape[1:] != (size, size):
        raise ValueError(f"heatmap must be (B, {size}, {size}), got {heatmap.shape}")
    centres = jnp.asarray(cell_centres_xy(size, cell), heatmap.dtype)
    h = jax.lax.stop_gradient(heatmap).reshape(heatmap.shape[0], -1)
    r2 = cfg.waypoint_nms_radius ** 2
    pos, score = [], []
    for _ in range(cfg.num_waypoints):
        idx = jnp.argmax(h, -1)
        sc = jnp.take_along_axis(h, idx[:, None], 1)[:, 0]
        p = centres[idx]                                                               # (B, 2)
        near = ((centres[None] - p[:, None]) ** 2).sum(-1) <= r2 + 1e-9 * cell ** 2
        h = jnp.where(near, -jnp.inf, h)
        pos.append(p)
        score.append(sc)
    pos, score = jnp.stack(pos, 1), jnp.stack(score, 1)
    return pos, score, jnp.isfinite(score) & (score > cfg.waypoint_peak_threshold)


def column_free_depth(depth: jax.Array, cfg: ModelConfig) -> jax.Array:
    """Depth (B, K, H, W) -> free distance per view column (B, K, W): the max (or median) over rows, with
    no-return pixels (<= 0) counted as infinitely far."""
    d = jnp.where(depth > 0, depth, jnp.inf)
    if cfg.waypoint_depth_reduce == "max":
        return d.max(2)
    if cfg.waypoint_depth_reduce == "median":
        return jnp.median(d, axis=2)
    raise ValueError(f"waypoint_depth_reduce must be 'max' or 'median', got {cfg.waypoint_depth_reduce!r}")


def depth_filter(pos: jax.Array, depth: jax.Array, cfg: ModelConfig) -> jax.Array:
    """keep (B, P): False where a waypoint (B, P, 2) lies beyond the observed depth along its bearing.

    The bearing picks the view whose centre is nearest and, through the pinhole model, the image column. For
    z-depth the waypoint's own z-depth in that view (distance times cos of the angle off the optical axis) is
    compared with the column's depth; for range depth its planar distance with the column's range.
    """
    if depth.ndim != 4 or depth.shape[0] != pos.shape[0]:
        raise ValueError(f"depth must be (B, K, H, W) with B={pos.shape[0]}, got {depth.shape}")
    k, w = depth.shape[1], depth.shape[3]
    free = column_free_depth(depth, cfg)                                               # (B, K, W)
    yaws = jnp.asarray(view_yaws(k), pos.dtype)
    step = 2.0 * math.pi / k
    bearing = jnp.arctan2(pos[..., 1], pos[..., 0])
    view = jnp.mod(jnp.round(bearing / step), k).astype(jnp.int32)                     # (B, P)
    rel = bearing - yaws[view]
    off = jnp.arctan2(jnp.sin(rel), jnp.cos(rel))                                      # wrapped to [-pi/K, pi/K]
    f = focal_length(w, cfg.hfov_deg)
    col = jnp.clip(jnp.floor(w / 2.0 - jnp.tan(off) * f), 0, w - 1).astype(jnp.int32)
    seen = free[jnp.arange(pos.shape[0])[:, None], view, col]                          # (B, P)
    dist = jnp.linalg.norm(pos, axis=-1)
    along = dist * jnp.cos(off) if cfg.depth_type == "z" else dist
    return along <= seen + cfg.waypoint_depth_margin


def occupancy_filter(pos: jax.Array, occupancy: jax.Array, cfg: ModelConfig) -> jax.Array:
    """keep (B, P): False where a waypoint's cell of `occupancy` (B, Ho, Ho) bool (True = obstacle, an agent-centred
    grid over the same square as the BEV, `geometry` cell convention) is occupied. Outside the grid counts as free."""
    if occupancy.ndim != 3 or occupancy.shape[1] != occupancy.shape[2] or occupancy.shape[0] != pos.shape[0]:
        raise ValueError(f"occupancy must be (B, Ho, Ho) with B={pos.shape[0]}, got {occupancy.shape}")
    ho = occupancy.shape[1]
    idx, inside = xy_to_cell(pos, ho, cfg.bev_size * cfg.bev_cell / ho)
    occ = jnp.take_along_axis(occupancy.reshape(pos.shape[0], -1), idx, 1)
    return ~(inside & occ.astype(bool))


def decode_waypoints(heatmap: jax.Array, depth: jax.Array | None, cfg: ModelConfig,
                     occupancy: jax.Array | None = None) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Heatmap (B, Hh, Wh) -> candidates (B, P, 2) metres, scores (B, P), mask (B, P) after NMS and filtering."""
    pos, score, valid = nms_peaks(heatmap, cfg)
    if cfg.waypoint_depth_filter and depth is not None:
        valid = valid & depth_filter(pos, depth, cfg)
    if occupancy is not None:
        valid = valid & occupancy_filter(pos, occupancy, cfg)
    return pos, score, valid
