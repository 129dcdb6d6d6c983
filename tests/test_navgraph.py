"""Occupancy, navigation graph, geodesic fields and lookups, graph search, top-down pictures.

References: a direct float64 geometric check of the occupancy written here, scipy.sparse.csgraph
Dijkstra on the same 8-connected grid graph and on the viewpoint graph, numpy bilinear interpolation."""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from envs_mjx.config import SceneConfig
from envs_mjx.navgraph import (build_navgraph, build_occupancy, distance_field, distance_fields, geodesic_lookup,
                               grid_path, path_length, shortest_viewpoint_path)
from envs_mjx.scenes import generate_house
from envs_mjx.topdown import draw_topdown
from reference_geometry import quat_mat

TINY = SceneConfig(min_rooms=3, max_rooms=4, max_objects_per_room=5, max_boxes=160, max_spheres=12,
                   max_capsules=12, max_ellipsoids=12, max_objects=40, max_viewpoints=48)


@pytest.fixture(scope="module")
def scene():
    return generate_house(2, TINY)


@pytest.fixture(scope="module")
def graph(scene):
    return build_navgraph(scene, agent_radius=0.1)


@pytest.fixture(scope="module")
def graphs():
    out = []
    for s in range(30):
        sc = generate_house(100 + s, TINY)
        out.append((sc, build_navgraph(sc, agent_radius=0.1)))
    return out


def _grid_graph(free):
    """scipy csr of the 8-connected grid graph over free cells (cell units), node = iy * W + ix."""
    H, W = free.shape
    ys, xs = np.nonzero(free)
    rows, cols, w = [], [], []
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        ny, nx = ys + dy, xs + dx
        ok = (ny < H) & (nx >= 0) & (nx < W)
        ok[ok] &= free[ny[ok], nx[ok]]
        rows.append(ys[ok] * W + xs[ok])
        cols.append(ny[ok] * W + nx[ok])
        w.append(np.full(ok.sum(), math.hypot(dy, dx)))
    r, c, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
    return csr_matrix((np.r_[w, w], (np.r_[r, c], np.r_[c, r])), shape=(H * W, H * W))


# ------------------------------------------------------------------------------------------------
# occupancy
# ------------------------------------------------------------------------------------------------
def _direct_distance(scene, pts, agent_height=1.5):
    """(N,) float64 distance from xy points to the nearest obstacle footprint, written independently:
    boxes by distances to polygon edges (0 inside), spheres / capsules as discs, ellipsoids by their
    bounding rectangle (the documented conservative footprint)."""
    best = np.full(len(pts), np.inf)
    for g in np.nonzero(scene.geom_mask)[0]:
        t, p, s = int(scene.geom_type[g]), scene.geom_pos[g], scene.geom_size[g]
        half = {6: s[2], 2: s[0], 3: s[0] + s[1], 4: s[2]}[t]
        if not (p[2] - half < agent_height and p[2] + half > 0.05):
            continue
        if t in (2, 3):
            d = np.maximum(np.linalg.norm(pts - p[:2], axis=1) - s[0], 0.0)
        else:
            R = quat_mat(scene.geom_quat[g])[:2, :2]
            loc = np.array([[-s[0], -s[1]], [s[0], -s[1]], [s[0], s[1]], [-s[0], s[1]]])
            poly = p[:2] + loc @ R.T
            inside = np.ones(len(pts), bool)
            d = np.full(len(pts), np.inf)
            for i in range(4):
                a, b = poly[i], poly[(i + 1) % 4]
                e = b - a
                inside &= e[0] * (pts[:, 1] - a[1]) - e[1] * (pts[:, 0] - a[0]) >= 0
                u = np.clip(((pts - a) @ e) / (e @ e), 0, 1)
                d = np.minimum(d, np.linalg.norm(pts - (a + u[:, None] * e), axis=1))
            d = np.where(inside, 0.0, d)
        best = np.minimum(best, d)
    inside_rooms = np.zeros(len(pts), bool)
    for r in scene.rooms:
        x0, y0, x1, y1 = r.rect
        inside_rooms |= (pts[:, 0] >= x0) & (pts[:, 0] <= x1) & (pts[:, 1] >= y0) & (pts[:, 1] <= y1)
    return np.where(inside_rooms, best, 0.0)


@pytest.mark.parametrize("radius", [0.1, 0.18])
def test_occupancy_matches_geometry(scene, radius):
    res = 0.1
    occ, origin = build_occupancy(scene, res, radius)
    H, W = occ.shape
    rng = np.random.default_rng(0)
    iy, ix = rng.integers(0, H, 3000), rng.integers(0, W, 3000)
    pts = origin + res * np.stack([ix, iy], -1)
    d = _direct_distance(scene, pts)
    clear = np.abs(d - radius) > 1e-6
    assert clear.mean() > 0.95
    np.testing.assert_array_equal(occ[iy, ix][clear], (d <= radius)[clear])
    assert 0.2 < occ.mean() < 0.9
    # a larger radius only adds blocked cells
    occ2, _ = build_occupancy(scene, res, radius + 0.1)
    assert np.all(occ2 >= occ) and occ2.sum() > occ.sum()


def test_rugs_are_traversable():
    for s in range(40):
        sc = generate_house(s, TINY)
        rugs = [o for o in sc.objects if o.cls == "rug"]
        if rugs:
            break
    occ, origin = build_occupancy(sc, 0.1, 0.1)
    rug = rugs[0]
    g = np.nonzero(sc.geom_mask & (sc.geom_object == rug.object_id))[0]
    assert len(g) == 1
    # cells under the rug are blocked exactly when the direct check (which ignores the rug) says so
    pts = (np.array(rug.center[:2])[None]
           + np.random.default_rng(1).uniform(-0.5, 0.5, (200, 2)) * np.array(rug.size[:2]) * 0.9)
    cells = np.rint((pts - origin) / 0.1).astype(int)
    centres = origin + 0.1 * cells
    d = _direct_distance(sc, centres)
    assert np.any(d > 0.15)
    np.testing.assert_array_equal(occ[cells[:, 1], cells[:, 0]][np.abs(d - 0.1) > 1e-6],
                                  (d <= 0.1)[np.abs(d - 0.1) > 1e-6])


# ------------------------------------------------------------------------------------------------
# navigation graph
# ------------------------------------------------------------------------------------------------
def test_graph_over_seeds(graphs):
    lengths, degrees = [], []
    for sc, ng in graphs:
        n = ng.num_viewpoints
        V = len(ng.vp_mask)
        assert V == sc.cfg.max_viewpoints and n >= len(sc.rooms)
        assert ng.vp_mask[:n].all() and not ng.vp_mask[n:].any()
        A = ng.adjacency
        assert A.shape == (V, V) and np.array_equal(A, A.T) and not A.diagonal().any() and not A[n:].any()
        ncomp, _ = connected_components(csr_matrix(A[:n, :n]), directed=False)
        assert ncomp == 1, sc.seed
        assert set(ng.vp_room[:n]) == set(range(len(sc.rooms))) and np.all(ng.vp_room[n:] == -1)
        # viewpoints on free cells, inside the room they name
        cells = np.rint((ng.viewpoints[:n] - ng.origin) / ng.resolution).astype(int)
        assert not ng.occupancy[cells[:, 1], cells[:, 0]].any()
        for k in range(n):
            x0, y0, x1, y1 = sc.rooms[ng.vp_room[k]].rect
            x, y = ng.viewpoints[k]
            assert x0 - 0.2 <= x <= x1 + 0.2 and y0 - 0.2 <= y <= y1 + 0.2
        i, j = np.nonzero(np.triu(A[:n, :n]))
        L = np.linalg.norm(ng.viewpoints[i] - ng.viewpoints[j], axis=1)
        assert np.all(L > 0) and np.all(L <= sc.cfg.max_edge_length + 1e-6)
        # straight edges: the grid geodesic is no longer than the octile length of the segment
        octile = (math.sqrt(2) - 1) * np.abs(ng.viewpoints[i] - ng.viewpoints[j]).min(1) + \
            np.abs(ng.viewpoints[i] - ng.viewpoints[j]).max(1)
        assert np.all(ng.vp_geodesic[i, j] <= octile + 1e-4)
        G = ng.vp_geodesic
        assert np.allclose(G[:n, :n], G[:n, :n].T) and np.all(np.diag(G[:n, :n]) == 0)
        assert np.all(np.isfinite(G[:n, :n])) and np.all(np.isinf(G[n:])) and np.all(np.isinf(G[:, n:]))
        eu = np.linalg.norm(ng.viewpoints[:n, None] - ng.viewpoints[None, :n], axis=-1)
        assert np.all(G[:n, :n] >= eu - 1e-4)
        lengths.append(L)
        degrees.append(A[:n, :n].sum(1).mean())
    mean_edge = np.concatenate(lengths).mean()
    assert 1.5 <= mean_edge <= 2.5, mean_edge
    assert 2.5 <= np.mean(degrees) <= 6.0, np.mean(degrees)


def test_navgraph_deterministic_and_validated(scene, graph):
    again = build_navgraph(scene, agent_radius=0.1)
    for f in ("viewpoints", "vp_mask", "vp_room", "adjacency", "vp_geodesic", "occupancy", "origin"):
        np.testing.assert_array_equal(getattr(again, f), getattr(graph, f))
    with pytest.raises(ValueError, match="agent_radius"):
        build_navgraph(scene, agent_radius=-0.1)
    with pytest.raises(ValueError, match="resolution"):
        build_occupancy(scene, 0.0, 0.1)


def test_vp_geodesic_vs_scipy(graph):
    free = ~graph.occupancy
    H, W = free.shape
    n = graph.num_viewpoints
    cells = np.rint((graph.viewpoints[:n] - graph.origin) / graph.resolution).astype(int)
    flat = cells[:, 1] * W + cells[:, 0]
    ref = dijkstra(_grid_graph(free), indices=flat[:6])[:, flat] * graph.resolution
    np.testing.assert_allclose(graph.vp_geodesic[:6, :n], ref, rtol=1e-5, atol=1e-4)


def test_distance_field_vs_scipy(graph):
    free = ~graph.occupancy
    H, W = free.shape
    fy, fx = np.nonzero(free)
    k = len(fx) // 3
    goal = graph.origin + graph.resolution * np.array([fx[k], fy[k]])
    field = distance_field(graph, goal)
    ref = dijkstra(_grid_graph(free), indices=fy[k] * W + fx[k]).reshape(H, W) * graph.resolution
    assert field.dtype == np.float32 and field.shape == (H, W)
    np.testing.assert_array_equal(np.isinf(field), np.isinf(ref))
    fin = np.isfinite(ref)
    np.testing.assert_allclose(field[fin], ref[fin], rtol=1e-5, atol=1e-4)
    assert np.all(np.isinf(field[graph.occupancy]))
    # an off-centre goal: cells within 1.5 cells start at their straight-line distance
    goal2 = goal + np.array([0.031, -0.017])
    f2 = distance_field(graph, goal2)
    near = np.abs(f2[fy[k], fx[k]] - np.linalg.norm(goal2 - goal))
    assert near < 1e-5
    np.testing.assert_allclose(distance_fields(graph, np.stack([goal, goal2]))[1], f2)


def test_distance_field_speed(graph):
    import time
    goal = graph.viewpoints[0]
    distance_field(graph, goal)
    t = time.perf_counter()
    distance_field(graph, goal)
    assert time.perf_counter() - t < 1.0      # budget 0.2 s; loose bound for a shared 2-core machine


@pytest.fixture(scope="module")
def lookup_jit():
    return jax.jit(geodesic_lookup)


def test_geodesic_lookup(graph, lookup_jit):
    field = distance_field(graph, graph.viewpoints[1])
    H, W = field.shape
    res, origin = graph.resolution, graph.origin
    f64 = field.astype(np.float64)
    rng = np.random.default_rng(0)
    # (a) cell centres of finite cells: the field value itself
    fy, fx = np.nonzero(np.isfinite(field))
    pick = rng.choice(len(fx), 300, replace=False)
    centres = origin + res * np.stack([fx[pick], fy[pick]], -1)
    want_a = f64[fy[pick], fx[pick]]
    # (b) inside fully finite 2x2 blocks: bilinear interpolation (numpy float64 reference)
    blk = (np.isfinite(field[:-1, :-1]) & np.isfinite(field[1:, :-1])
           & np.isfinite(field[:-1, 1:]) & np.isfinite(field[1:, 1:]))
    by, bx = np.nonzero(blk)
    sel = rng.choice(len(bx), 200, replace=False)
    t = rng.uniform(0.05, 0.95, (200, 2))
    xy_b = origin + res * (np.stack([bx[sel], by[sel]], -1) + t)
    y0, x0 = by[sel], bx[sel]
    want_b = ((1 - t[:, 0]) * (1 - t[:, 1]) * f64[y0, x0] + t[:, 0] * (1 - t[:, 1]) * f64[y0, x0 + 1]
              + (1 - t[:, 0]) * t[:, 1] * f64[y0 + 1, x0] + t[:, 0] * t[:, 1] * f64[y0 + 1, x0 + 1])
    # (c) inside an obstacle (all 4 neighbours inf): min(value + distance) over the 7x7 window, else `far`
    inf_all = ~np.isfinite(field)
    ring = inf_all.copy()
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            ring[1:-1, 1:-1] &= inf_all[1 + dy:H - 1 + dy, 1 + dx:W - 1 + dx]
    ry, rx = np.nonzero(ring[3:-3, 3:-3])
    ry, rx = ry + 3, rx + 3
    hasfin = np.array([np.isfinite(field[y - 3:y + 4, x - 3:x + 4]).any() for y, x in zip(ry, rx)])
    cases = list(zip(ry[hasfin], rx[hasfin]))[:20] + list(zip(ry[~hasfin], rx[~hasfin]))[:5]
    assert hasfin.sum() >= 20 and (~hasfin).sum() >= 5
    xy_c, want_c = [], []
    for y, x in cases:
        p = origin + res * np.array([x + 0.2, y - 0.1])
        wy, wx = np.mgrid[y - 3:y + 4, x - 3:x + 4]
        cand = f64[wy, wx] + np.hypot(*(origin[:, None, None] + res * np.stack([wx, wy]) - p[:, None, None]))
        xy_c.append(p)
        want_c.append(np.min(cand[np.isfinite(cand)]) if np.isfinite(cand).any() else 1e3)
    xy = np.concatenate([centres, xy_b, np.array(xy_c)])
    got = np.asarray(lookup_jit(field, origin, res, xy), np.float64)
    np.testing.assert_allclose(got[:300], want_a, rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(got[300:500], want_b, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got[500:], np.array(want_c), rtol=1e-5)
    # vmap over a batch of (field, positions), under jit
    fields = np.stack([field, distance_field(graph, graph.viewpoints[2])])
    xy2 = np.stack([centres[:5], centres[5:10]])
    vm = jax.jit(jax.vmap(geodesic_lookup, in_axes=(0, None, None, 0)))(jnp.asarray(fields), origin, res, xy2)
    np.testing.assert_allclose(np.asarray(vm[0]), want_a[:5], rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(np.asarray(vm[1]), fields[1][fy[pick[5:10]], fx[pick[5:10]]], rtol=1e-6, atol=1e-5)


def test_grid_path(graph):
    n = graph.num_viewpoints
    field = distance_field(graph, graph.viewpoints[0])
    start = graph.viewpoints[n - 1]
    path = grid_path(graph, field, start)
    np.testing.assert_allclose(path[0], start, atol=1e-6)
    np.testing.assert_allclose(path[-1], graph.viewpoints[0], atol=1e-6)
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert np.all(steps <= graph.resolution * math.sqrt(2) + 1e-9)
    assert steps.sum() == pytest.approx(float(graph.vp_geodesic[n - 1, 0]), abs=1e-3)
    cells = np.rint((path - graph.origin) / graph.resolution).astype(int)
    assert not graph.occupancy[cells[:, 1], cells[:, 0]].any()


def test_shortest_viewpoint_path_vs_scipy(graphs):
    for sc, ng in graphs[:6]:
        n = ng.num_viewpoints
        V = ng.viewpoints[:n].astype(np.float64)
        w = np.linalg.norm(V[:, None] - V[None], axis=-1) * ng.adjacency[:n, :n]
        ref = dijkstra(csr_matrix(w), directed=False)
        rng = np.random.default_rng(sc.seed)
        for _ in range(5):
            i, j = (int(v) for v in rng.choice(n, 2, replace=False))
            path = shortest_viewpoint_path(ng, i, j)
            assert path[0] == i and path[-1] == j
            assert all(ng.adjacency[a, b] for a, b in zip(path[:-1], path[1:]))
            assert path_length(ng, path) == pytest.approx(ref[i, j], rel=1e-5)
        assert shortest_viewpoint_path(ng, 0, 0) == [0]
    with pytest.raises(ValueError, match="vp_mask"):
        shortest_viewpoint_path(ng, 0, len(ng.vp_mask) - 1)


# ------------------------------------------------------------------------------------------------
# pictures
# ------------------------------------------------------------------------------------------------
def test_topdown_and_show(scene, graph, tmp_path):
    img = draw_topdown(scene, graph, agent_pose=(*graph.viewpoints[0], 0.5), path=graph.viewpoints[:3],
                       ref_path=graph.viewpoints[3:6], scale_px_per_m=30)
    x0, y0, x1, y1 = scene.bounds
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3
    assert (img.shape[1] == pytest.approx((x1 - x0) * 30 + 48, abs=2)
            and img.shape[0] == pytest.approx((y1 - y0) * 30 + 48, abs=2))
    assert len(np.unique(img.reshape(-1, 3), axis=0)) > 50
    from envs_mjx.show import main
    out = main(["--seed", "3", "--small", "--out", str(tmp_path), "--scale", "20"])
    assert [p.name for p in out] == ["topdown_seed3.png"] and out[0].stat().st_size > 10_000
