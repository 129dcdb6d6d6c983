"""Transformer blocks that the BEV encoder, the decoders and the planner (ISG, PFE) share, most of them over the grid.

Shapes: B batch, S = cfg.bev_size (the grid is S x S cells, flattened row-major to S*S, `geometry`), C = d_model,
Lq / Q query counts.
- `residual_norm(ln, x, h)`: post-norm residual LN(x + Dropout(h)), x and h (..., C).
- `grid_msda`: single-level deformable attention (`deform_attn.msda`) of queries (B, Lq, C) at normalised (u, v)
  reference points (B, Lq, 2) into a grid of values (B, S*S, C); offsets are in cells of the grid.
- `grid_refs(cfg, B)`: (B, S*S, 2) the cell centres as reference points (a grid attending to itself or to another
  grid of the same size).
- `query_decoder_layers`: Deformable DETR decoder layers over the grid for Q queries (B, Q, C): query
  self-attention, deformable cross-attention from a reference point, FFN (the object and scene decoders).
- `check_bev`: the (B, S*S, C) check every consumer of a grid tensor makes.

Every layer is post-norm as in Deformable DETR: x = LN(x + Dropout(Attn(x + pos))); x = LN(x + Dropout(FFN(x))).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .attention import ffn, ffn_init, mha, mha_init
from .config import ModelConfig
from .deform_attn import grid_reference_points, msda, msda_init
from .layers import Params, dropout, layer_norm, layer_norm_init, scan_layers, split_key


def check_bev(bev: jax.Array, cfg: ModelConfig, name: str = "bev") -> None:
    """Raise unless `bev` is a grid tensor (B, S*S, C); `name` says which input in the message."""
    s2 = cfg.bev_size ** 2
    if bev.ndim != 3 or bev.shape[1:] != (s2, cfg.d_model):
        raise ValueError(f"{name} must be (B, {s2}, {cfg.d_model}) (bev_size**2 cells, d_model), got {bev.shape}")


def residual_norm(ln: Params, x: jax.Array, h: jax.Array, key, cfg: ModelConfig, train: bool) -> jax.Array:
    """Post-norm residual: LN(x + Dropout(h)), x and h (..., C)."""
    return layer_norm(ln, x + dropout(key, h, cfg.dropout, not train))


def grid_msda_init(key, cfg: ModelConfig) -> Params:
    """Single-level deformable attention over the S x S grid."""
    return msda_init(key, cfg.d_model, cfg.n_heads, 1, cfg.deform_points)


def grid_msda(params: Params, query: jax.Array, ref: jax.Array, value: jax.Array, cfg: ModelConfig) -> jax.Array:
    """query (B, Lq, C), ref (B, Lq, 2) normalised (u, v), value (B, S*S, C) -> (B, Lq, C)."""
    s = cfg.bev_size
    return msda(params, query, ref, value, ((s, s),), cfg.n_heads, 1, cfg.deform_points)


def grid_refs(cfg: ModelConfig, batch: int) -> jax.Array:
    """(B, S*S, 2) normalised cell centres."""
    s = cfg.bev_size
    return jnp.broadcast_to(grid_reference_points(s, s), (batch, s * s, 2))


def query_decoder_layers_init(key, cfg: ModelConfig, n_layers: int) -> Params:
    """{'l0'..}: Deformable DETR decoder layers over the BEV grid (query self-attention, deformable
    cross-attention from a reference point, FFN; post-norm), shared by the object and scene decoders."""
    c, layers = cfg.d_model, {}
    for i, k in enumerate(jax.random.split(key, max(n_layers, 1))[:n_layers]):
        ks, kx, kf = jax.random.split(k, 3)
        layers[f"l{i}"] = {"self_attn": mha_init(ks, c, cfg.n_heads), "ln1": layer_norm_init(c),
                           "cross_attn": grid_msda_init(kx, cfg), "ln2": layer_norm_init(c),
                           "ffn": ffn_init(kf, c, cfg.ffn_dim), "ln3": layer_norm_init(c)}
    return layers


def query_decoder_layers(layers: Params, x: jax.Array, pos: jax.Array, ref: jax.Array, value: jax.Array,
                         cfg: ModelConfig, n_layers: int, *, key_mask=None, key=None, train: bool = False) -> jax.Array:
    """Apply `query_decoder_layers_init`'s layers. x (B, Q, C) content, pos (Q, C) or (B, Q, C) positional part
    (added to the attention queries and keys, DETR-style), ref (B, Q, 2) normalised reference points, value
    (B, S*S, C) the grid attended to, key_mask (B, Q) queries that may be attended to -> (B, Q, C)."""
    keys = split_key(key, 4 * max(n_layers, 1))
    drop = dict(dropout=cfg.dropout, deterministic=not train)

    def layer(p, x):
        lp, k = p
        q = x + pos
        x = residual_norm(lp["ln1"], x, mha(lp["self_attn"], q, q, cfg.n_heads, key_mask, key=k[0], **drop), k[1],
                          cfg, train)
        x = residual_norm(lp["ln2"], x, grid_msda(lp["cross_attn"], x + pos, ref, value, cfg), k[2], cfg, train)
        return residual_norm(lp["ln3"], x, ffn(lp["ffn"], x, jax.nn.relu), k[3], cfg, train)
    return scan_layers(layer, [(layers[f"l{i}"], keys[4 * i:4 * i + 4]) for i in range(n_layers)], x)
