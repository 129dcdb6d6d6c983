"""MJX navigation environment: capsule-box contacts, standalone MJCF, random-walk penetration, vmapped
scenes vs single, move_to, teleport/render, STOP, the expert's node label against NumPy, and replayed reference
actions.

Independent references: float64 numpy point/segment-to-primitive distances written here, MuJoCo's C
collider and compiled model, the navgraph's own geodesic lookup and shortest paths.
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from envs_mjx import expert, mjcf, navgraph as ng
from envs_mjx.config import AgentConfig, EnvConfig, RenderConfig, SceneConfig
from envs_mjx.env import FORWARD, STOP, TURN_LEFT, TURN_RIGHT, EpisodeArrays, NavEnv, stack_episodes
from envs_mjx.scene_types import CLASS_ID, GEOM_BOX, GEOM_CAPSULE, GEOM_ELLIPSOID, GEOM_SPHERE
from envs_mjx.scenes import generate_house
from p3nav_jax.graph_memory import graph_init
from p3nav_jax.layers import cheap_jit
from reference_geometry import quat_mat

TINY = SceneConfig(min_rooms=3, max_rooms=4, max_objects_per_room=5, max_boxes=160, max_spheres=12,
                   max_capsules=12, max_ellipsoids=12, max_objects=40, max_viewpoints=48)
CFG = EnvConfig(scene=TINY, agent=AgentConfig(max_move_steps=16, max_path_len=64),
                render=RenderConfig(num_views=4, height=8, width=8), max_episode_steps=10_000)
B, T = 3, 700


# ------------------------------------------------------------------------ float64 reference geometry
def _ellipsoid_distance(p, a):
    """Distance of local points (N, 3) to an ellipsoid of semi-axes a (0 inside), by bisection on the
    Lagrange parameter of the closest point x_i = a_i^2 p_i / (t + a_i^2)."""
    p, a = np.abs(p), np.asarray(a, float)
    inside = np.sum((p / a) ** 2, 1) <= 1
    lo, hi = np.zeros(len(p)), np.full(len(p), (np.linalg.norm(p, axis=1).max() + 1) * a.max() + 1)
    for _ in range(60):
        t = 0.5 * (lo + hi)
        f = np.sum((a * p / (t[:, None] + a * a)) ** 2, 1) - 1
        lo, hi = np.where(f > 0, t, lo), np.where(f > 0, hi, t)
    x = a * a * p / (t[:, None] + a * a)
    return np.where(inside, 0.0, np.linalg.norm(p - x, axis=1))


def point_distance(gtype, pos, quat, size, pts):
    """(N,) Euclidean distance from world points (N, 3) to one primitive (0 inside)."""
    lp = (np.asarray(pts, float) - pos) @ quat_mat(quat)
    if gtype == GEOM_BOX:
        return np.linalg.norm(np.maximum(np.abs(lp) - size[:3], 0), axis=1)
    if gtype == GEOM_SPHERE:
        return np.maximum(np.linalg.norm(lp, axis=1) - size[0], 0)
    if gtype == GEOM_CAPSULE:
        c = np.zeros_like(lp)
        c[:, 2] = np.clip(lp[:, 2], -size[1], size[1])
        return np.maximum(np.linalg.norm(lp - c, axis=1) - size[0], 0)
    if gtype == GEOM_ELLIPSOID:
        return _ellipsoid_distance(lp, size[:3])
    raise ValueError(gtype)


def capsule_penetration(scene, xy, agent: AgentConfig, nz: int = 40):
    """(N,) radius - distance from the agent's capsule axis (vertical segment at xy (N, 2)) to the nearest
    geom of the scene (positive = overlap), by dense sampling of the axis (geoms whose bounding sphere is
    farther than 1 m from every query are skipped: they cannot be the nearest within the radius)."""
    r = agent.radius
    zs = np.linspace(agent.clearance_height + r, agent.height - r, nz)
    xy = np.asarray(xy, float)
    n = len(xy)
    best = np.full(n, np.inf)
    for i in np.flatnonzero(scene.geom_mask):
        pos, size = scene.geom_pos[i], scene.geom_size[i]
        near = np.linalg.norm(xy - pos[:2], axis=1) < np.linalg.norm(size) + 2 * size[1] + 1.0
        if not near.any():
            continue
        k = np.flatnonzero(near)
        pts = np.concatenate([np.repeat(xy[k], nz, 0), np.tile(zs, len(k))[:, None]], 1)
        d = point_distance(int(scene.geom_type[i]), pos, scene.geom_quat[i], size, pts)
        best[k] = np.minimum(best[k], d.reshape(len(k), nz).min(1))
    return r - best


# ------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def env():
    return NavEnv(CFG)


@pytest.fixture(scope="module")
def houses():
    scenes = [generate_house(s, TINY) for s in range(B)]
    graphs = [ng.build_navgraph(sc, CFG.agent.radius) for sc in scenes]
    return scenes, graphs


def _far_pair(g):
    idx = np.flatnonzero(g.vp_mask)
    d = np.where(np.isfinite(g.vp_geodesic), g.vp_geodesic, -1)[np.ix_(idx, idx)]
    i, j = np.unravel_index(np.argmax(d), d.shape)
    return int(idx[i]), int(idx[j])


@pytest.fixture(scope="module")
def episodes(env, houses):
    scenes, graphs = houses
    eps = []
    for sc, g in zip(scenes, graphs):
        i, j = _far_pair(g)
        start = (*g.viewpoints[i], 0.3)
        eps.append(env.episode_arrays(sc, start, g.viewpoints[j], navgraph=g))
    return stack_episodes(eps)


def _one(episodes, b):
    return jax.tree_util.tree_map(lambda x: x[b], episodes)


@pytest.fixture(scope="module")
def fns(env):
    def rollout(state, actions):
        def body(s, a):
            s = env.step(s, a)
            return s, (s.pose, s.collided)
        return jax.lax.scan(body, state, actions)

    # cheap code generation for the programs that run a few times, where XLA's optimisation passes cost more
    # compile time than they save; not for the random walk's rollout (T physics steps: 33 s -> 50 s alone)
    return dict(reset_b=cheap_jit(jax.vmap(env.reset)), rollout_b=jax.jit(jax.vmap(rollout)),
                reset=cheap_jit(env.reset), step=cheap_jit(env.step), move_to=cheap_jit(env.move_to),
                teleport=cheap_jit(env.teleport), render=cheap_jit(env.render))


@pytest.fixture(scope="module")
def random_walk(env, episodes, fns):
    rng = np.random.default_rng(0)
    actions = rng.choice([FORWARD, TURN_LEFT, TURN_RIGHT], p=[0.5, 0.25, 0.25], size=(B, T)).astype(np.int32)
    s0 = fns["reset_b"](jax.random.split(jax.random.PRNGKey(0), B), episodes)
    s, (poses, collided) = fns["rollout_b"](s0, jnp.asarray(actions))
    return actions, np.asarray(s0.pose), np.asarray(poses, np.float64), np.asarray(collided), s


# --------------------------------------------------------------------------------------- contacts
def test_capsule_box_contacts_vs_segment_distance():
    """MJX's capsule-box collider (with envs_mjx.mjcf's fix) against the float64 distance from the
    capsule's axis segment to the box, for vertical capsules around yawed boxes of random heights."""
    from mujoco.mjx._src import collision_driver, mesh
    from mujoco.mjx._src.collision_types import GeomInfo
    from mujoco.mjx._src.types import GeomType
    assert getattr(collision_driver._COLLISION_FUNC[(GeomType.CAPSULE, GeomType.BOX)], "_p3nav_fixed", False)
    rng = np.random.default_rng(1)
    n, r, half, zc = 1500, 0.1, 0.6, 0.775
    yaw = rng.uniform(-np.pi, np.pi, n)
    size = rng.uniform(0.01, 0.6, (n, 3))
    bz = rng.uniform(0.0, 1.6, n)
    quat = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], 1)
    ang = rng.uniform(-np.pi, np.pi, n)
    rad = np.hypot(size[:, 0], size[:, 1]) * rng.uniform(0.3, 1.3, n)
    cxy = np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1)
    mats = np.stack([quat_mat(q) for q in quat])
    box = mesh.box(GeomInfo(jnp.asarray(np.stack([0 * yaw, 0 * yaw, bz], 1), jnp.float32),
                            jnp.asarray(mats, jnp.float32), jnp.asarray(size, jnp.float32)))
    cap = GeomInfo(jnp.asarray(np.concatenate([cxy, np.full((n, 1), zc)], 1), jnp.float32),
                   jnp.tile(jnp.eye(3), (n, 1, 1)), jnp.tile(jnp.array([r, half, 0.0]), (n, 1)))
    in_axes = jax.tree_util.tree_map(lambda x: None, box).replace(pos=0, mat=0, size=0, face=0, vert=0)
    dist, _, _ = jax.jit(jax.vmap(mjcf._capsule_box_fixed, in_axes=(0, in_axes)))(cap, box)
    got = np.maximum(-np.asarray(dist).min(1), 0.0)
    zs = np.linspace(zc - half, zc + half, 300)
    ref = np.array([r - point_distance(GEOM_BOX, np.array([0, 0, bz[i]]), quat[i], size[i],
                                       np.stack([np.full(300, cxy[i, 0]), np.full(300, cxy[i, 1]), zs], 1)).min()
                    for i in range(n)])
    ref = np.maximum(ref, 0.0)
    shallow = ref < 0.09            # axis outside the box: the contact depth is the overlap
    assert (shallow & (ref > 0.005)).sum() > 200
    np.testing.assert_allclose(got[shallow], ref[shallow], atol=2e-4)


def test_capsule_ellipsoid_contacts_vs_segment_distance():
    """The patched capsule-ellipsoid collider (straight-line code) against float64 distances from densely sampled
    capsule axes to the ellipsoid: upright capsules beside yawed ellipsoids (the agent beside a plant, exact
    start) and tilted capsules beside tilted ellipsoids (the bisection / secant refinement). Also: the normal is
    a unit vector pointing from the capsule to the ellipsoid, and pos lies between the two surfaces."""
    from mujoco.mjx._src import collision_driver
    from mujoco.mjx._src.collision_types import GeomInfo
    from mujoco.mjx._src.types import GeomType
    assert getattr(collision_driver._COLLISION_FUNC[(GeomType.CAPSULE, GeomType.ELLIPSOID)], "_p3nav_fixed", False)
    rng = np.random.default_rng(2)
    n, r, half = 400, 0.1, 0.6
    axes = rng.uniform(0.05, 0.6, (n, 3))
    tilt = np.arange(n) >= n // 2
    def rand_quat(tilted):
        q = rng.normal(size=4) if tilted else np.array([1.0, 0, 0, rng.normal()])
        return q / np.linalg.norm(q)
    eq = np.stack([rand_quat(t) for t in tilt])
    cq = np.stack([rand_quat(t) if t else np.array([1.0, 0, 0, 0]) for t in tilt])
    emat, cmat = np.stack([quat_mat(q) for q in eq]), np.stack([quat_mat(q) for q in cq])
    ang = rng.uniform(-np.pi, np.pi, n)
    rad = axes[:, :2].max(1) * rng.uniform(0.6, 1.6, n) + r * rng.uniform(0.0, 1.2, n)
    cpos = np.stack([rad * np.cos(ang), rad * np.sin(ang), rng.uniform(-0.8, 0.8, n)], 1)
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    ell = GeomInfo(f32(np.zeros((n, 3))), f32(emat), f32(axes))
    cap = GeomInfo(f32(cpos), f32(cmat), f32(np.tile([r, half, 0.0], (n, 1))))
    dist, pos, normal = (np.asarray(x, np.float64) for x in jax.jit(jax.vmap(mjcf._capsule_ellipsoid_fixed))(cap, ell))
    zs = np.linspace(-half, half, 1001)
    ref = np.array([point_distance(GEOM_ELLIPSOID, np.zeros(3), eq[i], axes[i],
                                   cpos[i] + zs[:, None] * cmat[i][:, 2]).min() - r for i in range(n)])
    outside = ref > -r + 1e-3          # axis outside the ellipsoid: the reference distance is defined
    near = outside & (ref < 0.05)
    assert near[:n // 2].sum() > 30 and near[n // 2:].sum() > 30 and (ref < 0).sum() > 60
    np.testing.assert_allclose(dist[outside], ref[outside], atol=2e-4)
    np.testing.assert_allclose(np.linalg.norm(normal, axis=1), 1.0, atol=1e-5)
    # the normal points from the capsule's centre side to the ellipsoid: towards the ellipsoid's centre
    assert np.all(np.einsum("ni,ni->n", normal[near], -cpos[near]) > 0)
    lp = np.einsum("nji,nj->ni", emat, pos)                   # pos in the ellipsoid frame
    level = np.sum((lp / axes) ** 2, 1)
    assert np.all(level[near & (ref > 0.01)] > 1.0)             # outside the ellipsoid when they do not touch


def test_scene_to_mjmodel_and_arrays(houses):
    scene = houses[0][0]
    agent = AgentConfig(radius=0.18)
    m = mjcf.scene_to_mjmodel(scene, agent)
    used = np.flatnonzero(scene.geom_mask)
    assert m.ngeom == len(used) + 1 and m.nmat >= 1 and m.nu == 3 and m.nq == 3
    ids = mjcf.agent_ids(m)
    assert m.geom_size[ids["geom"], 0] == pytest.approx(0.18)
    assert m.cam_pos[ids["camera"], 2] == pytest.approx(agent.camera_height)
    np.testing.assert_allclose(m.geom_pos[: len(used)], scene.geom_pos[used], atol=1e-6)
    cls = scene.geom_class[used]
    no_touch = np.isin(cls, [CLASS_ID["floor"], CLASS_ID["ceiling"]])
    assert np.all(m.geom_contype[: len(used)] == 0)
    assert np.all(m.geom_conaffinity[: len(used)][no_touch] == 0)
    assert np.all(m.geom_conaffinity[: len(used)][~no_touch] == 1)
    assert m.geom_contype[ids["geom"]] == 1 and m.geom_conaffinity[ids["geom"]] == 0
    # the per-scene template arrays equal what MuJoCo's compiler makes of the same geoms
    template = mjcf.template_model(TINY, agent)
    arrays = mjcf.scene_model_arrays(scene, template)
    for k in mjcf.SCENE_FIELDS:
        np.testing.assert_allclose(arrays[k][used], getattr(m, k)[: len(used)], atol=1e-5, err_msg=k)
    parked = np.flatnonzero(~scene.geom_mask)
    assert np.all(arrays["geom_rgba"][parked, 3] == 0) and np.all(arrays["geom_pos"][parked, 2] < -100)
    # C MuJoCo runs it: velocity control moves the agent
    d = mujoco.MjData(m)
    d.ctrl[:] = [0.5, 0.0, 0.0]
    for _ in range(20):
        mujoco.mj_step(m, d)
    assert d.qpos[0] > m.qpos0[0] + 0.05
    with pytest.raises(ValueError, match="geom_pos"):
        mjcf.scene_to_mjmodel(dataclasses.replace(scene, geom_pos=scene.geom_pos[:-1]))


# ------------------------------------------------------------------------------------ physics
def test_random_walk_never_penetrates(houses, random_walk):
    scenes, _ = houses
    actions, start, poses, collided, _ = random_walk
    a = CFG.agent
    prev = np.concatenate([start[:, None], poses[:, :-1]], 1)
    for b in range(B):
        pen = capsule_penetration(scenes[b], poses[b, :, :2], a)
        assert pen.max() < 0.02, (b, pen.max(), np.argmax(pen))
    fwd = actions == FORWARD
    move = poses[..., :2] - prev[..., :2]
    heading = np.stack([np.cos(prev[..., 2]), np.sin(prev[..., 2])], -1)
    # forward steps whose ideal straight segment keeps 5 mm clear of everything move exactly forward_step
    # along the heading
    ideal = prev[..., :2][..., None, :] + a.forward_step * heading[..., None, :] * np.array([0, 0.5, 1.0])[:, None]
    clear = np.zeros_like(fwd)
    for b in range(B):
        idx = np.flatnonzero(fwd[b])
        pen = capsule_penetration(scenes[b], ideal[b, idx].reshape(-1, 2), a).reshape(-1, 3)
        clear[b, idx] = pen.max(1) < -0.005
    np.testing.assert_allclose(move[clear], a.forward_step * heading[clear], atol=2e-3)
    assert not collided[clear].any()
    assert collided[fwd].mean() > 0.05 and clear.sum() > 50
    assert np.all(np.linalg.norm(move[fwd & collided], axis=-1) < 0.99 * a.forward_step)
    slid = fwd & collided & (np.linalg.norm(move, axis=-1) > 0.02)
    assert slid.sum() > 10
    # turns rotate by exactly turn_angle_deg and barely move
    turn = np.where(actions == TURN_LEFT, 1.0, np.where(actions == TURN_RIGHT, -1.0, 0.0))
    dyaw = np.remainder(poses[..., 2] - prev[..., 2] + np.pi, 2 * np.pi) - np.pi
    np.testing.assert_allclose(dyaw[turn != 0], turn[turn != 0] * math.radians(a.turn_angle_deg), atol=1e-4)
    assert np.abs(move[turn != 0]).max() < 0.02


def kinematic_one_steps(env_k, episodes, poses, actions):
    """End poses (B, N, 3) of single actions (B, N) from start poses (B, N, 3) in the kinematic env, one compiled
    program (vmapped over episodes, then over the actions of each)."""
    def one(ep, pose, action):
        s = env_k.reset(jax.random.PRNGKey(0), ep._replace(start_pose=pose))
        return env_k.step(s, action).pose
    fn = cheap_jit(jax.vmap(jax.vmap(one, in_axes=(None, 0, 0)), in_axes=(0, 0, 0)))
    return np.asarray(fn(episodes, jnp.asarray(poses, jnp.float32), jnp.asarray(actions)), np.float64)


def test_kinematic_agent_matches_mjx(houses, episodes, random_walk):
    """env.physics=kinematic from the MJX random walk's start poses with the same actions: the end positions
    are within 5 cm of the MJX agent's on >= 95 % of the actions (and on most of those where MJX collided),
    turns are exact, and no end pose overlaps an obstacle by 2 cm or more (float64 capsule distances).
    `python -m experiments.bench env --kinematic-check 10000` runs the same comparison over 10k actions."""
    scenes, _ = houses
    actions, start, poses, collided, _ = random_walk
    n = 150                                              # per house: 450 actions
    prev = np.concatenate([start[:, None], poses[:, :-1]], 1)[:, :n]
    env_k = NavEnv(dataclasses.replace(CFG, physics="kinematic"))
    got = kinematic_one_steps(env_k, episodes, prev, actions[:, :n])
    err = np.linalg.norm(got[..., :2] - poses[:, :n, :2], axis=-1)
    hit = collided[:, :n]
    assert hit.sum() >= 10                                 # the sample has collisions to compare
    assert np.mean(err < 0.05) >= 0.95, np.sort(err.ravel())[-20:]
    assert np.mean(err[hit] < 0.05) >= 0.7, err[hit]
    dyaw = np.remainder(got[..., 2] - poses[:, :n, 2] + np.pi, 2 * np.pi) - np.pi
    np.testing.assert_allclose(dyaw, 0.0, atol=1e-4)
    for b in range(B):
        pen = capsule_penetration(scenes[b], got[b, :, :2], CFG.agent)
        assert pen.max() < 0.02, (b, pen.max())
    with pytest.raises(ValueError, match="EnvConfig.physics"):
        NavEnv(dataclasses.replace(CFG, physics="bullet"))


def test_vmapped_scenes_match_single(env, episodes, fns, random_walk):
    actions, _, poses, collided, final = random_walk
    n = 25
    for b in (0, 1):
        ep = _one(episodes, b)
        s = fns["reset"](jax.random.PRNGKey(0), ep)
        for t in range(n):
            s = fns["step"](s, jnp.int32(actions[b, t]))
            np.testing.assert_allclose(np.asarray(s.pose), poses[b, t], atol=1e-4, err_msg=f"scene {b} step {t}")
            assert bool(s.collided) == bool(collided[b, t])
    assert np.abs(poses[0, :n] - poses[1, :n]).max() > 0.1       # the scenes differ
    L = CFG.agent.max_path_len
    np.testing.assert_array_equal(np.asarray(final.path_len), np.full(B, L))
    np.testing.assert_array_equal(np.asarray(final.step_count), np.full(B, T))
    np.testing.assert_allclose(np.asarray(final.path[:, 1:L - 1]), poses[:, : L - 2], atol=1e-6)


def test_stop_ends_episode(episodes, fns):
    s = fns["reset"](jax.random.PRNGKey(0), _one(episodes, 0))
    s = fns["step"](s, jnp.int32(FORWARD))
    s = fns["step"](s, jnp.int32(STOP))
    assert bool(s.done) and int(s.step_count) == 2 and int(s.path_len) == 2
    s2 = fns["step"](s, jnp.int32(FORWARD))
    np.testing.assert_array_equal(np.asarray(s2.pose), np.asarray(s.pose))
    assert int(s2.step_count) == 2 and int(s2.path_len) == 2
    s3 = fns["teleport"](s, jnp.array([1.0, 1.0]), jnp.float32(0.0))
    np.testing.assert_array_equal(np.asarray(s3.pose), np.asarray(s.pose))
    # the step limit ends an episode too
    s4 = fns["step"](s._replace(done=jnp.bool_(False), step_count=jnp.int32(CFG.max_episode_steps - 1)),
                     jnp.int32(TURN_LEFT))
    assert bool(s4.done)


def test_move_to(env, houses, episodes, fns):
    scenes, graphs = houses
    g = graphs[0]
    ep = _one(episodes, 0)
    s = fns["reset"](jax.random.PRNGKey(0), ep)
    start = np.asarray(s.pose[:2], np.float64)
    i = int(np.argmin(np.linalg.norm(g.viewpoints - start, axis=1) + 1e9 * ~g.vp_mask))
    nbrs = np.flatnonzero(g.adjacency[i])
    j = int(nbrs[np.argmax(np.linalg.norm(g.viewpoints[nbrs] - start, axis=1))])
    target = g.viewpoints[j].astype(np.float32)
    dist = float(np.linalg.norm(target - start))
    s2, info = fns["move_to"](s, jnp.asarray(target))
    assert bool(info["reached"]) and not bool(info["blocked"])
    assert np.linalg.norm(np.asarray(s2.pose[:2]) - target) <= CFG.agent.forward_step / 2 + 1e-3
    n = int(info["num_actions"])
    assert dist / CFG.agent.forward_step - 1 <= n <= CFG.agent.max_move_steps
    assert int(s2.step_count) == n and int(s2.path_len) == 1 + n
    # a target beyond the outer wall: the agent stops at the wall (blocked or out of steps), inside the house
    x0, y0, x1, y1 = scenes[0].bounds
    s3, info = fns["move_to"](s2, jnp.array([x1 + 6.0, 0.5 * (y0 + y1)], jnp.float32))
    assert not bool(info["reached"])
    assert bool(info["blocked"]) or int(info["num_actions"]) == CFG.agent.max_move_steps
    p = np.asarray(s3.pose)
    assert x0 < p[0] < x1 and y0 < p[1] < y1
    assert capsule_penetration(scenes[0], p[None, :2], CFG.agent)[0] < 0.02


def test_walk_hops_matches_hop_synchronised_move_to(env, houses, episodes, fns):
    """One loop over actions per episode (walk_hops, vmapped) takes exactly the actions of move_to called hop by
    hop across the batch: hops along the navigation graph, a target beyond the outer wall (blocked or out of
    actions), a hop already reached, masked tails, an episode that hits max_episode_steps mid-walk, and a
    small max_steps. The reference is the schedule walk_hops replaced (`bench walk`'s baseline). Both run the
    kinematic agent (`env.physics = kinematic`): the schedules are the same code for either physics, and its step
    compiles in a fraction of MJX's (the MJX step is covered by the random walk, move_to and the kinematic match)."""
    from experiments.bench import hop_synchronised_walk
    env = NavEnv(dataclasses.replace(CFG, physics="kinematic"))
    scenes, graphs = houses
    s0 = fns["reset_b"](jax.random.split(jax.random.PRNGKey(1), B), episodes)
    hops, mask = np.zeros((B, 5, 2), np.float32), np.zeros((B, 5), bool)
    for b, (sc, g) in enumerate(zip(scenes, graphs)):
        start = np.asarray(s0.pose[b, :2])
        i = int(np.argmin(np.linalg.norm(g.viewpoints - start, axis=1) + 1e9 * ~g.vp_mask))
        j = int(np.flatnonzero(g.adjacency[i])[0])
        k = int(np.flatnonzero(g.adjacency[j])[0])
        x0, y0, x1, y1 = sc.bounds
        hops[b] = [start, g.viewpoints[j], g.viewpoints[k], [x1 + 6.0, 0.5 * (y0 + y1)], g.viewpoints[j]]
        mask[b, :5 - b] = True                                   # episode b's last b hops are padding
    # episode 2 has 2 actions left before max_episode_steps ends it (its walk needs more)
    s0 = s0._replace(step_count=s0.step_count.at[2].set(CFG.max_episode_steps - 2))
    # max_steps traced: one compiled program per schedule serves both limits
    walk = cheap_jit(jax.vmap(env.walk_hops, in_axes=(0, 0, 0, None)))
    ref = cheap_jit(lambda s, h, m, n: hop_synchronised_walk(env, s, h, m, n))
    for max_steps in (jnp.int32(CFG.agent.max_move_steps), jnp.int32(3)):
        s_new, info = walk(s0, jnp.asarray(hops), jnp.asarray(mask), max_steps)
        s_ref, blocked, consumed = ref(s0, jnp.asarray(hops), jnp.asarray(mask), max_steps)
        for name in ("step_count", "path_len", "done", "collided"):
            np.testing.assert_array_equal(getattr(s_new, name), getattr(s_ref, name), err_msg=name)
        np.testing.assert_allclose(s_new.pose, s_ref.pose, atol=1e-6)
        np.testing.assert_allclose(s_new.path, s_ref.path, atol=1e-6)
        np.testing.assert_array_equal(info["blocked"], blocked)
        np.testing.assert_array_equal(info["consumed"], consumed)
        np.testing.assert_array_equal(info["num_actions"], s_new.step_count - s0.step_count)
        assert bool(s_new.done[2]) and not bool(s_new.done[0])
    assert (info["consumed"] < mask.sum(1)).any()                # the small max_steps cut some walk short


def test_teleport_and_observe(env, houses, episodes, fns):
    scenes, graphs = houses
    g = graphs[1]
    ep = _one(episodes, 1)
    s = fns["reset"](jax.random.PRNGKey(0), ep)
    vp = np.flatnonzero(g.vp_mask)[2]
    s = fns["teleport"](s, jnp.asarray(g.viewpoints[vp]), jnp.float32(4.0))
    np.testing.assert_allclose(np.asarray(s.pose), [*g.viewpoints[vp], 4.0 - 2 * np.pi], atol=1e-5)
    assert int(s.path_len) == 2 and int(s.step_count) == 1
    obs = fns["render"](s)
    r = CFG.render
    assert obs["rgb"].shape == (r.num_views, r.height, r.width, 3)
    assert obs["depth"].shape == (r.num_views, r.height, r.width)
    depth = np.asarray(obs["depth"])
    assert depth.min() > 0.1 and depth.max() <= r.max_depth          # the agent's own capsule is invisible
    sem, inst = np.asarray(obs["semantic"]), np.asarray(obs["instance"])
    assert sem.min() >= 0 and np.isin(CLASS_ID["floor"], sem) and np.isin(CLASS_ID["wall"], sem)
    valid_obj = np.unique(scenes[1].geom_object[scenes[1].geom_mask])
    assert np.all(np.isin(inst, valid_obj))


def test_teleport_hops_tells_close_viewpoints_apart(env, episodes, fns):
    """A graph whose viewpoints 0 and 1 are 0.3 m apart (closer than DISCRETE_SAME; generated houses hold such
    pairs): the hop onto viewpoint 1 is a move, not a stay, so the reference hops [1, 2] end on viewpoint 2; a
    hop 0.3 m from viewpoint 0 on its far side snaps to 0 and stays; masked hops are not executed."""
    s = fns["reset"](jax.random.PRNGKey(0), _one(episodes, 0))
    p0 = np.asarray(s.pose[:2], np.float64)
    vps = jnp.asarray(p0 + np.array([[0.0, 0.0], [0.3, 0.0], [1.8, 0.0], [0.0, 9.0]]), jnp.float32)
    vp_mask = jnp.array([True, True, True, False])
    adj = jnp.asarray(np.array([[0, 1, 0, 0], [1, 0, 1, 0], [0, 1, 0, 0], [0, 0, 0, 0]], bool))
    hops = lambda *rows: jnp.asarray(p0 + np.array(rows), jnp.float32)
    run = cheap_jit(env.teleport_hops)

    s2, consumed = run(s, hops([0.3, 0.0], [1.8, 0.0]), jnp.array([True, True]), vps, vp_mask, adj)
    np.testing.assert_allclose(np.asarray(s2.pose[:2]), np.asarray(vps[2]), atol=1e-5)
    assert int(consumed) == 2 and int(s2.step_count) == 2
    s3, consumed = run(s, hops([-0.3, 0.0], [0.0, 0.0]), jnp.array([True, True]), vps, vp_mask, adj)
    np.testing.assert_allclose(np.asarray(s3.pose[:2]), p0, atol=1e-5)
    assert int(consumed) == 2 and int(s3.step_count) == 0
    s4, consumed = run(s, hops([0.3, 0.0], [1.8, 0.0]), jnp.array([True, False]), vps, vp_mask, adj)
    np.testing.assert_allclose(np.asarray(s4.pose[:2]), np.asarray(vps[1]), atol=1e-5)
    assert int(consumed) == 1 and int(s4.step_count) == 1


# --------------------------------------------------------------------------------------- expert
def _graph(n, pos, visited, valid, adj, cur):
    """A GraphMemory of n slots with path distances from float64 NumPy (all pairs by repeated relaxation) -> (graph,
    the distances)."""
    g = graph_init(n, 4)
    g = g._replace(pos=jnp.asarray(pos, jnp.float32), valid=jnp.asarray(valid), visited=jnp.asarray(visited),
                   adj=jnp.asarray(adj), cur=jnp.int32(cur))
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    w = np.where(adj, d, np.inf)
    w[np.eye(n, dtype=bool) & valid[:, None]] = 0.0
    for k in range(n):
        w = np.minimum(w, w[:, k, None] + w[None, k, :])
    return g._replace(dist=jnp.asarray(w, jnp.float32)), w


def test_expert_label_against_numpy_reference():
    """argmin over choosable ghosts of graph path length + geodesic to the goal, and the STOP rules, on random
    graphs in an open room (geodesic = Euclidean distance on a 0.1 m grid field)."""

    rng = np.random.default_rng(0)
    res, side = 0.1, 101
    xs = np.arange(side) * res
    graphs, allowed, fields, poses, refs = [], [], [], [], []
    n = 8
    for case in range(12):
        # positions on cell centres, where the field's bilinear lookup is exact
        goal = np.round(rng.uniform(1, 9, 2) / res) * res
        field = np.hypot(xs[None, :] - goal[0], xs[:, None] - goal[1]).astype(np.float32)   # [iy, ix]
        pos = np.round(rng.uniform(0.5, 9.5, (n, 2)) / res) * res
        pos[0] = 0
        valid = np.ones(n, bool)
        visited = np.zeros(n, bool)
        visited[1:3] = True
        cur = 1
        if case % 4 == 0:            # agent right next to the goal
            pos[cur] = goal + np.round(rng.uniform(-0.3, 0.3, 2) / res) * res
        adj = np.zeros((n, n), bool)
        for i in range(1, n):
            for j in range(i + 1, n):
                if rng.uniform() < 0.5 or j == i + 1:
                    adj[i, j] = adj[j, i] = True
        al = np.zeros(n, bool)
        al[0] = True
        al[3:] = rng.uniform(size=n - 3) < (0.0 if case % 6 == 5 else 0.7)
        g, w = _graph(n, pos, visited, valid, adj, cur)
        d_goal = np.linalg.norm(pos - goal, axis=-1)
        here = float(np.linalg.norm(pos[cur] - goal))
        ghost = al & ~visited & (np.arange(n) > 0)
        cost = np.where(ghost, w[cur] + d_goal, np.inf)
        if here <= 1.5 or not ghost.any() or (here <= 3.0 and d_goal[ghost].min() >= here):
            want = 0
        else:
            want = int(np.argmin(cost))
        graphs.append(g), allowed.append(al), fields.append(field), poses.append(pos[cur]), refs.append(want)
    stack = lambda xs: jax.tree_util.tree_map(lambda *a: jnp.stack(a), *xs)
    G = stack(graphs)
    B = len(graphs)
    ep = EpisodeArrays(model={}, geom_class=None, geom_object=None, geom_bounds=None, start_pose=None, goal_xy=None,
                       field=jnp.asarray(np.stack(fields)), field_origin=jnp.zeros((B, 2)),
                       field_resolution=jnp.full((B,), res, jnp.float32))
    label = cheap_jit(lambda g, al, e, xy: expert.expert_node(g, al, e, xy, 1.5, 3.0))
    got = label(G, jnp.asarray(np.stack(allowed)), ep, jnp.asarray(np.stack(poses), jnp.float32))
    assert np.asarray(got).tolist() == refs
    assert 0 in refs and any(r > 0 for r in refs)


def test_reference_actions_replay(houses, episodes, fns):
    scenes, graphs = houses
    g = graphs[0]
    ep = _one(episodes, 0)
    i, j = _far_pair(g)
    path = g.viewpoints[ng.shortest_viewpoint_path(g, i, j)].astype(np.float64)
    assert len(path) >= 3
    gt = expert.reference_actions(g, path, CFG.agent, start_yaw=0.3)
    acts = gt["actions"]
    assert acts[-1] == STOP and gt["forward_steps"] == sum(a == FORWARD for a in acts)
    assert len(gt["locations"]) == gt["forward_steps"] + 1
    assert np.linalg.norm(gt["locations"][-1] - path[-1]) <= CFG.agent.forward_step / 2 + 1e-9
    s = fns["reset"](jax.random.PRNGKey(0), ep)
    np.testing.assert_allclose(np.asarray(s.pose[:2]), path[0], atol=1e-5)
    for a in acts:
        s = fns["step"](s, jnp.int32(a))
    assert bool(s.done) and int(s.step_count) == len(acts)
    assert np.linalg.norm(np.asarray(s.pose[:2]) - path[-1]) < 0.5
    # without obstacles in the way, replay follows the ideal locations closely
    assert np.linalg.norm(np.asarray(s.pose[:2]) - gt["locations"][-1]) < 0.25
    # a straight two-point "path" through walls: the expert detours through free space (doorways)
    direct = path[[0, -1]]
    assert not expert._free_segment(g, direct[0], direct[1])
    gt2 = expert.reference_actions(g, direct, CFG.agent, start_yaw=0.3)
    cells = np.rint((gt2["locations"] - g.origin) / g.resolution).astype(int)
    assert not g.occupancy[cells[:, 1], cells[:, 0]].any()
    s = fns["reset"](jax.random.PRNGKey(0), ep)
    for a in gt2["actions"]:
        s = fns["step"](s, jnp.int32(a))
    assert np.linalg.norm(np.asarray(s.pose[:2]) - path[-1]) < 0.5
    with pytest.raises(ValueError, match="reference_path"):
        expert.reference_actions(g, np.zeros((3, 4)), CFG.agent)
