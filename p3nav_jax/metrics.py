"""Navigation and waypoint metrics: SR, SPL, NE, OSR, nDTW, SDTW (R2R-CE / RxR-CE), SR, SPL, RGS,
RGSPL (REVERIE), %Open, Chamfer and Hausdorff distances (BridgeGap waypoints), plus host-side
aggregation and bootstrap confidence intervals.

Device functions (everything above `aggregate`) are pure JAX, jittable and written for ONE episode
over static, padded shapes with boolean masks; batch them with `jax.vmap` (the `*_batch` aliases
below are exactly that, vmapped over a leading axis of every positional argument).
Masks over points are prefixes: the valid points come first, padding after; padding contents are
never read into a result (they are replaced by zeros before any arithmetic, so NaN padding is safe).

Definitions follow docs/reference.md ("Metrics", "Waypoint prediction").
"""
from __future__ import annotations

from typing import Mapping

import jax
import jax.numpy as jnp
import numpy as np

SUCCESS_DISTANCE = 3.0
# REVERIE (DUET) floors the SPL/RGSPL denominator at 1 cm.
REVERIE_MIN_PATH = 0.01

__all__ = [
    "SUCCESS_DISTANCE", "within_success", "pairwise_distances", "dtw", "ndtw", "sdtw",
    "dedup_consecutive", "path_length", "spl", "navigation_metrics", "reverie_metrics",
    "waypoint_metrics", "dtw_batch", "ndtw_batch", "sdtw_batch", "navigation_metrics_batch",
    "reverie_metrics_batch", "waypoint_metrics_batch", "aggregate", "bootstrap_ci",
]


# ----------------------------------------------------------------------------------------------
# success test shared by every success-based metric
# ----------------------------------------------------------------------------------------------
def within_success(dist: jax.Array, radius: float = SUCCESS_DISTANCE) -> jax.Array:
    """Boolean `dist <= radius`, elementwise.

    docs/reference.md ("Success distance"): ETPNav uses `<= 3`, habitat and DUET `< 3`. We take ETPNav's
    inclusive `<=` because P3Nav's continuous-environment pipeline builds on ETPNav / BEVBert-CE; the
    two differ only on a measure-zero set (exactly 3.0 m). SR, OSR, SDTW all go through here.
    """
    return jnp.asarray(dist) <= radius


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------
def _check_points(name: str, pts, mask) -> tuple[jax.Array, jax.Array]:
    pts = jnp.asarray(pts)
    mask = jnp.asarray(mask)
    if pts.ndim != 2:
        raise ValueError(f"{name} must be (L, D) points, got shape {pts.shape}")
    if mask.shape != pts.shape[:1]:
        raise ValueError(f"{name}_mask must be (L,) = {pts.shape[:1]}, got shape {mask.shape}")
    if not jnp.issubdtype(pts.dtype, jnp.floating):
        pts = pts.astype(jnp.float32)
    # Padding is zeroed so that NaN/inf padding cannot leak through 0 * NaN or min(inf, ...).
    pts = jnp.where(mask.astype(bool)[:, None], pts, jnp.zeros((), pts.dtype))
    return pts, mask.astype(bool)


def _safe_norm(x: jax.Array, axis: int = -1) -> jax.Array:
    # sqrt has an infinite derivative at 0 (identical points); keep gradients finite.
    sq = jnp.sum(x * x, axis=axis)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def pairwise_distances(a: jax.Array, b: jax.Array) -> jax.Array:
    """Euclidean distances between point sets a (N, D) and b (M, D) -> (N, M)."""
    return _safe_norm(a[:, None, :] - b[None, :, :])


# ----------------------------------------------------------------------------------------------
# DTW family
# ----------------------------------------------------------------------------------------------
def dtw(pred: jax.Array, pred_mask: jax.Array, ref: jax.Array, ref_mask: jax.Array) -> jax.Array:
    """Exact dynamic time warping cost between two padded paths (Euclidean point distance).

    pred (Lp, D) with pred_mask (Lp,), ref (Lr, D) with ref_mask (Lr,); masks are prefixes.
    Returns the scalar raw DTW cost D[n-1, m-1] of the classic O(nm) recurrence
    D[i, j] = c(i, j) + min(D[i-1, j], D[i, j-1], D[i-1, j-1]), D[0, 0] = c(0, 0)
    (DUET's exact DTW; docs/reference.md prefers it over VLN-CE's approximate fastdtw).
    An empty path on either side gives +inf (so nDTW = 0).

    Computed by a `lax.scan` over the Lp + Lr - 1 anti-diagonals i + j = k: every cell of a diagonal
    depends only on the two previous diagonals, so each scan step is one vectorised (Lp,) update.
    Because masks are prefixes, D[n-1, m-1] depends only on valid cells, and padding cannot change it.
    Unbatched; use `jax.vmap(dtw)` or `dtw_batch` for a leading batch axis.
    """
    pred, pred_mask = _check_points("pred", pred, pred_mask)
    ref, ref_mask = _check_points("ref", ref, ref_mask)
    if pred.shape[1] != ref.shape[1]:
        raise ValueError(f"pred and ref must have the same point dimension D, got {pred.shape} and {ref.shape}")
    dtype = jnp.result_type(pred.dtype, ref.dtype)
    lp, lr = pred.shape[0], ref.shape[0]
    cost = pairwise_distances(pred.astype(dtype), ref.astype(dtype))          # (Lp, Lr)
    n = jnp.sum(pred_mask).astype(jnp.int32)
    m = jnp.sum(ref_mask).astype(jnp.int32)
    target_k = n + m - 2
    last_i = jnp.clip(n - 1, 0, lp - 1)

    inf = jnp.asarray(jnp.inf, dtype)
    rows = jnp.arange(lp)

    def shift_down(d):           # d[i-1] at position i, +inf at i = 0
        return jnp.concatenate([jnp.full((1,), inf, dtype), d[:-1]])

    def step(carry, k):
        prev1, prev2, out = carry                  # diagonals k-1 and k-2, indexed by row i
        cols = k - rows
        inside = (cols >= 0) & (cols < lr)
        c = jnp.where(inside, cost[rows, jnp.clip(cols, 0, lr - 1)], inf)
        best = jnp.minimum(jnp.minimum(shift_down(prev1), prev1), shift_down(prev2))
        best = jnp.where((k == 0) & (rows == 0), jnp.zeros((), dtype), best)
        cur = jnp.where(inside, c + best, inf)
        out = jnp.where(k == target_k, cur[last_i], out)
        return (cur, prev1, out), None

    init = (jnp.full((lp,), inf, dtype), jnp.full((lp,), inf, dtype), inf)
    (_, _, out), _ = jax.lax.scan(step, init, jnp.arange(lp + lr - 1))
    return jnp.where((n > 0) & (m > 0), out, inf)


def ndtw(pred, pred_mask, ref, ref_mask, threshold: float = SUCCESS_DISTANCE) -> jax.Array:
    """Normalised DTW = exp(-DTW / (|R| * threshold)), |R| = number of valid reference points
    (docs/reference.md, as in VLN-CE / RxR). Scalar in (0, 1]; 0 when either path is empty."""
    d = dtw(pred, pred_mask, ref, ref_mask)
    n_ref = jnp.sum(jnp.asarray(ref_mask).astype(bool)).astype(d.dtype)
    denom = jnp.maximum(n_ref, 1.0) * threshold
    return jnp.where(jnp.isfinite(d) & (n_ref > 0), jnp.exp(-jnp.where(jnp.isfinite(d), d, 0.0) / denom), 0.0)


def sdtw(pred, pred_mask, ref, ref_mask, final_geodesic_to_goal, stopped, threshold: float = SUCCESS_DISTANCE,
         radius: float = SUCCESS_DISTANCE) -> jax.Array:
    """Success-weighted nDTW = S * nDTW with S = stopped & within_success(final geodesic distance to goal)."""
    s = jnp.asarray(stopped).astype(bool) & within_success(final_geodesic_to_goal, radius)
    nd = ndtw(pred, pred_mask, ref, ref_mask, threshold)
    return s.astype(nd.dtype) * nd


def dedup_consecutive(traj: jax.Array, mask: jax.Array, atol: float = 0.0) -> tuple[jax.Array, jax.Array]:
    """Drop points equal (within `atol`, Euclidean) to the previous valid point and compact the rest
    to a prefix. traj (T, D), mask (T,) prefix -> (traj (T, D), mask (T,)); dropped slots become zeros.

    VLN-CE's nDTW measure appends the agent's location only when it changed, so in-place turns do not
    add points; with atol = 0 this matches it exactly (a point equal to its predecessor is also equal
    to the last kept one). With atol > 0 each point is compared to its predecessor, not to the last
    kept point, so slow drift of many tiny steps is still kept.
    """
    traj, mask = _check_points("traj", traj, mask)
    step = _safe_norm(traj[1:] - traj[:-1])
    keep = mask & jnp.concatenate([jnp.ones((1,), bool), step > atol])
    order = jnp.argsort((~keep).astype(jnp.int32), stable=True)     # kept points first, original order preserved
    new_mask = keep[order]
    return jnp.where(new_mask[:, None], traj[order], 0.0), new_mask


def path_length(traj: jax.Array, mask: jax.Array) -> jax.Array:
    """Sum of Euclidean segment lengths between consecutive valid points. traj (T, D), mask (T,)."""
    traj, mask = _check_points("traj", traj, mask)
    seg = _safe_norm(traj[1:] - traj[:-1])
    return jnp.sum(jnp.where(mask[1:] & mask[:-1], seg, 0.0))


def spl(success, shortest_path_length, path_len, min_denominator: float = 0.0) -> jax.Array:
    """Success weighted by path length S * l / max(p, l, min_denominator) (docs/reference.md).

    When the denominator is 0 (l = p = 0: the episode starts at the goal and the agent never moves)
    the ratio is taken as 1, i.e. SPL = S, instead of 0 / 0.
    """
    s = jnp.asarray(success).astype(jnp.float32)
    l = jnp.asarray(shortest_path_length, jnp.float32)
    p = jnp.asarray(path_len, jnp.float32)
    denom = jnp.maximum(jnp.maximum(p, l), min_denominator)
    return jnp.where(denom > 0, s * l / jnp.where(denom > 0, denom, 1.0), s)


def navigation_metrics(traj, traj_mask, final_geodesic_to_goal, geodesic_per_step, shortest_path_length,
                       ref_path, ref_mask, stopped, threshold: float = SUCCESS_DISTANCE,
                       radius: float = SUCCESS_DISTANCE, dedup: bool = True) -> dict[str, jax.Array]:
    """R2R-CE / RxR-CE episode metrics from a padded executed trajectory.

    traj (T, D) visited positions (D = 2 or 3, same D as ref_path) with traj_mask (T,) prefix;
    final_geodesic_to_goal scalar; geodesic_per_step (T,) geodesic distance to goal at each visited
    point (padding ignored via traj_mask); shortest_path_length scalar l (geodesic start-goal);
    ref_path (Lr, D) with ref_mask (Lr,) the reference path; stopped: bool scalar, the agent ended the episode
    with STOP (not cut at the step limit).
    Returns dict(sr, spl, ne, osr, ndtw, sdtw, path_length) of scalars:
    - sr  = stopped & within_success(final geodesic) (VLN-CE's success: an episode cut at the action limit
      near the goal is a failure, it never said it had arrived); ne = final geodesic;
    - osr = any valid visited point within the success distance (geodesic_per_step), STOP or not;
    - spl = S * l / max(p, l), p = Euclidean executed path length (habitat SPL, no floor);
    - ndtw / sdtw on `traj` after `dedup_consecutive` when dedup=True (VLN-CE convention, see there).
    """
    traj, traj_mask = _check_points("traj", traj, traj_mask)
    geo = jnp.asarray(geodesic_per_step)
    if geo.shape != traj_mask.shape:
        raise ValueError(f"geodesic_per_step must be (T,) = {traj_mask.shape}, got shape {geo.shape}")
    ne = jnp.asarray(final_geodesic_to_goal, jnp.float32)
    if ne.shape != ():
        raise ValueError(f"final_geodesic_to_goal must be a scalar, got shape {ne.shape}")
    success = jnp.asarray(stopped).astype(bool) & within_success(ne, radius)
    osr = jnp.any(traj_mask & within_success(geo, radius))
    p = path_length(traj, traj_mask)
    dtw_traj, dtw_mask = dedup_consecutive(traj, traj_mask) if dedup else (traj, traj_mask)
    nd = ndtw(dtw_traj, dtw_mask, ref_path, ref_mask, threshold)
    f = jnp.float32
    return {
        "sr": success.astype(f),
        "spl": spl(success, shortest_path_length, p),
        "ne": ne,
        "osr": osr.astype(f),
        "ndtw": nd.astype(f),
        "sdtw": (success.astype(f) * nd).astype(f),
        "path_length": p.astype(f),
    }


def reverie_metrics(success, pred_object_id, target_object_id, path_len, shortest_len) -> dict[str, jax.Array]:
    """REVERIE episode metrics (docs/reference.md, DUET's evaluation).

    success: bool, the final viewpoint sees the target object (decided by the caller);
    pred_object_id / target_object_id: int ids, a negative predicted id means "no object chosen"
    and never counts as grounded; path_len p, shortest_len l: scalars (metres).
    Returns dict(sr, spl, rgs, rgspl) with spl = S * l / max(p, l, 0.01), rgs = [pred == target],
    rgspl = RGS * l / max(p, l, 0.01) (RGS is not gated on navigation success).
    """
    pred_object_id = jnp.asarray(pred_object_id)
    target_object_id = jnp.asarray(target_object_id)
    s = jnp.asarray(success).astype(bool)
    rgs = (pred_object_id == target_object_id) & (pred_object_id >= 0)
    f = jnp.float32
    return {
        "sr": s.astype(f),
        "spl": spl(s, shortest_len, path_len, REVERIE_MIN_PATH),
        "rgs": rgs.astype(f),
        "rgspl": spl(rgs, shortest_len, path_len, REVERIE_MIN_PATH),
    }


def waypoint_metrics(pred, pred_mask, gt, gt_mask, pred_open) -> dict[str, jax.Array]:
    """BridgeGap waypoint metrics for one sample (docs/reference.md "Waypoint prediction").

    pred (P, 2) predicted waypoints with pred_mask (P,); gt (G, 2) ground-truth waypoints with
    gt_mask (G,); pred_open (P,) bool: whether each predicted waypoint lies in open space. The
    caller computes it from its occupancy / open-space mask (BridgeGap: the predicted cell is not an
    obstacle cell; in P3Nav's Cartesian BEV frame: look the point up in the BEV open mask).
    Returns dict of scalars:
    - chamfer   = 0.5 * (mean_p min_g d + mean_g min_p d),
    - hausdorff = max(max_p min_g d, max_g min_p d),
    - num_open, num_pred: counts of open / all valid predictions,
    - pct_open  = num_open / num_pred for this sample.
    Chamfer and Hausdorff are NaN if either set is empty; pct_open is NaN with no prediction.
    BridgeGap's dataset-level %Open pools counts (sum of num_open / sum of num_pred), which is what
    `aggregate` reports for 'pct_open' when 'num_open' and 'num_pred' are present.
    """
    pred, pred_mask = _check_points("pred", pred, pred_mask)
    gt, gt_mask = _check_points("gt", gt, gt_mask)
    pred_open = jnp.asarray(pred_open)
    if pred_open.shape != pred_mask.shape:
        raise ValueError(f"pred_open must be (P,) = {pred_mask.shape}, got shape {pred_open.shape}")
    d = pairwise_distances(pred, gt)                                        # (P, G)
    both = pred_mask[:, None] & gt_mask[None, :]
    inf = jnp.inf
    p2g = jnp.min(jnp.where(both, d, inf), axis=1)                          # (P,)
    g2p = jnp.min(jnp.where(both, d, inf), axis=0)                          # (G,)
    n_p = jnp.sum(pred_mask)
    n_g = jnp.sum(gt_mask)
    ok = (n_p > 0) & (n_g > 0)
    mean_p2g = jnp.sum(jnp.where(pred_mask, p2g, 0.0)) / jnp.maximum(n_p, 1)
    mean_g2p = jnp.sum(jnp.where(gt_mask, g2p, 0.0)) / jnp.maximum(n_g, 1)
    max_p2g = jnp.max(jnp.where(pred_mask, p2g, -inf))
    max_g2p = jnp.max(jnp.where(gt_mask, g2p, -inf))
    num_open = jnp.sum(pred_mask & pred_open.astype(bool))
    nan = jnp.nan
    f = jnp.float32
    return {
        "pct_open": jnp.where(n_p > 0, num_open / jnp.maximum(n_p, 1), nan).astype(f),
        "num_open": num_open.astype(f),
        "num_pred": n_p.astype(f),
        "chamfer": jnp.where(ok, 0.5 * (mean_p2g + mean_g2p), nan).astype(f),
        "hausdorff": jnp.where(ok, jnp.maximum(max_p2g, max_g2p), nan).astype(f),
    }


# Batched aliases: vmap over a leading axis of every positional argument. Pass them positional
# arguments only (jax.vmap would map keyword arguments too); for other keyword values batch
# `functools.partial(fn, threshold=...)` yourself.
dtw_batch = jax.vmap(dtw)
ndtw_batch = jax.vmap(ndtw)
sdtw_batch = jax.vmap(sdtw)
navigation_metrics_batch = jax.vmap(navigation_metrics)
reverie_metrics_batch = jax.vmap(reverie_metrics)
waypoint_metrics_batch = jax.vmap(waypoint_metrics)


# ----------------------------------------------------------------------------------------------
# host-side aggregation (numpy)
# ----------------------------------------------------------------------------------------------
def _stack_metrics(metric_dicts) -> dict[str, np.ndarray]:
    if isinstance(metric_dicts, Mapping):
        out = {k: np.asarray(v, np.float64).reshape(-1) for k, v in metric_dicts.items()}
    else:
        metric_dicts = list(metric_dicts)
        if not metric_dicts:
            raise ValueError("metric_dicts must hold at least one episode")
        keys = list(metric_dicts[0].keys())
        for i, d in enumerate(metric_dicts):
            if set(d.keys()) != set(keys):
                raise ValueError(f"metric_dicts[{i}] has keys {sorted(d)}, expected {sorted(keys)}")
        out = {k: np.concatenate([np.asarray(d[k], np.float64).reshape(-1) for d in metric_dicts])
               for k in keys}
    sizes = {v.shape[0] for v in out.values()}
    if len(sizes) != 1:
        raise ValueError(f"every metric must have one value per episode, got lengths {sorted(sizes)}")
    return out


def aggregate(metric_dicts, weights=None) -> dict[str, float]:
    """Weighted means of per-episode metrics on the host.

    metric_dicts: a list of dicts of scalars (or of (B,) arrays, concatenated), or one dict of (N,)
    arrays such as the output of a `*_batch` function; weights: optional (N,) float weights or bool
    mask (padding episodes of a batch get 0). NaN values mean "undefined for this episode" and are
    left out of that key's mean; a key with no defined value gives NaN. If 'num_open' and 'num_pred'
    are present, 'pct_open' is the pooled ratio sum(w num_open) / sum(w num_pred) (BridgeGap).
    """
    stacked = _stack_metrics(metric_dicts)
    n = next(iter(stacked.values())).shape[0]
    w = np.ones(n) if weights is None else np.asarray(weights, np.float64).reshape(-1)
    if w.shape != (n,):
        raise ValueError(f"weights must be (N,) = ({n},), got shape {w.shape}")
    if np.any(w < 0):
        raise ValueError("weights must be non-negative")
    out = {}
    for k, v in stacked.items():
        ok = ~np.isnan(v) & (w > 0)
        tot = w[ok].sum()
        out[k] = float(np.sum(w[ok] * v[ok]) / tot) if tot > 0 else float("nan")
    if "num_open" in stacked and "num_pred" in stacked:
        den = np.sum(w * stacked["num_pred"])
        out["pct_open"] = float(np.sum(w * stacked["num_open"]) / den) if den > 0 else float("nan")
    return out


def bootstrap_ci(values, n_boot: int = 1000, seed: int = 0, alpha: float = 0.05) -> tuple[float, float]:
    """Percentile bootstrap (1 - alpha) confidence interval of the mean of `values` (N,), numpy.

    NaN values are dropped first (as in `aggregate`). Deterministic for a given seed.
    """
    v = np.asarray(values, np.float64).reshape(-1)
    v = v[~np.isnan(v)]
    if v.size == 0:
        raise ValueError("values must contain at least one non-NaN value")
    if n_boot < 1:
        raise ValueError(f"n_boot must be >= 1, got {n_boot}")
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    rng = np.random.default_rng(seed)
    means = v[rng.integers(0, v.size, size=(n_boot, v.size))].mean(axis=1)
    low, high = np.quantile(means, [alpha / 2.0, 1.0 - alpha / 2.0])
    return float(low), float(high)
