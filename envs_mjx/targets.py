"""Supervision of P3Nav's intermediate modules: objects, map semantics, waypoints and future scene.

Frames follow `p3nav_jax.geometry` (this package does not import it): agent frame x forward, y left; the BEV is
an S x S grid of cells c (S = ModelConfig.bev_size, c = bev_cell) centred on the agent and aligned with its
heading, cell (i, j) centred at x = (S/2 - 0.5 - i) c, y = (S/2 - 0.5 - j) c (row 0 farthest forward,
column 0 farthest left); a point is inside when -S c/2 < x, y <= S c/2 (`xy_to_cell`). The waypoint
heatmap is the same square at (S U) x (S U) pixels of c / U.

Host side, once per house (`build_pose_grid`):
- a top-down semantic map of the whole house: the labelled point cloud (`export.labelled_point_cloud`,
  no ceiling) projected onto a raster of `map_raster_resolution`, each cell keeping the class of its
  highest point (the paper's Fig. 4 "crop the point cloud and project it onto the plane", done once per
  house and cropped per pose, which is the same for a top-most projection);
- a grid of poses (`pose_spacing` metres over the house bounds, `pose_headings` headings): per pose the
  heading-aligned crop of that map to the BEV extent, its two latent inputs and the `semantic_map` latent:
  * `semantic_map` (the paper's V_m): per-class occupancy fractions of the crop pooled on a
    `semantic_pool` x `semantic_pool` grid, flattened and projected by a fixed seeded Gaussian matrix to
    C_m, L2-normalised;
  * `template_text` (the paper's T): a template description of the crop ("a kitchen with a fridge ahead
    and a mug on the counter to the left; the hallway is behind"), embedded later by the frozen sentence
    encoder (`experiments.build_dataset`, which may join envs_mjx and p3nav_jax). Texts are deduplicated.
  Poses outside every room reuse the nearest pose inside one.

Inside jit (`pose_targets`, vmappable): for any pose (x, y, yaw) of house h in a stacked `HouseTables`:
objects whose centre is in the BEV extent (class, box (cx, cy, w, l, sin, cos, h) in the agent frame,
nearest first), the map latent of the nearest grid pose (`map_latent_at`), the navigable viewpoints
within `waypoint_radius` reachable in a straight line (list and Gaussian heatmap masked to open space),
and the future scene: the map latent at each GT waypoint, facing along the straight move to it. The
output fields and shapes are those of `p3nav_jax.perception.Targets`.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .scene_types import CLASS_ID, NUM_CLASSES, OBJECT_CLASSES, Scene
from . import instructions as ins

__all__ = ["TargetSpec", "target_spec", "house_semantic_raster", "room_raster", "pose_grid", "crop_labels",
           "semantic_features", "semantic_latents", "semantic_projection", "bev_labels", "describe_crop",
           "build_pose_grid", "HouseTables",
           "house_tables", "stack_tables", "heading_index", "map_latent_at", "object_targets",
           "segment_free", "waypoint_targets", "open_space_mask", "heatmap_target", "pose_targets",
           "batch_targets", "jitter_poses", "JITTER_TRIES", "EMPTY", "HEATMAP_PEAK"]

EMPTY = 255                # raster / crop value of a cell without any point
HEATMAP_PEAK = 10.0        # BridgeGap scales the normalised waypoint target by 10 (as p3nav_jax.target_encoding)
_PROJ_SEED = 0x5E3A       # seed of the fixed semantic_map projection
_START_SKIP = 0.2          # metres around the agent ignored by straight-line tests (it may touch the inflated margin)
_OBJECT_CLASS_INDEX = {c: i for i, c in enumerate(OBJECT_CLASSES)}
JITTER_TRIES = 8           # candidate positions per pose of `jitter_poses`


class TargetSpec(NamedTuple):
    """Static sizes of the targets (hashable: a jit static argument)."""
    bev_size: int
    bev_cell: float
    heatmap_size: int
    heatmap_cell: float
    waypoint_sigma: float
    waypoint_radius: float
    waypoint_min_distance: float
    max_objects: int
    max_waypoints: int
    pose_spacing: float
    pose_headings: int
    occ_resolution: float
    latent_dim: int

    @property
    def extent(self) -> float:
        return self.bev_size * self.bev_cell


def target_spec(model_cfg, data_cfg, scene_cfg) -> TargetSpec:
    """From a ModelConfig-like object (bev_size, bev_cell, waypoint_upsample, waypoint_sigma, map_latent_dim),
    a DataConfig and a SceneConfig (grid_resolution); read by attribute so envs_mjx needs no p3nav_jax import."""
    u = int(model_cfg.waypoint_upsample)
    if model_cfg.bev_size < 1 or model_cfg.bev_size % 2 == 0:
        raise ValueError(f"model.bev_size = {model_cfg.bev_size}: expected an odd int >= 1")
    if data_cfg.pose_headings < 1 or data_cfg.pose_spacing <= 0:
        raise ValueError(f"data.pose_headings = {data_cfg.pose_headings}, data.pose_spacing = "
                         f"{data_cfg.pose_spacing}: expected >= 1 and > 0")
    return TargetSpec(int(model_cfg.bev_size), float(model_cfg.bev_cell), int(model_cfg.bev_size) * u,
                      float(model_cfg.bev_cell) / u, float(model_cfg.waypoint_sigma), float(data_cfg.waypoint_radius),
                      float(data_cfg.waypoint_min_distance), int(data_cfg.max_target_objects),
                      int(data_cfg.max_gt_waypoints), float(data_cfg.pose_spacing), int(data_cfg.pose_headings),
                      float(scene_cfg.grid_resolution), int(model_cfg.map_latent_dim))


# ------------------------------------------------------------------------------ host: house maps
def house_semantic_raster(scene: Scene, resolution: float, points=None) -> tuple[np.ndarray, np.ndarray]:
    """(labels (H, W) uint8 semantic class of the highest point in each cell, EMPTY where none; origin (2,)
    world xy of cell (0, 0)'s corner). Raster covers the house bounds; `points` = (xyz (N, 3), class (N,))
    of a labelled point cloud, by default `export.labelled_point_cloud(scene, spacing=resolution / 2.5)`."""
    if points is None:
        from .export import labelled_point_cloud
        xyz, cls, _ = labelled_point_cloud(scene, spacing=resolution / 2.5, include_ceiling=False)
    else:
        xyz, cls = points
    xyz = np.asarray(xyz, np.float64)
    cls = np.asarray(cls)
    x0, y0, x1, y1 = scene.bounds
    W = int(math.ceil((x1 - x0) / resolution))
    H = int(math.ceil((y1 - y0) / resolution))
    keep = cls != CLASS_ID["ceiling"]
    xyz, cls = xyz[keep], cls[keep]
    ix = np.floor((xyz[:, 0] - x0) / resolution).astype(np.int64)
    iy = np.floor((xyz[:, 1] - y0) / resolution).astype(np.int64)
    ok = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
    ix, iy, z, cls = ix[ok], iy[ok], xyz[ok, 2], cls[ok]
    flat = iy * W + ix
    zmax = np.full(H * W, -np.inf)
    np.maximum.at(zmax, flat, z)
    top = z >= zmax[flat]
    labels = np.full(H * W, EMPTY, np.uint8)
    labels[flat[top]] = cls[top]
    labels = labels.reshape(H, W)
    # fill isolated sampling holes from a neighbour (the point cloud is random)
    hole = labels == EMPTY
    if hole.any():
        pad = np.pad(labels, 1, constant_values=EMPTY)
        for dy, dx in ((0, 1), (1, 0), (1, 2), (2, 1)):
            nb = pad[dy:dy + H, dx:dx + W]
            fill = hole & (nb != EMPTY)
            labels[fill] = nb[fill]
            hole &= ~fill
    return labels, np.array([x0, y0], np.float64)


def room_raster(scene: Scene, shape: tuple[int, int], origin: np.ndarray, resolution: float) -> np.ndarray:
    """(H, W) int16 room id of each raster cell centre (rect containment), -1 outside every room."""
    H, W = shape
    xs = origin[0] + (np.arange(W) + 0.5) * resolution
    ys = origin[1] + (np.arange(H) + 0.5) * resolution
    X, Y = np.meshgrid(xs, ys)
    rid = np.full(shape, -1, np.int16)
    for r in scene.rooms:
        x0, y0, x1, y1 = r.rect
        rid[(X >= x0) & (X < x1) & (Y >= y0) & (Y < y1)] = r.room_id
    return rid


def pose_grid(scene: Scene, spacing: float) -> tuple[np.ndarray, tuple[int, int]]:
    """(origin (2,) world xy of grid pose (0, 0), (ny, nx)): pose centres at bounds corner + (k + 0.5) spacing."""
    x0, y0, x1, y1 = scene.bounds
    nx = max(int(math.ceil((x1 - x0) / spacing - 1e-9)), 1)
    ny = max(int(math.ceil((y1 - y0) / spacing - 1e-9)), 1)
    return np.array([x0 + 0.5 * spacing, y0 + 0.5 * spacing]), (ny, nx)


def _crop_pixels(extent: float, resolution: float) -> np.ndarray:
    """(n, n, 2) agent-frame (x, y) of the crop's pixel centres, row 0 forward, column 0 left."""
    n = int(round(extent / resolution))
    c = (n / 2.0 - 0.5 - np.arange(n)) * (extent / n)
    return np.stack(np.meshgrid(c, c, indexing="ij"), -1)


def crop_labels(raster: np.ndarray, origin: np.ndarray, resolution: float, poses: np.ndarray,
                extent: float) -> np.ndarray:
    """(N, n, n) heading-aligned crops (agent at the centre, forward up) of a raster around poses (N, 3);
    nearest raster cell per crop pixel, EMPTY (uint8 rasters) or -1 outside the raster."""
    pix = _crop_pixels(extent, resolution) / resolution                     # (n, n, 2) in raster cells
    poses = np.asarray(poses, np.float64).reshape(-1, 3)
    H, W = raster.shape
    fill = EMPTY if raster.dtype == np.uint8 else -1
    out = np.empty((len(poses),) + pix.shape[:2], raster.dtype)
    base = (poses[:, :2] - origin) / resolution                             # (N, 2) pose in raster cells
    # poses sharing a heading share the rotated pixel offsets (the pose grid has a few headings)
    for yaw in np.unique(poses[:, 2]):
        sel = np.nonzero(poses[:, 2] == yaw)[0]
        c, s = math.cos(yaw), math.sin(yaw)
        ox = (c * pix[..., 0] - s * pix[..., 1]).astype(np.float32)
        oy = (s * pix[..., 0] + c * pix[..., 1]).astype(np.float32)
        for chunk in np.array_split(sel, max(1, len(sel) // 256)):
            ix = np.floor(base[chunk, 0, None, None].astype(np.float32) + ox).astype(np.int32)
            iy = np.floor(base[chunk, 1, None, None].astype(np.float32) + oy).astype(np.int32)
            ok = (ix >= 0) & (ix < W) & (iy >= 0) & (iy < H)
            vals = raster[np.clip(iy, 0, H - 1), np.clip(ix, 0, W - 1)]
            vals[~ok] = fill
            out[chunk] = vals
    return out


def semantic_projection(in_dim: int, out_dim: int) -> np.ndarray:
    """(in_dim, out_dim) fixed Gaussian matrix / sqrt(in_dim), the same for every house and build."""
    return (np.random.default_rng([_PROJ_SEED, in_dim, out_dim]).standard_normal((in_dim, out_dim))
            / math.sqrt(in_dim))


def semantic_features(crops: np.ndarray, pool: int) -> np.ndarray:
    """(N, pool * pool * NUM_CLASSES) float32 per-class fractions of each pool block of crops (N, n, n)."""
    N, n, _ = crops.shape
    if n % pool:
        raise ValueError(f"data.semantic_pool = {pool}: must divide the crop side ({n} pixels)")
    b = n // pool
    blk = (np.arange(n) // b)
    block = blk[:, None] * pool + blk[None, :]                               # (n, n)
    valid = crops != EMPTY
    idx = (np.arange(N)[:, None, None] * pool * pool + block[None]) * NUM_CLASSES + np.where(valid, crops, 0)
    counts = np.bincount(idx[valid], minlength=N * pool * pool * NUM_CLASSES)
    return (counts.reshape(N, pool * pool * NUM_CLASSES) / float(b * b)).astype(np.float32)


def semantic_latents(crops: np.ndarray, pool: int, latent_dim: int) -> np.ndarray:
    """(N, C_m) float32 `semantic_map` latents of crops (N, n, n): pooled class fractions, fixed projection,
    L2-normalised (zero for an all-empty crop)."""
    f = semantic_features(crops, pool)
    z = f @ semantic_projection(f.shape[1], latent_dim)
    norm = np.linalg.norm(z, axis=1, keepdims=True)
    return (z / np.maximum(norm, 1e-12)).astype(np.float32)


def bev_labels(crops: np.ndarray, bev_size: int) -> np.ndarray:
    """(N, S, S) uint8 majority class of each BEV cell's non-empty pixels (EMPTY if all are empty)."""
    N, n, _ = crops.shape
    b = n // bev_size
    if b * bev_size != n:
        raise ValueError(f"data.map_raster_resolution must divide model.bev_cell "
                         f"(crop side {n} px, bev_size {bev_size})")
    cell = (np.arange(n) // b)
    flat = (np.arange(N)[:, None, None] * bev_size + cell[None, :, None]) * bev_size + cell[None, None, :]
    valid = crops != EMPTY
    counts = np.bincount((flat * NUM_CLASSES + np.where(valid, crops, 0))[valid],
                         minlength=N * bev_size * bev_size * NUM_CLASSES).reshape(N, bev_size, bev_size, NUM_CLASSES)
    return np.where(counts.sum(-1) > 0, counts.argmax(-1), EMPTY).astype(np.uint8)


def _article(word: str) -> str:
    return "an" if word[0] in "aeiou" else "a"


def _direction(x: float, y: float) -> str:
    ang = math.degrees(math.atan2(y, x))
    if abs(ang) <= 45:
        return "ahead"
    if abs(ang) >= 135:
        return "behind"
    return "on the left" if ang > 0 else "on the right"


def describe_crop(scene: Scene, pose, extent: float, room_crop: np.ndarray, k_objects: int) -> str:
    """Template description of the map around pose (x, y, yaw): the room the agent is in, up to k_objects
    objects whose centre lies in the crop (objects of the agent's room first, larger first; small objects
    with their support) with their direction in the heading-aligned map, and other rooms covering at least
    15 % of the crop with the direction of their share. room_crop (n, n) room ids of the crop."""
    x, y, yaw = (float(v) for v in pose)
    c, s = math.cos(yaw), math.sin(yaw)
    half = extent / 2
    here = ins.room_at(scene, (x, y))
    inside = []
    for o in scene.objects:
        dx, dy = o.center[0] - x, o.center[1] - y
        ax, ay = c * dx + s * dy, -s * dx + c * dy
        if -half < ax <= half and -half < ay <= half:
            inside.append((o.room != here, -o.size[0] * o.size[1], o.object_id, ax, ay))
    inside.sort()
    parts = []
    for _, _, oid, ax, ay in inside[:k_objects]:
        o = scene.objects[oid]
        name = o.cls if o.parent < 0 else f"{o.cls} on the {scene.objects[o.parent].cls}"
        parts.append(f"{_article(name)} {name} {_direction(ax, ay)}")
    if here >= 0:
        head = f"{_article(scene.rooms[here].kind)} {scene.rooms[here].kind}"
    else:
        head = "a doorway"
    text = head + (" with " + ", ".join(parts[:-1]) + (" and " if len(parts) > 1 else "") + parts[-1] if parts else "")
    n = room_crop.shape[0]
    pix = _crop_pixels(extent, extent / n)
    others = []
    for r in np.unique(room_crop):
        if r < 0 or r == here:
            continue
        m = room_crop == r
        if m.mean() >= 0.15:
            others.append((-m.mean(), int(r), _direction(*pix[m].mean(0))))
    for _, r, d in sorted(others)[:2]:
        text += f"; the {scene.rooms[r].kind} is {d}"
    return text


def build_pose_grid(scene: Scene, spec: TargetSpec, data_cfg, points=None, navgraph=None,
                    encoders: dict | None = None) -> dict:
    """Per-house pose grid of map-semantics targets (host, numpy).

    Poses are computed where an agent can be: inside a room and, given a navgraph, on a free occupancy cell;
    every other grid pose takes the values of the nearest computed one (a lookup there comes from an agent
    pressed against an obstacle, whose nearest free pose describes it best).
    encoders: output key -> encode(crops (N, n, n) uint8, texts N str) -> (N, C_m), the map-semantics hook
    (`experiments.map_semantics`) called once on the N computed poses; default {'semantic': the `semantic_map`
    latents}, and 'semantic' is computed that way when the dict lacks it.
    -> {'origin' (2,), 'shape' (ny, nx), 'valid' (ny, nx) bool (computed), 'text_index' (ny, nx, A) int32
    into 'texts' (U,) list of str, 'semantic' (ny, nx, A, C_m) float16 `semantic_map` latents (and every other
    key of encoders, same shape), 'labels' (ny, nx, A, S, S) uint8 BEV-resolution class map of each crop}.
    Headings a * 2 pi / A.
    """
    res = float(data_cfg.map_raster_resolution)
    raster, r_origin = house_semantic_raster(scene, res, points)
    rooms = room_raster(scene, raster.shape, r_origin, res)
    origin, (ny, nx) = pose_grid(scene, spec.pose_spacing)
    A = spec.pose_headings
    gx = origin[0] + spec.pose_spacing * np.arange(nx)
    gy = origin[1] + spec.pose_spacing * np.arange(ny)
    X, Y = np.meshgrid(gx, gy)                                              # (ny, nx)
    valid = np.zeros((ny, nx), bool)
    for r in scene.rooms:
        x0, y0, x1, y1 = r.rect
        valid |= (X >= x0) & (X <= x1) & (Y >= y0) & (Y <= y1)
    if navgraph is not None:
        g = np.rint((np.stack([X, Y], -1) - navgraph.origin) / navgraph.resolution).astype(np.int64)
        H, W = navgraph.occupancy.shape
        inside = (g[..., 0] >= 0) & (g[..., 0] < W) & (g[..., 1] >= 0) & (g[..., 1] < H)
        free = inside & ~navgraph.occupancy[np.clip(g[..., 1], 0, H - 1), np.clip(g[..., 0], 0, W - 1)]
        if (valid & free).any():
            valid &= free
    if not valid.any():
        raise ValueError(f"scene seed {scene.seed}: no pose of the grid lies inside a room")
    # poses outside every room take the nearest pose inside one
    vy, vx = np.nonzero(valid)
    src = np.zeros((ny, nx, 2), np.int64)
    for iy in range(ny):
        for ix in range(nx):
            k = int(np.argmin((vy - iy) ** 2 + (vx - ix) ** 2))
            src[iy, ix] = (vy[k], vx[k])
    poses = np.array([(X[iy, ix], Y[iy, ix], 2 * math.pi * a / A) for iy, ix in zip(vy, vx) for a in range(A)])
    crops = crop_labels(raster, r_origin, res, poses, spec.extent)
    rcrops = crop_labels(rooms, r_origin, res, poses, spec.extent)
    lab = bev_labels(crops, spec.bev_size)
    texts, tindex = [], {}
    tid = np.array([tindex.setdefault(describe_crop(scene, p, spec.extent, rc, int(data_cfg.template_objects)),
                                      len(tindex)) for p, rc in zip(poses, rcrops)], np.int32)
    texts = sorted(tindex, key=tindex.get)
    encoders = dict(encoders or {})
    encoders.setdefault("semantic", lambda c, _t: semantic_latents(c, int(data_cfg.semantic_pool), spec.latent_dim))
    pose_texts = [texts[k] for k in tid]
    latents = {}
    for key, encode in encoders.items():
        z = np.asarray(encode(crops, pose_texts))
        if z.shape != (len(poses), spec.latent_dim):
            raise ValueError(f"map-semantics encoder {key!r}: shape {z.shape}, expected ({len(poses)}, "
                             f"{spec.latent_dim}) (model.map_latent_dim)")
        latents[key] = z
    flat = {(int(iy), int(ix)): k for k, (iy, ix) in enumerate(zip(vy, vx))}
    pick = np.array([[flat[tuple(src[iy, ix])] for ix in range(nx)] for iy in range(ny)])  # (ny, nx)
    per = (pick[..., None] * A + np.arange(A)).reshape(-1)
    S, C = spec.bev_size, spec.latent_dim
    return {"origin": origin, "shape": (ny, nx), "valid": valid,
            "text_index": tid[per].reshape(ny, nx, A), "texts": texts,
            **{k: z[per].reshape(ny, nx, A, C).astype(np.float16) for k, z in latents.items()},
            "labels": lab[per].reshape(ny, nx, A, S, S)}


# ----------------------------------------------------------------------------- jit: stacked tables
class HouseTables(NamedTuple):
    """Per-house arrays stacked over N_h houses (padded + masked), all that `pose_targets` reads.

    obj_cls (N_h, O) int32 index into OBJECT_CLASSES; obj_xy (N_h, O, 2) world centre; obj_lwh (N_h, O, 3) extent
    along the object's heading, across it, height; obj_yaw (N_h, O); obj_mask (N_h, O) bool; vp_xy (N_h, V, 2),
    vp_mask (N_h, V); occ (N_h, Hg, Wg) bool True = blocked (padding blocked), occ_origin (N_h, 2) world xy of
    cell (0, 0)'s centre; pose_origin (N_h, 2), pose_shape (N_h, 2) int32 (ny, nx), pose_index (N_h, NY, NX, A)
    int32 rows of `latents` (U, C_m).
    """
    obj_cls: jax.Array
    obj_xy: jax.Array
    obj_lwh: jax.Array
    obj_yaw: jax.Array
    obj_mask: jax.Array
    vp_xy: jax.Array
    vp_mask: jax.Array
    occ: jax.Array
    occ_origin: jax.Array
    pose_origin: jax.Array
    pose_shape: jax.Array
    pose_index: jax.Array
    latents: jax.Array


def house_tables(scene_objects: list, viewpoints, vp_mask, occupancy, occ_origin, grid: dict, latents: np.ndarray,
                 index: np.ndarray) -> dict:
    """One house's unstacked table dict (numpy). scene_objects: SceneObject list; latents (U, C_m) and index
    (ny, nx, A) into it (`grid['text_index']` for template_text, arange for semantic_map)."""
    O = len(scene_objects)
    return {
        "obj_cls": np.array([_OBJECT_CLASS_INDEX[o.cls] for o in scene_objects], np.int32).reshape(O),
        "obj_xy": np.array([o.center[:2] for o in scene_objects], np.float32).reshape(O, 2),
        "obj_lwh": np.array([o.size for o in scene_objects], np.float32).reshape(O, 3),
        "obj_yaw": np.array([o.yaw for o in scene_objects], np.float32).reshape(O),
        "obj_mask": np.ones(O, bool),
        "vp_xy": np.asarray(viewpoints, np.float32), "vp_mask": np.asarray(vp_mask, bool),
        "occ": np.asarray(occupancy, bool), "occ_origin": np.asarray(occ_origin, np.float32),
        "pose_origin": np.asarray(grid["origin"], np.float32), "pose_shape": np.asarray(grid["shape"], np.int32),
        "pose_index": np.asarray(index, np.int32), "latents": np.asarray(latents, np.float32),
    }


def _pad(a: np.ndarray, shape, value) -> np.ndarray:
    out = np.full(shape, value, a.dtype)
    out[tuple(slice(0, s) for s in a.shape)] = a
    return out


def stack_tables(tables: list[dict], max_objects: int | None = None) -> HouseTables:
    """Stack per-house table dicts into one HouseTables of jax arrays: objects, viewpoints, occupancy and pose
    indices padded to the largest house (or max_objects); latent tables concatenated with index offsets."""
    if not tables:
        raise ValueError("tables: need at least one house")
    O = max(max(len(t["obj_cls"]) for t in tables), 1) if max_objects is None else int(max_objects)
    if any(len(t["obj_cls"]) > O for t in tables):
        raise ValueError(f"max_objects = {O}: a house has {max(len(t['obj_cls']) for t in tables)} objects")
    V = max(len(t["vp_mask"]) for t in tables)
    Hg = max(t["occ"].shape[0] for t in tables)
    Wg = max(t["occ"].shape[1] for t in tables)
    NY = max(t["pose_index"].shape[0] for t in tables)
    NX = max(t["pose_index"].shape[1] for t in tables)
    A = tables[0]["pose_index"].shape[2]
    offs = np.cumsum([0] + [len(t["latents"]) for t in tables])
    st = lambda k, shape, v: np.stack([_pad(t[k], shape, v) for t in tables])
    return HouseTables(
        obj_cls=jnp.asarray(st("obj_cls", (O,), 0)), obj_xy=jnp.asarray(st("obj_xy", (O, 2), 0.0)),
        obj_lwh=jnp.asarray(st("obj_lwh", (O, 3), 1.0)), obj_yaw=jnp.asarray(st("obj_yaw", (O,), 0.0)),
        obj_mask=jnp.asarray(st("obj_mask", (O,), False)), vp_xy=jnp.asarray(st("vp_xy", (V, 2), 0.0)),
        vp_mask=jnp.asarray(st("vp_mask", (V,), False)), occ=jnp.asarray(st("occ", (Hg, Wg), True)),
        occ_origin=jnp.asarray(np.stack([t["occ_origin"] for t in tables])),
        pose_origin=jnp.asarray(np.stack([t["pose_origin"] for t in tables])),
        pose_shape=jnp.asarray(np.stack([t["pose_shape"] for t in tables])),
        pose_index=jnp.asarray(np.stack([_pad(t["pose_index"] + offs[k], (NY, NX, A), 0)
                                         for k, t in enumerate(tables)])),
        latents=jnp.asarray(np.concatenate([t["latents"] for t in tables]).astype(np.float32)))


def heading_index(yaw, headings: int):
    """Nearest grid heading a (yaws a * 2 pi / A) of yaw (...,); jnp."""
    step = 2 * math.pi / headings
    return jnp.mod(jnp.round(yaw / step).astype(jnp.int32), headings)


def map_latent_at(t: HouseTables, h, xy, yaw, spec: TargetSpec):
    """Map-semantics latent (..., C_m) of house h at the nearest grid pose to positions xy (..., 2), yaw (...,)."""
    g = jnp.round((xy - t.pose_origin[h]) / spec.pose_spacing).astype(jnp.int32)
    ix = jnp.clip(g[..., 0], 0, t.pose_shape[h, 1] - 1)
    iy = jnp.clip(g[..., 1], 0, t.pose_shape[h, 0] - 1)
    a = heading_index(yaw, spec.pose_headings)
    return t.latents[t.pose_index[h, iy, ix, a]]


def _to_agent(pose, xy):
    d = xy - pose[:2]
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    return jnp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def _inside_bev(a, spec: TargetSpec):
    g = jnp.floor(spec.bev_size / 2.0 - a / spec.bev_cell)
    return ((g >= 0) & (g < spec.bev_size)).all(-1)


def object_targets(t: HouseTables, h, pose, spec: TargetSpec):
    """Objects of house h whose centre lies in the BEV extent at pose (3,) -> (cls (Ng,) int32, box (Ng, 7)
    (cx, cy, w, l, sin yaw, cos yaw, h) agent frame, mask (Ng,)), nearest first, Ng = max_objects."""
    a = _to_agent(pose, t.obj_xy[h])                                        # (O, 2)
    ok = t.obj_mask[h] & _inside_bev(a, spec)
    d = jnp.where(ok, jnp.linalg.norm(a, axis=-1), jnp.inf)
    k = min(spec.max_objects, d.shape[0])
    _, idx = jax.lax.top_k(-d, k)
    yaw = t.obj_yaw[h][idx] - pose[2]
    lwh = t.obj_lwh[h][idx]
    box = jnp.concatenate([a[idx], lwh[:, 1:2], lwh[:, 0:1], jnp.sin(yaw)[:, None], jnp.cos(yaw)[:, None],
                           lwh[:, 2:3]], -1)
    mask = ok[idx]
    cls = jnp.where(mask, t.obj_cls[h][idx], 0)
    box = jnp.where(mask[:, None], box, 0.0)
    if k < spec.max_objects:
        pad = spec.max_objects - k
        cls, box, mask = jnp.pad(cls, (0, pad)), jnp.pad(box, ((0, pad), (0, 0))), jnp.pad(mask, (0, pad))
    return cls.astype(jnp.int32), box, mask


def _occupied(t: HouseTables, h, xy, spec: TargetSpec):
    """Blocked (True) at world xy (..., 2): nearest occupancy cell; outside the grid counts as blocked."""
    occ = t.occ[h]
    g = jnp.round((xy - t.occ_origin[h]) / spec.occ_resolution).astype(jnp.int32)
    H, W = occ.shape
    inside = (g[..., 0] >= 0) & (g[..., 0] < W) & (g[..., 1] >= 0) & (g[..., 1] < H)
    return jnp.where(inside, occ[jnp.clip(g[..., 1], 0, H - 1), jnp.clip(g[..., 0], 0, W - 1)], True)


def segment_free(t: HouseTables, h, start, ends, spec: TargetSpec, max_len: float):
    """(...,) whether straight segments start (2,) -> ends (..., 2) (length <= max_len) cross only free cells,
    sampled every half occupancy cell; the first _START_SKIP metres around the start are not tested."""
    n = int(math.ceil(max_len / (0.5 * spec.occ_resolution))) + 1
    s = jnp.linspace(0.0, 1.0, n)
    v = ends - start
    L = jnp.linalg.norm(v, axis=-1, keepdims=True)                          # (..., 1)
    pts = start + v[..., None, :] * s[:, None]                              # (..., n, 2)
    test = (s * L) >= _START_SKIP                                           # (..., n)
    return ~jnp.any(_occupied(t, h, pts, spec) & test, -1)


def waypoint_targets(t: HouseTables, h, pose, spec: TargetSpec):
    """GT waypoints at pose: viewpoints with waypoint_min_distance < distance <= waypoint_radius, inside the
    BEV extent and reachable in a straight line -> (pos (Pg, 2) agent frame, mask (Pg,)), nearest first."""
    vp = t.vp_xy[h]
    a = _to_agent(pose, vp)
    d = jnp.linalg.norm(a, axis=-1)
    ok = (t.vp_mask[h] & (d > spec.waypoint_min_distance) & (d <= spec.waypoint_radius) & _inside_bev(a, spec)
          & segment_free(t, h, pose[:2], vp, spec, spec.waypoint_radius))
    dd = jnp.where(ok, d, jnp.inf)
    k = min(spec.max_waypoints, dd.shape[0])
    _, idx = jax.lax.top_k(-dd, k)
    pos, mask = jnp.where(ok[idx][:, None], a[idx], 0.0), ok[idx]
    if k < spec.max_waypoints:
        pad = spec.max_waypoints - k
        pos, mask = jnp.pad(pos, ((0, pad), (0, 0))), jnp.pad(mask, (0, pad))
    return pos, mask


def _heatmap_centres(spec: TargetSpec) -> np.ndarray:
    n, c = spec.heatmap_size, spec.heatmap_cell
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    k = n / 2.0 - 0.5
    return np.stack([(k - i) * c, (k - j) * c], -1).astype(np.float32)     # (n, n, 2)


def open_space_mask(t: HouseTables, h, pose, spec: TargetSpec):
    """(Hh, Hh) bool: heatmap pixels whose centre is reachable from the agent in a straight line (BridgeGap's
    'cells before the first obstacle along each ray')."""
    a = jnp.asarray(_heatmap_centres(spec))
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    w = pose[:2] + jnp.stack([c * a[..., 0] - s * a[..., 1], s * a[..., 0] + c * a[..., 1]], -1)
    return segment_free(t, h, pose[:2], w, spec, spec.extent / math.sqrt(2.0) + spec.heatmap_cell)


def heatmap_target(wp_pos, wp_mask, spec: TargetSpec, open_mask=None):
    """(Hh, Hh) sum of Gaussians (sigma waypoint_sigma) at the valid waypoints (Pg, 2), normalised by its max,
    times HEATMAP_PEAK, times open_mask; zero without waypoints (as waypoint_decoder.heatmap_target)."""
    cen = jnp.asarray(_heatmap_centres(spec)).reshape(-1, 2)
    d2 = ((wp_pos[:, None, :] - cen[None]) ** 2).sum(-1)
    g = (jnp.exp(-d2 / (2.0 * spec.waypoint_sigma ** 2)) * wp_mask[:, None]).sum(0)
    peak = g.max()
    g = jnp.where(peak > 0, HEATMAP_PEAK * g / jnp.maximum(peak, 1e-30), 0.0).reshape(spec.heatmap_size,
                                                                                          spec.heatmap_size)
    return g if open_mask is None else g * open_mask


def pose_targets(t: HouseTables, h, pose, spec: TargetSpec) -> dict:
    """All targets of one pose (3,) (world x, y, yaw) in house h; the fields of `p3nav_jax.perception.Targets`
    without the batch axis: obj_cls (Ng,), obj_box (Ng, 7), obj_mask, map_latent (C_m,), wp_heatmap (Hh, Hh),
    wp_pos (Pg, 2), wp_mask (Pg,), future_latent (Pg, C_m)."""
    pose = jnp.asarray(pose, jnp.float32)
    cls, box, omask = object_targets(t, h, pose, spec)
    wp, wmask = waypoint_targets(t, h, pose, spec)
    heat = heatmap_target(wp, wmask, spec, open_space_mask(t, h, pose, spec))
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    wxy = pose[:2] + jnp.stack([c * wp[:, 0] - s * wp[:, 1], s * wp[:, 0] + c * wp[:, 1]], -1)
    bearing = pose[2] + jnp.arctan2(wp[:, 1], wp[:, 0])
    future = jnp.where(wmask[:, None], map_latent_at(t, h, wxy, bearing, spec), 0.0)
    return {"obj_cls": cls, "obj_box": box, "obj_mask": omask,
            "map_latent": map_latent_at(t, h, pose[:2], pose[2], spec),
            "wp_heatmap": heat, "wp_pos": wp, "wp_mask": wmask, "future_latent": future}


def batch_targets(t: HouseTables, houses, poses, spec: TargetSpec) -> dict:
    """pose_targets over a batch: houses (B,) int, poses (B, 3) -> dict of (B, ...) arrays."""
    return jax.vmap(lambda h, p: pose_targets(t, h, p, spec))(jnp.asarray(houses), jnp.asarray(poses))


def jitter_poses(t: HouseTables, houses, poses, key, spec: TargetSpec, radius: float, heading: float):
    """Poses moved off their positions: houses (N,) int, poses (N, 3) world (x, y, yaw), radius metres, heading
    radians -> (N, 3). Jittable.

    Position: the first of JITTER_TRIES offsets drawn uniformly over the disc of `radius` whose end lies on a free
    cell of the house's inflated occupancy grid (the grid `envs_mjx.navgraph` inflates by the agent radius, so the
    agent's centre may stand there: never inside furniture or walls) and is reached from the pose in a straight
    line over free cells (`segment_free`: not through a wall into the next room); no offset where none is. Yaw:
    plus uniform in [-heading, heading], wrapped to [-pi, pi). Radius and heading 0 draw nothing and return the
    poses as they are."""
    poses = jnp.asarray(poses, jnp.float32)
    if radius <= 0 and heading <= 0:
        return poses
    if radius <= 0:
        radius = 0.0
    n = poses.shape[0]
    k_r, k_a, k_h = jax.random.split(key, 3)
    r = radius * jnp.sqrt(jax.random.uniform(k_r, (n, JITTER_TRIES)))          # uniform over the disc
    a = jax.random.uniform(k_a, (n, JITTER_TRIES), minval=-math.pi, maxval=math.pi)
    cand = poses[:, None, :2] + jnp.stack([r * jnp.cos(a), r * jnp.sin(a)], -1)  # (N, tries, 2)
    one = lambda h, p, c: (~_occupied(t, h, c, spec)) & segment_free(t, h, p[:2], c, spec, max(radius, 1e-3))
    ok = jax.vmap(one)(jnp.asarray(houses), poses, cand)                       # (N, tries)
    first = jnp.argmax(ok, -1)
    pick = jnp.take_along_axis(cand, first[:, None, None], 1)[:, 0]
    xy = jnp.where(ok.any(-1)[:, None], pick, poses[:, :2])
    yaw = poses[:, 2]
    if heading > 0:
        yaw = yaw + jax.random.uniform(k_h, (n,), minval=-heading, maxval=heading)
        yaw = jnp.mod(yaw + math.pi, 2 * math.pi) - math.pi
    return jnp.concatenate([xy, yaw[:, None]], -1)
