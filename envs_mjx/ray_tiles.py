"""Tiled ray casting of panoramas: per-tile frustum culling, the nearest candidates per tile, exact fallback.

All rays of a panorama start at the camera. Rays are grouped in tiles (a few pixels square); a tile's rays lie
in a cone (axis, half-angle) and have a longest direction |v|max. A geom is a candidate of a tile when its
bounding sphere meets the cone, and no ray of the tile can hit it before the lower bound
lb = gap / |v|max, gap the distance from the origin to the geom (boxes) or to its bounding sphere (others). Per geom type each tile tests only its k candidates of
smallest lb (sorted by lb, ties to the lower id). The result equals the full cast (`render.cast_rays`, hence
mjx.ray) whenever every ray of the tile hit something nearer than the (k+1)-th candidate's lb of every type
(or the type has no (k+1)-th candidate): no geom left out can be hit first. Tiles where that fails are cast
again against every geom, a few tiles per iteration of a while loop (under vmap it runs for the batch member
with the most such tiles; in closed houses there are few or none). Parked (invisible) slots are never
candidates, so they cost only the cone test.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from . import render
from .render import _BOX, _CAPSULE, _ELLIPSOID, _MINVAL, _PLANE, _RAY_TYPE_ORDER, _SPHERE

CANDIDATE_TYPES = (_BOX, _SPHERE, _CAPSULE, _ELLIPSOID)   # the order of RenderConfig.tile_candidates
_CONE_MARGIN = 1e-3       # radians added to every tile's half-angle (float32 rounding of the angles)
_LB_SHRINK = 1e-4         # relative slack on the lower bounds (float32 rounding of the hit parameters)


def tile_shape(height: int, width: int, tile_size: int) -> tuple[int, int]:
    """(th, tw): tile_size where it divides the image side, else the largest common divisor."""
    if tile_size < 1:
        raise ValueError(f"RenderConfig.tile_size: expected an int >= 1, got {tile_size}")
    return math.gcd(height, tile_size), math.gcd(width, tile_size)


def to_tiles(x: jax.Array, views: int, height: int, width: int, th: int, tw: int) -> jax.Array:
    """(K*H*W, ...) in (view, row, column) order -> (T, th*tw, ...) tiles, T = K * H/th * W/tw."""
    rest = x.shape[1:]
    x = x.reshape(views, height // th, th, width // tw, tw, *rest)
    x = jnp.moveaxis(x, 3, 2)
    return x.reshape(views * (height // th) * (width // tw), th * tw, *rest)


def from_tiles(x: jax.Array, views: int, height: int, width: int, th: int, tw: int) -> jax.Array:
    """Inverse of `to_tiles`: (T, th*tw, ...) -> (K*H*W, ...)."""
    rest = x.shape[2:]
    x = x.reshape(views, height // th, width // tw, th, tw, *rest)
    x = jnp.moveaxis(x, 2, 3)
    return x.reshape(views * height * width, *rest)


def tile_cones(dirs: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """dirs (T, n, 3) -> (axis (T, 3) unit, half-angle (T,) radians incl. margin, |v|max (T,))."""
    norm = jnp.linalg.norm(dirs, axis=-1, keepdims=True)
    u = dirs / jnp.maximum(norm, _MINVAL)
    axis = jnp.sum(u, 1)
    axis = axis / jnp.maximum(jnp.linalg.norm(axis, axis=-1, keepdims=True), _MINVAL)
    ang = _angle(u, axis[:, None, :])
    return axis, jnp.max(ang, 1) + _CONE_MARGIN, jnp.max(norm[..., 0], 1)


def _angle(a, b):
    """Angle between vectors (..., 3) (atan2 form: accurate for small angles)."""
    return jnp.arctan2(jnp.linalg.norm(jnp.cross(a, b), axis=-1), jnp.sum(a * b, -1))


def bounding_radius(gtype: int, size: jax.Array) -> jax.Array:
    """(G,) radius of a sphere about the geom centre holding the whole geom, slightly enlarged."""
    if gtype == _BOX:
        r = jnp.linalg.norm(size, axis=-1)
    elif gtype == _SPHERE:
        r = size[:, 0]
    elif gtype == _CAPSULE:
        r = size[:, 0] + size[:, 1]
    elif gtype == _ELLIPSOID:
        r = jnp.max(size, -1)
    else:
        raise ValueError(f"geom type {gtype}: no bounding sphere")
    return r * (1 + 1e-5) + 1e-6


def origin_gap(gtype: int, origin, xpos, xmat, size, radius) -> jax.Array:
    """(G,) a lower bound of the distance from origin (3,) to any point of each geom: exact for boxes (point-box
    distance in the box frame; walls are long, their bounding spheres loose), the bounding sphere's otherwise."""
    if gtype == _BOX:
        local = jnp.einsum("gij,gi->gj", xmat, origin - xpos)
        return jnp.linalg.norm(jnp.maximum(jnp.abs(local) - size, 0.0), axis=-1) * (1 - 1e-5)
    return jnp.maximum(jnp.linalg.norm(xpos - origin, axis=-1) - radius, 0.0)


def candidate_bounds(origin, axis, half_angle, vmax, centre, radius, gap, usable) -> jax.Array:
    """(T, G) lower bound of any tile ray's hit parameter on each geom (inf: the geom is no candidate).

    origin (3,); axis (T, 3), half_angle (T,), vmax (T,) from `tile_cones`; centre (G, 3), radius (G,) bounding
    spheres; gap (G,) lower bounds of the distance from the origin (`origin_gap`); usable (G,) bool (visible
    and not filtered out). A hit at parameter t lies t |v| <= t vmax from the origin, so t >= gap / vmax."""
    w = centre - origin
    dist = jnp.linalg.norm(w, axis=-1)                                        # (G,)
    inside = dist <= radius
    beta = jnp.arcsin(jnp.clip(radius / jnp.maximum(dist, _MINVAL), 0.0, 1.0))
    theta = _angle(w[None], axis[:, None, :])                                 # (T, G)
    meets = inside[None] | (theta <= half_angle[:, None] + beta[None])
    lb = gap[None] / vmax[:, None] * (1 - _LB_SHRINK)
    return jnp.where(meets & usable[None], lb, jnp.inf)


def _nearest(lb: jax.Array, k: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """lb (T, G) -> (indices (T, k) of the k smallest, their lb (T, k), the (k+1)-th smallest lb (T,), inf when
    there is none)."""
    g = lb.shape[1]
    if k >= g:
        return jnp.broadcast_to(jnp.arange(g, dtype=jnp.int32), lb.shape), lb, jnp.full(lb.shape[:1], jnp.inf)
    neg, idx = jax.lax.top_k(-lb, k + 1)
    return idx[:, :k], -neg[:, :k], -neg[:, k]


def cast_tiles(m: mjx.Model, d: mjx.Data, origin: jax.Array, dirs: jax.Array, candidates: tuple[int, ...],
               fallback_tiles: int = 8, bodyexclude: int = -1,
               slots: np.ndarray | None = None) -> tuple[jax.Array, jax.Array, jax.Array]:
    """**contract** (dist (T, n), geom_id (T, n) int32, fallback () int32 tiles re-cast in full) of rays from
    one origin (3,) along dirs (T, n, 3) grouped in tiles, equal to `render.cast_rays` (= mjx.ray) ray by ray.

    candidates: per type of CANDIDATE_TYPES the candidates each tile tests (static ints >= 1). Same filters as
    cast_rays with flg_static True and no geomgroup (slots as there); planes are always tested (no bounding
    sphere)."""
    if dirs.ndim != 3 or dirs.shape[-1] != 3 or origin.shape != (3,):
        raise ValueError(f"origin, dirs: expected (3,) and (T, n, 3), got {origin.shape} and {dirs.shape}")
    if len(candidates) != len(CANDIDATE_TYPES) or min(candidates) < 1:
        raise ValueError(f"RenderConfig.tile_candidates: expected {len(CANDIDATE_TYPES)} ints >= 1 (boxes, "
                         f"spheres, capsules, ellipsoids), got {candidates}")
    gtype = np.asarray(m.geom_type)
    keep = render.candidate_geoms(m, slots, render.geom_filter(m, (), True, bodyexclude))
    if np.any(keep & (gtype == render._MESH)):
        raise ValueError("m.geom_type: cast_tiles handles plane, sphere, capsule, ellipsoid and box geoms")
    visible = render.visible_geoms(m)
    t_count, n = dirs.shape[:2]
    axis, half, vmax = tile_cones(dirs)
    k_of = dict(zip(CANDIDATE_TYPES, candidates))
    v = [dirs[:, :, None, k] for k in range(3)]                               # (T, n, 1)
    best_d = jnp.full((t_count, n), jnp.inf, dirs.dtype)
    best_id = jnp.full((t_count, n), -1, jnp.int32)
    next_lb = jnp.full((t_count,), jnp.inf, dirs.dtype)
    for t in _RAY_TYPE_ORDER:
        ids = np.nonzero(keep & (gtype == t))[0]
        if ids.size == 0:
            continue
        sel = render._index(ids)
        xpos, xmat, size = d.geom_xpos[sel], d.geom_xmat[sel], m.geom_size[sel]
        gid = jnp.asarray(ids, jnp.int32)
        if t == _PLANE:
            pick = jnp.broadcast_to(jnp.arange(ids.size), (t_count, ids.size))
            usable = jnp.broadcast_to(visible[sel], pick.shape)
        else:
            radius = bounding_radius(t, size)
            gap = origin_gap(t, origin, xpos, xmat, size, radius)
            lb = candidate_bounds(origin, axis, half, vmax, xpos, radius, gap, visible[sel])
            pick, lb_k, lb_next = _nearest(lb, k_of[t])
            usable = jnp.isfinite(lb_k)
            next_lb = jnp.minimum(next_lb, lb_next)
        # per (tile, candidate): origin minus centre, then every ray of the tile against the tile's candidates
        dp = [(origin[k] - xpos[:, k])[pick][:, None, :] for k in range(3)]  # (T, 1, k)
        dist = render.type_hits(t, dp, v, xmat[pick][:, None], size[pick][:, None])
        dist = jnp.where(usable[:, None, :], dist, jnp.inf)
        dmin, g = render._min_argmin(dist, gid[pick][:, None, :])
        best_d, best_id = render.merge_type(best_d, best_id, dmin, g)
    # decided: every ray's hit is nearer than anything left out of the candidate lists
    decided = jnp.isinf(next_lb) | (jnp.max(best_d, 1) < next_lb)
    best_d, best_id = _fallback(m, d, origin, dirs, best_d, best_id, decided, fallback_tiles, bodyexclude, slots)
    dist, ids = render.finish_hits(best_d, best_id, dirs.dtype)
    return dist, ids, jnp.sum(~decided).astype(jnp.int32)


def _fallback(m, d, origin, dirs, best_d, best_id, decided, chunk: int, bodyexclude: int, slots):
    """Tiles not decided re-cast against every geom (`render.cast_rays`), `chunk` tiles per loop iteration."""
    t_count, n = dirs.shape[:2]
    chunk = max(1, min(int(chunk), t_count))
    todo = jnp.sum(~decided)
    order = jnp.nonzero(~decided, size=t_count + chunk, fill_value=0)[0]     # undecided tiles first

    def body(c):
        i, bd, bi = c
        tiles = jax.lax.dynamic_slice(order, (i * chunk,), (chunk,))
        live = (i * chunk + jnp.arange(chunk)) < todo
        rays = dirs[tiles].reshape(chunk * n, 3)
        dist, gid = render.cast_rays(m, d, jnp.broadcast_to(origin, rays.shape), rays, bodyexclude=bodyexclude,
                                     slots=slots)
        dist = jnp.where(gid >= 0, dist, jnp.inf).reshape(chunk, n)
        gid = gid.reshape(chunk, n)
        # rows past the undecided tiles hold a filler index: their writes are dropped (out of bounds)
        dest = jnp.where(live, tiles, t_count)
        bd = bd.at[dest].set(dist, mode="drop")
        bi = bi.at[dest].set(gid, mode="drop")
        return i + 1, bd, bi

    _, best_d, best_id = jax.lax.while_loop(lambda c: c[0] * chunk < todo, body, (jnp.int32(0), best_d, best_id))
    return best_d, best_id
