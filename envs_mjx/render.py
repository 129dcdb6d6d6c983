"""Ray casting and panoramic RGB-D-semantic rendering of MJX scenes, inside jit.

`cast_rays` computes exactly what `mjx.ray` computes (same formulas, filters and tie order), but for all
rays at once: each geom type is one dense (R, G_type) block of element-wise arithmetic followed by a
single fused min/argmin reduction, instead of `vmap(mjx.ray)`, whose per-geom gathers and
per-type concatenations dominate its cost. Geom blocks come from the model's static type layout (the
fixed slots of the template model, `envs_mjx.mjcf`), so shapes are static and the whole thing vmaps over
environments whose jax-array model fields carry a batch axis.
"""
from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from .config import RenderConfig

_MINVAL = mujoco.mjMINVAL
_PLANE, _SPHERE, _CAPSULE, _ELLIPSOID, _BOX, _MESH = 0, 2, 3, 4, 6, 7
# mjx.ray concatenates its per-type results in this order; argmin then takes the first minimum, so ties
# between geoms at the same distance go to the earlier type, then the lower geom id.
_RAY_TYPE_ORDER = (_PLANE, _SPHERE, _CAPSULE, _ELLIPSOID, _BOX)
_IGNORED_TYPES = {1, 5}  # hfield, cylinder: mjx.ray skips them too
LIGHT_DIR = np.array([0.35, 0.55, 0.76]) / np.linalg.norm([0.35, 0.55, 0.76])
AMBIENT = 0.35


# ----------------------------------------------------------------------------------------- ray casting
def _safe_div(num, den):
    # mjx's math.safe_div
    return num / (den + _MINVAL * (den == 0))


def _quad(a, b, c):
    """Both roots of a x^2 + 2 b x + c = 0, inf where absent or negative (mjx.ray's _ray_quad)."""
    det = b * b - a * c
    det_2 = jnp.sqrt(jnp.maximum(det, 0))
    x0, x1 = _safe_div(-b - det_2, a), _safe_div(-b + det_2, a)
    x0 = jnp.where((det < _MINVAL) | (x0 < 0), jnp.inf, x0)
    x1 = jnp.where((det < _MINVAL) | (x1 < 0), jnp.inf, x1)
    return x0, x1


def _dot(u, v):
    return u[0] * v[0] + u[1] * v[1] + u[2] * v[2]


def _hit_plane(s, p, v):
    x = -_safe_div(p[2], v[2])
    valid = (v[2] <= -_MINVAL) & (x >= 0)
    for k in (0, 1):
        valid &= (s[k] <= 0) | (jnp.abs(p[k] + x * v[k]) <= s[k])
    return jnp.where(valid, x, jnp.inf)


def _hit_sphere(s, p, v):
    x0, x1 = _quad(_dot(v, v), _dot(v, p), _dot(p, p) - s[0] * s[0])
    return jnp.where(jnp.isinf(x0), x1, x0)


def _hit_capsule(s, p, v):
    r, h = s[0], s[1]
    a = v[0] * v[0] + v[1] * v[1]
    b = v[0] * p[0] + v[1] * p[1]
    c = p[0] * p[0] + p[1] * p[1] - r * r
    x0, x1 = _quad(a, b, c)
    x = jnp.where(jnp.isinf(x0), x1, x0)
    x = jnp.where(jnp.abs(p[2] + x * v[2]) <= h, x, jnp.inf)
    vv = _dot(v, v)
    for sign in (1.0, -1.0):
        dif = (p[0], p[1], p[2] - sign * h)
        x0, x1 = _quad(vv, _dot(v, dif), _dot(dif, dif) - r * r)
        for xc in (x0, x1):
            z = p[2] + xc * v[2]
            on_cap = z >= h if sign > 0 else z <= -h
            x = jnp.where(on_cap & (xc < x), xc, x)
    return x


def _hit_ellipsoid(s, p, v):
    inv = [_safe_div(1.0, s[k] * s[k]) for k in range(3)]
    a = sum(inv[k] * v[k] * v[k] for k in range(3))
    b = sum(inv[k] * v[k] * p[k] for k in range(3))
    c = sum(inv[k] * p[k] * p[k] for k in range(3)) - 1
    x0, x1 = _quad(a, b, c)
    return jnp.where(jnp.isinf(x0), x1, x0)


def _hit_box(s, p, v):
    """mjx.ray's box test on the three faces that can be hit first: per axis k the face on the origin's side
    (sign of p_k) when the origin lies outside that slab, else the face ahead (sign of v_k); the far face of
    an axis is hit after its near one, so the minimum is mjx.ray's minimum over all six. Each face's hit
    parameter is computed with mjx.ray's formula for that face (same rounding)."""
    best = jnp.inf
    for k in range(3):
        side = jnp.where(jnp.abs(p[k]) >= s[k], p[k] >= 0, v[k] >= 0)
        x = jnp.where(side, _safe_div(s[k] - p[k], v[k]), -_safe_div(s[k] + p[k], v[k]))
        i, j = [q for q in range(3) if q != k]
        valid = (jnp.abs(p[i] + x * v[i]) <= s[i]) & (jnp.abs(p[j] + x * v[j]) <= s[j]) & (x >= 0)
        best = jnp.minimum(best, jnp.where(valid, x, jnp.inf))
    return best


_HIT = {_PLANE: _hit_plane, _SPHERE: _hit_sphere, _CAPSULE: _hit_capsule, _ELLIPSOID: _hit_ellipsoid,
        _BOX: _hit_box}


def _min_argmin(x: jax.Array, idx: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """(min, first argmin) over the last axis of (R, G) in one variadic reduction (one pass, fusable). With
    idx (broadcastable to x) the second result is idx at the minimum, ties going to the smallest idx."""
    idx = jax.lax.broadcasted_iota(jnp.int32, x.shape, x.ndim - 1) if idx is None else jnp.broadcast_to(idx, x.shape)

    def pick(a, b):
        (va, ia), (vb, ib) = a, b
        take_b = (vb < va) | ((vb == va) & (ib < ia))
        return jnp.where(take_b, vb, va), jnp.where(take_b, ib, ia)

    return jax.lax.reduce((x, idx), (jnp.array(jnp.inf, x.dtype), jnp.int32(2 ** 31 - 1)), pick, (x.ndim - 1,))


def _index(ids: np.ndarray):
    """A static slice when the ids are contiguous (no gather), else the index array."""
    if ids.size and np.array_equal(ids, np.arange(ids[0], ids[0] + ids.size)):
        return slice(int(ids[0]), int(ids[0]) + ids.size)
    return ids


def geom_filter(m: mjx.Model, geomgroup: Sequence[int] = (), flg_static: bool = True,
                bodyexclude: Sequence[int] | int = -1) -> np.ndarray:
    """(ngeom,) static bool: the geoms `mjx.ray` considers (before its alpha/material test)."""
    if not isinstance(bodyexclude, Sequence):
        bodyexclude = [bodyexclude]
    keep = flg_static | (m.body_weldid[m.geom_bodyid] != 0)
    for b in bodyexclude:
        keep = keep & (m.geom_bodyid != b)
    if geomgroup:
        gg = np.array(geomgroup, dtype=bool)
        keep = keep & gg[np.clip(m.geom_group, 0, mujoco.mjNGROUP)]
    return np.broadcast_to(np.asarray(keep, bool), (m.ngeom,)).copy()


def cast_rays(m: mjx.Model, d: mjx.Data, origins: jax.Array, directions: jax.Array,
              bodyexclude: Sequence[int] | int = -1, geomgroup: Sequence[int] = (),
              flg_static: bool = True, slots: np.ndarray | None = None) -> tuple[jax.Array, jax.Array]:
    """**contract** (dist (R,), geom_id (R,) int32) of R rays, equal to `mjx.ray` ray by ray.

    origins, directions: (R, 3) world frame. As in mjx.ray, directions need not be unit: `dist` is the
    ray parameter t of the hit `origin + t * direction` (the Euclidean distance only for unit directions);
    -1 / -1 on a miss. geomgroup, flg_static and bodyexclude (static ints) filter geoms as in mjx.ray, and
    geoms with alpha 0 and no material (or a transparent material) are invisible. For one environment:
    vmap it over a batch. Meshes are not supported (ValueError); cylinders and height fields are skipped
    like mjx.ray does. slots: optional static (ngeom,) bool, the geoms that can be hit at all (`candidate_geoms`):
    the others are not tested (equal results when they are invisible, e.g. parked slots).
    """
    origins = jnp.asarray(origins)
    directions = jnp.asarray(directions)
    if origins.ndim != 2 or origins.shape[-1] != 3 or directions.shape != origins.shape:
        raise ValueError(f"origins, directions: expected two (R, 3) arrays, got {origins.shape} and "
                         f"{directions.shape}")
    gtype = np.asarray(m.geom_type)
    keep = candidate_geoms(m, slots, geom_filter(m, geomgroup, flg_static, bodyexclude))
    if np.any(keep & (gtype == _MESH)):
        raise ValueError("m.geom_type: cast_rays handles plane, sphere, capsule, ellipsoid and box geoms; "
                         "this model has meshes (use mjx.ray)")
    visible = visible_geoms(m)

    o = [origins[:, None, k] for k in range(3)]
    v = [directions[:, None, k] for k in range(3)]
    best_d = jnp.full(origins.shape[:1], jnp.inf, origins.dtype)
    best_id = jnp.full(origins.shape[:1], -1, jnp.int32)
    for t in _RAY_TYPE_ORDER:
        ids = np.nonzero(keep & (gtype == t))[0]
        if ids.size == 0:
            continue
        sel = _index(ids)
        xpos, xmat, size = d.geom_xpos[sel], d.geom_xmat[sel], m.geom_size[sel]
        dp = [o[k] - xpos[None, :, k] for k in range(3)]
        dist = type_hits(t, dp, v, xmat[None], size[None])
        dist = jnp.where(visible[sel][None, :], dist, jnp.inf)
        dmin, arg = _min_argmin(dist)
        gid = jnp.asarray(ids, jnp.int32)[arg]
        best_d, best_id = merge_type(best_d, best_id, dmin, gid)
    return finish_hits(best_d, best_id, origins.dtype)


def candidate_geoms(m: mjx.Model, slots: np.ndarray | None, keep: np.ndarray) -> np.ndarray:
    """keep (ngeom,) static bool restricted to `slots` ((G,) bool over the first G geoms, the scene slots; the
    geoms after them, the agent's, keep their filter), or keep itself for slots None."""
    if slots is None:
        return keep
    slots = np.asarray(slots, bool)
    if slots.ndim != 1 or slots.size > keep.size:
        raise ValueError(f"slots: expected a (G,) bool mask over at most ngeom = {keep.size} slots, got shape "
                         f"{slots.shape}")
    return keep & np.concatenate([slots, np.ones(keep.size - slots.size, bool)])


def visible_geoms(m: mjx.Model) -> jax.Array:
    """(ngeom,) bool: mjx.ray's alpha / material test (alpha-0 geoms without a material are invisible)."""
    visible = (m.geom_matid != -1) | (m.geom_rgba[:, 3] != 0)
    return visible & ((m.geom_matid == -1) | (m.mat_rgba[m.geom_matid, 3] != 0))


def type_hits(t: int, dp, v, xmat, size) -> jax.Array:
    """Ray parameters of hits on geoms of type t (inf on a miss), elementwise over broadcast shapes.

    dp: 3 arrays, world ray origin minus geom centre; v: 3 arrays, world ray direction; xmat (..., 3, 3) and
    size (..., 3) broadcast against them. The ray goes into each geom's frame as xmat^T dp, xmat^T v, summed
    in mjx.ray's order."""
    lp = [sum(dp[i] * xmat[..., i, j] for i in range(3)) for j in range(3)]
    lv = [sum(v[i] * xmat[..., i, j] for i in range(3)) for j in range(3)]
    return _HIT[t]([size[..., k] for k in range(3)], lp, lv)


def merge_type(best_d, best_id, dmin, gid):
    """The running nearest hit after one more geom type (types in _RAY_TYPE_ORDER): strictly nearer only, so
    an earlier type wins ties, as in mjx.ray."""
    better = dmin < best_d
    return jnp.where(better, dmin, best_d), jnp.where(better, gid, best_id)


def finish_hits(best_d, best_id, dtype):
    """mjx.ray's miss convention: (-1, -1) where nothing was hit."""
    miss = jnp.isinf(best_d)
    return jnp.where(miss, -1.0, best_d).astype(dtype), jnp.where(miss, -1, best_id)


def cast_rays_reference(m: mjx.Model, d: mjx.Data, origins, directions, bodyexclude=-1):
    """`jax.vmap(mjx.ray)` over rays: the reference `cast_rays` is tested (and benchmarked) against.

    mjx.ray moves rays into geom frames with matmuls, which GPUs run in TF32 by default (about 1e-3 relative
    error, enough to flip near-tangent hits); the reference is traced at full float32 precision so that it
    stays a reference there. `cast_rays` uses elementwise products and needs no such setting."""
    with jax.default_matmul_precision("highest"):
        return jax.vmap(lambda p, v: mjx.ray(m, d, p, v, bodyexclude=bodyexclude))(origins, directions)


# --------------------------------------------------------------------------------------------- normals
def surface_normals(m: mjx.Model, d: mjx.Data, points: jax.Array, geom_id: jax.Array) -> jax.Array:
    """(R, 3) unit outward world normals of the geoms `geom_id` (R,) at surface points (R, 3), computed
    analytically per primitive in the geom frame (box: the face whose normalised coordinate is largest;
    sphere / ellipsoid: gradient of the implicit surface; capsule: away from the axis segment;
    plane: +z). Rows with geom_id -1 get (0, 0, 1)."""
    gid = jnp.maximum(geom_id, 0)
    gtype = jnp.asarray(np.asarray(m.geom_type), jnp.int32)[gid]
    xpos, xmat, size = d.geom_xpos[gid], d.geom_xmat[gid], m.geom_size[gid]
    lp = jnp.einsum("rij,ri->rj", xmat, points - xpos)
    n_sphere = lp
    n_ell = lp / jnp.maximum(size * size, _MINVAL)
    n_cap = lp - jnp.stack([jnp.zeros_like(lp[:, 0]), jnp.zeros_like(lp[:, 0]),
                            jnp.clip(lp[:, 2], -size[:, 1], size[:, 1])], -1)
    rel = jnp.abs(lp) / jnp.maximum(size, _MINVAL)
    face = jax.nn.one_hot(jnp.argmax(rel, -1), 3, dtype=lp.dtype)
    n_box = face * jnp.sign(lp)
    n_plane = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0], lp.dtype), lp.shape)
    t = gtype[:, None]
    n = jnp.where(t == _BOX, n_box, jnp.where(t == _SPHERE, n_sphere, jnp.where(
        t == _CAPSULE, n_cap, jnp.where(t == _ELLIPSOID, n_ell, n_plane))))
    n = jnp.einsum("rij,rj->ri", xmat, n)
    n = n / jnp.maximum(jnp.linalg.norm(n, axis=-1, keepdims=True), _MINVAL)
    return jnp.where((geom_id >= 0)[:, None], n, n_plane)


# ------------------------------------------------------------------------------------------- panorama
def panorama_rays(render_cfg: RenderConfig) -> np.ndarray:
    """(K*H*W, 3) float32 ray directions in the agent frame (x forward at yaw 0, y left, z up), ordered
    (view, row top to bottom, column left to right). View k looks at yaw k * 360/K deg counter-clockwise,
    elevation 0, horizontal field of view hfov_deg, square pixels through pixel centres. Each direction has
    a forward (camera-axis) component of exactly 1, so a ray parameter t is the z-depth."""
    c = render_cfg
    check_render_config(c)
    tx = np.tan(np.radians(c.hfov_deg) / 2)
    ty = tx * c.height / c.width
    u = (2 * (np.arange(c.width) + 0.5) / c.width - 1) * tx          # right
    w = (1 - 2 * (np.arange(c.height) + 0.5) / c.height) * ty        # up
    yaw = 2 * np.pi * np.arange(c.num_views) / c.num_views
    fwd = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], -1)       # (K, 3)
    right = np.stack([np.sin(yaw), -np.cos(yaw), np.zeros_like(yaw)], -1)
    up = np.array([0.0, 0.0, 1.0])
    dirs = (fwd[:, None, None] + u[None, None, :, None] * right[:, None, None]
            + w[None, :, None, None] * up)
    return dirs.reshape(-1, 3).astype(np.float32)


def check_render_config(c: RenderConfig):
    """ValueError naming the RenderConfig field that cannot be rendered (before any tracing)."""
    if c.num_views < 1 or c.height < 1 or c.width < 1 or not (0 < c.hfov_deg < 180):
        raise ValueError(f"RenderConfig: need num_views, height, width >= 1 and 0 < hfov_deg < 180, got {c}")
    per = c.views_per_pass if 0 < c.views_per_pass < c.num_views else c.num_views
    if c.num_views % per:
        raise ValueError(f"RenderConfig.views_per_pass = {c.views_per_pass}: must divide num_views = {c.num_views}")
    if c.caster not in ("tiled", "dense"):
        raise ValueError(f"RenderConfig.caster: expected 'tiled' or 'dense', got {c.caster!r}")
    if c.caster == "tiled":
        t = tuple(c.tile_candidates)
        if len(t) != 4 or not all(isinstance(x, (int, np.integer)) and x >= 1 for x in t):
            raise ValueError(f"RenderConfig.tile_candidates: expected 4 ints >= 1 (boxes, spheres, capsules, "
                             f"ellipsoids), got {c.tile_candidates}")
        if c.tile_size < 1 or c.fallback_tiles < 1:
            raise ValueError(f"RenderConfig.tile_size, fallback_tiles: expected ints >= 1, got {c.tile_size}, "
                             f"{c.fallback_tiles}")
    return per


def cast_panorama(m: mjx.Model, d: mjx.Data, origin: jax.Array, dirs: jax.Array, c: RenderConfig,
                  bodyexclude: int = -1, with_fallback: bool = False, slots: np.ndarray | None = None):
    """(dist (R,), geom_id (R,)) of the panorama's rays dirs (R = K*H*W, 3) from origin (3,), equal to
    `cast_rays`: RenderConfig.caster 'dense' tests every ray against every geom, 'tiled' uses
    `envs_mjx.ray_tiles` (culled per tile, exact). views_per_pass views at a time (lax.map over the rest) bound
    the intermediates. with_fallback: also () int32, the tiles the tiled caster re-cast in full (0 if dense).
    slots: the scene slots tested at all (cast_rays), e.g. NavEnv.render_slots."""
    per = check_render_config(c)
    k = c.num_views
    if c.caster == "tiled":
        from . import ray_tiles
        th, tw = ray_tiles.tile_shape(c.height, c.width, c.tile_size)
        tiles = ray_tiles.to_tiles(dirs, k, c.height, c.width, th, tw)

        def one(tdirs):
            return ray_tiles.cast_tiles(m, d, origin, tdirs, tuple(c.tile_candidates), c.fallback_tiles, bodyexclude,
                                        slots)
    else:
        tiles = dirs.reshape(k, -1, 3)

        def one(vdirs):
            r = vdirs.reshape(-1, 3)
            dist, gid = cast_rays(m, d, jnp.broadcast_to(origin, r.shape), r, bodyexclude=bodyexclude, slots=slots)
            return dist, gid, jnp.int32(0)
    if per == k:
        dist, gid, fb = one(tiles)
    else:
        chunks = tiles.reshape(k // per, -1, *tiles.shape[1:])
        dist, gid, fb = jax.lax.map(one, chunks)
        dist, gid, fb = dist.reshape(-1, *tiles.shape[1:-1]), gid.reshape(-1, *tiles.shape[1:-1]), jnp.sum(fb)
    if c.caster == "tiled":
        dist = ray_tiles.from_tiles(dist, k, c.height, c.width, th, tw)
        gid = ray_tiles.from_tiles(gid, k, c.height, c.width, th, tw)
    dist, gid = dist.reshape(-1), gid.reshape(-1)
    return (dist, gid, fb) if with_fallback else (dist, gid)


def _texture(p: jax.Array) -> jax.Array:
    """(R,) procedural albedo modulation in [0.72, 1] from world points: a 0.5 m checker plus two
    incommensurate sine gratings, so that flat surfaces carry visible structure and parallax."""
    cell = jnp.floor(p / 0.5).astype(jnp.int32)
    checker = jnp.mod(cell[:, 0] + cell[:, 1] + cell[:, 2], 2).astype(p.dtype)
    grain = jnp.sin(p @ jnp.array([7.3, 5.1, 6.7], p.dtype)) * jnp.sin(p @ jnp.array([-3.7, 9.2, 4.3], p.dtype))
    return 0.86 + 0.08 * checker + 0.06 * grain


def shade(m: mjx.Model, d: mjx.Data, origins, directions, dist, geom_id) -> jax.Array:
    """(R, 3) RGB in [0, 1]: geom colour x procedural texture x (ambient + Lambertian diffuse from the
    fixed LIGHT_DIR, two-sided: normals are turned to face the ray); black on a miss."""
    hit = geom_id >= 0
    points = origins + jnp.maximum(dist, 0)[:, None] * directions
    n = surface_normals(m, d, points, geom_id)
    n = jnp.where(jnp.sum(n * directions, -1, keepdims=True) > 0, -n, n)
    lam = jnp.maximum(n @ jnp.asarray(LIGHT_DIR, n.dtype), 0.0)
    # a weak head-light term keeps surfaces facing away from the light distinguishable
    vhat = directions / jnp.linalg.norm(directions, axis=-1, keepdims=True)
    head = jnp.abs(jnp.sum(n * vhat, -1))
    light = AMBIENT + (1 - AMBIENT) * (0.75 * lam + 0.25 * head)
    base = m.geom_rgba[jnp.maximum(geom_id, 0), :3]
    rgb = base * (_texture(points) * light)[:, None]
    return jnp.where(hit[:, None], jnp.clip(rgb, 0.0, 1.0), 0.0)


def render_panorama(m: mjx.Model, d: mjx.Data, pose: jax.Array, render_cfg: RenderConfig,
                    camera_height: float, geom_class: jax.Array | None = None,
                    geom_object: jax.Array | None = None, bodyexclude: int = -1,
                    slots: np.ndarray | None = None) -> dict[str, jax.Array]:
    """Panoramic observation of one environment from pose (3,) = (x, y, yaw) at camera_height.

    Returns rgb (K, H, W, 3) float32 in [0, 1]; depth (K, H, W) float32 metres, the z-depth along each
    view's camera axis (as habitat depth sensors, not the Euclidean ray length), clipped to
    [min_depth, max_depth], misses at max_depth; depth_norm (K, H, W) = (depth - min) / (max - min) in
    [0, 1]; semantic (K, H, W) int32 = geom_class[hit geom] and instance (K, H, W) int32 =
    geom_object[hit geom] (-1 on a miss, or where the arrays are not given); geom (K, H, W) int32 hit geom
    id (-1 on a miss). geom_class / geom_object: (ngeom,) per-geom lookup arrays (pad rows past the scene
    slots with -1). bodyexclude: body whose geoms are invisible (the agent's own body). slots: the scene slots
    tested at all (`cast_rays`; NavEnv.render_slots). Jittable and vmappable over environments.
    """
    c = render_cfg
    k, h, w = c.num_views, c.height, c.width
    pose = jnp.asarray(pose)
    if pose.shape != (3,):
        raise ValueError(f"pose: expected (3,) = (x, y, yaw), got {pose.shape}")
    local = jnp.asarray(panorama_rays(c))
    cy, sy = jnp.cos(pose[2]), jnp.sin(pose[2])
    dirs = jnp.stack([cy * local[:, 0] - sy * local[:, 1], sy * local[:, 0] + cy * local[:, 1], local[:, 2]], -1)
    origin = jnp.stack([pose[0], pose[1], jnp.asarray(camera_height, pose.dtype)])
    origins = jnp.broadcast_to(origin, dirs.shape)
    dist, gid = cast_panorama(m, d, origin, dirs, c, bodyexclude, slots=slots)
    rgb = shade(m, d, origins, dirs, dist, gid)
    depth = jnp.where(gid >= 0, dist, c.max_depth)
    depth = jnp.clip(depth, c.min_depth, c.max_depth)
    depth_norm = (depth - c.min_depth) / (c.max_depth - c.min_depth)

    def lookup(table):
        if table is None:
            return jnp.full(gid.shape, -1, jnp.int32)
        return jnp.where(gid >= 0, jnp.asarray(table, jnp.int32)[jnp.maximum(gid, 0)], -1)

    out = dict(rgb=rgb.reshape(k, h, w, 3), depth=depth.reshape(k, h, w), depth_norm=depth_norm.reshape(k, h, w),
               semantic=lookup(geom_class).reshape(k, h, w), instance=lookup(geom_object).reshape(k, h, w),
               geom=gid.reshape(k, h, w))
    return out
