"""Immediate scene grounding (ISG, paper Sec. 3.3):
s_isg = MLP(CrossAttn(MultiAttn(Linear(B), [O, M, W]), T)), one score per BEV cell.

Query: Linear(B) over the S x S grid plus a learned positional embedding. MultiAttn layer (the same design as
the waypoint decoder's multi-attention layer, post-norm): deformable self-attention over the grid; three
parallel cross-attentions of the query against O (full attention over the N_o objects), M and W (deformable,
from the cell centre); [query, ctx_O, ctx_M, ctx_W] concatenated and fused by one Linear (4C -> C), LN; FFN.
`isg_layers` such layers. Then `isg_text_layers` layers of cross-attention to the projected instruction T
(padding masked) + FFN, and an MLP to one logit per cell.

Reading the scores (as BEVBert, docs/reference.md): the STOP logit is the centre cell (the agent's cell), each
candidate's logit is the cell containing it (`geometry` cell convention; candidates outside the grid are clipped to
the border cell). Output order [STOP, candidate 0, ..., candidate P-1].
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .attention import ffn, ffn_init, mha, mha_init
from .blocks import grid_msda, grid_msda_init, grid_refs, residual_norm
from .config import ModelConfig
from .geometry import xy_to_cell
from .layers import (Params, dense, dense_init, init_program, layer_norm, layer_norm_init, mlp, mlp_init, scan_layers,
                     split_key)


@init_program
def isg_init(key, cfg: ModelConfig) -> Params:
    c, s2 = cfg.d_model, cfg.bev_size ** 2
    ki, kp, kl, kt, kh = jax.random.split(key, 5)
    layers = {}
    for i, k in enumerate(jax.random.split(kl, max(cfg.isg_layers, 1))[:cfg.isg_layers]):
        ks, ko, km, kw, kfu, kf = jax.random.split(k, 6)
        layers[f"l{i}"] = {"self_attn": grid_msda_init(ks, cfg), "ln1": layer_norm_init(c),
                           "cross_o": mha_init(ko, c, cfg.n_heads), "cross_m": grid_msda_init(km, cfg),
                           "cross_w": grid_msda_init(kw, cfg), "fuse": dense_init(kfu, 4 * c, c, init="xavier"),
                           "ln2": layer_norm_init(c), "ffn": ffn_init(kf, c, cfg.ffn_dim), "ln3": layer_norm_init(c)}
    text = {}
    for i, k in enumerate(jax.random.split(kt, max(cfg.isg_text_layers, 1))[:cfg.isg_text_layers]):
        ka, kf = jax.random.split(k)
        text[f"l{i}"] = {"cross_t": mha_init(ka, c, cfg.n_heads), "ln1": layer_norm_init(c),
                         "ffn": ffn_init(kf, c, cfg.ffn_dim), "ln2": layer_norm_init(c)}
    return {"in_proj": dense_init(ki, c, c, init="xavier"), "pos": jax.random.normal(kp, (s2, c)),
            "layers": layers, "text_layers": text, "head": mlp_init(kh, (c, c, 1))}


def read_cells(cell_scores: jax.Array, cand_pos: jax.Array, cfg: ModelConfig) -> jax.Array:
    """cell scores (B, S*S), candidates (B, P, 2) agent frame -> (B, P + 1) [STOP = centre cell, candidates]."""
    s = cfg.bev_size
    centre = (s // 2) * s + s // 2
    idx, _ = xy_to_cell(cand_pos, s, cfg.bev_cell)
    cand = jnp.take_along_axis(cell_scores, idx, 1)
    return jnp.concatenate([cell_scores[:, centre:centre + 1], cand], 1)


def isg(params: Params, bev: jax.Array, obj: jax.Array, mapf: jax.Array, wp: jax.Array, text: jax.Array,
        text_mask: jax.Array, cand_pos: jax.Array, cfg: ModelConfig, *, key=None,
        train: bool = False) -> tuple[jax.Array, jax.Array]:
    """B, M, W (B, S*S, C); O (B, N_o, C); T (B, L, C) projected, mask (B, L); candidates (B, P, 2) agent frame
    -> (cell scores (B, S*S), s_isg (B, P + 1) [STOP, candidates])."""
    b = bev.shape[0]
    refs = grid_refs(cfg, b)
    pos = params["pos"]
    x = dense(params["in_proj"], bev)
    n_l, n_t = cfg.isg_layers, cfg.isg_text_layers
    keys = split_key(key, 3 * max(n_l, 1) + 3 * max(n_t, 1))
    drop = dict(dropout=cfg.dropout, deterministic=not train)

    def multi_layer(p, x):
        lp, k = p
        x = residual_norm(lp["ln1"], x, grid_msda(lp["self_attn"], x + pos, refs, x, cfg), k[0], cfg, train)
        q = x + pos
        ctx_o = mha(lp["cross_o"], q, obj, cfg.n_heads, key=k[1], **drop)
        ctx_m = grid_msda(lp["cross_m"], q, refs, mapf, cfg)
        ctx_w = grid_msda(lp["cross_w"], q, refs, wp, cfg)
        x = layer_norm(lp["ln2"], dense(lp["fuse"], jnp.concatenate([x, ctx_o, ctx_m, ctx_w], -1)))
        return residual_norm(lp["ln3"], x, ffn(lp["ffn"], x, jax.nn.relu), k[2], cfg, train)
    x = scan_layers(multi_layer, [(params["layers"][f"l{i}"], keys[3 * i:3 * i + 3]) for i in range(n_l)], x)
    tmask = text_mask.astype(bool)

    def text_layer(p, x):
        lp, k = p
        h = mha(lp["cross_t"], x + pos, text, cfg.n_heads, tmask, key=k[0], **drop)
        x = residual_norm(lp["ln1"], x, h, k[1], cfg, train)
        return residual_norm(lp["ln2"], x, ffn(lp["ffn"], x, jax.nn.relu), k[2], cfg, train)
    x = scan_layers(text_layer, [(params["text_layers"][f"l{i}"], keys[3 * n_l + 3 * i:3 * n_l + 3 * i + 3])
                                 for i in range(n_t)], x)
    cells = mlp(params["head"], x)[..., 0]
    return cells, read_cells(cells, cand_pos, cfg)
