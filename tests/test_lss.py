"""LSS geometry, splatting and depth supervision against float64 NumPy references and hand-computed cells."""
import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.configs import get_config
from p3nav_jax import lss

CFG = dataclasses.replace(get_config("tiny").model, d_model=3)   # 16 bins over [0, 6): centres avoid cell edges
K, H, W, STRIDE = 4, 8, 8, 2
FH, FW = H // STRIDE, W // STRIDE


def ref_point(view, v, u, depth, k=K, h=H, w=W, stride=STRIDE, hfov=90.0):
    """Agent-frame (x, y) of feature pixel (v, u) of `view` at z-depth `depth`: camera ray rotated into the agent."""
    f = (w / 2) / math.tan(math.radians(hfov) / 2)
    p_cam = np.array([((u + 0.5) * stride - w / 2) / f, ((v + 0.5) * stride - h / 2) / f, 1.0]) * depth
    t = 2 * math.pi * view / k
    # columns: camera right, camera down, camera forward, expressed in the agent frame (x fwd, y left, z up)
    rot = np.array([[math.sin(t), 0.0, math.cos(t)], [-math.cos(t), 0.0, math.sin(t)], [0.0, -1.0, 0.0]])
    return (rot @ p_cam)[:2]


def ref_cell(xy, size, cell):
    row, col = math.floor(size / 2 - xy[0] / cell), math.floor(size / 2 - xy[1] / cell)
    return (row, col) if 0 <= row < size and 0 <= col < size else None


@pytest.fixture(scope="module")
def splat_fn():
    return jax.jit(lambda lg, ctx: lss.splat(lg, ctx, CFG, (H, W)))


def one_lit(view, v, u, depth_bin, n_bins=CFG.depth_bins):
    logits = np.zeros((1, K, FH, FW, n_bins), np.float32)
    logits[0, view, v, u, depth_bin] = 40.0          # softmax ~ one-hot
    ctx = np.zeros((1, K, FH, FW, 3), np.float32)
    ctx[0, view, v, u] = [1.0, 2.0, 3.0]
    return jnp.asarray(logits), jnp.asarray(ctx)


@pytest.mark.parametrize("view,v,u,b", [(0, 1, 2, 3), (1, 0, 0, 6), (2, 3, 3, 1), (3, 2, 1, 9), (0, 0, 3, 15)])
def test_single_lit_pixel_lands_in_expected_cell(splat_fn, view, v, u, b):
    depth = lss.depth_bin_centres(CFG)[b]
    expect = ref_cell(ref_point(view, v, u, depth), CFG.bev_size, CFG.bev_cell)
    bev = np.array(splat_fn(*one_lit(view, v, u, b)))[0].reshape(CFG.bev_size, CFG.bev_size, 3)
    if expect is None:
        assert np.abs(bev).max() < 1e-6, "a point outside the grid must be dropped"
    else:
        np.testing.assert_allclose(bev[expect], [1.0, 2.0, 3.0], rtol=1e-5)
        bev[expect] = 0
        assert np.abs(bev).max() < 1e-5


def test_hand_computed_lit_pixels(splat_fn):
    # view 0 (forward), bin 3 (centre 1.3125 m): x = 1.3125 -> row 4; column u=2 is right of centre: y = -0.33 -> col 8
    bev = np.asarray(splat_fn(*one_lit(0, 1, 2, 3)))[0].reshape(15, 15, 3)
    y = -((2.5 * 2 - 4) / 4) * 1.3125
    assert np.argwhere(bev[..., 0] > 0.5).tolist() == [[4, math.floor(7.5 - y / 0.5)]]
    # view 1 looks left (+y) and its right points forward: y = +1.3125 (column 4), x = +0.33 (row 6)
    bev = np.asarray(splat_fn(*one_lit(1, 1, 2, 3)))[0].reshape(15, 15, 3)
    assert np.argwhere(bev[..., 0] > 0.5).tolist() == [[math.floor(7.5 - 0.328125 / 0.5), 4]]


def test_rolling_views_rotates_the_splat(splat_fn):
    rng = np.random.default_rng(0)
    logits = jnp.asarray(rng.normal(size=(2, K, FH, FW, CFG.depth_bins)).astype(np.float32))
    ctx = jnp.asarray(rng.normal(size=(2, K, FH, FW, 3)).astype(np.float32))
    bev = np.asarray(splat_fn(logits, ctx)).reshape(2, 15, 15, 3)
    # The agent turns left by 360/K: new view k is old view k + 1, the world turns clockwise in the BEV.
    rolled = np.asarray(splat_fn(jnp.roll(logits, -1, 1), jnp.roll(ctx, -1, 1))).reshape(2, 15, 15, 3)
    np.testing.assert_allclose(rolled, np.rot90(bev, k=-1, axes=(1, 2)), atol=1e-5)
    assert np.abs(rolled - bev).max() > 1e-2


def test_quarter_turn_of_a_twelve_view_panorama():
    """K = 12: rolling by 3 views is an exact quarter turn of the BEV as well."""
    k = 12
    fn = jax.jit(lambda lg, ctx: lss.splat(lg, ctx, CFG, (H, W)))
    rng = np.random.default_rng(3)
    logits = jnp.asarray(rng.normal(size=(1, k, FH, FW, CFG.depth_bins)).astype(np.float32))
    ctx = jnp.asarray(rng.normal(size=(1, k, FH, FW, 3)).astype(np.float32))
    bev = np.asarray(fn(logits, ctx)).reshape(1, 15, 15, 3)
    rolled = np.asarray(fn(jnp.roll(logits, -3, 1), jnp.roll(ctx, -3, 1))).reshape(1, 15, 15, 3)
    np.testing.assert_allclose(rolled, np.rot90(bev, k=-1, axes=(1, 2)), atol=1e-5)


def test_splat_mass_matches_reference(splat_fn):
    """Sum of the BEV with unit context = total depth probability of the points inside the grid (float64 ref)."""
    rng = np.random.default_rng(1)
    logits = rng.normal(size=(1, K, FH, FW, CFG.depth_bins)) * 2
    probs = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
    centres = lss.depth_bin_centres(CFG)
    expect = np.zeros((15, 15))
    for k in range(K):
        for v in range(FH):
            for u in range(FW):
                for b, d in enumerate(centres):
                    cell = ref_cell(ref_point(k, v, u, d), 15, 0.5)
                    if cell is not None:
                        expect[cell] += probs[0, k, v, u, b]
    ctx = jnp.ones((1, K, FH, FW, 3), jnp.float32)
    bev = np.asarray(splat_fn(jnp.asarray(logits, jnp.float32), ctx))[0].reshape(15, 15, 3)
    np.testing.assert_allclose(bev[..., 1], expect, atol=1e-4)
    assert expect.sum() < probs.sum() - 1.0, "some points must fall outside the grid for this test to bite"


def test_range_depth_cells_depend_on_row():
    cfg = dataclasses.replace(CFG, depth_type="range")
    pts = lss.frustum_points(cfg, K, (H, W), (FH, FW))
    d = lss.depth_bin_centres(cfg)
    # planar distance of a point at range d seen from row v: d * sqrt(1 + r^2) / sqrt(1 + r^2 + down^2)
    f, r, down = W / 2, (2.5 * 2 - 4) / 4, (0.5 * 2 - 4) / 4
    expect = d * math.sqrt(1 + r * r) / math.sqrt(1 + r * r + down * down)
    np.testing.assert_allclose(np.linalg.norm(pts[0, 0, 2], axis=-1), expect, rtol=1e-12)


def test_depth_targets_and_loss():
    rng = np.random.default_rng(2)
    depth = rng.uniform(-1.0, 8.0, size=(2, K, H, W))
    depth[0, 1, :2, :2] = -1.0                                        # a block without any return
    bins, valid = lss.depth_targets(jnp.asarray(depth, jnp.float32), CFG, (FH, FW))
    blocks = depth.reshape(2, K, FH, STRIDE, FW, STRIDE).transpose(0, 1, 2, 4, 3, 5).reshape(2, K, FH, FW, -1)
    ok = blocks > 0
    ref_valid = ok.any(-1)
    near = np.where(ok, blocks, np.inf).min(-1)
    width = (CFG.depth_max - CFG.depth_min) / CFG.depth_bins
    ref_bins = np.clip(np.floor((np.where(ref_valid, near, 0) - CFG.depth_min) / width), 0, CFG.depth_bins - 1)
    assert not ref_valid[0, 1, 0, 0]
    np.testing.assert_array_equal(np.asarray(valid), ref_valid)
    np.testing.assert_array_equal(np.asarray(bins)[ref_valid], ref_bins[ref_valid])
    logits = rng.normal(size=(2, K, FH, FW, CFG.depth_bins))
    logp = logits - np.log(np.exp(logits).sum(-1, keepdims=True))
    nll = -np.take_along_axis(logp, ref_bins[..., None].astype(int), -1)[..., 0]
    expect = nll[ref_valid].mean()
    got = lss.depth_loss(jnp.asarray(logits, jnp.float32), bins, valid)
    np.testing.assert_allclose(float(got), expect, rtol=1e-5)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="depth_logits"):
        lss.splat(jnp.zeros((1, K, FH, FW, 3)), jnp.zeros((1, K, FH, FW, 3)), CFG, (H, W))
    with pytest.raises(ValueError, match="image size"):
        lss.frustum_cells(CFG, K, (9, 8), (FH, FW))
