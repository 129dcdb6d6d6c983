"""Waypoint heatmap targets, greedy NMS, depth/occupancy filtering and the scene-decoder matching loss against
float64 NumPy / scipy references."""
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment as scipy_lsa

from experiments.configs import get_config
from p3nav_jax import scene_decoder as sd
from p3nav_jax import waypoint_decoder as wd

CFG = get_config("tiny").model                      # heatmap 30 x 30 of 0.25 m, P = 5, NMS radius 1 m
HS, HC = CFG.bev_size * CFG.waypoint_upsample, CFG.bev_cell / CFG.waypoint_upsample


def ref_centres():
    i, j = np.meshgrid(np.arange(HS), np.arange(HS), indexing="ij")
    return np.stack([(HS / 2 - i - 0.5) * HC, (HS / 2 - j - 0.5) * HC], -1).reshape(-1, 2)


def ref_nms(h, p, radius, thr):
    h = h.astype(np.float64).reshape(-1).copy()
    c = ref_centres()
    pos, score = [], []
    for _ in range(p):
        i = int(np.argmax(h))
        pos.append(c[i])
        score.append(h[i])
        h[((c - c[i]) ** 2).sum(-1) <= radius ** 2] = -np.inf
    score = np.array(score)
    return np.array(pos), score, np.isfinite(score) & (score > thr)


@pytest.mark.parametrize("thr,radius", [(-1e9, 1.0), (0.5, 0.6), (2.5, 3.0)])
def test_nms_matches_numpy(thr, radius):
    cfg = dataclasses.replace(CFG, waypoint_peak_threshold=thr, waypoint_nms_radius=radius)
    rng = np.random.default_rng(0)
    heat = rng.normal(size=(3, HS, HS)) + 2.0 * np.exp(-((np.arange(HS) - 9) ** 2) / 8.0)[None, :, None]
    pos, score, valid = jax.jit(lambda h: wd.nms_peaks(h, cfg))(jnp.asarray(heat, jnp.float32))
    for b in range(3):
        rp, rs, rv = ref_nms(heat[b].astype(np.float32), CFG.num_waypoints, radius, thr)
        np.testing.assert_allclose(np.asarray(pos[b]), rp, atol=1e-6)
        np.testing.assert_allclose(np.asarray(score[b])[rv], rs[rv], rtol=1e-6)
        np.testing.assert_array_equal(np.asarray(valid[b]), rv)
    if radius == 3.0:
        assert not np.asarray(valid).all(), "a large radius / threshold must invalidate some peaks"


def test_heatmap_target():
    rng = np.random.default_rng(1)
    wp = rng.uniform(-3, 3, size=(2, 3, 2))
    mask = np.array([[True, True, False], [False, False, False]])
    tgt = np.asarray(wd.heatmap_target(jnp.asarray(wp, jnp.float32), jnp.asarray(mask), CFG))
    c = ref_centres()
    g = sum(np.exp(-((c - wp[0, k]) ** 2).sum(-1) / (2 * CFG.waypoint_sigma ** 2)) for k in range(2))
    np.testing.assert_allclose(tgt[0].reshape(-1), 10 * g / g.max(), atol=1e-4)
    assert (tgt[1] == 0).all()
    padded = wd.heatmap_target(jnp.asarray(np.concatenate([wp, wp], 1), jnp.float32),
                               jnp.asarray(np.concatenate([mask, np.zeros_like(mask)], 1)), CFG)
    np.testing.assert_array_equal(np.asarray(padded), tgt)
    # the peak sits in the pixel containing the waypoint (within a pixel of it)
    pk = c[np.argmax(tgt[0])]
    assert min(np.abs(pk - wp[0, k]).max() for k in range(2)) <= HC


def ref_depth_keep(pos, depth, hfov=90.0, margin=0.0):
    """Project each waypoint into every view with a pinhole camera; use the view where it is most central."""
    k, h, w = depth.shape
    f = (w / 2) / math.tan(math.radians(hfov) / 2)
    keep = []
    for p in pos:
        best = None
        for v in range(k):
            t = 2 * math.pi * v / k
            fwd = p[0] * math.cos(t) + p[1] * math.sin(t)
            right = p[0] * math.sin(t) - p[1] * math.cos(t)
            if fwd <= 0:
                continue
            u = w / 2 + f * right / fwd
            if best is None or abs(u - w / 2) < best[0]:
                best = (abs(u - w / 2), v, u, fwd)
        _, v, u, fwd = best
        col = min(max(int(math.floor(u)), 0), w - 1)
        column = np.where(depth[v, :, col] > 0, depth[v, :, col], np.inf)
        keep.append(fwd <= column.max() + margin)
    return np.array(keep)


def test_depth_filter_matches_projection_reference():
    rng = np.random.default_rng(2)
    k, h, w = 12, 16, 16
    depth = rng.uniform(0.5, 4.0, size=(2, k, h, w))
    depth[0, 0, :, 8] = 0.0                         # no return at all in one column: never drops
    pos = rng.uniform(-3.5, 3.5, size=(2, 40, 2))
    pos[0, 0] = [3.0, -0.01]                        # bearing ~0 -> view 0, column 8
    keep = np.asarray(wd.depth_filter(jnp.asarray(pos, jnp.float32), jnp.asarray(depth, jnp.float32), CFG))
    for b in range(2):
        np.testing.assert_array_equal(keep[b], ref_depth_keep(pos[b], depth[b]))
    assert keep[0, 0] and 0 < keep.mean() < 1


def test_depth_filter_by_hand():
    depth = np.full((1, 12, 16, 16), 10.0)
    depth[0, 0] = 2.0                               # a wall 2 m ahead
    depth[0, 3, :, :] = 5.0                         # 5 m to the left
    pos = jnp.array([[[3.0, 0.1], [1.5, 0.1], [0.0, 3.0], [0.0, 5.5], [-3.0, 0.0]]])
    keep = np.asarray(wd.depth_filter(pos, jnp.asarray(depth, jnp.float32), CFG))
    assert keep.tolist() == [[False, True, True, False, True]]


def test_occupancy_filter():
    occ = np.zeros((1, 15, 15), bool)
    occ[0, 4, 7] = True                             # the cell 1.25-1.75 m straight ahead
    pos = jnp.array([[[1.5, 0.0], [0.5, 0.0], [1.5, 0.6], [9.0, 0.0], [1.3, -0.2]]])
    keep = np.asarray(wd.occupancy_filter(pos, jnp.asarray(occ), CFG))
    assert keep.tolist() == [[False, True, True, True, False]]


# ------------------------------------------------------------------------------------------ scene loss
def ref_scene_loss(latent, cand, cmask, wp, wmask, fut, max_dist):
    err, n = 0.0, 0
    for b in range(cand.shape[0]):
        ci, gi = np.flatnonzero(cmask[b]), np.flatnonzero(wmask[b])
        if len(ci) == 0 or len(gi) == 0:
            continue
        d = np.linalg.norm(cand[b, ci][:, None] - wp[b, gi][None], axis=-1)
        r, c = scipy_lsa(d)
        for i, j in zip(r, c):
            if d[i, j] <= max_dist:
                err += ((latent[b, ci[i]] - fut[b, gi[j]]) ** 2).mean()
                n += 1
    return err / max(n, 1)


def scene_problem(seed, pg=4):
    rng = np.random.default_rng(seed)
    p, cm = CFG.num_waypoints, CFG.map_latent_dim
    latent = rng.normal(size=(3, p, cm))
    cand = rng.uniform(-3, 3, size=(3, p, 2))
    cmask = rng.random((3, p)) < 0.7
    wp = rng.uniform(-3, 3, size=(3, pg, 2))
    wmask = rng.random((3, pg)) < 0.7
    fut = rng.normal(size=(3, pg, cm))
    return latent, cand, cmask, wp, wmask, fut


_SCENE_LOSS = {}


def run_scene(cfg, *a):
    f = _SCENE_LOSS.setdefault(cfg, jax.jit(lambda *x: sd.scene_loss(*x, cfg)))
    return float(f(*(jnp.asarray(x, jnp.float32) if x.dtype != bool else jnp.asarray(x) for x in a)))


@pytest.mark.parametrize("max_dist", [100.0, 1.5])
def test_scene_loss_matches_reference(max_dist):
    cfg = dataclasses.replace(CFG, scene_match_max_dist=max_dist)
    args = scene_problem(3)
    np.testing.assert_allclose(run_scene(cfg, *args), ref_scene_loss(*args, max_dist), rtol=1e-5)


def test_scene_loss_permutation_and_padding_invariance():
    latent, cand, cmask, wp, wmask, fut = scene_problem(4)
    base = run_scene(CFG, latent, cand, cmask, wp, wmask, fut)
    perm = np.random.default_rng(5).permutation(wp.shape[1])
    assert (run_scene(CFG, latent, cand, cmask, wp[:, perm], wmask[:, perm], fut[:, perm])
            == pytest.approx(base, rel=1e-6))
    pad = lambda x, v: np.concatenate([x, np.broadcast_to(v, x.shape[:1] + (2,) + x.shape[2:])], 1)
    padded = run_scene(CFG, latent, cand, cmask, pad(wp, cand[:, :1]), pad(wmask, False), pad(fut, 7.0))
    assert padded == pytest.approx(base, rel=1e-6)


def test_scene_decoder_masks_invalid_candidates():
    params = sd.scene_decoder_init(jax.random.PRNGKey(0), CFG)
    rng = np.random.default_rng(6)
    mapf = jnp.asarray(rng.normal(size=(2, CFG.bev_size ** 2, CFG.d_model)), jnp.float32)
    cand = rng.uniform(-3, 3, size=(2, CFG.num_waypoints, 2))
    mask = np.array([[True, False, True, True, False], [False] * 5])
    fn = jax.jit(lambda c: sd.scene_decoder(params, mapf, c, jnp.asarray(mask), CFG))
    s_hat, lat = fn(jnp.asarray(cand, jnp.float32))
    assert (s_hat.shape == (2, CFG.num_waypoints, CFG.d_model)
            and lat.shape == (2, CFG.num_waypoints, CFG.map_latent_dim))
    assert (np.asarray(s_hat)[~mask] == 0).all() and (np.asarray(lat)[~mask] == 0).all()
    moved = cand.copy()
    moved[~mask] += 1.7                              # invalid candidates move: valid outputs must not change
    s2, _ = fn(jnp.asarray(moved, jnp.float32))
    np.testing.assert_allclose(np.asarray(s2), np.asarray(s_hat), atol=1e-6)
    moved[0, 0] += 0.8                               # a valid candidate moves: its own output changes
    s3, _ = fn(jnp.asarray(moved, jnp.float32))
    assert np.abs(np.asarray(s3)[0, 0] - np.asarray(s_hat)[0, 0]).max() > 1e-4
