"""Prospective future evaluation (PFE, paper Sec. 3.3): s_pfe = MLP(GraphCrossAttn(G_f, T)).

Local graph G_f (fully connected): node 0 is the agent's own position (its STOP option), carrying the map feature
M of the centre cell (the current scene semantics); node k + 1 is candidate waypoint k, carrying its predicted
future scene feature S_hat_k. Every node adds MLP(position feature) of its agent-frame position p = (x, y):
[x / R, y / R, |p| / R, x / |p|, y / |p|] (the unit vector is 0 at the origin), R = half the BEV side in metres.

Graph transformer layer (post-norm), the GMC layer's order (DUET / BEVBert graph layer, docs/reference.md): cross-
attention to the projected instruction T, then self-attention over the nodes with the additive bias
Linear(d_ij / R) (one scalar per pair shared by the heads, as DUET's sprel_linear), invalid candidates masked as
keys, then FFN. `pfe_layers` layers, then an MLP to one logit per node: (B, P + 1) [STOP, candidates].
Invalid candidates' logits are returned unmasked; the fusion masks them.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .attention import ffn, ffn_init, mha, mha_init
from .blocks import residual_norm
from .config import ModelConfig
from .layers import Params, dense, dense_init, init_program, layer_norm_init, mlp, mlp_init, scan_layers, split_key


def local_range(cfg: ModelConfig) -> float:
    """R: half the BEV side in metres (the farthest a candidate can be along an axis)."""
    return cfg.bev_size * cfg.bev_cell / 2.0


def position_features(xy: jax.Array, scale: float) -> jax.Array:
    """(..., 2) metres -> (..., 5) [x / s, y / s, |p| / s, unit x, unit y] (unit vector 0 at the origin)."""
    d = jnp.linalg.norm(xy, axis=-1, keepdims=True)
    unit = jnp.where(d > 0, xy / jnp.where(d > 0, d, 1.0), 0.0)
    return jnp.concatenate([xy / scale, d / scale, unit], -1)


def graph_layer_init(key, cfg: ModelConfig) -> Params:
    """Text cross-attention, biased self-attention, FFN (each with LN)."""
    c = cfg.d_model
    kt, ks, kf = jax.random.split(key, 3)
    return {"cross_t": mha_init(kt, c, cfg.n_heads), "ln1": layer_norm_init(c),
            "self_attn": mha_init(ks, c, cfg.n_heads), "ln2": layer_norm_init(c),
            "ffn": ffn_init(kf, c, cfg.ffn_dim), "ln3": layer_norm_init(c)}


def graph_layer(lp: Params, x: jax.Array, node_mask: jax.Array, bias: jax.Array, text: jax.Array,
                text_mask: jax.Array, cfg: ModelConfig, keys, train: bool, text_attn: bool = False):
    """x (B, N, C), node_mask (B, N), bias (B, 1, N, N), text (B, L, C), text_mask (B, L); keys: 5 keys or Nones.
    -> x (B, N, C); with text_attn, (x, the text cross-attention's weights averaged over the heads (B, N, L): per
    node a distribution over the unmasked tokens, 0 on padding)."""
    drop = dict(dropout=cfg.dropout, deterministic=not train)
    h, w = mha(lp["cross_t"], x, text, cfg.n_heads, text_mask, key=keys[0], return_weights=True, **drop)
    x = residual_norm(lp["ln1"], x, h, keys[1], cfg, train)
    h = mha(lp["self_attn"], x, x, cfg.n_heads, node_mask, bias, key=keys[2], **drop)
    x = residual_norm(lp["ln2"], x, h, keys[3], cfg, train)
    x = residual_norm(lp["ln3"], x, ffn(lp["ffn"], x, jax.nn.relu), keys[4], cfg, train)
    return (x, w.mean(-3)) if text_attn else x


@init_program
def pfe_init(key, cfg: ModelConfig) -> Params:
    c = cfg.d_model
    kp, kd, kl, kh = jax.random.split(key, 4)
    layer_keys = jax.random.split(kl, max(cfg.pfe_layers, 1))
    return {"pos_mlp": mlp_init(kp, (5, c, c)), "dist_bias": dense_init(kd, 1, 1),
            "layers": {f"l{i}": graph_layer_init(layer_keys[i], cfg) for i in range(cfg.pfe_layers)},
            "head": mlp_init(kh, (c, c, 1))}


def centre_cell(features: jax.Array, cfg: ModelConfig) -> jax.Array:
    """(B, S*S, C) -> (B, C) feature of the agent's cell."""
    s = cfg.bev_size
    return features[:, (s // 2) * s + s // 2]


def pfe(params: Params, mapf: jax.Array, scene: jax.Array, text: jax.Array, text_mask: jax.Array,
        cand_pos: jax.Array, cand_mask: jax.Array, cfg: ModelConfig, *, key=None, train: bool = False) -> jax.Array:
    """M (B, S*S, C), S_hat (B, P, C), T (B, L, C) + mask, candidates (B, P, 2) + mask -> s_pfe (B, P + 1)."""
    b, p = cand_mask.shape
    rng = local_range(cfg)
    node_xy = jnp.concatenate([jnp.zeros((b, 1, 2), cand_pos.dtype), jax.lax.stop_gradient(cand_pos)], 1)
    x = jnp.concatenate([centre_cell(mapf, cfg)[:, None], scene], 1)                  # (B, P + 1, C)
    x = x + mlp(params["pos_mlp"], position_features(node_xy, rng))
    node_mask = jnp.concatenate([jnp.ones((b, 1), bool), cand_mask.astype(bool)], 1)
    d = jnp.linalg.norm(node_xy[:, :, None] - node_xy[:, None], axis=-1)              # (B, P + 1, P + 1)
    bias = dense(params["dist_bias"], (d / rng)[..., None])[..., 0][:, None]          # (B, 1, P + 1, P + 1)
    keys = split_key(key, 5 * max(cfg.pfe_layers, 1))
    tmask = text_mask.astype(bool)
    layer = lambda p, x: graph_layer(p[0], x, node_mask, bias, text, tmask, cfg, p[1], train)
    x = scan_layers(layer, [(params["layers"][f"l{i}"], keys[5 * i:5 * i + 5]) for i in range(cfg.pfe_layers)], x)
    return mlp(params["head"], x)[..., 0]
