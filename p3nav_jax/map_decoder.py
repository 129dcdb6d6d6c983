"""Map decoder: a learned S x S x C query attends to the BEV B through a deformable transformer decoder
-> map features M (B, S*S, C); M is then downsampled to one map-semantics latent m (C_m) regressed with MSE.

Per layer (post-norm): deformable self-attention over the query grid (a dense 225-cell query, so the encoder's
single-level deformable attention stands in for full self-attention), deformable cross-attention to B from the
query's own cell centre, FFN. Downsampling ("compact design" of the paper): `map_down_convs` 3x3 stride-2
convolutions with ReLU, flatten, Linear -> C_m.

Parameters: {'query' (S*S, C), 'pos' (S*S, C), 'layers': {'l0': {'self_attn', 'ln1', 'cross_attn', 'ln2', 'ffn',
'ln3'}}, 'down': {'c0', ...}, 'latent': dense}.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from .attention import ffn, ffn_init
from .blocks import check_bev, grid_msda, grid_msda_init, grid_refs, residual_norm
from .config import ModelConfig
from .layers import (Params, conv2d, conv2d_init, dense, dense_init, init_program, layer_norm_init, scan_layers,
                     split_key)


def down_size(cfg: ModelConfig) -> int:
    """Side of the map feature after the stride-2 SAME convolutions."""
    s = cfg.bev_size
    for _ in range(cfg.map_down_convs):
        s = math.ceil(s / 2)
    return s


def dense_decoder_layer_init(key, cfg: ModelConfig) -> Params:
    """Deformable self-attention + deformable cross-attention + FFN, for S x S grid queries."""
    ks, kx, kf = jax.random.split(key, 3)
    c = cfg.d_model
    return {"self_attn": grid_msda_init(ks, cfg), "ln1": layer_norm_init(c), "cross_attn": grid_msda_init(kx, cfg),
            "ln2": layer_norm_init(c), "ffn": ffn_init(kf, c, cfg.ffn_dim), "ln3": layer_norm_init(c)}


@init_program
def map_decoder_init(key, cfg: ModelConfig) -> Params:
    kq, kp, kl, kd, km = jax.random.split(key, 5)
    c, s2 = cfg.d_model, cfg.bev_size ** 2
    layer_keys = jax.random.split(kl, max(cfg.map_layers, 1))
    down_keys = jax.random.split(kd, max(cfg.map_down_convs, 1))
    return {
        "query": jax.random.normal(kq, (s2, c)),
        "pos": jax.random.normal(kp, (s2, c)),
        "layers": {f"l{i}": dense_decoder_layer_init(layer_keys[i], cfg) for i in range(cfg.map_layers)},
        "down": {f"c{i}": conv2d_init(down_keys[i], 3, 3, c, c) for i in range(cfg.map_down_convs)},
        "latent": dense_init(km, down_size(cfg) ** 2 * c, cfg.map_latent_dim),
    }


def map_decoder(params: Params, bev: jax.Array, cfg: ModelConfig, *, key=None,
                train: bool = False) -> tuple[jax.Array, jax.Array]:
    """B (B, S*S, C) -> (M (B, S*S, C), m (B, C_m))."""
    check_bev(bev, cfg)
    b, s, c = bev.shape[0], cfg.bev_size, cfg.d_model
    refs = grid_refs(cfg, b)
    pos = params["pos"]
    x = jnp.broadcast_to(params["query"], bev.shape)
    keys = split_key(key, 3 * max(cfg.map_layers, 1))

    def layer(p, x):
        lp, k = p
        x = residual_norm(lp["ln1"], x, grid_msda(lp["self_attn"], x + pos, refs, x, cfg), k[0], cfg, train)
        x = residual_norm(lp["ln2"], x, grid_msda(lp["cross_attn"], x + pos, refs, bev, cfg), k[1], cfg, train)
        return residual_norm(lp["ln3"], x, ffn(lp["ffn"], x, jax.nn.relu), k[2], cfg, train)
    x = scan_layers(layer, [(params["layers"][f"l{i}"], keys[3 * i:3 * i + 3]) for i in range(cfg.map_layers)], x)
    y = x.reshape(b, s, s, c)
    for i in range(cfg.map_down_convs):
        y = jax.nn.relu(conv2d(params["down"][f"c{i}"], y, stride=2, impl=cfg.conv_impl))
    return x, dense(params["latent"], y.reshape(b, -1))


def map_loss(latent: jax.Array, target: jax.Array) -> jax.Array:
    """MSE over batch and channels. latent, target (B, C_m)."""
    if latent.shape != target.shape:
        raise ValueError(f"map_latent target must be (B, C_m) = {latent.shape}, got {target.shape}")
    return jnp.mean((latent - target) ** 2)
