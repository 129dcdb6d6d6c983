"""Episode sampling: ray tests against MuJoCo's own ray caster, visibility, path families, splits, gt actions."""
import dataclasses
import math

import mujoco
import numpy as np
import pytest

from envs_mjx import episodes as E, expert
from envs_mjx.config import AgentConfig
from envs_mjx import episodes_io as eio
from envs_mjx import instructions as I
from envs_mjx import mjcf
from envs_mjx.navgraph import shortest_viewpoint_path
from experiments.configs import get_config
from tiny_houses import navigable_houses

CFG = get_config("tiny")


@pytest.fixture(scope="module")
def ctxs():
    return [E.house_context(scene, nav, CFG.env.agent.camera_height) for scene, nav in navigable_houses(CFG, 4)]


def _mj_model(scene):
    """Template MjModel holding the scene (geom i = slot i), with kinematics honouring each slot's quat."""
    m = mjcf.template_model(CFG.env.scene, CFG.env.agent)
    for k, v in mjcf.scene_model_arrays(scene, m).items():
        getattr(m, k)[:len(v)] = v
    m.geom_sameframe[:] = 0      # compiled with identity quats: otherwise mj_kinematics ignores geom_quat
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    return m, d, mjcf.agent_ids(m)["body"]


def _inside_any(scene, pts):
    from envs_mjx.scene_types import GEOM_BOX, GEOM_ELLIPSOID, GEOM_SPHERE
    from envs_mjx.scenes import yaw_of_quat
    res = np.zeros(len(pts), bool)
    for g in np.nonzero(scene.geom_mask)[0]:
        yaw = yaw_of_quat(scene.geom_quat[g])
        c, s = math.cos(yaw), math.sin(yaw)
        r = pts - scene.geom_pos[g]
        p = np.stack([c * r[:, 0] + s * r[:, 1], -s * r[:, 0] + c * r[:, 1], r[:, 2]], -1)
        sz, t = scene.geom_size[g], scene.geom_type[g]
        if t == GEOM_BOX:
            res |= (np.abs(p) <= sz).all(1)
        elif t == GEOM_SPHERE:
            res |= (p ** 2).sum(1) <= sz[0] ** 2
        elif t == GEOM_ELLIPSOID:
            res |= ((p / sz) ** 2).sum(1) <= 1
        else:
            res |= p[:, 0] ** 2 + p[:, 1] ** 2 + np.maximum(np.abs(p[:, 2]) - sz[1], 0) ** 2 <= sz[0] ** 2
    return res


def test_first_hit_matches_mj_ray(ctxs):
    rng = np.random.default_rng(0)
    for ctx in ctxs[:2]:
        scene = ctx.scene
        m, d, body = _mj_model(scene)
        x0, y0, x1, y1 = scene.bounds
        R = 600
        o = np.stack([rng.uniform(x0, x1, R), rng.uniform(y0, y1, R), rng.uniform(0.05, 2.5, R)], -1)
        o = o[~_inside_any(scene, o)]
        dr = rng.normal(size=(len(o), 3))
        dr[: len(o) // 3, 2] *= 0.05            # many near-horizontal rays, as a camera casts
        dr /= np.linalg.norm(dr, axis=1, keepdims=True)
        dist, gid = E.first_hit(scene, o, dr)
        gbuf = np.zeros(1, np.int32)
        for i in range(len(o)):
            ref = mujoco.mj_ray(m, d, o[i], dr[i], None, 1, body, gbuf)
            assert (ref < 0) == (dist[i] < 0), (i, ref, dist[i])
            if ref >= 0:
                assert abs(ref - dist[i]) < 1e-4, (i, ref, dist[i])
                if gbuf[0] != gid[i]:    # touching geoms: the other one must be hit at the same distance
                    alt = E.first_hit(scene, o[i:i + 1], dr[i:i + 1])[0]
                    assert abs(alt[0] - ref) < 1e-4


def test_object_visibility_matches_mj_ray(ctxs):
    ctx = ctxs[0]
    scene, nav = ctx.scene, ctx.navgraph
    m, d, body = _mj_model(scene)
    gbuf = np.zeros(1, np.int32)
    rng = np.random.default_rng(1)
    vps = np.nonzero(nav.vp_mask)[0]
    checked = {True: 0, False: 0}
    for v in rng.choice(vps, size=min(6, len(vps)), replace=False):
        cam = np.array([*nav.viewpoints[v], CFG.env.agent.camera_height], np.float64)
        for o in scene.objects:
            # the object's own geoms go to group 1 and are left out of the ray test
            m.geom_group[:] = 0
            m.geom_group[np.nonzero(scene.geom_object == o.object_id)[0]] = 1
            groups = np.array([1, 0, 0, 0, 0, 0], np.uint8)
            vis = False
            for p in E._sample_points(o):
                vec = p - cam
                L = np.linalg.norm(vec)
                hit = mujoco.mj_ray(m, d, cam, vec / L, groups, 1, body, gbuf)
                vis |= (hit < 0 or hit >= L - 1e-4) and L <= E.MAX_VIS_RANGE
            assert ctx.visible[v, o.object_id] == vis, (v, o.object_id, o.cls)
            checked[vis] += 1
            fd = np.hypot(*np.maximum(np.abs(np.array([[math.cos(o.yaw), math.sin(o.yaw)],
                                                       [-math.sin(o.yaw), math.cos(o.yaw)]])
                                             @ (nav.viewpoints[v] - np.array(o.center[:2])))
                                      - np.array(o.size[:2]) / 2, 0))
            assert abs(ctx.distance[v, o.object_id] - fd) < 1e-4
    assert checked[True] > 5 and checked[False] > 5     # both outcomes exercised


def test_all_pairs_paths_are_shortest(ctxs):
    for ctx in ctxs[:2]:
        nav = ctx.navgraph
        vps = np.nonzero(nav.vp_mask)[0]
        for i in vps[:4]:
            for j in vps:
                if i == j:
                    continue
                p = E.extract_path(ctx.nxt, i, j)
                ref = shortest_viewpoint_path(nav, int(i), int(j))
                L = lambda q: np.linalg.norm(np.diff(nav.viewpoints[q].astype(np.float64), axis=0), axis=1).sum()
                assert abs(L(p) - L(ref)) < 1e-5
                assert abs(ctx.graph_dist[i, j] - L(p)) < 1e-5
                assert all(nav.adjacency[a, b] for a, b in zip(p[:-1], p[1:]))
                assert ctx.hops[i, j] == len(p) - 1


def test_r2r_paths(ctxs):
    d = CFG.data
    n = 0
    for ctx in ctxs:
        excl = set()
        for smp in E.sample_r2r(ctx, d, np.random.default_rng(0), 20, excl):
            p = smp.path
            assert d.r2r_min_hops <= len(p) - 1 <= d.r2r_max_hops
            geo = ctx.navgraph.vp_geodesic[p[0], p[-1]]
            assert d.r2r_min_geodesic <= geo <= d.r2r_max_geodesic
            L = np.linalg.norm(np.diff(ctx.navgraph.viewpoints[p].astype(np.float64), axis=0), axis=1).sum()
            assert abs(L - ctx.graph_dist[p[0], p[-1]]) < 1e-5                      # shortest
            assert all(ctx.navgraph.adjacency[a, b] for a, b in zip(p[:-1], p[1:]))
            assert -math.pi <= smp.start_yaw <= math.pi
            n += 1
        assert len(excl) == len({(min(a, b), max(a, b)) for a, b in excl})
    assert n >= 10


def test_rxr_paths_are_simple_detours(ctxs):
    d = CFG.data
    n = 0
    for ctx in ctxs:
        for smp in E.sample_rxr(ctx, d, np.random.default_rng(0), 10, set()):
            p = smp.path
            assert len(set(p)) == len(p) and len(p) - 1 <= d.rxr_max_hops
            assert all(ctx.navgraph.adjacency[a, b] for a, b in zip(p[:-1], p[1:]))
            L = np.linalg.norm(np.diff(ctx.navgraph.viewpoints[p].astype(np.float64), axis=0), axis=1).sum()
            assert d.rxr_min_length - 1e-6 <= L <= d.rxr_max_length + 1e-6
            assert L >= d.rxr_min_detour * ctx.navgraph.vp_geodesic[p[0], p[-1]] - 1e-6
            assert L > ctx.graph_dist[p[0], p[-1]] + 1e-6                           # not the shortest path
            n += 1
    assert n >= 4


def test_reverie_targets(ctxs):
    d = CFG.data
    n = 0
    for ctx in ctxs:
        for smp in E.sample_reverie(ctx, d, np.random.default_rng(0), 5, set()):
            o = ctx.scene.objects[smp.target]
            ok = ctx.visible[:, o.object_id] & (ctx.distance[:, o.object_id] <= d.reverie_visible_distance)
            assert sorted(smp.success) == sorted(np.nonzero(ok)[0].tolist())
            end, start = smp.path[-1], smp.path[0]
            assert end in smp.success and start not in smp.success
            assert I.room_at(ctx.scene, ctx.navgraph.viewpoints[end]) == o.room       # the path enters the room
            assert d.reverie_min_hops <= len(smp.path) - 1 <= d.reverie_max_hops
            # the expression (room kind, class, relation) names exactly this object in the house
            key = I.reverie_expression(ctx.scene, o.object_id, smp.neighbour)
            same = [q for q in ctx.scene.objects if q.parent >= 0 and o.parent >= 0 and
                    I.reverie_expression(ctx.scene, q.object_id, None) == key]
            assert o.parent < 0 or len(same) == 1
            n += 1
    assert n >= 4


def test_house_partition_and_val_seen_disjoint(ctxs):
    part = E.house_partition(list(range(10, 20)), 6, 2, 2)
    assert set(part["train"]).isdisjoint(part["val_unseen"] + part["test_unseen"])
    assert set(part["val_unseen"]).isdisjoint(part["test_unseen"])
    with pytest.raises(ValueError, match="need 11 houses"):
        E.house_partition(list(range(10)), 7, 2, 2)
    for ctx in ctxs:
        out = E.house_episodes(ctx, "SynR2R-CE", ("train", "val_seen"), CFG.data)
        tr = {(min(s.path[0], s.path[-1]), max(s.path[0], s.path[-1])) for s, _, _ in out["train"]}
        vs = {(min(s.path[0], s.path[-1]), max(s.path[0], s.path[-1])) for s, _, _ in out["val_seen"]}
        assert tr.isdisjoint(vs)
        rv = E.house_episodes(ctx, "SynREVERIE", ("train", "val_seen"), CFG.data)
        assert {s.target for s, _, _ in rv["train"]}.isdisjoint({s.target for s, _, _ in rv["val_seen"]})
    seed3 = dataclasses.replace(CFG.data, episode_seed=3)
    a = E.house_episodes(ctxs[0], "SynRxR-CE", ("val_unseen",), seed3)
    b = E.house_episodes(ctxs[0], "SynRxR-CE", ("val_unseen",), seed3)
    assert [(s.path, t) for s, t, _ in a["val_unseen"]] == [(s.path, t) for s, t, _ in b["val_unseen"]]


def _replay(start_xy, yaw, actions, step, turn):
    pos, out = np.asarray(start_xy, np.float64), [np.asarray(start_xy, np.float64)]
    for a in actions:
        if a == 1:
            pos = pos + step * np.array([math.cos(yaw), math.sin(yaw)])
            out.append(pos)
        elif a == 2:
            yaw += math.radians(turn)
        elif a == 3:
            yaw -= math.radians(turn)
    return np.array(out)


def test_reference_actions_reach_every_waypoint():
    rng = np.random.default_rng(2)
    for _ in range(20):
        pts = np.cumsum(rng.uniform(-2.5, 2.5, (5, 2)), axis=0)
        yaw = rng.uniform(-math.pi, math.pi)
        ref = expert.reference_actions(None, pts, AgentConfig(forward_step=0.25, turn_angle_deg=15.0), start_yaw=yaw)
        assert ref["actions"][-1] == eio.ACTION_STOP and eio.ACTION_STOP not in ref["actions"][:-1]
        locs = _replay(pts[0], yaw, ref["actions"], 0.25, 15.0)
        np.testing.assert_allclose(locs, ref["locations"], atol=1e-9)
        assert ref["forward_steps"] == len(locs) - 1
        assert np.linalg.norm(locs[-1] - pts[-1]) <= 0.25 / 2 + 0.25 * math.sin(math.radians(7.5)) + 1e-9
        for p in pts[1:]:          # the trajectory passes close to every intermediate point
            assert np.min(np.linalg.norm(locs - p, axis=1)) <= 0.2


def test_make_episode_round_trip(ctxs, tmp_path):
    ctx = ctxs[0]
    smp = E.sample_r2r(ctx, CFG.data, np.random.default_rng(0), 1, set())[0]
    text = E.instruction_for(ctx, "SynR2R-CE", smp, np.random.default_rng(0))
    ep, gt = E.make_episode(ctx, "SynR2R-CE", smp, text, 7, 3, CFG.env.agent)
    vocab = eio.make_vocab([text])
    ep.instruction_tokens = eio.encode_instruction(text, vocab)
    eio.write_episodes(str(tmp_path / "x.json.gz"), [ep], vocab)
    eio.write_gt(str(tmp_path / "x_gt.json.gz"), {"7": gt})
    (back,), _ = eio.read_episodes(str(tmp_path / "x.json.gz"))
    gtb = eio.read_gt(str(tmp_path / "x_gt.json.gz"))["7"]
    xy = np.array([eio.habitat_to_world(p)[:2] for p in back.reference_path])
    np.testing.assert_allclose(xy, ctx.navgraph.viewpoints[smp.path], atol=1e-6)
    assert abs(eio.habitat_quat_to_yaw(back.start_rotation) - smp.start_yaw) < 1e-9
    assert back.scene_id == E.house_id(ctx.seed) and back.extra["info"]["reference_viewpoints"] == smp.path
    assert abs(back.geodesic_distance - ctx.navgraph.vp_geodesic[smp.path[0], smp.path[-1]]) < 1e-5
    # the gt actions replayed from the start pose give the gt locations and end at the goal
    locs = np.array([eio.habitat_to_world(p)[:2] for p in gtb["locations"]])
    replay = _replay(xy[0], smp.start_yaw, gtb["actions"], CFG.env.agent.forward_step, CFG.env.agent.turn_angle_deg)
    np.testing.assert_allclose(replay, locs, atol=1e-5)
    assert gtb["actions"][-1] == eio.ACTION_STOP and gtb["forward_steps"] == len(locs) - 1
    assert np.linalg.norm(locs[-1] - xy[-1]) <= 0.2


# ----------------------------------------------------------------------------------- goals per start
def _earlier_r2r(ctx, cfg, rng, n, exclude):
    """sample_r2r before data.r2r_goals_per_start, verbatim: the reference for k = 1."""
    g = ctx.navgraph
    m = g.vp_mask
    ok = (ctx.hops >= cfg.r2r_min_hops) & (ctx.hops <= cfg.r2r_max_hops) & m[:, None] & m[None]
    geo = g.vp_geodesic
    ok &= (geo >= cfg.r2r_min_geodesic) & (geo <= cfg.r2r_max_geodesic)
    pairs = np.argwhere(ok)
    rng.shuffle(pairs)
    out = []
    for i, j in pairs:
        if len(out) >= n:
            break
        key = (min(i, j), max(i, j))
        if key in exclude:
            continue
        exclude.add(key)
        out.append(E.PathSample(E.extract_path(ctx.nxt, int(i), int(j)), float(rng.uniform(-math.pi, math.pi))))
    return out


def _earlier_rxr(ctx, cfg, rng, n, exclude):
    """sample_rxr before data.rxr_goals_per_start, verbatim."""
    g = ctx.navgraph
    valid = np.nonzero(g.vp_mask)[0]
    D, H = ctx.graph_dist, ctx.hops
    s, mid, e = np.meshgrid(valid, valid, valid, indexing="ij")
    s, mid, e = s.ravel(), mid.ravel(), e.ravel()
    keep = (s != mid) & (mid != e) & (s != e)
    s, mid, e = s[keep], mid[keep], e[keep]
    length = D[s, mid] + D[mid, e]
    geo = g.vp_geodesic[s, e]
    ok = (np.isfinite(length) & (length >= cfg.rxr_min_length) & (length <= cfg.rxr_max_length)
          & (length >= cfg.rxr_min_detour * geo) & (H[s, mid] + H[mid, e] <= cfg.rxr_max_hops) & (H[s, mid] > 0))
    idx = np.nonzero(ok)[0]
    rng.shuffle(idx)
    out = []
    for k in idx:
        if len(out) >= n:
            break
        i, j, c = int(s[k]), int(e[k]), int(mid[k])
        key = (min(i, j), max(i, j))
        if key in exclude:
            continue
        path = E.extract_path(ctx.nxt, i, c) + E.extract_path(ctx.nxt, c, j)[1:]
        if len(set(path)) != len(path):
            continue
        exclude.add(key)
        out.append(E.PathSample(path, float(rng.uniform(-math.pi, math.pi))))
    return out


def test_one_goal_per_start_is_the_earlier_sampling(ctxs):
    d = dataclasses.replace(CFG.data, r2r_goals_per_start=1, rxr_goals_per_start=1)
    for ctx in ctxs:
        for new, old, n in ((E.sample_r2r, _earlier_r2r, 6), (E.sample_rxr, _earlier_rxr, 4)):
            ex_a, ex_b = {(0, 5)}, {(0, 5)}
            a = new(ctx, d, np.random.default_rng([7, ctx.seed]), n, ex_a)
            b = old(ctx, d, np.random.default_rng([7, ctx.seed]), n, ex_b)
            assert [(p.path, p.start_yaw) for p in a] == [(p.path, p.start_yaw) for p in b] and ex_a == ex_b


@pytest.mark.parametrize("k,sep", [(3, 3.0), (2, 6.0)])
def test_min_goals_per_start_keeps_only_full_starts(ctxs, k, sep):
    """data.min_goals_per_start = k: every kept start has k goals, pairwise data.goal_separation apart (geodesic),
    one heading, every unordered pair once; with every pair open to the sampler (n unbounded) a start left out
    has no k free goals pairwise that far apart (brute force over its usable goals)."""
    import itertools
    d = dataclasses.replace(CFG.data, r2r_goals_per_start=k, rxr_goals_per_start=k, goal_separation=sep,
                            min_goals_per_start=k)
    kept = 0
    for ctx in ctxs:
        geo = ctx.navgraph.vp_geodesic
        for fn, n in ((E.sample_r2r, 6), (E.sample_rxr, 4), (E.sample_r2r, 10 ** 6)):
            excl = {(0, 5)}
            out = fn(ctx, d, np.random.default_rng([2, ctx.seed]), n, excl)
            pairs = [(min(p.path[0], p.path[-1]), max(p.path[0], p.path[-1])) for p in out]
            assert len(out) <= n and len(set(pairs)) == len(pairs) and (0, 5) not in pairs
            groups = {}
            for p in out:
                groups.setdefault(p.path[0], []).append(p)
            for g in groups.values():
                goals = [p.path[-1] for p in g]
                assert len(set(goals)) == len(goals) == k and len({p.start_yaw for p in g}) == 1
                assert all(geo[a, b] >= sep for a in goals for b in goals if a != b)
            kept += len(out)
            if n == 10 ** 6:
                ok = _r2r_ok(ctx, d)
                for s in set(np.nonzero(ctx.navgraph.vp_mask)[0]) - set(groups):
                    free = [j for j in np.nonzero(ok[s])[0] if (min(s, j), max(s, j)) not in excl]
                    assert not any(all(geo[a, b] >= sep for a, b in itertools.combinations(c, 2))
                                   for c in itertools.combinations(free, k)), (ctx.seed, s)
    assert kept > 0


def _r2r_ok(ctx, d):
    m = ctx.navgraph.vp_mask
    geo = ctx.navgraph.vp_geodesic
    return ((ctx.hops >= d.r2r_min_hops) & (ctx.hops <= d.r2r_max_hops) & m[:, None] & m[None]
            & (geo >= d.r2r_min_geodesic) & (geo <= d.r2r_max_geodesic))


@pytest.mark.parametrize("k,sep", [(2, 0.0), (3, 0.0), (2, 3.0)])
def test_goals_per_start(ctxs, k, sep):
    """k distinct goals per start, one start heading per start, every unordered pair once, the goals of a start
    at least data.goal_separation apart (geodesic); a start with fewer goals had no other usable goal that far
    from its goals (checked where the sampler could take every pair: n unbounded)."""
    d = dataclasses.replace(CFG.data, r2r_goals_per_start=k, rxr_goals_per_start=k, goal_separation=sep)
    full = 0
    for ctx in ctxs:
        geo = ctx.navgraph.vp_geodesic
        for fn, n in ((E.sample_r2r, 6), (E.sample_rxr, 4), (E.sample_r2r, 10 ** 6)):
            before = {(0, 5)}
            excl = set(before)
            out = fn(ctx, d, np.random.default_rng([1, ctx.seed]), n, excl)
            assert len(out) <= n
            pairs = [(min(p.path[0], p.path[-1]), max(p.path[0], p.path[-1])) for p in out]
            assert len(set(pairs)) == len(pairs) and before.isdisjoint(pairs) and excl == before | set(pairs)
            groups = {}
            for p in out:
                groups.setdefault(p.path[0], []).append(p)
            for start, g in groups.items():
                goals = [p.path[-1] for p in g]
                assert len(set(goals)) == len(goals) <= k and len({p.start_yaw for p in g}) == 1
                assert all(geo[a, b] >= sep for a in goals for b in goals if a != b)
                full += len(goals) == k
            if n == 10 ** 6:           # every pair was open to the sampler: short groups are the house's limit
                ok = _r2r_ok(ctx, d)
                used = {s: {(min(s, p.path[-1]), max(s, p.path[-1])) for p in g} for s, g in groups.items()}
                for s, g in groups.items():
                    if len(g) < k:
                        others = set().union(*(u for t, u in used.items() if t != s))
                        free = {j for j in np.nonzero(ok[s])[0] if (min(s, j), max(s, j)) not in others | before}
                        goals = {p.path[-1] for p in g}
                        assert goals <= free
                        assert all(any(geo[j, a] < sep for a in goals) for j in free - goals)
    assert full >= (3 if sep == 0 else 1) * len(ctxs)
    assert E.goals_apart(ctxs[0].navgraph.vp_geodesic, 0.0) is None      # 0: no rule (the sampling without it)
