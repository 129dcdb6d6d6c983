"""A BridgeGap-style waypoint predictor: its own small network over the RGB-D panorama, trained on the waypoint
heatmap targets and then frozen. It is the candidate source of the paper's Base Model and w/o Waypoint Decoder
rows (which have no waypoint decoder), as P3Nav's Base model uses a separately trained predictor.

    view k of the panorama (rgb (H, W, 3), depth (H, W)) --convs (3x3, stride 2, ReLU), mean pool--> (C,)
    + Linear(cos, sin of the view's yaw)                                               view tokens (K, dim)
    --L post-norm transformer encoder layers across the views--> flatten (K dim) --MLP--> heatmap (Hh, Hh)

BridgeGap's predictor works the same way (per-view RGB and depth encoders, a transformer across the 12 views, an
MLP to the heatmap); its heatmap is polar (120 headings x 12 distances), this one is P3Nav's Cartesian BEV grid
(`waypoint_decoder.heatmap_grid`), so it trains on the targets the waypoint decoder trains on and decodes with
the same NMS and depth filter (`waypoint_decoder.decode_waypoints`). Loss: MSE against the target (BridgeGap).
Pure functions over a parameter dict; `init(key, pcfg, mcfg, num_views)`, `heatmap(params, rgb, depth, pcfg,
mcfg)`.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp


from .attention import encoder_layer, encoder_layer_init
from .backbone import backbone_inputs
from .config import ModelConfig, PredictorConfig
from .layers import Params, conv2d, conv2d_init, dense, dense_init, mlp, mlp_init
from .lss import view_yaws
from .waypoint_decoder import decode_waypoints, heatmap_grid, heatmap_loss

__all__ = ["init", "heatmap", "loss", "candidates"]


def init(key, pcfg: PredictorConfig, mcfg: ModelConfig, num_views: int) -> Params:
    """Parameters for panoramas of num_views views: convs {c0, c1, ...}, proj, yaw, layers {l0, ...}, head."""
    if not pcfg.widths:
        raise ValueError("predictor.widths: expected at least one convolution width")
    if pcfg.dim % pcfg.heads:
        raise ValueError(f"predictor.dim = {pcfg.dim} must be a multiple of predictor.heads = {pcfg.heads}")
    ks = jax.random.split(key, len(pcfg.widths) + pcfg.layers + 3)
    c_in, convs = 4, {}
    for i, w in enumerate(pcfg.widths):
        convs[f"c{i}"] = conv2d_init(ks[i], 3, 3, c_in, w, gain=math.sqrt(2.0))   # ReLU
        c_in = w
    n = len(pcfg.widths)
    hh, _ = heatmap_grid(mcfg)
    return {"convs": convs, "proj": dense_init(ks[n], c_in, pcfg.dim), "yaw": dense_init(ks[n + 1], 2, pcfg.dim),
            "layers": {f"l{i}": encoder_layer_init(ks[n + 2 + i], pcfg.dim, pcfg.heads, pcfg.ffn_dim)
                       for i in range(pcfg.layers)},
            "head": mlp_init(ks[-1], [num_views * pcfg.dim, pcfg.head_hidden, hh * hh])}


def heatmap(params: Params, rgb: jax.Array, depth: jax.Array, pcfg: PredictorConfig, mcfg: ModelConfig) -> jax.Array:
    """rgb (B, K, H, W, 3) in [0, 1], depth (B, K, H, W) metres -> raw heatmap (B, Hh, Hh) in the BEV frame."""
    x = backbone_inputs(rgb, depth, mcfg)                                     # (B, K, H, W, 4)
    b, k = x.shape[:2]
    x = x.reshape((b * k,) + x.shape[2:])
    for i in range(len(pcfg.widths)):
        x = jax.nn.relu(conv2d(params["convs"][f"c{i}"], x, stride=2, impl=mcfg.conv_impl))
    tok = dense(params["proj"], x.mean((1, 2))).reshape(b, k, pcfg.dim)       # (B, K, dim)
    yaw = jnp.asarray(view_yaws(k), jnp.float32)
    tok = tok + dense(params["yaw"], jnp.stack([jnp.cos(yaw), jnp.sin(yaw)], -1))[None]
    for i in range(pcfg.layers):
        tok = encoder_layer(params["layers"][f"l{i}"], tok, pcfg.heads)
    hh, _ = heatmap_grid(mcfg)
    return mlp(params["head"], tok.reshape(b, k * pcfg.dim)).reshape(b, hh, hh)


def loss(params: Params, rgb, depth, target: jax.Array, pcfg: PredictorConfig, mcfg: ModelConfig) -> jax.Array:
    """MSE of the heatmap against the waypoint target (B, Hh, Hh) (`waypoint_decoder.heatmap_target`, BridgeGap)."""
    return heatmap_loss(heatmap(params, rgb, depth, pcfg, mcfg), target)


def candidates(params: Params, rgb, depth, pcfg: PredictorConfig, mcfg: ModelConfig):
    """The frozen predictor's candidates: (B, P, 2) agent-frame metres, (B, P) scores, (B, P) bool, decoded as the
    waypoint decoder's are (NMS, depth filter); no gradient flows into the predictor."""
    params = jax.lax.stop_gradient(params)
    return decode_waypoints(heatmap(params, rgb, depth, pcfg, mcfg), depth, mcfg)


