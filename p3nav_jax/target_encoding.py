"""How Model I's regression targets are encoded: the object box code and the waypoint heatmap's scale.

Shared by the decoders (their losses and decoding) and the planner's modular variant, which re-encodes the
decoded outputs in the same code (`planner._object_symbols`, `planner._waypoint_grid`); both import it from here
so that the planner does not depend on the decoders' internals.

Boxes, (..., 7): (cx, cy, w, l, sin yaw, cos yaw, h), agent frame (`geometry`); the code is
(cx, cy, log w, log l, sin, cos, log h) (`encode_boxes`, BEVFormer's `normalize_bbox`), with log sizes clipped to
[LOG_SIZE_MIN, LOG_SIZE_MAX] where they are decoded (`object_decoder.decode_boxes`).

Waypoint heatmap: a target is a sum of Gaussians normalised by its maximum and scaled to HEATMAP_PEAK
(`waypoint_decoder.heatmap_target`).
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

LOG_SIZE_MIN, LOG_SIZE_MAX = -7.0, 5.0      # log-size clip: 1 mm .. 148 m
HEATMAP_PEAK = 10.0                          # BridgeGap scales the normalised target by 10


def encode_boxes(boxes: jax.Array) -> jax.Array:
    """(..., 7) (cx, cy, w, l, sin, cos, h) -> (..., 7) (cx, cy, log w, log l, sin, cos, log h), the space of the
    L1 loss; sizes are floored at exp(LOG_SIZE_MIN) so that a zero size has a finite code."""
    logs = jnp.log(jnp.maximum(boxes[..., jnp.array([2, 3, 6])], math.exp(LOG_SIZE_MIN)))
    return jnp.concatenate([boxes[..., :2], logs[..., :2], boxes[..., 4:6], logs[..., 2:]], -1)
