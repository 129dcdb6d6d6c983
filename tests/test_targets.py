"""Perception / prediction targets: float64 NumPy references for every jitted lookup, and the model's own
waypoint-heatmap target as an independent reference for ours."""
import math
from collections import Counter

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx import instructions as I
from envs_mjx import targets as T
from envs_mjx.scene_types import CLASS_ID, NUM_CLASSES, OBJECT_CLASSES
from experiments.configs import get_config
from tiny_houses import navigable_houses

CFG = get_config("tiny")
SPEC = T.target_spec(CFG.model, CFG.data, CFG.env.scene)


@pytest.fixture(scope="module")
def houses():
    return [(scene, nav, T.build_pose_grid(scene, SPEC, CFG.data))
            for scene, nav in navigable_houses(CFG, 2, max_seed=None)]


@pytest.fixture(scope="module")
def tables(houses):
    tabs = []
    for scene, nav, grid in houses:
        sem = grid["semantic"].astype(np.float32)
        tabs.append(T.house_tables(scene.objects, nav.viewpoints, nav.vp_mask, nav.occupancy, nav.origin, grid,
                                   sem.reshape(-1, sem.shape[-1]), np.arange(sem[..., 0].size).reshape(sem.shape[:3])))
    return T.stack_tables(tabs, max_objects=CFG.env.scene.max_objects)


N_POSES = 8     # one batch size everywhere: the jitted functions compile once


@pytest.fixture(scope="module")
def batch_fn():
    return jax.jit(lambda t, h, p: T.batch_targets(t, h, p, SPEC))


@pytest.fixture(scope="module")
def open_fn():
    return jax.jit(jax.vmap(lambda t, h, p: T.open_space_mask(t, h, p, SPEC), in_axes=(None, 0, 0)))


def _poses(houses, n, seed):
    rng = np.random.default_rng(seed)
    hs, ps = [], []
    for k in range(n):
        h = k % len(houses)
        scene, nav, _ = houses[h]
        free = np.argwhere(~nav.occupancy)
        iy, ix = free[rng.integers(len(free))]
        xy = nav.origin + nav.resolution * np.array([ix, iy]) + rng.uniform(-0.04, 0.04, 2)
        hs.append(h)
        ps.append([*xy, rng.uniform(-math.pi, math.pi)])
    return np.array(hs, np.int32), np.array(ps, np.float32)


def _agent(pose, xy):
    d = np.asarray(xy, np.float64) - np.asarray(pose[:2], np.float64)
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def _inside(a):
    half = SPEC.extent / 2
    return (a[..., 0] > -half) & (a[..., 0] <= half) & (a[..., 1] > -half) & (a[..., 1] <= half)


def _segment_ok(nav, start, end, max_len):
    """NumPy float64 reference of the straight-line test (samples every half cell, 0.2 m around the start free);
    end (2,) or (..., 2)."""
    end = np.asarray(end, np.float64)
    n = int(math.ceil(max_len / (0.5 * nav.resolution))) + 1
    s = np.linspace(0, 1, n)
    pts = start + (end - start)[..., None, :] * s[:, None]
    g = np.rint((pts - nav.origin) / nav.resolution).astype(int)
    H, W = nav.occupancy.shape
    inside = (g[..., 0] >= 0) & (g[..., 0] < W) & (g[..., 1] >= 0) & (g[..., 1] < H)
    occ = np.where(inside, nav.occupancy[np.clip(g[..., 1], 0, H - 1), np.clip(g[..., 0], 0, W - 1)], True)
    L = np.linalg.norm(end - start, axis=-1)[..., None]
    return ~np.any(occ & (s * L >= 0.2), -1)


def test_objects_waypoints_and_latents_match_numpy(houses, tables, batch_fn):
    hs, ps = _poses(houses, N_POSES, 0)
    out = jax.tree.map(np.asarray, batch_fn(tables, jnp.asarray(hs), jnp.asarray(ps)))
    n_obj = n_wp = 0
    for b, (h, pose) in enumerate(zip(hs, ps.astype(np.float64))):
        scene, nav, grid = houses[h]
        # objects: centres in the BEV square, nearest first, boxes (cx, cy, w, l, sin, cos, h)
        ref = []
        for o in scene.objects:
            a = _agent(pose, o.center[:2])
            if _inside(a):
                y = o.yaw - pose[2]
                ref.append((np.hypot(*a), OBJECT_CLASSES.index(o.cls),
                            [a[0], a[1], o.size[1], o.size[0], math.sin(y), math.cos(y), o.size[2]]))
        ref.sort(key=lambda r: r[0])
        ref = ref[:SPEC.max_objects]
        m = out["obj_mask"][b]
        assert m.sum() == len(ref) and m[:len(ref)].all()
        np.testing.assert_array_equal(out["obj_cls"][b][:len(ref)], [r[1] for r in ref])
        np.testing.assert_allclose(out["obj_box"][b][:len(ref)], np.array([r[2] for r in ref]).reshape(-1, 7),
                                   atol=1e-4)
        n_obj += len(ref)
        # waypoints: viewpoints in (min, radius], in the BEV square, straight line free
        vp = nav.viewpoints.astype(np.float64)
        a = _agent(pose, vp)
        d = np.linalg.norm(a, axis=1)
        ok = [k for k in np.nonzero(nav.vp_mask)[0] if SPEC.waypoint_min_distance < d[k] <= SPEC.waypoint_radius
              and _inside(a[k]) and _segment_ok(nav, pose[:2], vp[k], SPEC.waypoint_radius)]
        ok = sorted(ok, key=lambda k: d[k])[:SPEC.max_waypoints]
        wm = out["wp_mask"][b]
        assert wm.sum() == len(ok)
        np.testing.assert_allclose(out["wp_pos"][b][:len(ok)], a[ok].reshape(-1, 2), atol=1e-4)
        n_wp += len(ok)
        # map latent: the nearest grid pose (row of the stacked semantic table)
        g = np.rint((pose[:2] - grid["origin"]) / SPEC.pose_spacing).astype(int)
        ny, nx = grid["shape"]
        ix, iy = np.clip(g[0], 0, nx - 1), np.clip(g[1], 0, ny - 1)
        ai = int(np.rint(pose[2] / (2 * math.pi / SPEC.pose_headings))) % SPEC.pose_headings
        np.testing.assert_allclose(out["map_latent"][b], grid["semantic"][iy, ix, ai].astype(np.float32), atol=1e-6)
        # future scene: the latent at each waypoint, heading along the move to it
        for k, v in enumerate(ok):
            bear = math.atan2(vp[v, 1] - pose[1], vp[v, 0] - pose[0])
            g = np.rint((vp[v] - grid["origin"]) / SPEC.pose_spacing).astype(int)
            ai = int(np.rint(bear / (2 * math.pi / SPEC.pose_headings))) % SPEC.pose_headings
            want = grid["semantic"][np.clip(g[1], 0, ny - 1), np.clip(g[0], 0, nx - 1), ai].astype(np.float32)
            np.testing.assert_allclose(out["future_latent"][b][k], want, atol=1e-6)
        assert not out["future_latent"][b][len(ok):].any()
    assert n_obj > 20 and n_wp > 5


def test_heatmap_matches_model_target_and_open_space(houses, tables, batch_fn, open_fn):
    from p3nav_jax.waypoint_decoder import heatmap_grid, heatmap_target
    hs, ps = _poses(houses, N_POSES, 1)
    out = jax.tree.map(np.asarray, batch_fn(tables, jnp.asarray(hs), jnp.asarray(ps)))
    opens = np.asarray(open_fn(tables, jnp.asarray(hs), jnp.asarray(ps)))
    size, cell = heatmap_grid(CFG.model)
    assert out["wp_heatmap"].shape == (N_POSES, size, size) and (size, cell) == (SPEC.heatmap_size, SPEC.heatmap_cell)
    model_t = np.asarray(heatmap_target(jnp.asarray(out["wp_pos"]), jnp.asarray(out["wp_mask"]), CFG.model))
    opened = 0
    for b, (h, pose) in enumerate(zip(hs, ps.astype(np.float64))):
        nav = houses[h][1]
        # open space: pixel centre reachable in a straight line (NumPy reference per pixel)
        k = size / 2 - 0.5
        ii, jj = np.meshgrid(np.arange(size), np.arange(size), indexing="ij")
        ax, ay = (k - ii) * cell, (k - jj) * cell
        c, s = math.cos(pose[2]), math.sin(pose[2])
        wx, wy = pose[0] + c * ax - s * ay, pose[1] + s * ax + c * ay
        L = SPEC.extent / math.sqrt(2) + cell
        ref_open = _segment_ok(nav, pose[:2], np.stack([wx, wy], -1), L)
        got_open = opens[b]
        assert (got_open == ref_open).mean() > 0.995       # float32 vs float64 rounding at cell borders
        np.testing.assert_allclose(out["wp_heatmap"][b], model_t[b] * got_open, atol=1e-4)
        opened += got_open.mean()
    assert 0.05 < opened / N_POSES < 0.95


def test_crops_and_semantic_latents(houses):
    scene, nav, grid = houses[0]
    res = CFG.data.map_raster_resolution
    raster, origin = T.house_semantic_raster(scene, res)
    poses = np.array([[*(nav.viewpoints[0]), 0.3], [*(nav.viewpoints[1]), -2.0]])
    crops = T.crop_labels(raster, origin, res, poses, SPEC.extent)
    n = crops.shape[1]
    for p, crop in zip(poses, crops):
        for i in range(0, n, 7):
            for j in range(0, n, 5):
                ax, ay = (n / 2 - 0.5 - i) * res, (n / 2 - 0.5 - j) * res
                wx = p[0] + math.cos(p[2]) * ax - math.sin(p[2]) * ay
                wy = p[1] + math.sin(p[2]) * ax + math.cos(p[2]) * ay
                ix, iy = math.floor((wx - origin[0]) / res), math.floor((wy - origin[1]) / res)
                inside = 0 <= ix < raster.shape[1] and 0 <= iy < raster.shape[0]
                assert crop[i, j] == (raster[iy, ix] if inside else T.EMPTY)
    # pooled per-class fractions, projection, normalisation
    pool = CFG.data.semantic_pool
    b = n // pool
    f = np.zeros((2, pool, pool, NUM_CLASSES))
    for k in range(2):
        for i in range(n):
            for j in range(n):
                if crops[k, i, j] != T.EMPTY:
                    f[k, i // b, j // b, crops[k, i, j]] += 1.0 / (b * b)
    z = f.reshape(2, -1) @ T.semantic_projection(f[0].size, SPEC.latent_dim)
    np.testing.assert_allclose(T.semantic_latents(crops, pool, SPEC.latent_dim),
                               z / np.linalg.norm(z, axis=1, keepdims=True), atol=1e-5)
    # BEV-resolution label map: majority of each cell's non-empty pixels
    lab = T.bev_labels(crops, SPEC.bev_size)
    c = n // SPEC.bev_size
    for i in range(SPEC.bev_size):
        for j in range(SPEC.bev_size):
            vals = [v for v in crops[0, i * c:(i + 1) * c, j * c:(j + 1) * c].ravel() if v != T.EMPTY]
            if vals:
                cnt = Counter(vals)
                assert cnt[lab[0, i, j]] == max(cnt.values())
            else:
                assert lab[0, i, j] == T.EMPTY
    # the whole-house raster: floors, walls and furniture are all there, no ceiling
    present = set(np.unique(raster)) - {T.EMPTY}
    assert {CLASS_ID["floor"], CLASS_ID["wall"]} <= present and CLASS_ID["ceiling"] not in present
    assert (raster == T.EMPTY).mean() < 0.02


def test_semantic_raster_keeps_the_highest_point(houses):
    scene = houses[0][0]
    rng = np.random.default_rng(3)
    x0, y0, x1, y1 = scene.bounds
    xyz = np.stack([rng.uniform(x0, x1, 4000), rng.uniform(y0, y1, 4000), rng.uniform(0, 2, 4000)], -1)
    cls = rng.integers(0, NUM_CLASSES, 4000)
    cls[cls == CLASS_ID["ceiling"]] = 0
    raster, origin = T.house_semantic_raster(scene, 0.5, points=(xyz, cls))
    ix = np.floor((xyz[:, 0] - x0) / 0.5).astype(int)
    iy = np.floor((xyz[:, 1] - y0) / 0.5).astype(int)
    for (a, b) in {(a, b) for a, b in zip(iy[:300], ix[:300])}:
        sel = (iy == a) & (ix == b)
        assert raster[a, b] == cls[sel][np.argmax(xyz[sel, 2])]


def test_descriptions_name_what_is_in_the_crop(houses):
    scene, nav, grid = houses[0]
    assert len(grid["texts"]) > 20 and grid["text_index"].max() == len(grid["texts"]) - 1
    ny, nx = grid["shape"]
    rng = np.random.default_rng(4)
    for _ in range(30):
        iy, ix, a = rng.integers(ny), rng.integers(nx), rng.integers(SPEC.pose_headings)
        if not grid["valid"][iy, ix]:
            continue
        pose = (grid["origin"][0] + ix * SPEC.pose_spacing, grid["origin"][1] + iy * SPEC.pose_spacing,
                2 * math.pi * a / SPEC.pose_headings)
        text = grid["texts"][grid["text_index"][iy, ix, a]]
        inside = [o for o in scene.objects if _inside(_agent(pose, o.center[:2]))]
        classes = {o.cls for o in inside} | {scene.objects[o.parent].cls for o in inside if o.parent >= 0}
        here = I.room_at(scene, pose[:2])
        for kind, name in I.parse_mentions(text):
            if kind == "object":
                assert name in classes, (text, classes)
        if here >= 0:
            assert text.startswith(("a ", "an ")) and scene.rooms[here].kind in text.split(" with ")[0].split(";")[0]
    # poses outside every room reuse a pose inside one
    assert grid["valid"].any() and grid["semantic"].shape == (ny, nx, SPEC.pose_headings, SPEC.latent_dim)


def test_shapes_fit_the_model_losses(houses, tables, batch_fn):
    from p3nav_jax.map_decoder import map_loss
    from p3nav_jax.perception import Targets
    from p3nav_jax.waypoint_decoder import heatmap_loss
    hs, ps = _poses(houses, N_POSES, 5)
    t = Targets(**batch_fn(tables, jnp.asarray(hs), jnp.asarray(ps)))
    B, m = N_POSES, CFG.model
    assert t.obj_box.shape == (B, SPEC.max_objects, 7) and t.obj_cls.dtype == jnp.int32
    assert (t.map_latent.shape == (B, m.map_latent_dim)
            and t.future_latent.shape == (B, SPEC.max_waypoints, m.map_latent_dim))
    assert np.isfinite(float(map_loss(jnp.zeros((B, m.map_latent_dim)), t.map_latent)))
    assert np.isfinite(float(heatmap_loss(jnp.zeros_like(t.wp_heatmap), t.wp_heatmap)))
    # scene_loss's shape contract (its Hungarian matching is too slow to run un-jitted here)
    assert t.wp_pos.shape == (B, SPEC.max_waypoints, 2) and t.wp_mask.shape == (B, SPEC.max_waypoints)
    assert t.wp_mask.dtype == jnp.bool_ and t.obj_mask.dtype == jnp.bool_
