"""BEV encoder: L_b layers of single-level deformable self-attention over the LSS grid (Deformable DETR
encoder). The grid blocks it is built from, which the decoders share too, are in `blocks`.

Every layer is post-norm as in Deformable DETR: x = LN(x + Dropout(Attn(x + pos))); x = LN(x + Dropout(FFN(x))).
Deformable self-attention on a grid uses the cell centre as reference point (`deform_attn.grid_reference_points`,
the same (u, v) convention as `geometry`); offsets are in cells of the grid.

Parameters: {'ln_in', 'pos' (S*S, C) learned positional embedding, 'layers': {'l0': {'attn': msda, 'ln1', 'ffn',
'ln2'}, ...}}. The LSS sum pooling gives cells very different magnitudes (near cells collect many more
frustum points), so the splat is layer-normalised before the first layer.
"""
from __future__ import annotations

import jax

from .attention import ffn, ffn_init
from .blocks import check_bev, grid_msda, grid_msda_init, grid_refs, residual_norm
from .config import ModelConfig
from .layers import Params, init_program, layer_norm, layer_norm_init, scan_layers, split_key


# ---------------------------------------------------------------------------------------------- layer
def deform_self_layer_init(key, cfg: ModelConfig) -> Params:
    ka, kf = jax.random.split(key)
    return {"attn": grid_msda_init(ka, cfg), "ln1": layer_norm_init(cfg.d_model),
            "ffn": ffn_init(kf, cfg.d_model, cfg.ffn_dim), "ln2": layer_norm_init(cfg.d_model)}


def deform_self_layer(params: Params, x: jax.Array, pos: jax.Array, cfg: ModelConfig, *, key=None,
                      train: bool = False) -> jax.Array:
    """Deformable self-attention over the grid then FFN. x (B, S*S, C), pos (S*S, C) -> (B, S*S, C)."""
    k1, k2 = split_key(key, 2)
    h = grid_msda(params["attn"], x + pos, grid_refs(cfg, x.shape[0]), x, cfg)
    x = residual_norm(params["ln1"], x, h, k1, cfg, train)
    return residual_norm(params["ln2"], x, ffn(params["ffn"], x, jax.nn.relu), k2, cfg, train)


def check_grid_size(cfg: ModelConfig) -> None:
    if cfg.bev_size < 1 or cfg.bev_size % 2 == 0:
        raise ValueError(f"bev_size must be odd so that the agent sits in the centre cell, got {cfg.bev_size}")


# ------------------------------------------------------------------------------------------ encoder
@init_program
def bev_encoder_init(key, cfg: ModelConfig) -> Params:
    check_grid_size(cfg)
    kp, kl = jax.random.split(key)
    layer_keys = jax.random.split(kl, max(cfg.bev_layers, 1))
    return {
        "ln_in": layer_norm_init(cfg.d_model),
        # BEVFormer's LearnedPositionalEncoding: an nn.Embedding, N(0, 1).
        "pos": jax.random.normal(kp, (cfg.bev_size ** 2, cfg.d_model)),
        "layers": {f"l{i}": deform_self_layer_init(layer_keys[i], cfg) for i in range(cfg.bev_layers)},
    }


def bev_encoder(params: Params, bev: jax.Array, cfg: ModelConfig, *, key=None, train: bool = False) -> jax.Array:
    """LSS splat (B, S*S, C) -> B (B, S*S, C)."""
    check_bev(bev, cfg)
    x = layer_norm(params["ln_in"], bev)
    keys = split_key(key, max(cfg.bev_layers, 1))
    layer = lambda p, x: deform_self_layer(p[0], x, params["pos"], cfg, key=p[1], train=train)
    return scan_layers(layer, [(params["layers"][f"l{i}"], keys[i]) for i in range(cfg.bev_layers)], x)
