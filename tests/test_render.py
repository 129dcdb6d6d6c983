"""Fast ray caster vs mjx.ray, panoramic ray layout, z-depth, analytic normals, semantic lookups, vmap.

References: `mjx.ray` (vmapped) for every ray; float64 numpy geometry written here (fronto-parallel wall
depth, implicit-surface gradients); the hand-built scene below and generated houses.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco import mjx

from envs_mjx import mjcf, render
from envs_mjx.config import AgentConfig, RenderConfig, SceneConfig
from envs_mjx.scene_types import (CLASS_ID, GEOM_BOX, GEOM_CAPSULE, GEOM_ELLIPSOID, GEOM_SPHERE, Room, Scene,
                                  slot_counts, slot_types)

TOY = SceneConfig(max_boxes=12, max_spheres=2, max_capsules=2, max_ellipsoids=2, max_objects=8)
TINY = SceneConfig(min_rooms=3, max_rooms=4, max_objects_per_room=5, max_boxes=160, max_spheres=12,
                   max_capsules=12, max_ellipsoids=12, max_objects=40, max_viewpoints=48)
RCFG = RenderConfig(num_views=4, height=8, width=8)


# ------------------------------------------------------------------------------ hand-built scene
def _yaw_quat(a):
    return np.array([np.cos(a / 2), 0, 0, np.sin(a / 2)])


def toy_scene(seed: int = 0, cfg: SceneConfig = TOY) -> Scene:
    """One W x 4 m room (floor, ceiling, 4 walls, an inner wall with a doorway at x = 3), a yawed table
    (box), a sphere, a tilted capsule and a yawed ellipsoid, each in its proper slot block."""
    rng = np.random.default_rng(seed)
    types = slot_types(cfg)
    g = len(types)
    start, off = {}, 0
    for t, n in slot_counts(cfg).items():
        start[t], off = off, off + n
    used = {t: 0 for t in start}
    s = dict(pos=np.zeros((g, 3)), quat=np.tile([1.0, 0, 0, 0], (g, 1)), size=np.zeros((g, 3)),
             rgba=np.zeros((g, 4)), cls=np.full(g, -1), obj=np.full(g, -1), room=np.full(g, -1),
             mask=np.zeros(g, bool))

    def add(t, pos, size, quat=(1, 0, 0, 0), cls="wall", obj=-1):
        i = start[t] + used[t]
        used[t] += 1
        s["pos"][i], s["size"][i], s["quat"][i] = pos, size, quat
        s["rgba"][i] = [*rng.uniform(0.2, 0.9, 3), 1]
        s["cls"][i], s["obj"][i], s["room"][i], s["mask"][i] = CLASS_ID[cls], obj, 0, True

    w, h, t = 6.0 + rng.uniform(-0.5, 0.5), 2.6, 0.05
    add(GEOM_BOX, (w / 2, 2, -0.05), (w / 2, 2, 0.05), cls="floor")
    add(GEOM_BOX, (w / 2, 2, h + 0.05), (w / 2, 2, 0.05), cls="ceiling")
    add(GEOM_BOX, (w / 2, -t, h / 2), (w / 2 + t, t, h / 2))
    add(GEOM_BOX, (w / 2, 4 + t, h / 2), (w / 2 + t, t, h / 2))
    add(GEOM_BOX, (-t, 2, h / 2), (t, 2, h / 2))
    add(GEOM_BOX, (w + t, 2, h / 2), (t, 2, h / 2))
    add(GEOM_BOX, (3.0, 0.75, h / 2), (t, 0.75, h / 2))
    add(GEOM_BOX, (3.0, 3.25, h / 2), (t, 0.75, h / 2))
    add(GEOM_BOX, (1.2, 1.0, 0.375), (0.4, 0.25, 0.375), _yaw_quat(rng.uniform(0, np.pi)), cls="table", obj=0)
    add(GEOM_SPHERE, (4.5, 1.0, 0.3), (0.3, 0, 0), cls="vase", obj=1)
    tilt = np.array([np.cos(0.6), np.sin(0.6) * np.sqrt(0.5), np.sin(0.6) * np.sqrt(0.5), 0])
    add(GEOM_CAPSULE, (4.5, 3.0, 0.5), (0.15, 0.4, 0), tilt, cls="lamp", obj=2)
    add(GEOM_ELLIPSOID, (1.5, 3.0, 0.4), (0.5, 0.3, 0.4), _yaw_quat(0.7), cls="plant", obj=3)
    return Scene(seed=seed, cfg=cfg, rooms=[Room(0, "living room", (0, 0, w, 4))], objects=[],
                 geom_type=types, geom_pos=s["pos"], geom_quat=s["quat"], geom_size=s["size"], geom_rgba=s["rgba"],
                 geom_class=s["cls"].astype(np.int32), geom_object=s["obj"].astype(np.int32),
                 geom_room=s["room"].astype(np.int32), geom_mask=s["mask"], bounds=(0, 0, w, 4))


def scene_model(scene: Scene, template, agent_pose=(2.0, 2.0, 0.3)):
    """(mjx.Model with the scene put in, mjx.Data after kinematics at agent_pose)."""
    mx = mjx.put_model(template)
    mx = mjcf.put_scene(mx, {k: jnp.asarray(v) for k, v in mjcf.scene_model_arrays(scene, template).items()})
    d = _kinematics(mx, mjx.make_data(mx).replace(qpos=jnp.asarray(agent_pose, jnp.float32)))
    return mx, d


_kinematics = jax.jit(mjx.kinematics)


def _house(seed):
    from envs_mjx.scenes import generate_house
    return generate_house(seed, TINY)


@pytest.fixture(scope="module")
def templates():
    return {"toy": mjcf.template_model(TOY, AgentConfig()), "tiny": mjcf.template_model(TINY, AgentConfig())}


@pytest.fixture(scope="module")
def casters():
    fast = jax.jit(render.cast_rays, static_argnames=("bodyexclude",))
    ref = jax.jit(render.cast_rays_reference, static_argnames=("bodyexclude",))
    return fast, ref


def _random_rays(rng, bounds, n):
    x0, y0, x1, y1 = bounds
    o = rng.uniform([x0 - 0.5, y0 - 0.5, -0.3], [x1 + 0.5, y1 + 0.5, 2.9], (n, 3))
    v = rng.normal(size=(n, 3)) * rng.uniform(0.2, 3.0, (n, 1))      # not unit: t is in units of |v|
    v[np.arange(n // 10), rng.integers(0, 3, n // 10)] = 0.0          # exact zero components (safe_div)
    axes = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, 1.0], [0.3, 0.3, 0]])
    v[n // 10: n // 5] = axes[np.arange(n // 5 - n // 10) % 4]
    return o.astype(np.float32), v.astype(np.float32)


NRAYS = 1024     # every cast uses this many rays (padded), so each caster compiles once per model layout


def _cast(fn, m, d, o, v, bodyexclude=-1):
    n = len(o)
    assert n <= NRAYS
    pad = lambda a: jnp.asarray(np.concatenate([a, np.repeat(a[:1], NRAYS - n, 0)]), jnp.float32)
    dist, ids = fn(m, d, pad(o), pad(v), bodyexclude=bodyexclude)
    return np.asarray(dist)[:n], np.asarray(ids)[:n]


def _compare(fast, ref, m, d, o, v, bodyexclude):
    df, idf = _cast(fast, m, d, o, v, bodyexclude)
    dr, idr = _cast(ref, m, d, o, v, bodyexclude)
    np.testing.assert_array_equal(idf, idr)
    np.testing.assert_allclose(df, dr, rtol=1e-4, atol=1e-4)
    assert np.all((idf == -1) == (df == -1.0))
    return idr, dr


@pytest.mark.parametrize("kind,seed", [("toy", 0), ("toy", 1), ("house", 0), ("house", 1)])
def test_cast_rays_equals_mjx_ray(kind, seed, templates, casters):
    fast, ref = casters
    scene = toy_scene(seed) if kind == "toy" else _house(seed)
    template = templates["toy" if kind == "toy" else "tiny"]
    m, d = scene_model(scene, template)
    rng = np.random.default_rng(seed)
    o, v = _random_rays(rng, scene.bounds, 824)
    # 200 rays starting inside the agent capsule: they hit it from inside (furniture may overlap the
    # capsule at this arbitrary pose, so only most of them)
    agent_geom = mjcf.agent_ids(template)["geom"]
    o = np.concatenate([o, np.tile(np.array([[2.0, 2.0, 0.8]], np.float32), (200, 1))])
    v = np.concatenate([v, rng.normal(size=(200, 3)).astype(np.float32)])
    ids, dist = _compare(fast, ref, m, d, o, v, bodyexclude=-1)
    assert np.mean(ids[-200:] == agent_geom) > 0.5
    if kind == "toy":
        # excluding the agent's body (what the renderer does); one layout suffices for this variant
        ids_ex, _ = _compare(fast, ref, m, d, o, v, bodyexclude=mjcf.agent_ids(template)["body"])
        assert not np.any(ids_ex == agent_geom)
        assert np.mean(ids_ex == ids) > 0.5
    # sanity of the sample: many hits over several geom types, and some misses
    hit_types = set(np.asarray(m.geom_type)[ids[ids >= 0]].tolist())
    assert len(hit_types) >= 3 and (ids >= 0).sum() > 400
    assert (ids == -1).sum() > 0


def test_misses_and_parked_slots_invisible(templates, casters):
    fast, ref = casters
    scene = toy_scene(0)
    template = templates["toy"]
    m, d = scene_model(scene, template)
    # rays from far outside pointing away: every one misses
    o = np.tile(np.array([[50.0, 50.0, 1.0]], np.float32), (64, 1))
    v = np.abs(np.random.default_rng(0).normal(size=(64, 3))).astype(np.float32)
    dist, ids = _cast(fast, m, d, o, v)
    assert np.all(dist == -1.0) and np.all(ids == -1)
    # straight down onto the parking spot of unused slots: nothing (they are transparent) but mjx agrees
    o = np.tile(mjcf.PARK_POS[None].astype(np.float32) + [0, 0, 1.0], (8, 1)).astype(np.float32)
    v = np.tile(np.array([[0.0, 0.0, -1.0]], np.float32), (8, 1))
    ids, _ = _compare(fast, ref, m, d, o, v, bodyexclude=-1)
    assert np.all(ids == -1)


# ------------------------------------------------------------------------------------- tiled caster
TILED = RenderConfig(num_views=4, height=16, width=16, caster="tiled")   # 4 x 16 x 16 = NRAYS rays, 16 tiles of 8 x 8


def _tiled_panorama(cfg: RenderConfig, body: int):
    """jitted (model, data, origin (3,), yaw) -> (dist, ids, tiles re-cast in full, world directions)."""
    from p3nav_jax.layers import cheap_jit
    local = jnp.asarray(render.panorama_rays(cfg))

    def fn(m, d, origin, yaw):
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        dirs = jnp.stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1], local[:, 2]], -1)
        dist, ids, fallback = render.cast_panorama(m, d, origin, dirs, cfg, body, with_fallback=True)
        return dist, ids, fallback, dirs
    return cheap_jit(fn)


def test_tiled_caster_equals_mjx_ray(templates, casters):
    """Panoramas from free space (navigation-graph viewpoints of generated houses, random yaw and camera height)
    through the tiled caster against vmapped mjx.ray at full float32 matmul precision: every id equal, depths
    within 1e-4. With one candidate per type most tiles cannot be decided and go through the full-list
    fallback: still exact. On CPU this checks 6 x 1024 rays; `python -m experiments.bench env --check-rays
    1000000` runs the same comparison over a million panorama rays (its JSON: check.ids_equal)."""
    from envs_mjx import navgraph as ng
    _, ref = casters
    template = templates["tiny"]
    body = mjcf.agent_ids(template)["body"]
    rng = np.random.default_rng(5)
    fallbacks = {}
    for cand, seeds in (((32, 4, 4, 4), (0, 1)), ((1, 1, 1, 1), (0,))):
        fn = _tiled_panorama(dataclasses.replace(TILED, tile_candidates=cand), body)
        for seed in seeds:
            scene = _house(seed)
            g = ng.build_navgraph(scene, 0.1)
            vp = g.viewpoints[g.vp_mask]
            m, d = scene_model(scene, template, agent_pose=(*vp[0], 0.0))
            for i in rng.choice(len(vp), 2, replace=False):
                origin = np.array([*vp[i], rng.uniform(0.3, 2.2)], np.float32)
                dist, ids, fb, dirs = fn(m, d, jnp.asarray(origin), jnp.float32(rng.uniform(-np.pi, np.pi)))
                dr, idr = _cast(ref, m, d, np.broadcast_to(origin, dirs.shape), np.asarray(dirs), bodyexclude=body)
                np.testing.assert_array_equal(np.asarray(ids), idr)
                np.testing.assert_allclose(np.asarray(dist), dr, rtol=1e-4, atol=1e-4)
                assert (idr >= 0).all() and len(np.unique(idr)) >= 4      # inside a closed house: no misses
                fallbacks.setdefault(cand, []).append(int(fb))
    assert max(fallbacks[(1, 1, 1, 1)]) > 8                  # the fallback path ran on most tiles
    assert min(fallbacks[(32, 4, 4, 4)]) < 16                 # and the candidates decided some tiles alone


def test_tile_layout_and_cones():
    """to_tiles / from_tiles are inverse permutations grouping th x tw pixel blocks; each tile's cone holds its
    rays (angle to the axis <= half-angle) and |v|max bounds them."""
    from envs_mjx import ray_tiles
    k, h, w = 3, 8, 12
    th, tw = ray_tiles.tile_shape(h, w, 8)
    assert (th, tw) == (8, 4)
    idx = np.arange(k * h * w)
    tiles = np.asarray(ray_tiles.to_tiles(jnp.asarray(idx), k, h, w, th, tw))
    np.testing.assert_array_equal(np.asarray(ray_tiles.from_tiles(jnp.asarray(tiles), k, h, w, th, tw)), idx)
    view, row, col = np.unravel_index(tiles, (k, h, w))
    assert np.all(view == view[:, :1]) and np.all(row // th == row[:, :1] // th) and np.all(col // tw == col[:, :1] // tw)
    dirs = render.panorama_rays(RenderConfig(num_views=k, height=h, width=w)).astype(np.float64)
    tdirs = np.asarray(ray_tiles.to_tiles(jnp.asarray(dirs, jnp.float32), k, h, w, th, tw), np.float64)
    axis, half, vmax = (np.asarray(x, np.float64) for x in ray_tiles.tile_cones(jnp.asarray(tdirs, jnp.float32)))
    u = tdirs / np.linalg.norm(tdirs, axis=-1, keepdims=True)
    ang = np.arccos(np.clip(np.einsum("tnk,tk->tn", u, axis), -1, 1))
    assert np.all(ang <= half[:, None]) and np.all(half < 0.6)
    np.testing.assert_allclose(vmax, np.linalg.norm(tdirs, axis=-1).max(1), rtol=1e-6)


# ----------------------------------------------------------------------------------------- panorama
def test_panorama_rays_layout():
    cfg = RenderConfig(num_views=6, height=5, width=7, hfov_deg=79.0)
    dirs = render.panorama_rays(cfg).astype(np.float64).reshape(6, 5, 7, 3)
    tx = np.tan(np.radians(79.0) / 2)
    for k in range(6):
        yaw = 2 * np.pi * k / 6
        f = np.array([np.cos(yaw), np.sin(yaw), 0])
        np.testing.assert_allclose(dirs[k] @ f, 1.0, atol=1e-6)         # unit camera-axis component
        mean = dirs[k].reshape(-1, 3).mean(0)
        np.testing.assert_allclose(np.arctan2(mean[1], mean[0]) % (2 * np.pi), yaw % (2 * np.pi), atol=1e-6)
        right = np.array([np.sin(yaw), -np.cos(yaw), 0])
        u = dirs[k] @ right                                             # (H, W) tangent-plane coordinates
        w = dirs[k][..., 2]
        # columns left to right span the HFOV through pixel centres; rows top to bottom; square pixels
        np.testing.assert_allclose(u[0], (2 * (np.arange(7) + 0.5) / 7 - 1) * tx, atol=1e-6)
        np.testing.assert_allclose(np.diff(u[0]), 2 * tx / 7, atol=1e-6)
        np.testing.assert_allclose(np.diff(w[:, 0]), -2 * tx / 7, atol=1e-6)
        assert w[0, 0] > 0 > w[-1, 0]


@pytest.fixture(scope="module")
def panorama_fn():
    return jax.jit(render.render_panorama, static_argnames=("render_cfg", "camera_height", "bodyexclude"))


def test_render_panorama_depth_semantics(templates, panorama_fn):
    scene = toy_scene(0)
    template = templates["toy"]
    agent_body = mjcf.agent_ids(template)["body"]
    x0, y0 = 3.6, 2.0          # right half of the room, facing +x at the end wall
    m, d = scene_model(scene, template, agent_pose=(x0, y0, 0.0))
    cls = np.full(template.ngeom, -1, np.int32)
    obj = np.full(template.ngeom, -1, np.int32)
    cls[: len(scene.geom_class)] = np.where(scene.geom_mask, scene.geom_class, -1)
    obj[: len(scene.geom_object)] = np.where(scene.geom_mask, scene.geom_object, -1)
    out = panorama_fn(m, d, jnp.array([x0, y0, 0.0]), RCFG, 1.25, jnp.asarray(cls), jnp.asarray(obj),
                      bodyexclude=agent_body)
    out = {k: np.asarray(v) for k, v in out.items()}
    assert out["rgb"].shape == (4, 8, 8, 3) and out["depth"].shape == (4, 8, 8)
    assert out["rgb"].dtype == np.float32 and out["semantic"].dtype == np.int32
    assert out["rgb"].min() >= 0 and out["rgb"].max() <= 1
    geom = out["geom"]
    assert not np.any(geom == mjcf.agent_ids(template)["geom"])
    np.testing.assert_array_equal(out["semantic"], np.where(geom >= 0, cls[np.maximum(geom, 0)], -1))
    np.testing.assert_array_equal(out["instance"], np.where(geom >= 0, obj[np.maximum(geom, 0)], -1))
    # view 0 looks at the end wall x = W (slot 5): z-depth of a fronto-parallel plane is constant
    w = scene.bounds[2]
    front = geom[0] == 5
    assert front.sum() >= 16
    np.testing.assert_allclose(out["depth"][0][front], w - x0, atol=1e-4)
    np.testing.assert_allclose(out["depth_norm"], np.clip(out["depth"], 0, 10) / 10, atol=1e-6)
    # floor pixels (class floor) are below the horizon: depth = 1.25 / tan(elevation below the axis)
    dirs = render.panorama_rays(RCFG).reshape(4, 8, 8, 3).astype(np.float64)
    floor = geom == 0
    assert floor.sum() >= 16
    np.testing.assert_allclose(out["depth"][floor], (1.25 / -dirs[..., 2])[floor], rtol=1e-4)
    # shading: floor normal is +z, so rgb / colour lies in (ambient + diffuse terms) * texture range
    # (away from the floor's rim, where a ray grazing the wall junction may hit its side face)
    hit = np.array([x0, y0, 1.25]) + out["depth"][..., None] * dirs
    floor &= (hit[..., 0] > 0.02) & (hit[..., 0] < w - 0.02) & (hit[..., 1] > 0.02) & (hit[..., 1] < 3.98)
    rgba = scene.geom_rgba[0, :3]
    ratio = out["rgb"][floor] / rgba
    lam = render.LIGHT_DIR[2]
    vhat = dirs[floor] / np.linalg.norm(dirs[floor], axis=-1, keepdims=True)
    light = render.AMBIENT + (1 - render.AMBIENT) * (0.75 * lam + 0.25 * np.abs(vhat[:, 2]))
    tex = ratio / light[:, None]
    assert tex.min() >= 0.79 and tex.max() <= 1.0 + 1e-5
    assert tex.std() > 0.01        # the procedural texture modulates flat surfaces


def _sdf_grad(gtype, size, p, eps=1e-6):
    """Central-difference gradient of a float64 implicit function of each primitive at local points."""
    def f(q):
        if gtype == GEOM_BOX:
            d = np.abs(q) - size
            return np.linalg.norm(np.maximum(d, 0), axis=-1) + np.minimum(d.max(-1), 0)
        if gtype == GEOM_SPHERE:
            return np.linalg.norm(q, axis=-1) - size[0]
        if gtype == GEOM_CAPSULE:
            c = np.stack([0 * q[:, 0], 0 * q[:, 0], np.clip(q[:, 2], -size[1], size[1])], -1)
            return np.linalg.norm(q - c, axis=-1) - size[0]
        return np.sum((q / size) ** 2, -1)
    g = np.stack([(f(p + eps * e) - f(p - eps * e)) / (2 * eps) for e in np.eye(3)], -1)
    return g / np.linalg.norm(g, axis=-1, keepdims=True)


def test_surface_normals_vs_implicit_gradient(templates, casters):
    fast, _ = casters
    scene = toy_scene(1)
    template = templates["toy"]
    m, d = scene_model(scene, template)
    rng = np.random.default_rng(3)
    o, v = _random_rays(rng, scene.bounds, NRAYS)
    dist, ids = _cast(fast, m, d, o, v)
    pts = jnp.asarray(o + np.maximum(dist, 0)[:, None] * v)
    n = np.asarray(jax.jit(render.surface_normals)(m, d, pts, jnp.asarray(ids)), np.float64)
    pts = np.asarray(pts, np.float64)
    xpos, xmat = np.asarray(d.geom_xpos, np.float64), np.asarray(d.geom_xmat, np.float64)
    gtype, size = np.asarray(m.geom_type), np.asarray(m.geom_size, np.float64)
    checked = set()
    for g in np.unique(ids[ids >= 0]):
        sel = ids == g
        lp = np.einsum("ij,ni->nj", xmat[g], pts[sel] - xpos[g])
        ref = _sdf_grad(int(gtype[g]), size[g], lp) @ xmat[g].T
        if gtype[g] == GEOM_BOX:
            # away from edges (where the box gradient is not a face normal)
            rel = np.sort(np.abs(lp) / size[g], -1)
            keep = rel[:, 1] < 0.999
            ref, got = ref[keep], n[sel][keep]
        else:
            got = n[sel]
        np.testing.assert_allclose(got, ref, atol=2e-3)
        checked.add(int(gtype[g]))
    assert checked == {GEOM_BOX, GEOM_SPHERE, GEOM_CAPSULE, GEOM_ELLIPSOID}
    miss = np.asarray(jax.jit(render.surface_normals)(m, d, jnp.asarray(pts), jnp.full(NRAYS, -1)))
    np.testing.assert_allclose(miss, np.tile([0, 0, 1.0], (NRAYS, 1)))


def test_render_vmaps_over_scenes(templates, panorama_fn):
    template = templates["toy"]
    body = mjcf.agent_ids(template)["body"]
    scenes = [toy_scene(0), toy_scene(2)]
    mds = [scene_model(s, template) for s in scenes]
    poses = jnp.array([[2.0, 2.0, 0.3], [4.0, 1.5, -1.0]])
    no_cls = jnp.full(template.ngeom, -1, jnp.int32)
    singles = [panorama_fn(m, d, p, RCFG, 1.25, no_cls, no_cls, bodyexclude=body) for (m, d), p in zip(mds, poses)]
    arrays = {k: jnp.stack([mjcf.scene_model_arrays(s, template)[k] for s in scenes]) for k in mjcf.SCENE_FIELDS}
    mb, in_axes = mjcf.batched_mjx_model(mjx.put_model(template), arrays)
    db = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[d for _, d in mds])
    batched = jax.jit(jax.vmap(lambda m, d, p: render.render_panorama(m, d, p, RCFG, 1.25, bodyexclude=body),
                               in_axes=(in_axes, 0, 0)))(mb, db, poses)
    for b in range(2):
        for k in ("rgb", "depth", "geom"):
            np.testing.assert_allclose(np.asarray(batched[k][b]), np.asarray(singles[b][k]), atol=1e-5)
    assert not np.array_equal(np.asarray(batched["depth"][0]), np.asarray(batched["depth"][1]))


def test_bad_inputs(templates):
    template = templates["toy"]
    m, d = scene_model(toy_scene(0), template)
    with pytest.raises(ValueError, match="origins"):
        render.cast_rays(m, d, jnp.zeros((4, 2)), jnp.zeros((4, 2)))
    with pytest.raises(ValueError, match="pose"):
        render.render_panorama(m, d, jnp.zeros(2), RCFG, 1.25)
    with pytest.raises(ValueError, match="RenderConfig"):
        render.panorama_rays(dataclasses.replace(RCFG, hfov_deg=180.0))


# --------------------------------------------------------------------------------------- slot limits
@pytest.mark.parametrize("caster", ["dense", "tiled"])
def test_slot_limits_render_the_same_panorama(templates, caster):
    """The casters restricted to the slots two generated houses use (render.slot_limits = their
    scene_types.slot_usage) give bit-identical depth and geom ids to every-slot casting, from navigation-graph
    viewpoints at random yaws: the skipped slots are parked and invisible. The limits drop most of tiny's slots, so
    the restriction is not vacuous."""
    from envs_mjx import navgraph as ng
    from envs_mjx.scene_types import slot_limit_mask, slot_usage
    template = templates["tiny"]
    body = mjcf.agent_ids(template)["body"]
    scenes = [_house(s) for s in (0, 1)]
    limits = tuple(np.max([slot_usage(s.geom_type, s.geom_mask) for s in scenes], 0).tolist())
    slots = slot_limit_mask(TINY, limits)
    assert slots.sum() < 0.7 * slots.size
    cfg = dataclasses.replace(TILED, caster=caster)
    local = jnp.asarray(render.panorama_rays(cfg))

    def cast(m, d, origin, yaw, slots):
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        dirs = jnp.stack([c * local[:, 0] - s * local[:, 1], s * local[:, 0] + c * local[:, 1], local[:, 2]], -1)
        return render.cast_panorama(m, d, origin, dirs, cfg, body, slots=slots)

    full, limited = jax.jit(lambda *a: cast(*a, None)), jax.jit(lambda *a: cast(*a, slots))
    rng = np.random.default_rng(7)
    for scene in scenes:
        g = ng.build_navgraph(scene, 0.1)
        vp = g.viewpoints[g.vp_mask]
        m, d = scene_model(scene, template, agent_pose=(*vp[0], 0.0))
        for i in rng.choice(len(vp), 2, replace=False):
            args = (m, d, jnp.asarray([*vp[i], 1.25], jnp.float32), jnp.float32(rng.uniform(-np.pi, np.pi)))
            (d0, i0), (d1, i1) = full(*args), limited(*args)
            np.testing.assert_array_equal(np.asarray(i1), np.asarray(i0))
            np.testing.assert_array_equal(np.asarray(d1), np.asarray(d0))
            assert (np.asarray(i0) >= 0).all()


def test_slot_limit_mask_and_usage():
    from envs_mjx.scene_types import slot_limit_mask, slot_usage
    counts = list(slot_counts(TOY).values())                   # 12, 2, 2, 2
    mask = slot_limit_mask(TOY, (3, 0, 2, 1))
    starts = np.cumsum([0] + counts[:-1])
    for start, n, lim in zip(starts, counts, (3, 0, 2, 1)):
        assert mask[start:start + n].tolist() == [True] * lim + [False] * (n - lim)
    assert slot_limit_mask(TOY, ()).all() and slot_limit_mask(TOY, ()).size == sum(counts)
    scene = toy_scene(0)
    usage = slot_usage(scene.geom_type, scene.geom_mask)
    # the hand-built room: 7 walls, floor and ceiling boxes plus a table, one of each other type
    assert usage[1:] == (1, 1, 1) and usage[0] == int((scene.geom_mask & (scene.geom_type == GEOM_BOX)).sum())
    with pytest.raises(ValueError, match="render.slot_limits"):
        slot_limit_mask(TOY, (1, 2))


def test_a_house_beyond_the_slot_limits_is_refused():
    from envs_mjx.config import EnvConfig
    from envs_mjx.env import NavEnv
    from envs_mjx.scene_types import slot_usage
    scene = _house(0)
    usage = slot_usage(scene.geom_type, scene.geom_mask)
    env = NavEnv(EnvConfig(scene=TINY, render=dataclasses.replace(RCFG, slot_limits=usage)))
    env.episode_arrays(scene, (0.0, 0.0, 0.0), (1.0, 1.0))                 # exactly enough
    tight = NavEnv(EnvConfig(scene=TINY, render=dataclasses.replace(RCFG, slot_limits=(usage[0] - 1, *usage[1:]))))
    with pytest.raises(ValueError, match=r"render.slot_limits = .*house 0 uses slots up to"):
        tight.episode_arrays(scene, (0.0, 0.0, 0.0), (1.0, 1.0))
