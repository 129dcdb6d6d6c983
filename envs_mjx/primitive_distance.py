"""Closest points between a segment (a capsule's axis) and the house's primitives, in straight-line code.

Shared by the kinematic agent (`envs_mjx.kinematic`) and the patched MJX capsule-ellipsoid collider
(`envs_mjx.mjcf`). No loops: every iteration is unrolled (a few Newton steps), so XLA fuses each into one kernel
instead of launching a loop body per step.

Point-ellipsoid: the closest surface point of p is x_i = a_i^2 p_i / (t + a_i^2), t the root of
f(t) = sum (a_i p_i / (t + a_i^2))^2 - 1 (t > 0 outside, -min a^2 < t < 0 inside); f is convex and decreasing,
so Newton steps from a start left of the root (where one term alone is >= 1) rise monotonically to it. Segment-primitive: for a primitive symmetric about a plane through its centre and
convex (box, ellipsoid), the distance along a line perpendicular to that plane is convex and symmetric, so the
nearest line point lies in the plane: the line point nearest the centre in the primitive's scaled frame is exact
for lines along a principal axis (an upright agent beside upright furniture) and a start point otherwise.
"""
from __future__ import annotations

import jax.numpy as jnp

_TINY = 1e-12


def ellipsoid_closest(p, axes, iters: int = 8):
    """(closest surface point (..., 3), signed distance (...,), negative inside) of points p (..., 3) to
    ellipsoids of semi-axes axes (..., 3), both in the ellipsoid frame."""
    sign = jnp.where(p < 0, -1.0, 1.0)
    q = jnp.abs(p)
    a2 = axes * axes
    inside = jnp.sum((q / axes) ** 2, -1) < 1.0
    # a start left of the root: where t <= a_i q_i - a_i^2 the i-th term alone is >= 1, so f >= 0
    t = jnp.max(axes * q - a2, -1)
    t = jnp.where(inside, t, jnp.maximum(t, 0.0))
    for _ in range(iters):
        den = jnp.maximum(t[..., None] + a2, _TINY)
        w = axes * q / den
        f = jnp.sum(w * w, -1) - 1.0
        df = -2.0 * jnp.sum(w * w / den, -1)
        # f convex and decreasing: Newton steps from the left stay left of the root and rise to it
        t = t - jnp.maximum(f, 0.0) / jnp.minimum(df, -_TINY)
    x = sign * a2 * q / jnp.maximum(t[..., None] + a2, _TINY)
    dist = jnp.linalg.norm(p - x, axis=-1)
    return x, jnp.where(inside, -dist, dist)


def scaled_nearest(a, b, scale):
    """(...,) segment parameter s in [0, 1] of the point of a + s (b - a) nearest the origin in coordinates
    divided by scale (..., 3) (a, b (..., 3) in the primitive's frame)."""
    u, inv = b - a, 1.0 / (scale * scale)
    den = jnp.sum(u * u * inv, -1)
    return jnp.clip(-jnp.sum(a * u * inv, -1) / jnp.maximum(den, _TINY), 0.0, 1.0)


def segment_ellipsoid(a, b, axes, refine: int = 6):
    """(segment point (..., 3), closest surface point (..., 3), signed distance (...,)) of the segment a..b to
    ellipsoids of semi-axes axes (all in the ellipsoid frame).

    The start is `scaled_nearest` (exact for a segment along a principal axis). With refine > 0, that many
    bisection steps on the sign of the distance's derivative along the segment (the distance is convex along
    it) and a final secant step on the derivative bracket the nearest point of any other segment; the nearer
    of the two candidates is returned."""
    u = b - a

    def at(s):
        pt = a + s[..., None] * u
        x, sd = ellipsoid_closest(pt, axes)
        slope = jnp.sum(x / (axes * axes) * u, -1)        # sign of d(distance)/ds: outward normal . u
        slope = slope / jnp.maximum(jnp.linalg.norm(x / (axes * axes), axis=-1), _TINY)
        return (pt, x, sd), slope

    best, _ = at(scaled_nearest(a, b, axes))
    if refine:
        lo, hi = jnp.zeros(a.shape[:-1]), jnp.ones(a.shape[:-1])
        g_lo, g_hi = at(lo)[1], at(hi)[1]
        for _ in range(refine):
            mid = 0.5 * (lo + hi)
            g = at(mid)[1]
            grows = g > 0                                  # the minimum lies towards a
            lo, g_lo = jnp.where(grows, lo, mid), jnp.where(grows, g_lo, g)
            hi, g_hi = jnp.where(grows, mid, hi), jnp.where(grows, g, g_hi)
        s = jnp.where(g_hi > g_lo, lo - g_lo * (hi - lo) / jnp.maximum(g_hi - g_lo, _TINY), 0.5 * (lo + hi))
        other, _ = at(jnp.clip(s, lo, hi))
        take = other[2] < best[2]
        best = tuple(jnp.where(take[..., None] if v.ndim > take.ndim else take, o, v) for v, o in zip(best, other))
    return best


def box_closest(p, half):
    """(closest surface point (..., 3), signed distance (...,), outward unit normal (..., 3)) of points p to
    boxes of half-extents half, in the box frame (inside: the nearest face)."""
    out = jnp.abs(p) - half
    clamped = jnp.clip(p, -half, half)
    outside = jnp.any(out > 0, -1)
    d_out = jnp.linalg.norm(p - clamped, axis=-1)
    face = jnp.argmax(out, -1)                                            # least-deep face when inside
    onehot = (jnp.arange(3) == face[..., None])
    sgn = jnp.where(p < 0, -1.0, 1.0)
    x_in = jnp.where(onehot, sgn * half, p)
    n_in = jnp.where(onehot, sgn, 0.0)
    n_out = (p - clamped) / jnp.maximum(d_out, _TINY)[..., None]
    return (jnp.where(outside[..., None], clamped, x_in), jnp.where(outside, d_out, jnp.max(out, -1)),
            jnp.where(outside[..., None], n_out, n_in))


def segment_point_params(a, b, c):
    """(...,) parameter in [0, 1] of the point of segment a..b nearest point c."""
    u = b - a
    return jnp.clip(jnp.sum((c - a) * u, -1) / jnp.maximum(jnp.sum(u * u, -1), _TINY), 0.0, 1.0)


def segment_segment(a0, a1, b0, b1):
    """(point on a (..., 3), point on b (..., 3)) nearest each other, for segments a0..a1 and b0..b1 (closed
    form, as in Ericson's Real-Time Collision Detection 5.1.9)."""
    u, v, w = a1 - a0, b1 - b0, a0 - b0
    uu, vv, uv = jnp.sum(u * u, -1), jnp.sum(v * v, -1), jnp.sum(u * v, -1)
    uw, vw = jnp.sum(u * w, -1), jnp.sum(v * w, -1)
    den = uu * vv - uv * uv
    s = jnp.where(den > 1e-9 * jnp.maximum(uu * vv, _TINY), (uv * vw - vv * uw) / jnp.maximum(den, _TINY), 0.0)
    s = jnp.clip(s, 0.0, 1.0)
    t_line = (uv * s + vw) / jnp.maximum(vv, _TINY)
    t = jnp.clip(t_line, 0.0, 1.0)
    # where t was clamped, s moves to the point of a nearest b's clamped end
    s = jnp.where(t_line == t, s, jnp.clip((uv * t - uw) / jnp.maximum(uu, _TINY), 0.0, 1.0))
    return a0 + s[..., None] * u, b0 + t[..., None] * v
