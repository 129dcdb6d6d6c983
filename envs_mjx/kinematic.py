"""Kinematic agent (`EnvConfig.physics = "kinematic"`): the capsule slides along obstacles without dynamics.

A FORWARD step is `kinematic_substeps` equal moves along the heading; after each, `kinematic_passes` push-out
passes each move the agent out of its deepest overlap with the house's primitives, horizontally (the agent is
planar), by the overlap along the contact normal. What remains of a move into a wall is its component along the
wall: the agent slides, as VLN-CE's navmesh agent and the frictionless MJX agent do. A move whose push-outs
leave the agent overlapping something by more than ACCEPT_OVERLAP (and by more than before the move) is undone:
between two obstacles closer than the agent's diameter the passes only shuttle it from one to the other, and it
would squeeze into the gap (5.6 cm overlaps in 20k random actions on `paper` houses, H100, 2026-12-22), where the
navmesh agent and the MJX agent stop. Turning never collides (the capsule is symmetric about its axis).

Distances are between the capsule's vertical axis segment and each primitive (`envs_mjx.primitive_distance`):
exact for spheres and capsules, and for boxes and ellipsoids whose local z axis is vertical (every house geom:
yaw-only); for tilted boxes and ellipsoids the nearest axis point is the one nearest their centre in their
scaled frame (an approximation). Parked slots lie far below the house and never touch.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .primitive_distance import (box_closest, scaled_nearest, segment_ellipsoid, segment_point_params,
                                 segment_segment)
from .scene_types import GEOM_BOX, GEOM_CAPSULE, GEOM_ELLIPSOID, GEOM_SPHERE

_TINY = 1e-9
ACCEPT_OVERLAP = 0.01   # metres: a substep ending deeper than this in an obstacle (and deeper than it began) is undone
_MIN_HORIZONTAL = 0.2    # a contact normal this close to vertical pushes at most 1 / 0.2^2 = 25x its overlap


def _unit(v):
    return v / jnp.maximum(jnp.linalg.norm(v, axis=-1, keepdims=True), _TINY)


def signed_distances(gtype: int, a, b, xpos, xmat, size):
    """(signed distance (G,), world unit normal (G, 3) from the geom towards the segment) of the segment a..b
    (3,) to G geoms of one type: centres xpos (G, 3), frames xmat (G, 3, 3), MuJoCo sizes (G, 3)."""
    if gtype == GEOM_SPHERE:
        pt = a + segment_point_params(a, b, xpos)[:, None] * (b - a)
        rel = pt - xpos
        return jnp.linalg.norm(rel, axis=-1) - size[:, 0], _unit(rel)
    if gtype == GEOM_CAPSULE:
        half = xmat[:, :, 2] * size[:, 1:2]
        pa, pb = segment_segment(jnp.broadcast_to(a, xpos.shape), jnp.broadcast_to(b, xpos.shape),
                                 xpos - half, xpos + half)
        rel = pa - pb
        return jnp.linalg.norm(rel, axis=-1) - size[:, 0], _unit(rel)
    la = jnp.einsum("gij,gi->gj", xmat, a - xpos)          # segment in each geom's frame
    lb = jnp.einsum("gij,gi->gj", xmat, b - xpos)
    if gtype == GEOM_BOX:
        pt = la + scaled_nearest(la, lb, size)[:, None] * (lb - la)
        _, sd, n = box_closest(pt, size)
    elif gtype == GEOM_ELLIPSOID:
        _, x, sd = segment_ellipsoid(la, lb, size, refine=0)
        n = _unit(x / (size * size))
    else:
        raise ValueError(f"geom type {gtype}: the kinematic agent handles boxes, spheres, capsules, ellipsoids")
    return sd, jnp.einsum("gij,gj->gi", xmat, n)


def deepest_overlap(types: np.ndarray, xy, z_range, radius: float, xpos, xmat, size):
    """(overlap () = radius - signed distance of the nearest geom, its unit normal (3,)) of the agent's capsule
    at xy (2,): its axis is the vertical segment z_range = (lo, hi) at xy. types (G,) static geom types of the
    rows of xpos (G, 3), xmat (G, 3, 3), size (G, 3)."""
    a = jnp.stack([xy[0], xy[1], jnp.asarray(z_range[0], xy.dtype)])
    b = jnp.stack([xy[0], xy[1], jnp.asarray(z_range[1], xy.dtype)])
    sds, normals = [], []
    for t in (GEOM_BOX, GEOM_SPHERE, GEOM_CAPSULE, GEOM_ELLIPSOID):
        ids = np.flatnonzero(types == t)
        if ids.size:
            sl = slice(int(ids[0]), int(ids[-1]) + 1) if np.all(np.diff(ids) == 1) else ids
            sd, n = signed_distances(t, a, b, xpos[sl], xmat[sl], size[sl])
            sds.append(sd)
            normals.append(n)
    sd, n = jnp.concatenate(sds), jnp.concatenate(normals)
    i = jnp.argmin(sd)
    return radius - sd[i], n[i]


def push_out(types, xy, z_range, radius: float, xpos, xmat, size):
    """xy (2,) moved horizontally out of the deepest overlap (unchanged where there is none)."""
    overlap, n = deepest_overlap(types, xy, z_range, radius, xpos, xmat, size)
    nxy = n[:2]
    step = nxy * jnp.maximum(overlap, 0.0) / jnp.maximum(jnp.sum(nxy * nxy), _MIN_HORIZONTAL ** 2)
    return xy + step


def slide(types, xy, delta, z_range, radius: float, xpos, xmat, size, substeps: int, passes: int):
    """**contract** xy (2,) after moving by delta (2,) in `substeps` equal moves, each followed by `passes`
    push-outs and undone where it still ends more than ACCEPT_OVERLAP (and more than it began) inside an obstacle
    (unrolled: straight-line code)."""
    before = deepest_overlap(types, xy, z_range, radius, xpos, xmat, size)[0]
    for _ in range(substeps):
        moved = xy + delta / substeps
        for _ in range(passes):
            moved = push_out(types, moved, z_range, radius, xpos, xmat, size)
        after = deepest_overlap(types, moved, z_range, radius, xpos, xmat, size)[0]
        ok = after <= jnp.maximum(before, ACCEPT_OVERLAP)
        xy = jnp.where(ok, moved, xy)
        before = jnp.where(ok, after, before)
    return xy
