"""Occupancy grid, navigation graph and geodesic distances of a generated house.

Grid convention: `occ[iy, ix]` is the cell whose centre is `origin + (ix, iy) * resolution` (x along
columns, y along rows, world frame, z up). Geodesic distances are shortest paths on the 8-connected
grid graph of free cells (edge length `resolution` for the 4 axis neighbours and `sqrt(2) *
resolution` for diagonals); they are computed once per scene on the host (numpy only: scipy is a
test-time dependency) and looked up inside jit with `geodesic_lookup`.

Obstacles are the footprints of geoms that the agent's body can hit: bottom below `agent_height`
and top above `TRAVERSABLE_TOP` (floors, rugs, door lintels and ceilings are not obstacles). A cell is
blocked when its centre is within `agent_radius` of an obstacle footprint (exact Euclidean distance,
oriented boxes with their yaw, discs for spheres and upright capsules, bounding rectangles for
ellipsoids) or outside every room.
"""
from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import cv2
import jax.numpy as jnp
import numpy as np

from .scene_types import Scene
from .scenes import geom_footprint, geom_z_extent, yaw_of_quat

__all__ = ["NavGraph", "TRAVERSABLE_TOP", "build_occupancy", "build_navgraph", "distance_field", "distance_fields",
           "geodesic_lookup", "shortest_viewpoint_path", "path_length", "grid_path", "world_to_cell", "cell_centres"]

TRAVERSABLE_TOP = 0.05     # anything whose top is below this (floor, rugs) can be driven over
_SQRT2 = math.sqrt(2.0)
_BIG = 1.0e6               # segment offset of the row sweeps (cell units; real distances are << this)
_TOL = 1.0e-6              # row-sweep improvements below this (cells) are rounding noise of the offset
_VP_CLEARANCE = 0.2        # viewpoints prefer cells this much farther from obstacles than the radius
_LLOYD_ITERS = 5
_COVER = 0.8


@dataclass
class NavGraph:
    """Viewpoint graph over one house, padded to `SceneConfig.max_viewpoints` (V) with `vp_mask`.

    viewpoints (V, 2) float32 world xy (cell centres), vp_mask (V,) bool, vp_room (V,) int32 (-1 pad),
    adjacency (V, V) bool (symmetric, False on the diagonal and on padding), vp_geodesic (V, V) float32
    grid-geodesic metres (inf on padding), occupancy (Hg, Wg) bool True = blocked, origin (2,) world xy
    of cell (0, 0)'s centre, resolution (m per cell), agent_radius (m) the occupancy was inflated by,
    vp_door (V,) int32 index into scene.extras['doors'] of a doorway viewpoint, else -1.
    """
    viewpoints: np.ndarray
    vp_mask: np.ndarray
    vp_room: np.ndarray
    adjacency: np.ndarray
    vp_geodesic: np.ndarray
    occupancy: np.ndarray
    origin: np.ndarray
    resolution: float
    agent_radius: float
    vp_door: np.ndarray | None = None
    agent_height: float = 1.5

    @property
    def num_viewpoints(self) -> int:
        return int(self.vp_mask.sum())


# ----------------------------------------------------------------------------------------------
# grid
# ----------------------------------------------------------------------------------------------
def _grid_frame(scene: Scene, resolution: float) -> tuple[np.ndarray, tuple[int, int]]:
    x0, y0, x1, y1 = scene.bounds
    pad = 2 * resolution
    # a quarter-cell offset keeps cell centres off the 5 cm layout lattice (no exact distance ties)
    origin = np.array([x0 - pad + 0.25 * resolution, y0 - pad + 0.25 * resolution])
    W = int(math.ceil((x1 - x0 + 2 * pad) / resolution)) + 1
    H = int(math.ceil((y1 - y0 + 2 * pad) / resolution)) + 1
    return origin, (H, W)


def cell_centres(origin: np.ndarray, shape: tuple[int, int], resolution: float) -> tuple[np.ndarray, np.ndarray]:
    """(Hg, Wg) x and y of every cell centre."""
    H, W = shape
    xs = origin[0] + resolution * np.arange(W)
    ys = origin[1] + resolution * np.arange(H)
    return np.meshgrid(xs, ys)


def world_to_cell(origin: np.ndarray, resolution: float, xy: np.ndarray) -> np.ndarray:
    """(..., 2) world xy -> (..., 2) integer (iy, ix) of the nearest cell centre (unclipped)."""
    g = np.rint((np.asarray(xy, np.float64) - origin) / resolution).astype(np.int64)
    return g[..., ::-1]


def _obstacle_distance(scene: Scene, resolution: float, agent_height: float, cap: float):
    """(Hg, Wg) Euclidean distance from each cell centre to the nearest obstacle footprint, exact below
    `cap` (cells farther than `cap` from everything hold a value >= cap); 0 outside every room."""
    origin, shape = _grid_frame(scene, resolution)
    px, py = cell_centres(origin, shape, resolution)
    dist = np.full(shape, np.inf)
    inside = np.zeros(shape, bool)
    for r in scene.rooms:
        rx0, ry0, rx1, ry1 = r.rect
        inside |= (px >= rx0) & (px <= rx1) & (py >= ry0) & (py <= ry1)
    dist[~inside] = 0.0

    m = scene.geom_mask
    zlo, zhi = geom_z_extent(scene.geom_type, scene.geom_pos, scene.geom_size)
    obstacle = m & (zlo < agent_height) & (zhi > TRAVERSABLE_TOP)
    q = scene.geom_quat[obstacle]
    if np.any(np.abs(q[:, 1:3]) > 1e-6):
        raise ValueError("scene.geom_quat: navgraph footprints need yaw-only rotations (x = y = 0)")
    yaw = yaw_of_quat(q)
    hx, hy, round_ = geom_footprint(scene.geom_type[obstacle], scene.geom_size[obstacle])
    pos = scene.geom_pos[obstacle]
    H, W = shape
    for k in range(len(pos)):
        reach = math.hypot(hx[k], hy[k]) + cap
        c0 = max(int(math.floor((pos[k, 0] - reach - origin[0]) / resolution)), 0)
        c1 = min(int(math.ceil((pos[k, 0] + reach - origin[0]) / resolution)) + 1, W)
        r0 = max(int(math.floor((pos[k, 1] - reach - origin[1]) / resolution)), 0)
        r1 = min(int(math.ceil((pos[k, 1] + reach - origin[1]) / resolution)) + 1, H)
        if c0 >= c1 or r0 >= r1:
            continue
        dx = px[r0:r1, c0:c1] - pos[k, 0]
        dy = py[r0:r1, c0:c1] - pos[k, 1]
        if round_[k]:
            d = np.maximum(np.hypot(dx, dy) - hx[k], 0.0)
        else:
            c, s = math.cos(yaw[k]), math.sin(yaw[k])
            lx, ly = c * dx + s * dy, -s * dx + c * dy
            d = np.hypot(np.maximum(np.abs(lx) - hx[k], 0.0), np.maximum(np.abs(ly) - hy[k], 0.0))
        np.minimum(dist[r0:r1, c0:c1], d, out=dist[r0:r1, c0:c1])
    return dist, origin


def build_occupancy(scene: Scene, resolution: float | None = None, agent_radius: float = 0.1,
                    agent_height: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """(occ (Hg, Wg) bool True = blocked, origin (2,) world xy of cell (0, 0)'s centre)."""
    resolution = scene.cfg.grid_resolution if resolution is None else float(resolution)
    if resolution <= 0:
        raise ValueError(f"resolution = {resolution}: expected > 0 metres")
    if agent_radius < 0:
        raise ValueError(f"agent_radius = {agent_radius}: expected >= 0 metres")
    dist, origin = _obstacle_distance(scene, resolution, agent_height, cap=agent_radius + resolution)
    return dist <= agent_radius, origin


# ----------------------------------------------------------------------------------------------
# geodesic distance fields (host side)
# ----------------------------------------------------------------------------------------------
def _row_pass(vals: np.ndarray, seg: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Left-to-right relaxation d[j] = min_{k<=j, same free run} d[k] + (j - k) on (S, W) rows.

    A running minimum of d[k] - k restricted to runs of free cells: subtracting BIG * run id makes the
    current run win over earlier runs; values still carrying an earlier run's offset are discarded.
    Adding and removing the offset rounds, so only improvements above _TOL are taken (this also makes
    the sweeps reach an exact fixed point).
    """
    off = _BIG * seg
    m = np.minimum.accumulate(vals - idx - off, axis=-1) + idx + off
    m[m >= 0.5 * _BIG] = np.inf
    return np.where(m < vals - _TOL, m, vals)


def _sweep_fields(free: np.ndarray, init: np.ndarray, max_iters: int = 500) -> np.ndarray:
    """Exact 8-connected grid shortest-path distances (cell units) from initial values `init` (S, H, W).

    Label-correcting Gauss-Seidel sweeps: a downward sweep relaxes every row from the row above (three
    neighbours) and then along the row in both directions, an upward sweep mirrors it; the pair repeats
    until nothing changes. Every update is the length of a real path and the fixed point satisfies
    Bellman's equations on every edge, so the result equals Dijkstra's.
    """
    H, W = free.shape
    d = np.where(free[None], init, np.inf).astype(np.float64)
    idx = np.arange(W, dtype=np.float64)
    blocked = ~free
    seg_f = np.cumsum(blocked, axis=1).astype(np.float64)                  # run ids, left to right
    seg_b = np.cumsum(blocked[:, ::-1], axis=1).astype(np.float64)         # run ids, right to left
    rows_free = free.any(axis=1)

    def relax_row(i, prev):
        row = d[:, i]
        if prev is not None:
            cand = prev + 1.0
            np.minimum(cand[:, 1:], prev[:, :-1] + _SQRT2, out=cand[:, 1:])
            np.minimum(cand[:, :-1], prev[:, 1:] + _SQRT2, out=cand[:, :-1])
            row = np.minimum(row, cand)
        row[:, blocked[i]] = np.inf
        row = _row_pass(row, seg_f[i], idx)
        row = _row_pass(row[:, ::-1], seg_b[i], idx)[:, ::-1]
        row[:, blocked[i]] = np.inf
        d[:, i] = row

    for _ in range(max_iters):
        before = d.copy()
        for i in range(H):
            if rows_free[i]:
                relax_row(i, d[:, i - 1] if i > 0 else None)
        for i in range(H - 2, -1, -1):
            if rows_free[i]:
                relax_row(i, d[:, i + 1])
        if np.array_equal(before, d):
            return d
    raise RuntimeError("geodesic sweeps did not converge")


def _goal_init(free: np.ndarray, origin: np.ndarray, resolution: float, goals: np.ndarray) -> np.ndarray:
    """(N, H, W) initial values: free cells within 1.5 cells of a goal hold their Euclidean distance to it
    (cell units); a goal with no free cell nearby is attached to the nearest free cell."""
    H, W = free.shape
    init = np.full((len(goals), H, W), np.inf)
    fy, fx = np.nonzero(free)
    for n, g in enumerate(goals):
        gx, gy = (g - origin) / resolution
        c0, c1 = max(int(math.floor(gx - 1.5)), 0), min(int(math.ceil(gx + 1.5)) + 1, W)
        r0, r1 = max(int(math.floor(gy - 1.5)), 0), min(int(math.ceil(gy + 1.5)) + 1, H)
        hit = False
        for iy in range(r0, r1):
            for ix in range(c0, c1):
                e = math.hypot(ix - gx, iy - gy)
                if free[iy, ix] and e <= 1.5 + 1e-9:
                    init[n, iy, ix] = e
                    hit = True
        if not hit and len(fx):
            k = int(np.argmin((fx - gx) ** 2 + (fy - gy) ** 2))
            init[n, fy[k], fx[k]] = math.hypot(fx[k] - gx, fy[k] - gy)
    return init


def distance_fields(navgraph: NavGraph, goals_xy: np.ndarray) -> np.ndarray:
    """(N, Hg, Wg) float32 geodesic metres from every free cell to each of N goals (N, 2); inf on blocked
    and unreachable cells. Cells within 1.5 cells of a goal start at their straight-line distance."""
    goals = np.asarray(goals_xy, np.float64).reshape(-1, 2)
    free = ~navgraph.occupancy
    init = _goal_init(free, navgraph.origin, navgraph.resolution, goals)
    return (_sweep_fields(free, init) * navgraph.resolution).astype(np.float32)


def distance_field(navgraph: NavGraph, goal_xy) -> np.ndarray:
    """(Hg, Wg) float32 geodesic distance in metres from every free cell to `goal_xy` (2,)."""
    return distance_fields(navgraph, np.asarray(goal_xy, np.float64)[None])[0]


def geodesic_lookup(field, origin, resolution, xy, far: float = 1.0e3):
    """Geodesic distance at continuous positions xy (..., 2) from a field (Hg, Wg); jittable, vmappable.

    Bilinear interpolation over the 4 surrounding cells, renormalised over the finite ones (blocked or
    unreachable cells are inf and ignored). If none of the 4 is finite (the position is deep inside the
    inflated margin of an obstacle), the value is min over the finite cells of the 7 x 7 window around
    the nearest cell of (cell value + straight-line distance to that cell centre); if the window has no
    finite cell either, `far`. Positions outside the grid are clamped onto its border cells.
    """
    field = jnp.asarray(field)
    H, W = field.shape
    xy = jnp.asarray(xy, field.dtype)
    origin = jnp.asarray(origin, field.dtype)
    g = (xy - origin) / resolution
    gx = jnp.clip(g[..., 0], 0.0, W - 1.0)
    gy = jnp.clip(g[..., 1], 0.0, H - 1.0)
    x0 = jnp.clip(jnp.floor(gx).astype(jnp.int32), 0, W - 2)
    y0 = jnp.clip(jnp.floor(gy).astype(jnp.int32), 0, H - 2)
    tx, ty = gx - x0, gy - y0
    vals = jnp.stack([field[y0, x0], field[y0, x0 + 1], field[y0 + 1, x0], field[y0 + 1, x0 + 1]], -1)
    wts = jnp.stack([(1 - tx) * (1 - ty), tx * (1 - ty), (1 - tx) * ty, tx * ty], -1)
    ok = jnp.isfinite(vals) & (wts > 0)
    wsum = jnp.sum(jnp.where(ok, wts, 0.0), -1)
    bil = jnp.sum(jnp.where(ok, wts * jnp.where(ok, vals, 0.0), 0.0), -1) / jnp.maximum(wsum, 1e-12)

    off = jnp.arange(-3, 4)
    cx = jnp.clip(jnp.round(g[..., 0]).astype(jnp.int32), 0, W - 1)
    cy = jnp.clip(jnp.round(g[..., 1]).astype(jnp.int32), 0, H - 1)
    wx = jnp.clip(cx[..., None, None] + off[None, :], 0, W - 1)            # (..., 1, 7)
    wy = jnp.clip(cy[..., None, None] + off[:, None], 0, H - 1)            # (..., 7, 1)
    wv = field[wy, wx]                                                       # (..., 7, 7)
    ex = (wx - g[..., 0, None, None]) * resolution
    ey = (wy - g[..., 1, None, None]) * resolution
    cand = jnp.where(jnp.isfinite(wv), wv + jnp.sqrt(ex ** 2 + ey ** 2), jnp.inf)
    win = jnp.min(cand, axis=(-2, -1))
    fallback = jnp.where(jnp.isfinite(win), win, far)
    return jnp.where(wsum > 1e-6, bil, fallback)


def grid_path(navgraph: NavGraph, field: np.ndarray, start_xy) -> np.ndarray:
    """(N, 2) world xy of cell centres from the cell nearest `start_xy` down the field to its minimum
    (the goal): each step moves to the 8-neighbour on a shortest path. A blocked start begins at the
    nearest reachable cell; empty if nothing is reachable."""
    return _grid_path(field, navgraph.origin, navgraph.resolution, start_xy)


def _grid_path(field, origin, resolution, start_xy) -> np.ndarray:
    free = np.isfinite(field)
    H, W = field.shape
    iy, ix = world_to_cell(origin, resolution, np.asarray(start_xy, np.float64))
    iy, ix = int(np.clip(iy, 0, H - 1)), int(np.clip(ix, 0, W - 1))
    if not free[iy, ix]:
        fy, fx = np.nonzero(free)
        if not len(fx):
            return np.zeros((0, 2))
        k = int(np.argmin((fy - iy) ** 2 + (fx - ix) ** 2))
        iy, ix = int(fy[k]), int(fx[k])
    steps = [(dy, dx, resolution * math.hypot(dy, dx)) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx]
    cells = [(iy, ix)]
    for _ in range(H * W):
        best, nxt = field[iy, ix], None
        for dy, dx, c in steps:
            y, x = iy + dy, ix + dx
            if (0 <= y < H and 0 <= x < W and free[y, x] and field[y, x] < best - 1e-6
                    and field[y, x] + c <= field[iy, ix] + 1e-4):
                best, nxt = field[y, x], (y, x)
        if nxt is None:
            break
        iy, ix = nxt
        cells.append(nxt)
    c = np.array(cells, np.float64)
    return origin + resolution * c[:, ::-1]


# ----------------------------------------------------------------------------------------------
# viewpoint graph
# ----------------------------------------------------------------------------------------------
def _segment_free(free: np.ndarray, origin, resolution, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(P,) whether the digital straight line between the cells of a[p] and b[p] (P, 2) runs through free
    cells only. The line steps one cell along its major axis at a time (DDA), so it is itself a path of
    the 8-connected grid graph: "in straight view" never disagrees with the geodesics."""
    if len(a) == 0:
        return np.zeros(0, bool)
    ca = world_to_cell(origin, resolution, a)
    cb = world_to_cell(origin, resolution, b)
    n = int(np.abs(cb - ca).max()) + 1
    t = np.linspace(0.0, 1.0, max(n, 2))
    steps = np.maximum(np.abs(cb - ca).max(-1), 1)                             # (P,)
    k = np.minimum(np.rint(t[None, :] * steps[:, None]), steps[:, None])      # (P, n) step index per sample
    pts = ca[:, None, :] + np.rint((cb - ca)[:, None, :] * (k / steps[:, None])[..., None]).astype(np.int64)
    H, W = free.shape
    inside = (pts[..., 0] >= 0) & (pts[..., 0] < H) & (pts[..., 1] >= 0) & (pts[..., 1] < W)
    iy, ix = np.clip(pts[..., 0], 0, H - 1), np.clip(pts[..., 1], 0, W - 1)
    return np.all(free[iy, ix] & inside, axis=1)


def _edges(vps: np.ndarray, free, origin, resolution, max_len: float) -> np.ndarray:
    V = len(vps)
    adj = np.zeros((V, V), bool)
    i, j = np.triu_indices(V, 1)
    d = np.linalg.norm(vps[i] - vps[j], axis=-1)
    keep = d <= max_len
    i, j = i[keep], j[keep]
    ok = _segment_free(free, origin, resolution, vps[i], vps[j])
    adj[i[ok], j[ok]] = True
    return adj | adj.T


def _components(adj: np.ndarray) -> np.ndarray:
    V = len(adj)
    comp = np.full(V, -1)
    c = 0
    for s in range(V):
        if comp[s] >= 0:
            continue
        stack = [s]
        comp[s] = c
        while stack:
            u = stack.pop()
            for v in np.nonzero(adj[u] & (comp < 0))[0]:
                comp[v] = c
                stack.append(v)
        c += 1
    return comp


def _sample_room(cand_xy: np.ndarray, fixed: np.ndarray, spacing: float, clearance: np.ndarray) -> np.ndarray:
    """Viewpoints among candidate cells (M, 2) of one room: farthest-point sampling seeded by `fixed`
    (doorway viewpoints) until every candidate is within _COVER * spacing, then Lloyd relaxation of the
    new points (snapped back to candidate cells) so they sit in the middle of their share of the room."""
    mind = np.full(len(cand_xy), np.inf)
    for f in fixed:
        mind = np.minimum(mind, np.linalg.norm(cand_xy - f, axis=-1))
    chosen = []
    # always at least one viewpoint of the room's own: the most open cell when nothing is fixed yet
    first = int(np.argmax(clearance)) if not np.isfinite(mind).any() else int(np.argmax(mind))
    chosen.append(first)
    mind = np.minimum(mind, np.linalg.norm(cand_xy - cand_xy[first], axis=-1))
    while mind.max() > _COVER * spacing:
        k = int(np.argmax(mind))
        chosen.append(k)
        mind = np.minimum(mind, np.linalg.norm(cand_xy - cand_xy[k], axis=-1))
    pts = cand_xy[chosen].copy()
    allp = np.concatenate([fixed.reshape(-1, 2), pts])
    nf = len(fixed)
    for _ in range(_LLOYD_ITERS):
        d2 = ((cand_xy[:, None, :] - allp[None, :, :]) ** 2).sum(-1)
        owner = np.argmin(d2, axis=1)
        for k in range(len(pts)):
            sel = owner == nf + k
            if sel.any():
                target = cand_xy[sel].mean(0)
                # snap to the owned candidate cell nearest the centroid (stays in free space)
                own = cand_xy[sel]
                allp[nf + k] = own[int(np.argmin(((own - target) ** 2).sum(-1)))]
    return allp[nf:]


def _room_map(scene: Scene, origin, shape, resolution) -> np.ndarray:
    """(Hg, Wg) room id whose interior (inside the wall faces) holds the cell centre, else -1."""
    px, py = cell_centres(origin, shape, resolution)
    rid = np.full(shape, -1, np.int32)
    h = scene.cfg.wall_thickness / 2
    for r in scene.rooms:
        x0, y0, x1, y1 = r.rect
        rid[(px > x0 + h) & (px < x1 - h) & (py > y0 + h) & (py < y1 - h)] = r.room_id
    return rid


def build_navgraph(scene: Scene, agent_radius: float = 0.1, resolution: float | None = None,
                   agent_height: float = 1.5) -> NavGraph:
    """Viewpoints about `cfg.viewpoint_spacing` apart in every room plus one in each doorway, straight
    unobstructed edges up to `cfg.max_edge_length`, and all-pairs grid geodesics.

    Raises ValueError if some room has no free space reachable from the rest, or if the viewpoints do
    not fit `cfg.max_viewpoints` even at a coarser spacing.
    """
    cfg = scene.cfg
    resolution = cfg.grid_resolution if resolution is None else float(resolution)
    if resolution <= 0:
        raise ValueError(f"resolution = {resolution}: expected > 0 metres")
    if agent_radius < 0:
        raise ValueError(f"agent_radius = {agent_radius}: expected >= 0 metres")
    dist, origin = _obstacle_distance(scene, resolution, agent_height, cap=agent_radius + _VP_CLEARANCE + resolution)
    occ = dist <= agent_radius
    free = ~occ
    shape = occ.shape
    n_lab, labels = cv2.connectedComponents(free.astype(np.uint8), connectivity=8)
    sizes = np.bincount(labels[free], minlength=n_lab) if free.any() else np.zeros(1)
    if n_lab <= 1:
        raise ValueError("scene: no free space for the agent (agent_radius too large?)")
    main = int(np.argmax(sizes[1:]) + 1)
    reach = labels == main
    rid = _room_map(scene, origin, shape, resolution)
    px, py = cell_centres(origin, shape, resolution)
    for r in scene.rooms:
        if not np.any(reach & (rid == r.room_id)):
            raise ValueError(f"scene seed {scene.seed}: room {r.room_id} ({r.kind}) has no free space connected to "
                             f"the rest of the house for agent_radius = {agent_radius}")

    # doorway viewpoints
    door_xy, door_room, door_idx = [], [], []
    rys, rxs = np.nonzero(reach)
    for k, d in enumerate(scene.extras.get("doors", [])):
        c = np.asarray(d["center"], np.float64)
        d2 = (origin[0] + resolution * rxs - c[0]) ** 2 + (origin[1] + resolution * rys - c[1]) ** 2
        j = int(np.argmin(d2))
        if d2[j] > (0.3 + resolution) ** 2:
            continue
        p = np.array([origin[0] + resolution * rxs[j], origin[1] + resolution * rys[j]])
        room = next((a for a in d["rooms"] if _in_rect(p, scene.rooms[a].rect)), d["rooms"][0])
        door_xy.append(p)
        door_room.append(room)
        door_idx.append(k)
    door_xy = np.array(door_xy).reshape(-1, 2)

    spacing = cfg.viewpoint_spacing
    for _attempt in range(6):
        vps, vroom, vdoor = list(door_xy), list(door_room), list(door_idx)
        for r in scene.rooms:
            cell = reach & (rid == r.room_id)
            roomy = cell & (dist > agent_radius + _VP_CLEARANCE)
            if roomy.sum() >= 4:
                cell = roomy
            cand = np.stack([px[cell], py[cell]], -1)
            clear = dist[cell]
            fixed = np.array([door_xy[i] for i, dk in enumerate(door_idx)
                              if r.room_id in scene.extras["doors"][dk]["rooms"]]).reshape(-1, 2)
            pts = _sample_room(cand, fixed, spacing, clear)
            vps += list(pts)
            vroom += [r.room_id] * len(pts)
            vdoor += [-1] * len(pts)
        vps = np.array(vps)
        adj = _edges(vps, free, origin, resolution, cfg.max_edge_length)
        vps, vroom, vdoor, adj = _connect(vps, vroom, vdoor, adj, free, origin, resolution, rid, cfg, spacing)
        if len(vps) <= cfg.max_viewpoints:
            break
        spacing *= 1.15
    else:
        raise ValueError(f"SceneConfig.max_viewpoints = {cfg.max_viewpoints}: scene seed {scene.seed} needs "
                         f"{len(vps)} viewpoints even at spacing {spacing / 1.15:.2f} m")

    # all-pairs geodesics from one batched sweep (viewpoints are cell centres)
    n = len(vps)
    cells = world_to_cell(origin, resolution, vps)
    init = np.full((n,) + shape, np.inf)
    init[np.arange(n), cells[:, 0], cells[:, 1]] = 0.0
    fields = _sweep_fields(free, init)
    geo = fields[:, cells[:, 0], cells[:, 1]] * resolution
    geo = np.minimum(geo, geo.T)

    V = cfg.max_viewpoints
    out_vp = np.zeros((V, 2), np.float32)
    out_vp[:n] = vps
    mask = np.zeros(V, bool)
    mask[:n] = True
    room = np.full(V, -1, np.int32)
    room[:n] = vroom
    door = np.full(V, -1, np.int32)
    door[:n] = vdoor
    A = np.zeros((V, V), bool)
    A[:n, :n] = adj
    G = np.full((V, V), np.inf, np.float32)
    G[:n, :n] = geo
    return NavGraph(viewpoints=out_vp, vp_mask=mask, vp_room=room, adjacency=A, vp_geodesic=G, occupancy=occ,
                    origin=origin.astype(np.float64), resolution=resolution, agent_radius=float(agent_radius),
                    vp_door=door, agent_height=float(agent_height))


def _in_rect(p, rect) -> bool:
    return rect[0] <= p[0] <= rect[2] and rect[1] <= p[1] <= rect[3]


def _connect(vps, vroom, vdoor, adj, free, origin, resolution, rid, cfg, spacing):
    """Join graph components: follow the grid geodesic from the stray viewpoint nearest the main
    component towards it, and drop a viewpoint at the farthest path point that is still in straight
    view (and within `max_edge_length`) of the previous one, until the main component is in view."""
    vps = np.asarray(vps, np.float64)
    vroom, vdoor = list(vroom), list(vdoor)
    H, W = free.shape
    reach = min(cfg.max_edge_length, spacing * 1.25)
    for _ in range(len(vps) + 8):
        comp = _components(adj)
        if comp.max() == 0:
            return vps, vroom, vdoor, adj
        main = int(np.argmax(np.bincount(comp)))
        cells = world_to_cell(origin, resolution, vps)
        init = np.full((1, H, W), np.inf)
        src = comp == main
        init[0, cells[src, 0], cells[src, 1]] = 0.0
        field = _sweep_fields(free, init)[0] * resolution
        d_other = np.where(~src, field[cells[:, 0], cells[:, 1]], np.inf)
        k = int(np.argmin(d_other))
        if not np.isfinite(d_other[k]):
            raise ValueError("scene: viewpoints lie in disconnected free space")
        path = _grid_path(field, origin, resolution, vps[k])
        new, cur = [], 0
        while True:
            ahead = path[cur + 1:]
            ok = _segment_free(free, origin, resolution, np.repeat(path[cur][None], len(ahead), 0), ahead)
            ok &= np.linalg.norm(ahead - path[cur], axis=1) <= reach
            if ok[-1] and np.linalg.norm(path[-1] - path[cur]) <= cfg.max_edge_length:
                break
            nxt = cur + 1 + (int(np.nonzero(ok)[0].max()) if ok.any() else 0)
            new.append(path[nxt])
            cur = nxt
        if not new:    # in view but too far: halve the gap
            new = [path[len(path) // 2]]
        new = [p for p in new if np.min(np.abs(vps - p).sum(-1)) > 1e-6]
        if not new:
            raise ValueError("scene: could not connect the navigation graph (no new viewpoint to add)")
        for p in new:
            c = world_to_cell(origin, resolution, p)
            r = int(rid[c[0], c[1]])
            if r < 0:   # on a wall line (doorway): take a neighbouring room
                win = rid[max(c[0] - 2, 0):c[0] + 3, max(c[1] - 2, 0):c[1] + 3]
                r = int(win[win >= 0][0]) if (win >= 0).any() else 0
            vroom.append(r)
            vdoor.append(-1)
        vps = np.concatenate([vps, np.array(new)])
        adj = _edges(vps, free, origin, resolution, cfg.max_edge_length)
    raise ValueError("scene: could not connect the navigation graph")


# ----------------------------------------------------------------------------------------------
# graph search
# ----------------------------------------------------------------------------------------------
def shortest_viewpoint_path(navgraph: NavGraph, i: int, j: int) -> list[int]:
    """Viewpoint indices of the shortest graph path i -> j (edge weight = Euclidean edge length)."""
    V = len(navgraph.vp_mask)
    for name, v in (("i", i), ("j", j)):
        if not (0 <= v < V) or not navgraph.vp_mask[v]:
            raise ValueError(f"{name} = {v}: expected the index of a valid viewpoint (vp_mask True)")
    xy = navgraph.viewpoints.astype(np.float64)
    dist = np.full(V, np.inf)
    prev = np.full(V, -1)
    dist[i] = 0.0
    heap = [(0.0, i)]
    while heap:
        du, u = heapq.heappop(heap)
        if du > dist[u]:
            continue
        if u == j:
            break
        for v in np.nonzero(navgraph.adjacency[u])[0]:
            nd = du + float(np.linalg.norm(xy[u] - xy[v]))
            if nd < dist[v]:
                dist[v] = nd
                prev[v] = u
                heapq.heappush(heap, (nd, int(v)))
    if not np.isfinite(dist[j]):
        raise ValueError(f"viewpoint {j} is not reachable from {i}")
    path = [j]
    while path[-1] != i:
        path.append(int(prev[path[-1]]))
    return path[::-1]


def path_length(navgraph: NavGraph, path: list[int]) -> float:
    """Euclidean length of a viewpoint path."""
    xy = navgraph.viewpoints[np.asarray(path, int)].astype(np.float64)
    return float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())
