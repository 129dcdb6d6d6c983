"""Episodes of the three task families over generated houses, and the split assignment.

Families (VLN-CE episode format, `episodes_io`):
- SynR2R-CE: shortest viewpoint paths of `r2r_min_hops..r2r_max_hops` hops and `r2r_min_geodesic..
  r2r_max_geodesic` metres, step-by-step instructions (`instructions.r2r_instruction`). Paths come in groups of
  `r2r_goals_per_start` goals sharing one start pose (SynRxR-CE: `rxr_goals_per_start`), so the start and the
  house do not give the goal away: only the instruction does.
- SynRxR-CE: not-shortest paths, the shortest path to an intermediate viewpoint and from there to the
  goal (simple: no viewpoint twice; length / geodesic >= `rxr_min_detour`), descriptive instructions.
- SynREVERIE (discrete): a target object named by room, class and support relation; success viewpoints =
  those from which the target is visible (ray tests against the scene geometry, `object_visibility`)
  within `reverie_visible_distance`; the reference path is the shortest path to the nearest success
  viewpoint inside the target's room.

Splits: one house partition for every family, `house_partition`: train houses (splits train and
val_seen: val_seen paths are never train paths in either direction, REVERIE val_seen targets are new
objects), val_unseen houses and test_unseen houses, so no unseen house of any family is a train house.

Randomness: every draw comes from `np.random.default_rng([seed, house, family, split, ...])`, so the
episodes of a house are a pure function of the config seed and the house id.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import episodes_io as eio
from . import instructions as ins
from .scene_types import GEOM_BOX, GEOM_CAPSULE, GEOM_ELLIPSOID, GEOM_SPHERE, Scene
from .scenes import yaw_of_quat

__all__ = ["FAMILIES", "SPLITS", "house_id", "house_partition", "first_hit", "object_visibility",
           "footprint_distance", "all_pairs_paths", "extract_path", "HouseContext",
           "house_context", "PathSample", "sample_r2r", "sample_rxr", "sample_reverie", "make_episode",
           "house_episodes", "instruction_for", "MAX_VIS_RANGE"]

FAMILIES = ("SynR2R-CE", "SynRxR-CE", "SynREVERIE")
SPLITS = ("train", "val_seen", "val_unseen", "test_unseen")
MAX_VIS_RANGE = 10.0       # line-of-sight tests beyond this (the depth sensor's range) count as not visible
REVERIE_GOAL_RADIUS = 0.25  # discrete agents stand exactly on viewpoints; viewpoints are >= ~1 m apart
_RAY_EPS = 1e-4


def house_id(seed: int) -> str:
    """scene_id of a generated house: its mesh 'houses/000123.glb', relative to the dataset folder (as VLN-CE's
    scene_id is a .glb path relative to its scenes folder; envs_mjx.dataset writes the mesh, y-up)."""
    return f"houses/{int(seed):06d}.glb"


def house_partition(seeds: list[int], n_train: int, n_val_unseen: int, n_test_unseen: int) -> dict[str, list[int]]:
    """Disjoint house lists {'train', 'val_unseen', 'test_unseen'} in the order of `seeds` (train houses also
    serve val_seen)."""
    need = n_train + n_val_unseen + n_test_unseen
    if len(seeds) < need:
        raise ValueError(f"seeds: need {need} houses, got {len(seeds)}")
    return {"train": list(seeds[:n_train]), "val_unseen": list(seeds[n_train:n_train + n_val_unseen]),
            "test_unseen": list(seeds[n_train + n_val_unseen:need])}


# ------------------------------------------------------------------------------------------ rays
def _ray_t(scene: Scene, o: np.ndarray, d: np.ndarray, geoms: np.ndarray) -> np.ndarray:
    """(R, g) distance along unit rays o + t d (R, 3) to each geom of `geoms` (g,), inf on a miss (t >= 0)."""
    gt = scene.geom_type[geoms]
    pos, size = scene.geom_pos[geoms], scene.geom_size[geoms]
    yaw = yaw_of_quat(scene.geom_quat[geoms])
    c, s = np.cos(yaw)[None], np.sin(yaw)[None]
    rel = o[:, None, :] - pos[None]                                    # (R, g, 3) geom-local (yaw-only frames)
    p = np.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1], rel[..., 2]], -1)
    dz = np.broadcast_to(d[:, None, 2], p.shape[:2])
    q = np.stack([c * d[:, None, 0] + s * d[:, None, 1], -s * d[:, None, 0] + c * d[:, None, 1], dz], -1)
    out = np.full(p.shape[:2], np.inf)

    def first_root(a, b, cc):
        """Smallest t >= 0 of a t^2 + 2 b t + cc = 0 (a > 0)."""
        disc = b * b - a * cc
        ok = disc >= 0
        sq = np.sqrt(np.where(ok, disc, 0.0))
        t0, t1 = (-b - sq) / a, (-b + sq) / a
        t = np.where(t0 >= 0, t0, t1)
        return np.where(ok & (t >= 0), t, np.inf), np.where(ok, t0, np.inf), np.where(ok, t1, np.inf)

    box = gt == GEOM_BOX
    if box.any():
        P, Q, h = p[:, box], q[:, box], size[box][None]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / Q
            t1, t2 = (-h - P) * inv, (h - P) * inv
        par = np.abs(Q) < 1e-12                                         # ray parallel to a slab
        inside = np.abs(P) <= h
        lo = np.where(par, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
        hi = np.where(par, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
        tmin, tmax = lo.max(-1), hi.min(-1)
        hit = (tmax >= np.maximum(tmin, 0.0)) & np.isfinite(tmax)
        out[:, box] = np.where(hit, np.where(tmin >= 0, tmin, tmax), np.inf)
    sph = gt == GEOM_SPHERE
    if sph.any():
        P, Q, r = p[:, sph], q[:, sph], size[sph, 0][None]
        out[:, sph] = first_root((Q * Q).sum(-1), (P * Q).sum(-1), (P * P).sum(-1) - r * r)[0]
    ell = gt == GEOM_ELLIPSOID
    if ell.any():
        P, Q = p[:, ell] / size[ell][None], q[:, ell] / size[ell][None]
        out[:, ell] = first_root((Q * Q).sum(-1), (P * Q).sum(-1), (P * P).sum(-1) - 1.0)[0]
    cap = gt == GEOM_CAPSULE
    if cap.any():
        P, Q = p[:, cap], q[:, cap]
        r, hl = size[cap, 0][None], size[cap, 1][None]
        a = Q[..., 0] ** 2 + Q[..., 1] ** 2
        best = np.full(P.shape[:2], np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            _, t0, t1 = first_root(np.where(a > 1e-12, a, 1.0), (P[..., :2] * Q[..., :2]).sum(-1),
                                   (P[..., :2] ** 2).sum(-1) - r * r)
        for t in (t0, t1):                                              # the cylinder side, clipped to |z| <= hl
            z = P[..., 2] + t * Q[..., 2]
            ok = (a > 1e-12) & np.isfinite(t) & (t >= 0) & (np.abs(z) <= hl)
            best = np.where(ok, np.minimum(best, t), best)
        for sgn in (-1.0, 1.0):                                         # the end caps
            Pc = P - np.stack([np.zeros_like(hl), np.zeros_like(hl), sgn * hl], -1)
            t = first_root((Q * Q).sum(-1), (Pc * Q).sum(-1), (Pc * Pc).sum(-1) - r * r)[0]
            best = np.minimum(best, t)
        out[:, cap] = best
    return out


def first_hit(scene: Scene, origins, directions, chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
    """(dist (R,), geom slot (R,)) of the first used geom hit by rays origins + t * unit(directions) (R, 3);
    -1 / -1 on a miss (the `mjx.ray` / `mujoco.mj_ray` convention, distances in metres)."""
    o = np.asarray(origins, np.float64).reshape(-1, 3)
    d = np.asarray(directions, np.float64).reshape(-1, 3)
    d = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)
    geoms = np.nonzero(scene.geom_mask)[0]
    dist = np.full(len(o), -1.0)
    gid = np.full(len(o), -1, np.int64)
    for i in range(0, len(o), chunk):
        t = _ray_t(scene, o[i:i + chunk], d[i:i + chunk], geoms)
        k = np.argmin(t, axis=1)
        tk = t[np.arange(len(k)), k]
        hit = np.isfinite(tk)
        dist[i:i + chunk] = np.where(hit, tk, -1.0)
        gid[i:i + chunk] = np.where(hit, geoms[k], -1)
    return dist, gid


def _sample_points(o) -> np.ndarray:
    """(7, 3) points an observer may see of an object: centre, top centre and four inset top corners."""
    cx, cy, cz = o.center
    hx, hy, hz = o.size[0] / 2, o.size[1] / 2, o.size[2] / 2
    top = cz + hz - min(0.02, 0.25 * hz)
    c, s = math.cos(o.yaw), math.sin(o.yaw)
    pts = [(cx, cy, cz), (cx, cy, top)]
    for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
        lx, ly = 0.6 * sx * hx, 0.6 * sy * hy
        pts.append((cx + c * lx - s * ly, cy + s * lx + c * ly, top))
    return np.array(pts)


def footprint_distance(o, xy) -> np.ndarray:
    """Horizontal distance from points xy (..., 2) to an object's footprint rectangle (0 inside)."""
    xy = np.asarray(xy, np.float64)
    dx, dy = xy[..., 0] - o.center[0], xy[..., 1] - o.center[1]
    c, s = math.cos(o.yaw), math.sin(o.yaw)
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    return np.hypot(np.maximum(np.abs(lx) - o.size[0] / 2, 0.0), np.maximum(np.abs(ly) - o.size[1] / 2, 0.0))


def object_visibility(scene: Scene, viewpoints: np.ndarray, vp_mask: np.ndarray, camera_height: float,
                      max_range: float = MAX_VIS_RANGE) -> tuple[np.ndarray, np.ndarray]:
    """(visible (V, O) bool, distance (V, O) float32) for viewpoints (V, 2) and the scene's objects.

    visible: some sample point of the object (centre, top centre, inset top corners) is in line of sight
    of a camera at `camera_height` above the viewpoint, within max_range, no other geom in between (the
    object's own geoms are transparent to its own rays). distance: horizontal distance from the
    viewpoint to the object's footprint. Padded viewpoints (vp_mask False) see nothing.
    """
    V, O = len(viewpoints), len(scene.objects)
    visible = np.zeros((V, O), bool)
    distance = np.full((V, O), np.inf, np.float32)
    if O == 0:
        return visible, distance
    vps = np.nonzero(vp_mask)[0]
    pts = np.stack([_sample_points(o) for o in scene.objects])          # (O, 7, 3)
    n_pts = pts.shape[1]
    geoms = np.nonzero(scene.geom_mask)[0]
    owner = scene.geom_object[geoms]
    for v in vps:
        cam = np.array([viewpoints[v, 0], viewpoints[v, 1], camera_height], np.float64)
        tgt = pts.reshape(-1, 3)
        vec = tgt - cam
        L = np.linalg.norm(vec, axis=-1)
        d = vec / np.maximum(L, 1e-9)[:, None]
        t = _ray_t(scene, np.broadcast_to(cam, tgt.shape), d, geoms)  # (O*7, g)
        own = owner[None, :] == np.repeat(np.arange(O), n_pts)[:, None]
        blocked = ((t < L[:, None] - _RAY_EPS) & ~own).any(-1)
        ok = (~blocked & (L <= max_range)).reshape(O, n_pts).any(-1)
        visible[v] = ok
        distance[v] = [footprint_distance(o, viewpoints[v]) for o in scene.objects]
    return visible, distance


# ----------------------------------------------------------------------------------------- graph
def all_pairs_paths(viewpoints: np.ndarray, adjacency: np.ndarray, vp_mask: np.ndarray):
    """Floyd-Warshall over Euclidean edge lengths -> (dist (V, V), next hop (V, V) int, -1 if unreachable)."""
    V = len(viewpoints)
    xy = np.asarray(viewpoints, np.float64)
    w = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    A = adjacency & vp_mask[:, None] & vp_mask[None]
    D = np.where(A, w, np.inf)
    np.fill_diagonal(D, np.where(vp_mask, 0.0, np.inf))
    nxt = np.where(A, np.arange(V)[None, :], -1)
    nxt[np.arange(V), np.arange(V)] = np.where(vp_mask, np.arange(V), -1)
    for k in range(V):
        if not vp_mask[k]:
            continue
        cand = D[:, k:k + 1] + D[k:k + 1, :]
        better = cand < D - 1e-9
        D = np.where(better, cand, D)
        nxt = np.where(better, nxt[:, k:k + 1], nxt)
    return D, nxt


def extract_path(nxt: np.ndarray, i: int, j: int) -> list[int]:
    """Viewpoint indices i -> j from an `all_pairs_paths` next-hop table."""
    if nxt[i, j] < 0:
        raise ValueError(f"viewpoint {j} is not reachable from {i}")
    path = [int(i)]
    while path[-1] != j:
        path.append(int(nxt[path[-1], j]))
        if len(path) > len(nxt) + 1:
            raise RuntimeError("next-hop table has a cycle")
    return path


def _gt_actions(navgraph, xy: np.ndarray, start_yaw: float, agent_cfg) -> dict:
    """Ground-truth low-level actions along a viewpoint path: `expert.reference_actions` (the environment's
    action semantics, detours around inflated obstacles)."""
    from .expert import reference_actions      # imported here: expert pulls in the MJX environment

    return reference_actions(navgraph, xy, agent_cfg, start_yaw=start_yaw)


# ------------------------------------------------------------------------------------ per house
@dataclass
class HouseContext:
    """A house with what episode sampling needs: the scene, its navigation graph, all-pairs viewpoint paths
    (graph distance `graph_dist`, next hops `nxt`, hop counts `hops`) and object visibility."""
    seed: int
    scene: Scene
    navgraph: object
    graph_dist: np.ndarray
    nxt: np.ndarray
    hops: np.ndarray
    visible: np.ndarray
    distance: np.ndarray
    extras: dict = field(default_factory=dict)


def house_context(scene: Scene, navgraph, camera_height: float) -> HouseContext:
    D, nxt = all_pairs_paths(navgraph.viewpoints, navgraph.adjacency, navgraph.vp_mask)
    V = len(D)
    hops = np.full((V, V), -1, np.int32)
    for i in np.nonzero(navgraph.vp_mask)[0]:
        for j in np.nonzero(navgraph.vp_mask)[0]:
            if nxt[i, j] >= 0:
                hops[i, j] = len(extract_path(nxt, i, j)) - 1
    vis, dist = object_visibility(scene, navgraph.viewpoints, navgraph.vp_mask, camera_height)
    return HouseContext(scene.seed, scene, navgraph, D, nxt, hops, vis, dist)


@dataclass
class PathSample:
    """One sampled path: viewpoint indices, the start heading and (REVERIE) the target and goal viewpoints."""
    path: list[int]
    start_yaw: float
    target: int = -1
    neighbour: int | None = None
    success: list[int] = field(default_factory=list)


def _pair_key(i: int, j: int) -> tuple[int, int]:
    return (min(i, j), max(i, j))


def _grouped_by_start(candidates, k: int, n: int, rng: np.random.Generator, exclude: set,
                      apart=None, at_least: int = 1) -> list[PathSample]:
    """Up to n paths from `candidates`, an iterable of (start, goal, path()) in random order (path() -> viewpoint
    list, or None when the candidate is not usable), in groups of k distinct goals per start that share one start
    heading (data.r2r_goals_per_start): the same start pose leads to k goals and only the instruction tells them
    apart. Unordered start-goal pairs in `exclude` are skipped and the chosen ones added to it. apart(a, b) ->
    bool (None: always True): whether goals a and b are far enough apart to share a start; a candidate whose goal
    is not apart from every goal of its start's pending group is skipped.

    Greedy, one pass: a candidate joins its start's pending group (its pair held, so no other start takes it);
    a group is committed when it reaches k goals (or the paths still wanted), its heading drawn then, and its start
    takes no further goals (k > 1: one start pose, one group). Pending groups left at the end (starts with fewer
    than k usable goals: "where the house allows") are committed largest first, so the path count stays n where
    the house has n pairs. k = 1 commits every candidate at once and closes no start, which is the earlier
    sampling draw for draw (the same rng calls in the same order). at_least > 1 (data.min_goals_per_start):
    `_full_groups_by_start` instead."""
    if at_least > 1:
        return _full_groups_by_start(candidates, k, n, rng, exclude, apart, at_least)
    out: list[PathSample] = []
    pending: dict[int, list[list[int]]] = {}
    held: set = set()
    closed: set = set()

    def commit(start, paths):
        paths = paths[:n - len(out)]
        yaw = float(rng.uniform(-math.pi, math.pi))
        for path in paths:
            exclude.add(_pair_key(path[0], path[-1]))
            out.append(PathSample(path, yaw))
        if k > 1:
            closed.add(start)

    for i, j, make in candidates:
        if len(out) >= n:
            break
        key = _pair_key(i, j)
        if key in exclude or key in held or i in closed:
            continue
        group = pending.get(int(i), [])
        if apart is not None and not all(apart(p[-1], int(j)) for p in group):
            continue
        path = make()
        if path is None:
            continue
        pending[int(i)] = group
        group.append(path)
        held.add(key)
        if len(group) >= min(k, n - len(out)):
            del pending[int(i)]
            held -= {_pair_key(p[0], p[-1]) for p in group}
            commit(int(i), group)
    for start in sorted(pending, key=lambda s: -len(pending[s])):   # dicts keep first-seen order for ties
        if len(out) >= n:
            break
        commit(start, pending[start])
    return out


def _full_groups_by_start(candidates, k: int, n: int, rng: np.random.Generator, exclude: set, apart,
                          at_least: int, budget: int = 4000) -> list[PathSample]:
    """`_grouped_by_start` where no start keeps fewer than at_least goals (data.min_goals_per_start > 1): a start
    the house cannot give that many goals, pairwise apart, is dropped instead, so that with the goals twice the
    success radius apart a language-blind walker succeeds on at most 1 / at_least of the episodes. The starts in
    the order the shuffled candidates first name them; for each, a depth-first search over its candidates (in
    drawn order, at most `budget` nodes) for min(k, paths still wanted) distinct goals, pairwise apart, whose
    pairs are not in `exclude`, else the largest set found of at least at_least goals. A search rather than the
    greedy pass, whose pending pairs of goals often leave no room for a third: in the first 12 houses of
    `small-graph` (5-8 rooms, 3 goals 6 m apart, 9 paths wanted per house) the greedy pass with the minimum would
    keep 60 paths, the search keeps 78 (103 with starts of fewer goals; 3 of the houses have no start with 3
    such goals)."""
    by_start: dict[int, list] = {}
    for i, j, make in candidates:
        by_start.setdefault(int(i), []).append((int(j), make))
    out: list[PathSample] = []
    for start, cands in by_start.items():
        want = min(k, n - len(out))
        if want < at_least:
            break
        group = _goal_search(start, cands, want, at_least, exclude, apart, budget)
        if group:
            yaw = float(rng.uniform(-math.pi, math.pi))
            for path in group:
                exclude.add(_pair_key(path[0], path[-1]))
                out.append(PathSample(path, yaw))
    return out


def _goal_search(start: int, cands: list, want: int, at_least: int, exclude: set, apart, budget: int) -> list:
    """[path] of `want` distinct goals of one start, pairwise apart (apart(a, b); None: always), pairs not in
    `exclude`, found depth-first over cands ([(goal, path())] in drawn order; path() -> list or None, called
    once per candidate) within `budget` nodes; else the largest set found if it holds >= at_least, else []."""
    paths: dict[int, list | None] = {}
    best: list = []
    nodes = 0

    def usable(idx):
        if idx not in paths:
            paths[idx] = cands[idx][1]()
        return paths[idx] is not None

    def dfs(first: int, chosen: list) -> bool:
        nonlocal best, nodes
        if len(chosen) > len(best):
            best = list(chosen)
        if len(chosen) == want:
            return True
        for idx in range(first, len(cands)):
            nodes += 1
            if nodes > budget:
                return False
            j = cands[idx][0]
            if (_pair_key(start, j) in exclude or any(j == cands[c][0] for c in chosen)
                    or (apart is not None and not all(apart(cands[c][0], j) for c in chosen)) or not usable(idx)):
                continue
            if dfs(idx + 1, chosen + [idx]) or nodes > budget:
                return len(best) == want
        return False

    dfs(0, [])
    return [paths[c] for c in best] if len(best) >= at_least else []


def goals_apart(geodesic: np.ndarray, separation: float):
    """apart(a, b) for `_grouped_by_start`: viewpoints a, b at least `separation` metres apart along the floor
    (geodesic (V, V)); None where separation <= 0 (every pair)."""
    if separation <= 0:
        return None
    return lambda a, b: bool(geodesic[a, b] >= separation)


def sample_r2r(ctx: HouseContext, cfg, rng: np.random.Generator, n: int, exclude: set) -> list[PathSample]:
    """Up to n shortest paths with hop count and geodesic in the configured ranges, `r2r_goals_per_start` goals
    per start (`_grouped_by_start`); unordered start-goal pairs in `exclude` are skipped and the chosen ones added
    to it."""
    g = ctx.navgraph
    m = g.vp_mask
    ok = (ctx.hops >= cfg.r2r_min_hops) & (ctx.hops <= cfg.r2r_max_hops) & m[:, None] & m[None]
    geo = g.vp_geodesic
    ok &= (geo >= cfg.r2r_min_geodesic) & (geo <= cfg.r2r_max_geodesic)
    pairs = np.argwhere(ok)
    rng.shuffle(pairs)
    cands = ((int(i), int(j), lambda i=i, j=j: extract_path(ctx.nxt, int(i), int(j))) for i, j in pairs)
    return _grouped_by_start(cands, int(getattr(cfg, "r2r_goals_per_start", 1)), n, rng, exclude,
                             goals_apart(geo, float(getattr(cfg, "goal_separation", 0.0))),
                             int(getattr(cfg, "min_goals_per_start", 1)))


def sample_rxr(ctx: HouseContext, cfg, rng: np.random.Generator, n: int, exclude: set) -> list[PathSample]:
    """Up to n simple paths start -> intermediate -> goal (each leg shortest) with length in
    [rxr_min_length, rxr_max_length], length / geodesic >= rxr_min_detour and at most rxr_max_hops hops,
    `rxr_goals_per_start` goals per start (`_grouped_by_start`)."""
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

    def make(i, c, j):
        path = extract_path(ctx.nxt, i, c) + extract_path(ctx.nxt, c, j)[1:]
        return path if len(set(path)) == len(path) else None

    cands = ((int(s[q]), int(e[q]), lambda q=q: make(int(s[q]), int(mid[q]), int(e[q]))) for q in idx)
    return _grouped_by_start(cands, int(getattr(cfg, "rxr_goals_per_start", 1)), n, rng, exclude,
                             goals_apart(g.vp_geodesic, float(getattr(cfg, "goal_separation", 0.0))),
                             int(getattr(cfg, "min_goals_per_start", 1)))


def _reverie_candidates(ctx: HouseContext, cfg) -> list[tuple[int, int | None, list[int], list[int]]]:
    """[(target, neighbour or None, success viewpoints, end viewpoints)] of objects with a unique expression."""
    scene, g = ctx.scene, ctx.navgraph
    vis_ok = ctx.visible & (ctx.distance <= cfg.reverie_visible_distance)
    vp_room = np.array([ins.room_at(scene, p) if m else -1 for p, m in zip(g.viewpoints, g.vp_mask)])
    near = ctx.visible & (ctx.distance <= ins.LANDMARK_RANGE)
    exprs, cands = {}, []
    for o in scene.objects:
        nb = None
        if o.parent < 0:
            best = None
            for q in scene.objects:
                if q.object_id == o.object_id or q.parent >= 0 or q.room != o.room or q.cls in (o.cls, "rug"):
                    continue
                dd = float(footprint_distance(q, np.array(o.center[:2])))
                if dd <= 1.2 and (best is None or dd < best[0]):
                    best = (dd, q.object_id)
            nb = None if best is None else best[1]
        key = ins.reverie_expression(scene, o.object_id, nb)
        exprs[key] = exprs.get(key, 0) + 1
        success = [int(v) for v in np.nonzero(vis_ok[:, o.object_id])[0]]
        ends = [v for v in success if vp_room[v] == o.room and (nb is None or near[v, nb])]
        cands.append((o.object_id, nb, success, ends, key))
    return [(t, nb, s, e) for t, nb, s, e, key in cands
            if e and exprs[key] == 1 and scene.objects[t].cls != "rug"]


def sample_reverie(ctx: HouseContext, cfg, rng: np.random.Generator, n_targets: int, exclude: set) -> list[PathSample]:
    """Up to n_targets new target objects (ids in `exclude` are skipped), `reverie_starts_per_target` starts
    each: a viewpoint that does not see the target, shortest path of reverie_min..max_hops hops to the
    nearest end viewpoint (sees the target, inside its room)."""
    cands = _reverie_candidates(ctx, cfg)
    # small objects on furniture first (REVERIE's typical targets), in random order within each group
    order = rng.permutation(len(cands))
    order = sorted(order, key=lambda k: ctx.scene.objects[cands[k][0]].parent < 0)
    out = []
    geo = ctx.navgraph.vp_geodesic
    n_done = 0
    for k in order:
        if n_done >= n_targets:
            break
        target, nb, success, ends = cands[k]
        if target in exclude:
            continue
        starts = []
        for v in rng.permutation(np.nonzero(ctx.navgraph.vp_mask)[0]):
            if v in success:
                continue
            end = min(ends, key=lambda e: geo[v, e])
            h = ctx.hops[v, end]
            if cfg.reverie_min_hops <= h <= cfg.reverie_max_hops:
                starts.append((int(v), int(end)))
            if len(starts) >= cfg.reverie_starts_per_target:
                break
        if not starts:
            continue
        exclude.add(target)
        n_done += 1
        for v, end in starts:
            out.append(PathSample(extract_path(ctx.nxt, v, end), float(rng.uniform(-math.pi, math.pi)),
                                  target=target, neighbour=nb, success=success))
    return out


# -------------------------------------------------------------------------------------- episodes
def _hab(xy) -> list[float]:
    return eio.world_to_habitat((float(xy[0]), float(xy[1]), 0.0))


def make_episode(ctx: HouseContext, family: str, sample: PathSample, text: str, episode_id: int,
                 trajectory_id: int, agent_cfg) -> tuple[eio.Episode, dict]:
    """(VLN-CE Episode, gt record) for a sampled path and its instruction text (tokens are filled later, once
    the split's vocabulary is known)."""
    g = ctx.navgraph
    xy = g.viewpoints[np.asarray(sample.path)].astype(np.float64)
    start, goal = sample.path[0], sample.path[-1]
    extra_info = {"house_seed": int(ctx.seed), "family": family, "path_length": float(
        np.linalg.norm(np.diff(xy, axis=0), axis=1).sum()), "reference_viewpoints": [int(v) for v in sample.path]}
    if family == "SynREVERIE":
        o = ctx.scene.objects[sample.target]
        goals = [{"position": _hab(xy[-1]), "radius": REVERIE_GOAL_RADIUS}]
        goals += [{"position": _hab(g.viewpoints[v]), "radius": REVERIE_GOAL_RADIUS} for v in sample.success
                  if v != goal]
        extra = {"target_object_id": int(sample.target), "target_class": o.cls,
                 "success_viewpoints": [int(v) for v in sample.success],
                 "relation_object_id": int(o.parent if o.parent >= 0 else
                                           (sample.neighbour if sample.neighbour is not None else -1))}
        geodesic = float(min(g.vp_geodesic[start, v] for v in sample.success))
    else:
        goals = [{"position": _hab(xy[-1]), "radius": 3.0}]
        extra = {}
        geodesic = float(g.vp_geodesic[start, goal])
    extra["info"] = extra_info
    ep = eio.Episode(episode_id=episode_id, trajectory_id=int(trajectory_id), scene_id=house_id(ctx.seed),
                     start_position=tuple(_hab(xy[0])), start_rotation=tuple(eio.yaw_to_habitat_quat(sample.start_yaw)),
                     geodesic_distance=geodesic, goals=goals, reference_path=[tuple(_hab(p)) for p in xy],
                     instruction_text=text, instruction_tokens=[], extra=extra)
    ref = _gt_actions(g, xy, sample.start_yaw, agent_cfg)
    gt = {"locations": [_hab(p) for p in ref["locations"]], "forward_steps": ref["forward_steps"],
          "actions": ref["actions"]}
    return ep, gt


_FAMILY_INDEX = {f: i for i, f in enumerate(FAMILIES)}
_SPLIT_INDEX = {s: i for i, s in enumerate(SPLITS)}


def _counts(cfg, family: str, split: str) -> tuple[int, int]:
    """(paths or targets per house, instructions per path) of a family and split."""
    if family == "SynR2R-CE":
        n = {"train": cfg.r2r_paths_train, "val_seen": cfg.r2r_paths_val_seen}.get(split, cfg.r2r_paths_unseen)
        return n, cfg.r2r_instructions_per_path
    if family == "SynRxR-CE":
        n = {"train": cfg.rxr_paths_train, "val_seen": cfg.rxr_paths_val_seen}.get(split, cfg.rxr_paths_unseen)
        return n, cfg.rxr_instructions_per_path
    n = {"train": cfg.reverie_targets_train,
         "val_seen": cfg.reverie_targets_val_seen}.get(split, cfg.reverie_targets_unseen)
    return n, 1


def house_episodes(ctx: HouseContext, family: str, splits: tuple[str, ...], data_cfg) -> dict[str, list]:
    """{split: [(PathSample, instruction text, path index)]} of one house for one family, drawn from
    data_cfg.episode_seed. `splits` is ('train', 'val_seen') for a train house (val_seen drawn after train, never
    reusing its paths or targets) or a single unseen split."""
    if family not in FAMILIES:
        raise ValueError(f"family = {family!r}: expected one of {FAMILIES}")
    seed = data_cfg.episode_seed
    exclude: set = set()
    out = {}
    for split in splits:
        if split not in SPLITS:
            raise ValueError(f"split = {split!r}: expected one of {SPLITS}")
        rng = np.random.default_rng([int(seed), int(ctx.seed), _FAMILY_INDEX[family], _SPLIT_INDEX[split]])
        n, per = _counts(data_cfg, family, split)
        sampler = {"SynR2R-CE": sample_r2r, "SynRxR-CE": sample_rxr, "SynREVERIE": sample_reverie}[family]
        samples = sampler(ctx, data_cfg, rng, n, exclude)
        items = []
        for p_idx, smp in enumerate(samples):
            for i_idx in range(per):
                irng = np.random.default_rng([int(seed), int(ctx.seed), _FAMILY_INDEX[family], _SPLIT_INDEX[split],
                                              p_idx, i_idx, 1])
                items.append((smp, instruction_for(ctx, family, smp, irng), p_idx))
        out[split] = items
    return out


def instruction_for(ctx: HouseContext, family: str, smp: PathSample, rng: np.random.Generator) -> str:
    if family == "SynREVERIE":
        return ins.reverie_instruction(ctx.scene, smp.target, smp.neighbour, rng)
    facts = ins.path_facts(ctx.scene, ctx.navgraph.viewpoints, ctx.visible, ctx.distance, smp.path, smp.start_yaw)
    fn = ins.r2r_instruction if family == "SynR2R-CE" else ins.rxr_instruction
    return fn(ctx.scene, facts, ctx.distance, rng)
