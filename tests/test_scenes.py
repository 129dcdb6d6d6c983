"""House generator and mesh export: determinism, layout invariants, labels, support relations,
non-overlap (independent polygon clipping), config validation, trimesh export and point clouds."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import trimesh

from envs_mjx.config import SceneConfig
from envs_mjx import episodes_io as eio
from envs_mjx.export import export_scene, labelled_point_cloud, scene_to_trimesh
from envs_mjx.scene_types import (CLASS_ID, OBJECT_CLASSES, ROOM_TYPES, SEMANTIC_CLASSES, STRUCTURE_CLASSES,
                                  slot_types)
from envs_mjx.scenes import generate_house
from reference_geometry import quat_mat

TINY = SceneConfig(min_rooms=3, max_rooms=4, max_objects_per_room=5, max_boxes=160, max_spheres=12,
                   max_capsules=12, max_ellipsoids=12, max_objects=40, max_viewpoints=48)
PAPER = SceneConfig()
SMALL = ("pillow", "cushion", "mug", "vase", "book", "towel", "bowl")
ALLOWED_TYPES = {2, 3, 4, 6}          # sphere, capsule, ellipsoid, box (never cylinder = 5)


@pytest.fixture(scope="module")
def tiny_scenes():
    return [generate_house(s, TINY) for s in range(12)]


@pytest.fixture(scope="module")
def paper_scenes():
    return [generate_house(s, PAPER) for s in range(14)]


def _all(tiny, paper):
    return list(tiny) + list(paper)


# ------------------------------------------------------------------------------------------------
# independent float64 geometry written for the tests
# ------------------------------------------------------------------------------------------------
def _geom_z(scene, g):
    t, p, s = scene.geom_type[g], scene.geom_pos[g], scene.geom_size[g]
    half = {6: s[2], 2: s[0], 3: s[0] + s[1], 4: s[2]}[int(t)]
    return p[2] - half, p[2] + half


def _geom_polygon(scene, g, n_round=24):
    """Counter-clockwise xy footprint polygon of a geom (rotation from the quaternion matrix)."""
    t, p, s = int(scene.geom_type[g]), scene.geom_pos[g], scene.geom_size[g]
    R = quat_mat(scene.geom_quat[g])[:2, :2]
    if t in (2, 3):
        a = np.linspace(0, 2 * np.pi, n_round, endpoint=False)
        loc = np.stack([s[0] * np.cos(a), s[0] * np.sin(a)], -1)
    elif t == 4:
        a = np.linspace(0, 2 * np.pi, n_round, endpoint=False)
        loc = np.stack([s[0] * np.cos(a), s[1] * np.sin(a)], -1)
    else:
        loc = np.array([[s[0], s[1]], [-s[0], s[1]], [-s[0], -s[1]], [s[0], -s[1]]])
        loc = loc[[2, 3, 0, 1]]        # ccw starting bottom-left
    return p[:2] + loc @ R.T


def _rect_polygon(cx, cy, hx, hy, yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    loc = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
    return np.array([cx, cy]) + loc @ np.array([[c, -s], [s, c]]).T


def _area(poly):
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _ccw(poly):
    x, y = poly[:, 0], poly[:, 1]
    return poly if np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)) > 0 else poly[::-1]


def _clip(subject, clipper):
    """Sutherland-Hodgman: intersection polygon of two convex polygons."""
    out = list(_ccw(subject))
    clipper = _ccw(clipper)
    for i in range(len(clipper)):
        a, b = clipper[i], clipper[(i + 1) % len(clipper)]
        inp, out = out, []
        if not inp:
            break
        side = lambda p: (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])
        for j in range(len(inp)):
            p, q = inp[j], inp[(j + 1) % len(inp)]
            sp, sq = side(p), side(q)
            if sp >= 0:
                out.append(p)
            if (sp >= 0) != (sq >= 0):
                t = sp / (sp - sq)
                out.append(p + t * (q - p))
    return np.array(out).reshape(-1, 2)


def _overlap_area(p, q):
    cp, cq = p.mean(0), q.mean(0)
    rp, rq = np.linalg.norm(p - cp, axis=1).max(), np.linalg.norm(q - cq, axis=1).max()
    if np.linalg.norm(cp - cq) > rp + rq:      # bounding circles apart: no overlap
        return 0.0
    return _area(_clip(p, q))


def test_polygon_helpers():
    """The test's own geometry: a unit square and its 45-degree-rotated copy overlap by 2(sqrt2-1)... checked
    numerically, disjoint squares do not, and yawed rectangles keep their area."""
    sq = _rect_polygon(0, 0, 0.5, 0.5, 0.0)
    rot = _rect_polygon(0, 0, 0.5, 0.5, math.pi / 4)
    assert _overlap_area(sq, rot) == pytest.approx(2 * (math.sqrt(2) - 1), rel=1e-9)
    assert _overlap_area(sq, _rect_polygon(1.01, 0, 0.5, 0.5, 0.0)) == 0.0
    assert _overlap_area(sq, _rect_polygon(0.9, 0, 0.5, 0.5, 0.3)) > 0.0
    assert _area(_rect_polygon(3, 1, 0.2, 0.7, 1.1)) == pytest.approx(0.56)
    assert _point_in_poly(np.array([0.4, 0.4]), sq) and not _point_in_poly(np.array([0.6, 0.0]), sq)


def _point_in_poly(pt, poly, tol=1e-6):
    poly = _ccw(poly)
    for i in range(len(poly)):
        a, b = poly[i], poly[(i + 1) % len(poly)]
        e = b - a
        if e[0] * (pt[1] - a[1]) - e[1] * (pt[0] - a[0]) < -tol * np.linalg.norm(e):
            return False
    return True


# ------------------------------------------------------------------------------------------------
# tests
# ------------------------------------------------------------------------------------------------
def test_determinism():
    a, b = generate_house(7, TINY), generate_house(7, TINY)
    for f in dataclasses.fields(a):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if isinstance(va, np.ndarray):
            np.testing.assert_array_equal(va, vb, err_msg=f.name)
    assert a.rooms == b.rooms and a.objects == b.objects and a.extras == b.extras
    c = generate_house(8, TINY)
    assert not np.array_equal(a.geom_pos, c.geom_pos)


@pytest.mark.parametrize("n", [3, 8])
def test_exact_room_counts(n):
    cfg = dataclasses.replace(PAPER, min_rooms=n, max_rooms=n)
    for s in range(3):
        assert len(generate_house(s, cfg).rooms) == n


def test_room_counts_and_layout(tiny_scenes, paper_scenes):
    counts = set()
    for sc in _all(tiny_scenes, paper_scenes):
        cfg = sc.cfg
        assert cfg.min_rooms <= len(sc.rooms) <= cfg.max_rooms
        counts.add(len(sc.rooms))
        x0, y0, x1, y1 = sc.bounds
        area = 0.0
        for r in sc.rooms:
            assert r.kind in ROOM_TYPES
            w, h = r.rect[2] - r.rect[0], r.rect[3] - r.rect[1]
            assert cfg.room_min_size - 1e-6 <= min(w, h) and max(w, h) <= cfg.room_max_size + 1e-6
            assert (x0 - 1e-9 <= r.rect[0] and r.rect[2] <= x1 + 1e-9
                    and y0 - 1e-9 <= r.rect[1] and r.rect[3] <= y1 + 1e-9)
            area += w * h
        # rooms tile the footprint: total area and no pairwise overlap
        assert area == pytest.approx((x1 - x0) * (y1 - y0), rel=1e-9)
        for i, a in enumerate(sc.rooms):
            for b in sc.rooms[i + 1:]:
                ox = min(a.rect[2], b.rect[2]) - max(a.rect[0], b.rect[0])
                oy = min(a.rect[3], b.rect[3]) - max(a.rect[1], b.rect[1])
                assert min(ox, oy) <= 1e-9
    assert len(counts) >= 4          # several sizes across seeds


def test_geom_types_and_slots(tiny_scenes, paper_scenes):
    for sc in _all(tiny_scenes, paper_scenes):
        np.testing.assert_array_equal(sc.geom_type, slot_types(sc.cfg))
        G = len(sc.geom_type)
        for name in ("geom_pos", "geom_size"):
            assert getattr(sc, name).shape == (G, 3)
        assert sc.geom_quat.shape == (G, 4) and sc.geom_rgba.shape == (G, 4)
        m = sc.geom_mask
        assert set(np.unique(sc.geom_type[m])) <= ALLOWED_TYPES
        assert 5 not in sc.geom_type
        # unused slots: parked far below, tiny, unlabelled
        assert np.all(sc.geom_pos[~m, 2] <= -50) and np.all(sc.geom_size[~m] <= 1e-2) and np.all(sc.geom_size[~m] > 0)
        assert np.all(sc.geom_class[~m] == -1)
        # used slots: positive sizes, unit yaw-only quaternions, opaque colours
        t = sc.geom_type[m]
        sz = sc.geom_size[m]
        assert np.all(sz[:, 0] > 0)
        assert np.all(sz[(t == 6) | (t == 4)] > 0) and np.all(sz[t == 3, 1] > 0)
        np.testing.assert_allclose(np.linalg.norm(sc.geom_quat[m], axis=1), 1.0, atol=1e-9)
        assert np.all(sc.geom_rgba[m, 3] == 1.0) and np.all((sc.geom_rgba[m, :3] >= 0) & (sc.geom_rgba[m, :3] <= 1))
        for arr in (sc.geom_pos, sc.geom_size, sc.geom_quat, sc.geom_rgba):
            assert np.all(np.isfinite(arr))


def test_labels(tiny_scenes, paper_scenes):
    structure = {CLASS_ID[c] for c in STRUCTURE_CLASSES}
    for sc in _all(tiny_scenes, paper_scenes):
        m = sc.geom_mask
        n_rooms = len(sc.rooms)
        assert np.all((sc.geom_class[m] >= 0) & (sc.geom_class[m] < len(SEMANTIC_CLASSES)))
        assert np.all((sc.geom_room[m] >= 0) & (sc.geom_room[m] < n_rooms))
        assert len(sc.objects) <= sc.cfg.max_objects
        for g in np.nonzero(m)[0]:
            oid = int(sc.geom_object[g])
            if oid < 0:
                assert int(sc.geom_class[g]) in structure
            else:
                o = sc.objects[oid]
                assert o.object_id == oid
                assert sc.geom_class[g] == CLASS_ID[o.cls] and sc.geom_room[g] == o.room
        used = set(sc.geom_object[m].tolist())
        assert used >= set(range(len(sc.objects)))           # every object has geometry
        for r in sc.rooms:
            # a floor and a ceiling over the room's centre, walls in the room's colour
            cx, cy = (r.rect[0] + r.rect[2]) / 2, (r.rect[1] + r.rect[3]) / 2
            for cls, z in (("floor", -0.01), ("ceiling", sc.cfg.wall_height + 0.01)):
                sel = m & (sc.geom_class == CLASS_ID[cls]) & (sc.geom_room == r.room_id)
                hit = [g for g in np.nonzero(sel)[0]
                       if np.all(np.abs(np.array([cx, cy, z]) - sc.geom_pos[g]) <= sc.geom_size[g] + 1e-9)]
                assert hit, (cls, r)
            assert np.any(m & (sc.geom_class == CLASS_ID["wall"]) & (sc.geom_room == r.room_id))


def test_class_coverage(paper_scenes):
    classes = {o.cls for sc in paper_scenes for o in sc.objects}
    kinds = {r.kind for sc in paper_scenes for r in sc.rooms}
    assert len(classes) >= 24, sorted(set(OBJECT_CLASSES) - classes)
    assert kinds == set(ROOM_TYPES), set(ROOM_TYPES) - kinds


def test_support_relations(tiny_scenes, paper_scenes):
    n_children = 0
    for sc in _all(tiny_scenes, paper_scenes):
        m = sc.geom_mask
        for o in sc.objects:
            assert (o.parent >= 0) == (o.cls in SMALL), o
            if o.parent < 0:
                continue
            n_children += 1
            p = sc.objects[o.parent]
            assert p.parent == -1 and p.room == o.room
            mine = np.nonzero(m & (sc.geom_object == o.object_id))[0]
            theirs = np.nonzero(m & (sc.geom_object == p.object_id))[0]
            bottom = min(_geom_z(sc, g)[0] for g in mine)
            # some geom of the parent whose footprint holds the child's centre has its top at the child's bottom
            tops = [_geom_z(sc, g)[1] for g in theirs if _point_in_poly(np.array(o.center[:2]), _geom_polygon(sc, g))]
            assert tops and min(abs(t - bottom) for t in tops) <= 0.01, (o, tops, bottom)
            # the child's footprint lies within the parent's footprint rectangle
            prect = _rect_polygon(p.center[0], p.center[1], p.size[0] / 2, p.size[1] / 2, p.yaw)
            for g in mine:
                for v in _geom_polygon(sc, g):
                    assert _point_in_poly(v, prect, tol=1e-4), (o, p)
    assert n_children > 50


def _candidate_pairs(polys_a, polys_b):
    """Index pairs (i, j) whose bounding circles meet (a vectorised prefilter before exact clipping)."""
    if not polys_a or not polys_b:
        return []
    ca = np.array([p.mean(0) for p in polys_a])
    ra = np.array([np.linalg.norm(p - p.mean(0), axis=1).max() for p in polys_a])
    cb = np.array([p.mean(0) for p in polys_b])
    rb = np.array([np.linalg.norm(p - p.mean(0), axis=1).max() for p in polys_b])
    d = np.linalg.norm(ca[:, None] - cb[None], axis=-1)
    return list(zip(*np.nonzero(d <= ra[:, None] + rb[None])))


def test_furniture_does_not_overlap(tiny_scenes, paper_scenes):
    wall_like = (CLASS_ID["wall"], CLASS_ID["door frame"])
    for sc in _all(tiny_scenes, paper_scenes):
        m = sc.geom_mask
        floor_ids = {o.object_id for o in sc.objects if o.parent < 0 and o.cls != "rug"}
        fg = [g for g in np.nonzero(m)[0] if int(sc.geom_object[g]) in floor_ids]
        fpoly = [_geom_polygon(sc, g) for g in fg]
        owner = [int(sc.geom_object[g]) for g in fg]
        walls = [_geom_polygon(sc, g) for g in np.nonzero(m & np.isin(sc.geom_class, wall_like))[0]]
        for i, j in _candidate_pairs(fpoly, fpoly):
            if owner[i] < owner[j]:
                assert _overlap_area(fpoly[i], fpoly[j]) < 1e-8, (sc.seed, sc.objects[owner[i]], sc.objects[owner[j]])
        for i, j in _candidate_pairs(fpoly, walls):
            assert _overlap_area(fpoly[i], walls[j]) < 1e-8, (sc.seed, sc.objects[owner[i]])
        # doorways: nothing but rugs within door_width x door_clear_depth on either side of a door
        t = sc.cfg.wall_thickness
        zones = []
        for d in sc.extras["doors"]:
            cx, cy = d["center"]
            along, depth = d["width"] / 2, t / 2 + sc.cfg.door_clear_depth - 0.01
            zones.append(_rect_polygon(cx, cy, depth, along, 0.0) if d["axis"] == 0
                         else _rect_polygon(cx, cy, along, depth, 0.0))
        for i, j in _candidate_pairs(fpoly, zones):
            assert _overlap_area(fpoly[i], zones[j]) < 1e-8, (sc.seed, sc.objects[owner[i]], sc.extras["doors"][j])


def test_doors_connect_all_rooms(tiny_scenes, paper_scenes):
    for sc in _all(tiny_scenes, paper_scenes):
        n = len(sc.rooms)
        adj = {i: set() for i in range(n)}
        m = sc.geom_mask & (sc.geom_class == CLASS_ID["wall"])
        for d in sc.extras["doors"]:
            a, b = d["rooms"]
            adj[a].add(b)
            adj[b].add(a)
            # the doorway is open at body height: no wall box contains points across the opening
            cx, cy = d["center"]
            for off in np.linspace(-0.45, 0.45, 7) * d["width"]:
                pt = np.array([cx, cy + off, 1.0]) if d["axis"] == 0 else np.array([cx + off, cy, 1.0])
                inside = np.all(np.abs(pt - sc.geom_pos[m]) <= sc.geom_size[m], axis=1)
                assert not inside.any(), (sc.seed, d)
        seen, stack = {0}, [0]
        while stack:
            u = stack.pop()
            for v in adj[u] - seen:
                seen.add(v)
                stack.append(v)
        assert seen == set(range(n))


@pytest.mark.parametrize("field,value", [
    ("min_rooms", 0), ("max_rooms", 2), ("room_min_size", -1.0), ("room_max_size", 2.0), ("wall_thickness", 0.0),
    ("door_width", 2.7), ("door_height", 3.0), ("max_boxes", 10), ("grid_resolution", 0.0),
    ("extra_door_prob", 1.5), ("viewpoint_spacing", -2.0), ("max_spheres", -1),
])
def test_bad_config_raises(field, value):
    cfg = dataclasses.replace(TINY, **{field: value})
    with pytest.raises(ValueError, match=field):
        generate_house(0, cfg)


def test_structure_overflow_and_bad_seed():
    cfg = dataclasses.replace(PAPER, min_rooms=8, max_rooms=8, max_boxes=56)
    with pytest.raises(ValueError, match="max_boxes"):
        generate_house(0, cfg)
    with pytest.raises(ValueError, match="seed"):
        generate_house(-1, TINY)


def test_scarce_slots_skip_furniture():
    cfg = dataclasses.replace(TINY, max_spheres=0, max_capsules=0, max_ellipsoids=1, max_objects=6)
    for s in range(3):
        sc = generate_house(s, cfg)
        assert len(sc.objects) <= 6
        assert np.sum(sc.geom_mask & (sc.geom_type == 4)) <= 1
        assert not np.any(sc.geom_mask & np.isin(sc.geom_type, [2, 3]))


# ------------------------------------------------------------------------------------------------
# export
# ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def export_scene_(tiny_scenes):
    sc = tiny_scenes[1]
    return sc, scene_to_trimesh(sc)


def _inside_geom(sc, g, pts, tol):
    """Points (N, 3) inside (or within tol of) geom g, by the geom's own implicit equation."""
    R = quat_mat(sc.geom_quat[g])
    loc = (pts - sc.geom_pos[g]) @ R
    s = sc.geom_size[g]
    t = int(sc.geom_type[g])
    if t == 6:
        return np.all(np.abs(loc) <= s + tol, axis=1)
    if t == 2:
        return np.linalg.norm(loc, axis=1) <= s[0] + tol
    if t == 4:
        return np.linalg.norm(loc / (s + tol), axis=1) <= 1 + 1e-9
    z = np.clip(loc[:, 2], -s[1], s[1])
    return np.linalg.norm(loc - np.stack([0 * z, 0 * z, z], -1), axis=1) <= s[0] + tol


def test_trimesh_labels(export_scene_):
    sc, mesh = export_scene_
    F = len(mesh.faces)
    for k in ("class", "instance", "room", "geom"):
        assert mesh.face_attributes[k].shape == (F,)
        np.testing.assert_array_equal(mesh.metadata[f"face_{k}"], mesh.face_attributes[k])
    g = mesh.face_attributes["geom"]
    m = sc.geom_mask
    assert set(np.unique(g)) == set(np.nonzero(m)[0])
    np.testing.assert_array_equal(mesh.face_attributes["class"], sc.geom_class[g])
    np.testing.assert_array_equal(mesh.face_attributes["instance"], sc.geom_object[g])
    # vertices of each face lie on their geom's surface (inside within a small tolerance, not deep inside)
    tri = mesh.triangles
    for gg in np.unique(g):
        sel = g == gg
        pts = tri[sel].reshape(-1, 3)
        assert _inside_geom(sc, gg, pts, 1e-6).all()
    # vertex colours come from geom_rgba
    vc = mesh.visual.vertex_colors[mesh.faces[:, 0]][:, :3].astype(float) / 255
    np.testing.assert_allclose(vc, sc.geom_rgba[g, :3], atol=1 / 255 + 1e-9)


def test_point_cloud(export_scene_):
    sc, _ = export_scene_
    pts, cls, inst = labelled_point_cloud(sc, spacing=0.1, seed=3)
    assert pts.shape[1] == 3 and len(pts) == len(cls) == len(inst) > 1000
    m = sc.geom_mask
    expected = set(np.unique(sc.geom_class[m])) - {CLASS_ID["ceiling"]}
    assert set(np.unique(cls)) == expected
    assert set(np.unique(inst)) == set(range(len(sc.objects))) | {-1}
    # every point lies on some geom of its own object and class
    for oid in np.unique(inst)[:40]:
        sel = inst == oid
        gs = np.nonzero(m & (sc.geom_object == oid) & (sc.geom_class != CLASS_ID["ceiling"]))[0]
        ok = np.zeros(sel.sum(), bool)
        for g in gs:
            ok |= _inside_geom(sc, g, pts[sel].astype(np.float64), 2e-3) & (cls[sel] == sc.geom_class[g])
        assert ok.all(), oid
    # determinism, n_points mode, ceiling flag
    p2, _, _ = labelled_point_cloud(sc, spacing=0.1, seed=3)
    np.testing.assert_array_equal(pts, p2)
    p3, c3, _ = labelled_point_cloud(sc, spacing=None, n_points=5000, include_ceiling=True)
    assert 4000 <= len(p3) <= 7000 and CLASS_ID["ceiling"] in set(c3)
    with pytest.raises(ValueError, match="spacing"):
        labelled_point_cloud(sc, spacing=-1.0)


def test_export_files(export_scene_, tmp_path):
    sc, mesh = export_scene_
    p = export_scene(sc, tmp_path / "house.ply")
    back = trimesh.load(p, process=False)
    assert len(back.faces) == len(mesh.faces)
    raw = back.metadata["_ply_raw"]["face"]["data"]
    np.testing.assert_array_equal(raw["class"], mesh.face_attributes["class"])
    np.testing.assert_array_equal(raw["instance"], mesh.face_attributes["instance"])
    g = export_scene(sc, tmp_path / "house.glb")
    loaded = trimesh.load(g)
    assert sum(len(x.faces) for x in loaded.geometry.values()) == len(mesh.faces)
    # y-up like the episode files: every vertex is the habitat position (x, z, -y) of a world vertex
    glb = np.concatenate([x.vertices for x in loaded.dump()]) if hasattr(loaded, "dump") else loaded.vertices
    hab = np.array([eio.world_to_habitat(v) for v in mesh.vertices])
    np.testing.assert_allclose(np.sort(glb, 0), np.sort(hab, 0), atol=1e-5)
    assert glb[:, 1].min() > -0.2 and glb[:, 1].max() == pytest.approx(mesh.vertices[:, 2].max(), abs=1e-5)
    with pytest.raises(ValueError, match="path"):
        export_scene(sc, tmp_path / "house.obj")
