"""Frames and the BEV grid that every module of p3nav_jax shares: agent <-> world transforms and the metre <-> cell
maps of the agent-centred grid.

Its own module rather than part of `lss` because the lifting is only one of its users: the decoders, the planner
and the agent step (`model`) read the grid and the frames too, and should not import the LSS camera model to do
so (`lss` keeps the cameras, the lift and the splat, and imports the grid from here).

Frames
------
- World frame: pose = (x, y, yaw) metres and radians, yaw counter-clockwise.
- Agent frame: x forward, y left, z up, metres, origin at the agent; angles counter-clockwise about z.
- BEV grid of S x S cells of size c (S odd): cell (i, j) (row i, column j, flattened i * S + j) is centred at
  x = (S//2 - i) * c, y = (S//2 - j) * c. Row 0 is the farthest forward, column 0 the farthest left, the agent
  sits in the centre cell (S//2, S//2): the top-down map drawn with forward up. A point belongs to the cell
  whose half-open square [centre - c/2, centre + c/2) in continuous grid units contains it.
  Normalised coordinates (deformable attention, `deform_attn`): (u, v) = ((j + 0.5) / S, (i + 0.5) / S), u
  along columns (the attention's x), v along rows.
- The waypoint heatmap uses the same convention on an (S*U) x (S*U) grid of cells c/U covering the same square.

The grid maps work on jax and numpy arrays alike (numpy at trace time for constant tables, `lss.frustum_cells`).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


# ----------------------------------------------------------------------------------------- agent <-> world
def to_agent_frame(xy: jax.Array, pose: jax.Array) -> jax.Array:
    """World (B, ..., 2) -> agent frame (x forward, y left) of poses (B, 3) = (x, y, yaw)."""
    shape = (pose.shape[0],) + (1,) * (xy.ndim - 2)
    c, s = jnp.cos(pose[:, 2]).reshape(shape), jnp.sin(pose[:, 2]).reshape(shape)
    d = xy - pose[:, :2].reshape(shape + (2,))
    return jnp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def to_world_frame(xy: jax.Array, pose: jax.Array) -> jax.Array:
    """Agent frame (B, ..., 2) of poses (B, 3) -> world (B, ..., 2)."""
    shape = (pose.shape[0],) + (1,) * (xy.ndim - 2)
    c, s = jnp.cos(pose[:, 2]).reshape(shape), jnp.sin(pose[:, 2]).reshape(shape)
    w = jnp.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1)
    return w + pose[:, :2].reshape(shape + (2,))


# ------------------------------------------------------------------------------------------------- grid
def xy_to_grid(xy, size: int, cell: float):
    """Agent-frame metres (..., 2) as (x, y) -> continuous grid coordinates (..., 2) as (row, col).

    Cell (i, j) spans [i, i + 1) x [j, j + 1); works for jax and numpy arrays alike.
    """
    x, y = xy[..., 0], xy[..., 1]
    stack = jnp.stack if isinstance(xy, jax.Array) else np.stack
    return stack([size / 2.0 - x / cell, size / 2.0 - y / cell], -1)


def xy_to_cell(xy, size: int, cell: float):
    """Agent-frame (..., 2) -> (flat index (...,) int32, inside (...,) bool); the index is clipped when outside."""
    xp = jnp if isinstance(xy, jax.Array) else np
    g = xp.floor(xy_to_grid(xy, size, cell))
    inside = (g >= 0).all(-1) & (g < size).all(-1)
    g = xp.clip(g, 0, size - 1).astype(xp.int32)
    return g[..., 0] * size + g[..., 1], inside


def xy_to_normalized(xy, size: int, cell: float):
    """Agent-frame (..., 2) -> normalised (u, v) (..., 2) of the grid (u along columns)."""
    g = xy_to_grid(xy, size, cell)
    return g[..., ::-1] / size


def normalized_to_xy(uv, size: int, cell: float):
    """Normalised (u, v) (..., 2) -> agent-frame (x, y) metres (..., 2); inverse of `xy_to_normalized`."""
    stack = jnp.stack if isinstance(uv, jax.Array) else np.stack
    col, row = uv[..., 0] * size, uv[..., 1] * size
    return stack([(size / 2.0 - row) * cell, (size / 2.0 - col) * cell], -1)


def cell_centres_xy(size: int, cell: float) -> np.ndarray:
    """(size * size, 2) float64 agent-frame centres of the grid cells, row-major."""
    i, j = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
    c = size / 2.0 - 0.5                       # continuous centre i + 0.5 maps to x = (size/2 - i - 0.5) * cell
    return np.stack([(c - i) * cell, (c - j) * cell], -1).reshape(-1, 2).astype(np.float64)
