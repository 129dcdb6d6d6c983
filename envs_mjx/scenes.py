"""Seeded procedural houses: rooms by recursive rectangle partition, walls with doorways, furniture.

**contract** `generate_house(seed, cfg=None) -> Scene`.

Layout: a rectangular footprint is split recursively (mostly across its longer side) into
`cfg.min_rooms..cfg.max_rooms` rooms whose sides lie in [room_min_size, room_max_size]; rooms sharing
a long enough wall are adjacent, a random spanning tree of adjacencies gets doors (so every room is
reachable) plus extra doors with probability `extra_door_prob`. Each room owns half of every interior
wall (so both faces carry their room's wall colour) and the full thickness of exterior walls; a door
cuts both halves and a "door frame" lintel fills the gap above `door_height`. Floors and ceilings are
thin boxes per room.

Furniture follows per-room-type plans (wall-backed, corner, free-standing, relative to an anchor such
as chairs around a table) and is accepted only if it stays inside the room, clear of other furniture
and of the zone in front of each doorway, and if the room's free space (inflated by
`layout_clearance`) still joins all of the room's doors in one component holding most of the free
area. Small objects (pillows, mugs, books, ...) are then put on support surfaces of furniture with
their bottom at the surface height; `SceneObject.parent` names the support.

Every primitive is a box, sphere, capsule (vertical) or ellipsoid; rotations are yaw-only. Geometry
goes into the fixed slot layout of `scene_types` (boxes, spheres, capsules, ellipsoids); a house whose
structure does not fit raises ValueError, furniture that would overflow a slot block or
`max_objects` is skipped.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .config import SceneConfig
from .scene_types import (CLASS_ID, GEOM_BOX, GEOM_CAPSULE, GEOM_ELLIPSOID, GEOM_SPHERE, OBJECT_CLASSES,
                          ROOM_TYPES, SLOT_ORDER, Room, Scene, SceneObject, slot_counts)

__all__ = ["generate_house", "validate_scene_config", "geom_z_extent", "geom_footprint", "yaw_of_quat",
           "FLOOR_THICKNESS", "CEILING_THICKNESS", "PARK_Z", "ROOM_FLOOR_RGB", "ROOM_WALL_RGB", "CLASS_RGB"]

FLOOR_THICKNESS = 0.05
CEILING_THICKNESS = 0.05
PARK_Z = -100.0          # unused slots sit far below the floor
UNUSED_SIZE = 1e-3
_SNAP = 0.05             # layout coordinates (room corners, doors) are multiples of this
_EPS = 1e-6
_LAYOUT_RES = 0.1        # raster of the per-room connectivity check
_MAIN_COMPONENT_SHARE = 0.8

ROOM_FLOOR_RGB = {
    "bedroom": (0.62, 0.50, 0.38), "bathroom": (0.80, 0.82, 0.84), "kitchen": (0.70, 0.66, 0.58),
    "living room": (0.55, 0.42, 0.30), "dining room": (0.60, 0.45, 0.32), "office": (0.45, 0.45, 0.52),
    "hallway": (0.50, 0.48, 0.45), "laundry": (0.72, 0.76, 0.70),
}
ROOM_WALL_RGB = {
    "bedroom": (0.82, 0.78, 0.90), "bathroom": (0.72, 0.87, 0.90), "kitchen": (0.95, 0.92, 0.76),
    "living room": (0.93, 0.87, 0.78), "dining room": (0.90, 0.78, 0.70), "office": (0.78, 0.86, 0.78),
    "hallway": (0.88, 0.88, 0.85), "laundry": (0.84, 0.90, 0.96),
}
CEILING_RGB = (0.96, 0.96, 0.96)
DOOR_FRAME_RGB = (0.45, 0.33, 0.22)

# (main, accent) colour per object class; instances vary around these.
CLASS_RGB = {
    "bed": ((0.92, 0.92, 0.95), (0.45, 0.30, 0.20)), "sofa": ((0.30, 0.40, 0.62), (0.24, 0.32, 0.50)),
    "chair": ((0.55, 0.38, 0.24), (0.42, 0.29, 0.18)), "table": ((0.62, 0.43, 0.27), (0.45, 0.32, 0.20)),
    "desk": ((0.72, 0.62, 0.46), (0.30, 0.30, 0.32)), "cabinet": ((0.76, 0.70, 0.62), (0.52, 0.46, 0.40)),
    "shelf": ((0.50, 0.36, 0.22), (0.40, 0.28, 0.17)), "toilet": ((0.97, 0.97, 0.97), (0.88, 0.88, 0.90)),
    "sink": ((0.95, 0.95, 0.97), (0.40, 0.45, 0.55)), "bathtub": ((0.96, 0.96, 0.98), (0.85, 0.87, 0.90)),
    "fridge": ((0.85, 0.87, 0.88), (0.30, 0.30, 0.30)), "stove": ((0.25, 0.25, 0.27), (0.08, 0.08, 0.08)),
    "counter": ((0.55, 0.55, 0.56), (0.85, 0.80, 0.70)), "tv": ((0.05, 0.05, 0.06), (0.35, 0.25, 0.18)),
    "plant": ((0.20, 0.55, 0.22), (0.65, 0.35, 0.20)), "lamp": ((0.98, 0.92, 0.65), (0.25, 0.25, 0.25)),
    "nightstand": ((0.50, 0.35, 0.22), (0.40, 0.28, 0.18)), "wardrobe": ((0.62, 0.48, 0.34), (0.20, 0.20, 0.20)),
    "pillow": ((0.95, 0.93, 0.85), (0.95, 0.93, 0.85)), "cushion": ((0.85, 0.35, 0.30), (0.85, 0.35, 0.30)),
    "mug": ((0.90, 0.82, 0.20), (0.90, 0.82, 0.20)), "vase": ((0.30, 0.60, 0.80), (0.90, 0.30, 0.50)),
    "book": ((0.70, 0.15, 0.15), (0.70, 0.15, 0.15)), "towel": ((0.30, 0.70, 0.75), (0.30, 0.70, 0.75)),
    "washing machine": ((0.95, 0.95, 0.95), (0.30, 0.35, 0.40)), "armchair": ((0.55, 0.25, 0.25), (0.45, 0.20, 0.20)),
    "rug": ((0.65, 0.30, 0.25), (0.65, 0.30, 0.25)), "bowl": ((0.92, 0.90, 0.85), (0.92, 0.90, 0.85)),
}
# Small objects get stronger colour variation (books, mugs and cushions come in many colours).
_SMALL_CLASSES = ("pillow", "cushion", "mug", "vase", "book", "towel", "bowl")


# ----------------------------------------------------------------------------------------------
# config validation
# ----------------------------------------------------------------------------------------------
def validate_scene_config(cfg: SceneConfig) -> None:
    """Raise ValueError naming the first SceneConfig field that cannot give a valid house."""
    def need(ok: bool, name: str, expect: str):
        if not ok:
            raise ValueError(f"SceneConfig.{name} = {getattr(cfg, name)!r}: expected {expect}")
    for name in ("min_rooms", "max_rooms", "max_objects_per_room", "max_boxes", "max_spheres", "max_capsules",
                 "max_ellipsoids", "max_objects", "max_viewpoints"):
        need(isinstance(getattr(cfg, name), (int, np.integer)), name, "an int")
    need(cfg.min_rooms >= 1, "min_rooms", ">= 1")
    need(cfg.max_rooms >= cfg.min_rooms, "max_rooms", f">= min_rooms ({cfg.min_rooms})")
    for name in ("room_min_size", "room_max_size", "wall_height", "wall_thickness", "door_width", "door_height",
                 "viewpoint_spacing", "grid_resolution", "door_clear_depth", "layout_clearance", "max_edge_length"):
        need(getattr(cfg, name) > 0, name, "> 0")
    for name in ("furniture_wall_gap", "free_margin"):
        need(getattr(cfg, name) >= 0, name, ">= 0")
    need(0.0 <= cfg.extra_door_prob <= 1.0, "extra_door_prob", "in [0, 1]")
    need(cfg.room_max_size >= cfg.room_min_size, "room_max_size", f">= room_min_size ({cfg.room_min_size})")
    need(cfg.door_width + 2 * _door_margin(cfg) <= cfg.room_min_size, "door_width",
         f"<= room_min_size - 2 * (wall_thickness + 0.2) = {cfg.room_min_size - 2 * _door_margin(cfg):.3f}")
    need(cfg.door_height < cfg.wall_height, "door_height", f"< wall_height ({cfg.wall_height})")
    need(cfg.wall_thickness < 0.25 * cfg.room_min_size, "wall_thickness", f"< room_min_size / 4")
    need(cfg.max_edge_length >= cfg.viewpoint_spacing, "max_edge_length",
         f">= viewpoint_spacing ({cfg.viewpoint_spacing})")
    need(cfg.max_boxes >= 7 * cfg.max_rooms, "max_boxes",
         f">= 7 * max_rooms = {7 * cfg.max_rooms} (floor, ceiling and walls of every room)")
    for name in ("max_spheres", "max_capsules", "max_ellipsoids", "max_objects", "max_objects_per_room"):
        need(getattr(cfg, name) >= 0, name, ">= 0")
    need(cfg.max_viewpoints >= 2 * cfg.max_rooms, "max_viewpoints", f">= 2 * max_rooms = {2 * cfg.max_rooms}")


def _door_margin(cfg: SceneConfig) -> float:
    """Doorways keep this far from a wall's ends so the perpendicular walls leave them open."""
    return cfg.wall_thickness + 0.2


# ----------------------------------------------------------------------------------------------
# geometry helpers shared with navgraph / export / topdown
# ----------------------------------------------------------------------------------------------
def yaw_of_quat(quat: np.ndarray) -> np.ndarray:
    """(..., 4) (w, x, y, z) yaw-only quaternions -> (...,) yaw about z."""
    q = np.asarray(quat, np.float64)
    return 2.0 * np.arctan2(q[..., 3], q[..., 0])


def _quat_of_yaw(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def geom_z_extent(gtype: np.ndarray, pos: np.ndarray, size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(G,) bottom and top z of vertical-axis geoms (capsules stand upright, rotations are yaw-only)."""
    gtype = np.asarray(gtype)
    half = np.where(gtype == GEOM_BOX, size[:, 2],
                    np.where(gtype == GEOM_SPHERE, size[:, 0],
                             np.where(gtype == GEOM_CAPSULE, size[:, 0] + size[:, 1], size[:, 2])))
    return pos[:, 2] - half, pos[:, 2] + half


def geom_footprint(gtype: np.ndarray, size: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(G,) xy footprint of every geom in its own frame: half extents hx, hy and a `round` flag.

    Boxes are rectangles; spheres and vertical capsules are discs of radius hx (= hy); ellipsoids are
    represented by their bounding rectangle (conservative: a slightly larger obstacle).
    """
    gtype = np.asarray(gtype)
    round_ = (gtype == GEOM_SPHERE) | (gtype == GEOM_CAPSULE)
    hx = size[:, 0].copy()
    hy = np.where(round_, size[:, 0], size[:, 1])
    return hx, hy, round_


# ----------------------------------------------------------------------------------------------
# oriented rectangles (cx, cy, hx, hy, yaw)
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _OBB:
    cx: float
    cy: float
    hx: float
    hy: float
    yaw: float

    def axes(self):
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return (c, s), (-s, c)

    def corners(self) -> np.ndarray:
        (ux, uy), (vx, vy) = self.axes()
        out = []
        for sx, sy in ((1, 1), (-1, 1), (-1, -1), (1, -1)):
            out.append((self.cx + sx * self.hx * ux + sy * self.hy * vx,
                        self.cy + sx * self.hx * uy + sy * self.hy * vy))
        return np.array(out)


def _obb_overlap(a: _OBB, b: _OBB, gap: float = 0.0) -> bool:
    """Separating-axis test: True if the rectangles come closer than `gap` along every axis."""
    d = (b.cx - a.cx, b.cy - a.cy)
    ua, va = a.axes()
    ub, vb = b.axes()
    for ax in (ua, va, ub, vb):
        ra = a.hx * abs(ua[0] * ax[0] + ua[1] * ax[1]) + a.hy * abs(va[0] * ax[0] + va[1] * ax[1])
        rb = b.hx * abs(ub[0] * ax[0] + ub[1] * ax[1]) + b.hy * abs(vb[0] * ax[0] + vb[1] * ax[1])
        if abs(d[0] * ax[0] + d[1] * ax[1]) >= ra + rb + gap:
            return False
    return True


def _obb_inside(o: _OBB, rect: tuple[float, float, float, float]) -> bool:
    c = o.corners()
    return bool(np.all(c[:, 0] >= rect[0] - _EPS) and np.all(c[:, 0] <= rect[2] + _EPS)
                and np.all(c[:, 1] >= rect[1] - _EPS) and np.all(c[:, 1] <= rect[3] + _EPS))


def _obb_distance(o: _OBB, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """Euclidean distance from points to the rectangle (0 inside)."""
    c, s = math.cos(o.yaw), math.sin(o.yaw)
    dx, dy = px - o.cx, py - o.cy
    lx, ly = c * dx + s * dy, -s * dx + c * dy
    ex = np.maximum(np.abs(lx) - o.hx, 0.0)
    ey = np.maximum(np.abs(ly) - o.hy, 0.0)
    return np.hypot(ex, ey)


# ----------------------------------------------------------------------------------------------
# furniture designs: parts in a local frame (front = +y, back = -y against a wall, z = 0 on the floor)
# ----------------------------------------------------------------------------------------------
@dataclass
class _Part:
    gtype: int
    pos: tuple[float, float, float]
    size: tuple[float, float, float]      # MuJoCo size convention
    role: str                              # "main" or "accent" colour


@dataclass
class _Support:
    cx: float
    cy: float
    hx: float
    hy: float
    z: float                               # height of the surface above the object's base


def _box(cx, cy, z0, w, d, h, role="main"):
    return _Part(GEOM_BOX, (cx, cy, z0 + h / 2), (w / 2, d / 2, h / 2), role)


def _sphere(cx, cy, cz, r, role="main"):
    return _Part(GEOM_SPHERE, (cx, cy, cz), (r, 0.0, 0.0), role)


def _capsule(cx, cy, z0, r, half_len, role="main"):
    return _Part(GEOM_CAPSULE, (cx, cy, z0 + half_len + r), (r, half_len, 0.0), role)


def _ellipsoid(cx, cy, z0, a, b, c, role="main"):
    return _Part(GEOM_ELLIPSOID, (cx, cy, z0 + c), (a, b, c), role)


def _part_bounds(p: _Part) -> tuple[float, float, float, float, float, float]:
    x, y, z = p.pos
    if p.gtype == GEOM_BOX:
        ex, ey, ez = p.size
    elif p.gtype == GEOM_SPHERE:
        ex = ey = ez = p.size[0]
    elif p.gtype == GEOM_CAPSULE:
        ex = ey = p.size[0]
        ez = p.size[0] + p.size[1]
    else:
        ex, ey, ez = p.size
    return x - ex, x + ex, y - ey, y + ey, z - ez, z + ez


def _design(cls: str, rng: np.random.Generator, variant: str = "") -> tuple[list[_Part], list[_Support]]:
    u = rng.uniform
    B, S = _box, _Support
    if cls == "bed":
        w, L = u(1.2, 1.8), u(1.95, 2.15)
        hb = u(0.9, 1.1)
        parts = [B(0, 0, 0, w, L, 0.3, "accent"), B(0, 0.03, 0.3, w - 0.06, L - 0.12, 0.2, "main"),
                 B(0, -L / 2 + 0.04, 0, w, 0.08, hb, "accent")]
        # pillows go on the head end of the mattress
        head = -L / 2 + 0.1 + 0.3
        return parts, [S(0, head, w / 2 - 0.06, 0.28, 0.5)]
    if cls == "nightstand":
        w, d, h = u(0.4, 0.5), 0.4, u(0.5, 0.6)
        return [B(0, 0, 0, w, d, h, "main"), B(0, d / 2 + 0.005, h * 0.55, w * 0.4, 0.01, 0.03, "accent")], \
            [S(0, 0, w / 2 - 0.02, d / 2 - 0.02, h)]
    if cls == "wardrobe":
        w, d, h = u(1.0, 1.6), 0.6, u(1.9, 2.05)
        return [B(0, 0, 0, w, d, h, "main"), B(-0.06, d / 2 + 0.01, 0.9, 0.03, 0.02, 0.35, "accent"),
                B(0.06, d / 2 + 0.01, 0.9, 0.03, 0.02, 0.35, "accent")], []
    if cls == "lamp":
        top = u(1.35, 1.55)
        r = u(0.15, 0.19)
        return [B(0, 0, 0, 0.3, 0.3, 0.03, "accent"), _capsule(0, 0, 0.03, 0.02, (top - 0.03) / 2 - 0.02, "accent"),
                _sphere(0, 0, top + 0.5 * r, r, "main")], []
    if cls == "toilet":
        return [B(0, 0.05, 0, 0.38, 0.5, 0.4, "main"), B(0, -0.2, 0.4, 0.42, 0.18, 0.38, "accent"),
                _ellipsoid(0, 0.08, 0.35, 0.2, 0.25, 0.06, "main")], []
    if cls == "sink":
        w = u(0.6, 0.9)
        return [B(0, 0, 0, w, 0.46, 0.8, "accent"), B(0, 0, 0.8, w + 0.02, 0.5, 0.05, "main"),
                _capsule(0, -0.19, 0.85, 0.015, 0.07, "accent")], [S(0, 0.04, w / 2 - 0.03, 0.19, 0.85)]
    if cls == "bathtub":
        L, W, h = u(1.5, 1.75), u(0.7, 0.8), 0.55
        t = 0.08
        return [B(0, 0, 0, L, W, 0.12, "main"), B(0, -W / 2 + t / 2, 0, L, t, h, "main"),
                B(0, W / 2 - t / 2, 0, L, t, h, "main"), B(-L / 2 + t / 2, 0, 0, t, W - 2 * t, h, "accent"),
                B(L / 2 - t / 2, 0, 0, t, W - 2 * t, h, "accent")], []
    if cls == "fridge":
        h = u(1.7, 1.9)
        return [B(0, 0, 0, 0.7, 0.68, h, "main"), B(0.28, 0.35, h * 0.45, 0.03, 0.02, 0.5, "accent")], []
    if cls == "stove":
        return [B(0, 0, 0, 0.6, 0.6, 0.88, "main"), B(0, 0, 0.88, 0.6, 0.6, 0.02, "accent"),
                B(0, -0.275, 0.9, 0.6, 0.05, 0.15, "main")], [S(0, 0.03, 0.27, 0.24, 0.9)]
    if cls == "counter":
        w = u(1.0, 2.2)
        return [B(0, 0, 0, w, 0.58, 0.86, "accent"), B(0, 0, 0.86, w + 0.02, 0.62, 0.04, "main")], \
            [S(0, 0, w / 2 - 0.03, 0.28, 0.9)]
    if cls in ("sofa", "armchair"):
        w = u(1.7, 2.3) if cls == "sofa" else u(0.8, 0.95)
        d = u(0.85, 0.95) if cls == "sofa" else u(0.8, 0.9)
        arm, back, seat_h = 0.15, 0.2, 0.42
        parts = [B(0, back / 2, 0, w - 2 * arm, d - back, seat_h, "main"),
                 B(0, -d / 2 + back / 2, 0, w, back, 0.85, "accent"),
                 B(-w / 2 + arm / 2, 0, 0, arm, d, 0.6, "accent"), B(w / 2 - arm / 2, 0, 0, arm, d, 0.6, "accent")]
        return parts, [S(0, back / 2, w / 2 - arm - 0.02, (d - back) / 2 - 0.02, seat_h)]
    if cls == "tv":
        w = u(1.0, 1.6)
        sh = u(0.5, 0.7)
        return [B(0, 0, 0, w, 0.4, 0.5, "accent"), B(0, -0.1, 0.5, w * 0.8, 0.05, sh, "main")], \
            [S(0, 0.1, w / 2 - 0.03, 0.07, 0.5)]
    if cls == "plant":
        c = u(0.35, 0.5)
        a = u(0.18, 0.26)
        return [B(0, 0, 0, 0.3, 0.3, 0.32, "accent"), _ellipsoid(0, 0, 0.28, a, a, c, "main")], []
    if cls == "rug":
        return [B(0, 0, 0, u(1.6, 2.6), u(1.2, 1.8), 0.01, "main")], []
    if cls == "table":
        if variant == "coffee":
            w, d, h = u(0.9, 1.2), u(0.5, 0.6), 0.45
        else:
            w, d, h = u(1.2, 1.8), u(0.8, 1.0), 0.75
        leg, inset = 0.06, 0.05
        lx, ly = w / 2 - inset - leg / 2, d / 2 - inset - leg / 2
        parts = [B(0, 0, h - 0.04, w, d, 0.04, "main")]
        parts += [B(sx * lx, sy * ly, 0, leg, leg, h - 0.04, "accent") for sx in (-1, 1) for sy in (-1, 1)]
        return parts, [S(0, 0, w / 2 - 0.04, d / 2 - 0.04, h)]
    if cls == "chair":
        w = d = 0.45
        return [B(0, 0, 0.43, w, d, 0.04, "main"), B(0, -d / 2 + 0.025, 0.47, w, 0.05, 0.45, "accent"),
                B(-w / 2 + 0.02, 0, 0, 0.04, d - 0.04, 0.43, "accent"),
                B(w / 2 - 0.02, 0, 0, 0.04, d - 0.04, 0.43, "accent")], []
    if cls == "desk":
        w, d, h = u(1.1, 1.5), 0.65, 0.75
        return [B(0, 0, h - 0.04, w, d, 0.04, "main"), B(-w / 2 + 0.02, 0, 0, 0.04, d - 0.04, h - 0.04, "accent"),
                B(w / 2 - 0.02, 0, 0, 0.04, d - 0.04, h - 0.04, "accent")], [S(0, 0, w / 2 - 0.05, d / 2 - 0.04, h)]
    if cls == "shelf":
        w, d, h = u(0.8, 1.2), 0.35, u(0.9, 1.4)
        return [B(0, 0, 0, w, d, h - 0.03, "accent"), B(0, 0, h - 0.03, w + 0.02, d + 0.01, 0.03, "main")], \
            [S(0, 0, w / 2 - 0.03, d / 2 - 0.02, h)]
    if cls == "cabinet":
        w, d, h = u(0.6, 1.2), 0.45, u(0.8, 1.0)
        return [B(0, 0, 0, w, d, h - 0.03, "accent"), B(0, 0, h - 0.03, w + 0.02, d + 0.01, 0.03, "main")], \
            [S(0, 0, w / 2 - 0.03, d / 2 - 0.03, h)]
    if cls == "washing machine":
        return [B(0, 0, 0, 0.6, 0.6, 0.85, "main"), _sphere(0, 0.22, 0.45, 0.17, "accent")], \
            [S(0, 0, 0.27, 0.27, 0.85)]
    # small objects: z = 0 is their bottom, which is placed on the support surface
    if cls == "pillow":
        return [_ellipsoid(0, 0, 0, u(0.25, 0.32), u(0.15, 0.19), u(0.06, 0.08))], []
    if cls == "cushion":
        s = u(0.32, 0.42)
        return [B(0, 0, 0, s, s, u(0.1, 0.14))], []
    if cls == "mug":
        return [_capsule(0, 0, 0, 0.04, u(0.02, 0.035))], []
    if cls == "vase":
        r, hl = u(0.05, 0.07), u(0.05, 0.1)
        top = 2 * (r + hl)
        return [_capsule(0, 0, 0, r, hl, "main"), _sphere(0, 0, top + 0.03, 0.06, "accent")], []
    if cls == "book":
        return [B(0, 0, 0, u(0.14, 0.18), u(0.2, 0.25), u(0.025, 0.05))], []
    if cls == "towel":
        return [B(0, 0, 0, u(0.28, 0.36), u(0.18, 0.24), u(0.04, 0.06))], []
    if cls == "bowl":
        r = u(0.08, 0.11)
        return [_ellipsoid(0, 0, 0, r, r, u(0.035, 0.05))], []
    raise ValueError(f"no design for object class {cls!r}")


# Per room type: (class, placement, probability, (min count, max count), variant). Order matters:
# anchors come before the items placed relative to them; rugs come first so furniture may stand on them.
_ROOM_PLANS = {
    "bedroom": [("rug", "free", 0.3, (1, 1), ""), ("bed", "wall", 1.0, (1, 1), ""),
                ("nightstand", "beside:bed", 0.85, (1, 2), ""), ("wardrobe", "wall", 0.7, (1, 1), ""),
                ("lamp", "corner", 0.5, (1, 1), ""), ("desk", "wall", 0.25, (1, 1), ""),
                ("chair", "at:desk", 1.0, (1, 1), ""), ("plant", "corner", 0.3, (1, 1), "")],
    "bathroom": [("bathtub", "corner", 0.75, (1, 1), ""), ("toilet", "wall", 1.0, (1, 1), ""),
                 ("sink", "wall", 1.0, (1, 1), ""), ("cabinet", "wall", 0.4, (1, 1), ""),
                 ("plant", "corner", 0.15, (1, 1), "")],
    "kitchen": [("counter", "wall", 1.0, (1, 2), ""), ("fridge", "corner", 0.9, (1, 1), ""),
                ("stove", "wall", 0.9, (1, 1), ""), ("table", "centre", 0.5, (1, 1), ""),
                ("chair", "around:table", 1.0, (2, 4), ""), ("cabinet", "wall", 0.3, (1, 1), ""),
                ("plant", "corner", 0.2, (1, 1), "")],
    "living room": [("rug", "centre", 0.6, (1, 1), ""), ("sofa", "wall", 1.0, (1, 1), ""),
                    ("tv", "opposite:sofa", 0.9, (1, 1), ""), ("table", "front:sofa", 0.7, (1, 1), "coffee"),
                    ("armchair", "free", 0.6, (1, 1), ""), ("lamp", "corner", 0.6, (1, 1), ""),
                    ("plant", "corner", 0.6, (1, 1), ""), ("shelf", "wall", 0.3, (1, 1), "")],
    "dining room": [("rug", "centre", 0.3, (1, 1), ""), ("table", "centre", 1.0, (1, 1), ""),
                    ("chair", "around:table", 1.0, (2, 6), ""), ("cabinet", "wall", 0.6, (1, 1), ""),
                    ("plant", "corner", 0.5, (1, 1), ""), ("lamp", "corner", 0.3, (1, 1), "")],
    "office": [("desk", "wall", 1.0, (1, 1), ""), ("chair", "at:desk", 1.0, (1, 1), ""),
               ("shelf", "wall", 0.9, (1, 2), ""), ("lamp", "corner", 0.5, (1, 1), ""),
               ("plant", "corner", 0.5, (1, 1), ""), ("armchair", "free", 0.3, (1, 1), ""),
               ("cabinet", "wall", 0.3, (1, 1), "")],
    "hallway": [("rug", "centre", 0.5, (1, 1), ""), ("cabinet", "wall", 0.6, (1, 1), ""),
                ("plant", "corner", 0.6, (1, 1), ""), ("shelf", "wall", 0.3, (1, 1), ""),
                ("lamp", "corner", 0.3, (1, 1), "")],
    "laundry": [("washing machine", "wall", 1.0, (1, 2), ""), ("cabinet", "wall", 0.8, (1, 1), ""),
                ("shelf", "wall", 0.5, (1, 1), ""), ("plant", "corner", 0.2, (1, 1), "")],
}
# Small objects per supporting class: (class, probability, max count).
_CHILDREN = {
    "bed": [("pillow", 0.95, 2)], "sofa": [("cushion", 0.9, 3), ("pillow", 0.3, 1)],
    "armchair": [("cushion", 0.6, 1)],
    "table": [("vase", 0.45, 1), ("mug", 0.5, 2), ("bowl", 0.45, 1), ("book", 0.25, 1)],
    "counter": [("mug", 0.5, 2), ("bowl", 0.6, 1), ("vase", 0.2, 1)], "desk": [("book", 0.7, 2), ("mug", 0.5, 1)],
    "shelf": [("book", 0.9, 3), ("vase", 0.35, 1)], "nightstand": [("book", 0.5, 1), ("mug", 0.25, 1)],
    "cabinet": [("vase", 0.4, 1), ("towel", 0.3, 1), ("bowl", 0.2, 1), ("book", 0.2, 1)],
    "sink": [("towel", 0.7, 1)], "washing machine": [("towel", 0.6, 2)], "stove": [("bowl", 0.3, 1)],
    "tv": [("vase", 0.3, 1)],
}
_TRAVERSABLE_CLASSES = ("rug",)     # traversable: may overlap furniture, ignored by the clearance check


# ----------------------------------------------------------------------------------------------
# layout: footprint partition, adjacency, doors, room types
# ----------------------------------------------------------------------------------------------
def _snap(v: float) -> float:
    return round(v / _SNAP) * _SNAP


def _partition(rng: np.random.Generator, n: int, cfg: SceneConfig) -> list[tuple[float, float, float, float]] | None:
    lo, hi = cfg.room_min_size, cfg.room_max_size
    mean_side = 0.5 * (lo + hi)
    area = n * rng.uniform(0.7, 1.15) * mean_side ** 2
    aspect = math.exp(rng.uniform(-1.1, 1.1))
    W = max(lo, _snap(math.sqrt(area * aspect)))
    H = max(lo, _snap(area / W))
    rects = [(0.0, 0.0, W, H)]
    while len(rects) < n:
        sides = [max(r[2] - r[0], r[3] - r[1]) for r in rects]
        cand = [k for k, s in enumerate(sides) if s >= 2 * lo - _EPS]
        if not cand:
            return None
        areas = np.array([(rects[k][2] - rects[k][0]) * (rects[k][3] - rects[k][1]) for k in cand])
        k = cand[int(rng.choice(len(cand), p=areas / areas.sum()))]
        x0, y0, x1, y1 = rects[k]
        along_x = (x1 - x0) >= (y1 - y0)
        if min(x1 - x0, y1 - y0) >= 2 * lo - _EPS and rng.uniform() < 0.3:
            along_x = not along_x
        L = (x1 - x0) if along_x else (y1 - y0)
        t = _snap(float(np.clip(L * rng.uniform(0.35, 0.65), lo, L - lo)))
        t = min(max(t, lo), L - lo)
        if along_x:
            new = [(x0, y0, x0 + t, y1), (x0 + t, y0, x1, y1)]
        else:
            new = [(x0, y0, x1, y0 + t), (x0, y0 + t, x1, y1)]
        rects = rects[:k] + new + rects[k + 1:]
    if any(max(r[2] - r[0], r[3] - r[1]) > hi + _EPS or min(r[2] - r[0], r[3] - r[1]) < lo - _EPS for r in rects):
        return None
    return rects


def _adjacencies(rects, cfg: SceneConfig) -> list[tuple[int, int, int, float, float, float]]:
    """(i, j, axis, line, lo, hi): rooms i, j share the wall segment [lo, hi] on line x = line (axis 0)
    or y = line (axis 1), long enough for a door away from the segment's ends."""
    need = cfg.door_width + 2 * _door_margin(cfg)
    out = []
    for i in range(len(rects)):
        for j in range(i + 1, len(rects)):
            a, b = rects[i], rects[j]
            for axis, (a_lo, a_hi, b_lo, b_hi, oa0, oa1, ob0, ob1) in enumerate((
                    (a[0], a[2], b[0], b[2], a[1], a[3], b[1], b[3]),
                    (a[1], a[3], b[1], b[3], a[0], a[2], b[0], b[2]))):
                for line in (a_hi,) if abs(a_hi - b_lo) < _EPS else (a_lo,) if abs(a_lo - b_hi) < _EPS else ():
                    lo, hi = max(oa0, ob0), min(oa1, ob1)
                    if hi - lo >= need - _EPS:
                        out.append((i, j, axis, line, lo, hi))
    return out


def _choose_doors(rng, n, adj, cfg) -> list[dict] | None:
    order = rng.permutation(len(adj))
    parent = list(range(n))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i
    chosen = []
    for k in order:
        i, j = adj[k][:2]
        ri, rj = find(i), find(j)
        if ri != rj:
            parent[ri] = rj
            chosen.append(int(k))
        elif rng.uniform() < cfg.extra_door_prob:
            chosen.append(int(k))
    if len({find(i) for i in range(n)}) != 1:
        return None
    doors = []
    m = _door_margin(cfg) + cfg.door_width / 2
    for k in sorted(chosen):
        i, j, axis, line, lo, hi = adj[k]
        c = _snap(rng.uniform(lo + m, hi - m))
        c = min(max(c, lo + m), hi - m)
        center = (line, c) if axis == 0 else (c, line)
        doors.append(dict(rooms=(i, j), axis=axis, line=line, along=c, center=center, width=cfg.door_width))
    return doors


_KIND_SIZE_RANK = {"living room": 5.0, "dining room": 4.0, "kitchen": 3.5, "bedroom": 3.0, "office": 2.5,
                   "hallway": 2.0, "laundry": 1.0, "bathroom": 1.0}
_EXTRA_KINDS = ("bedroom", "office", "dining room", "bathroom", "hallway", "laundry")
_EXTRA_WEIGHTS = np.array([0.26, 0.16, 0.16, 0.14, 0.14, 0.14])


def _room_kinds(rng, rects) -> list[str]:
    n = len(rects)
    kinds = ["living room", "kitchen", "bedroom", "bathroom"][:n]
    while len(kinds) < n:
        kinds.append(_EXTRA_KINDS[int(rng.choice(len(_EXTRA_KINDS), p=_EXTRA_WEIGHTS))])
    # big rooms become living/dining rooms, small ones bathrooms and laundries (with some noise)
    score = np.array([_KIND_SIZE_RANK[k] + rng.uniform(0, 1.5) for k in kinds])
    kinds_sorted = [kinds[i] for i in np.argsort(-score, kind="stable")]
    areas = np.array([(r[2] - r[0]) * (r[3] - r[1]) for r in rects])
    out = [""] * n
    for rank, idx in enumerate(np.argsort(-areas, kind="stable")):
        out[int(idx)] = kinds_sorted[rank]
    return out


# ----------------------------------------------------------------------------------------------
# geometry accumulation with slot budgets
# ----------------------------------------------------------------------------------------------
@dataclass
class _Geom:
    gtype: int
    pos: np.ndarray
    size: np.ndarray
    yaw: float
    rgb: tuple[float, float, float]
    cls: int
    obj: int
    room: int


class _Budget:
    def __init__(self, cfg: SceneConfig):
        self.limit = slot_counts(cfg)
        self.used = {t: 0 for t in SLOT_ORDER}
        self.max_objects = cfg.max_objects

    def fits(self, parts: list[_Part], n_objects: int) -> bool:
        if n_objects + 1 > self.max_objects:
            return False
        need = {t: 0 for t in SLOT_ORDER}
        for p in parts:
            need[p.gtype] += 1
        return all(self.used[t] + need[t] <= self.limit[t] for t in SLOT_ORDER)

    def take(self, parts: list[_Part]):
        for p in parts:
            self.used[p.gtype] += 1


def _structure(rooms: list[Room], doors: list[dict], cfg: SceneConfig, footprint) -> list[_Geom]:
    """Floors, ceilings, each room's share of its walls (cut by doorways) and door lintels."""
    t, H = cfg.wall_thickness, cfg.wall_height
    fx0, fy0, fx1, fy1 = footprint
    geoms: list[_Geom] = []

    def box(x0, y0, z0, x1, y1, z1, rgb, cls, room):
        geoms.append(_Geom(GEOM_BOX, np.array([(x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2]),
                           np.array([(x1 - x0) / 2, (y1 - y0) / 2, (z1 - z0) / 2]), 0.0, rgb, cls, -1, room))

    for r in rooms:
        x0, y0, x1, y1 = r.rect
        box(x0, y0, -FLOOR_THICKNESS, x1, y1, 0.0, ROOM_FLOOR_RGB[r.kind], CLASS_ID["floor"], r.room_id)
        box(x0, y0, H, x1, y1, H + CEILING_THICKNESS, CEILING_RGB, CLASS_ID["ceiling"], r.room_id)
        wall_rgb = ROOM_WALL_RGB[r.kind]
        # side: (axis of the wall line, line coordinate, inward sign, along-range)
        for axis, line, inward, a0, a1 in ((1, y0, +1, x0, x1), (1, y1, -1, x0, x1),
                                           (0, x0, +1, y0, y1), (0, x1, -1, y0, y1)):
            boundary = (fy0, fy1) if axis == 1 else (fx0, fx1)
            exterior = any(abs(line - b) < _EPS for b in boundary)
            inner = line + inward * t / 2
            outer = line - inward * t / 2 if exterior else line
            n0, n1 = min(inner, outer), max(inner, outer)
            if exterior:   # close the outer corners of the house
                lo_b, hi_b = (fx0, fx1) if axis == 1 else (fy0, fy1)
                a0 = a0 - t / 2 if abs(a0 - lo_b) < _EPS else a0
                a1 = a1 + t / 2 if abs(a1 - hi_b) < _EPS else a1
            cuts = sorted((d["along"] - d["width"] / 2, d["along"] + d["width"] / 2) for d in doors
                          if d["axis"] == axis and abs(d["line"] - line) < _EPS and r.room_id in d["rooms"])
            pieces, start = [], a0
            for c0, c1 in cuts:
                pieces.append((start, c0))
                start = c1
            pieces.append((start, a1))
            for p0, p1 in pieces:
                if p1 - p0 < 1e-3:
                    continue
                if axis == 1:
                    box(p0, n0, 0.0, p1, n1, H, wall_rgb, CLASS_ID["wall"], r.room_id)
                else:
                    box(n0, p0, 0.0, n1, p1, H, wall_rgb, CLASS_ID["wall"], r.room_id)
    for d in doors:
        c0, c1 = d["along"] - d["width"] / 2, d["along"] + d["width"] / 2
        l0, l1 = d["line"] - t / 2, d["line"] + t / 2
        if d["axis"] == 1:
            box(c0, l0, cfg.door_height, c1, l1, H, DOOR_FRAME_RGB, CLASS_ID["door frame"], d["rooms"][0])
        else:
            box(l0, c0, cfg.door_height, l1, c1, H, DOOR_FRAME_RGB, CLASS_ID["door frame"], d["rooms"][0])
    return geoms


# ----------------------------------------------------------------------------------------------
# furniture placement inside one room
# ----------------------------------------------------------------------------------------------
@dataclass
class _Placed:
    object_id: int
    cls: str
    obb: _OBB
    parts: list[_Part]            # local frame, re-centred on the footprint
    supports: list[_Support]
    base_z: float
    side: int                     # wall side index it backs onto (-1 if none)


class _RoomLayout:
    """Free-space bookkeeping of one room: interior rectangle, doorway clear zones, placed furniture and
    a coarse raster of cells closer than `layout_clearance` to walls or furniture."""

    def __init__(self, room: Room, doors: list[dict], cfg: SceneConfig):
        self.room, self.cfg = room, cfg
        x0, y0, x1, y1 = room.rect
        h = cfg.wall_thickness / 2
        self.interior = (x0 + h, y0 + h, x1 - h, y1 - h)
        self.placed: list[_Placed] = []
        self.zones: list[_OBB] = []
        c = cfg.layout_clearance
        ix0, iy0, ix1, iy1 = self.interior
        self.xs = np.arange(ix0 + _LAYOUT_RES / 2, ix1, _LAYOUT_RES)
        self.ys = np.arange(iy0 + _LAYOUT_RES / 2, iy1, _LAYOUT_RES)
        self.px, self.py = np.meshgrid(self.xs, self.ys)
        self.blocked = ((self.px - ix0 < c) | (ix1 - self.px < c) | (self.py - iy0 < c) | (iy1 - self.py < c))
        self.anchors = []
        for d in doors:
            if room.room_id not in d["rooms"]:
                continue
            inward = self._inward(d)
            depth = cfg.door_clear_depth
            cx, cy = d["center"]
            zc = (cx + inward[0] * (h + depth / 2), cy + inward[1] * (h + depth / 2))
            along_half = d["width"] / 2 + 0.15
            yaw = 0.0 if d["axis"] == 1 else math.pi / 2
            self.zones.append(_OBB(zc[0], zc[1], along_half, depth / 2, yaw))
            ax, ay = cx + inward[0] * (h + c + 0.15), cy + inward[1] * (h + c + 0.15)
            self.anchors.append((int(np.clip(round((ay - self.ys[0]) / _LAYOUT_RES), 0, len(self.ys) - 1)),
                                 int(np.clip(round((ax - self.xs[0]) / _LAYOUT_RES), 0, len(self.xs) - 1))))

    def _inward(self, d) -> tuple[float, float]:
        x0, y0, x1, y1 = self.room.rect
        if d["axis"] == 0:
            return (1.0, 0.0) if abs(d["line"] - x0) < _EPS else (-1.0, 0.0)
        return (0.0, 1.0) if abs(d["line"] - y0) < _EPS else (0.0, -1.0)

    def accept(self, cls: str, obb: _OBB) -> np.ndarray | None:
        """The new blocked raster if `obb` can stand here, else None."""
        cfg = self.cfg
        g = cfg.furniture_wall_gap
        ix0, iy0, ix1, iy1 = self.interior
        if not _obb_inside(obb, (ix0 + g - 1e-4, iy0 + g - 1e-4, ix1 - g + 1e-4, iy1 - g + 1e-4)):
            return None
        rug = cls in _TRAVERSABLE_CLASSES
        if not rug:
            for p in self.placed:
                if p.cls not in _TRAVERSABLE_CLASSES and _obb_overlap(obb, p.obb, gap=0.04):
                    return None
        for z in self.zones:
            if _obb_overlap(obb, z):
                return None
        if rug:
            return self.blocked
        new = self.blocked | (_obb_distance(obb, self.px, self.py) < cfg.layout_clearance)
        free = (~new).astype(np.uint8)
        _, labels = cv2.connectedComponents(free, connectivity=8)
        anchor_labels = {int(labels[a]) for a in self.anchors}
        if 0 in anchor_labels or len(anchor_labels) != 1:
            return None
        main = anchor_labels.pop()
        if (labels == main).sum() < _MAIN_COMPONENT_SHARE * free.sum():
            return None
        return new

    # --- candidate poses ---------------------------------------------------------------------
    def wall_pose(self, rng, hx, hy, side=None, along=None):
        """Back of the object against wall `side` (0 south, 1 north, 2 west, 3 east)."""
        ix0, iy0, ix1, iy1 = self.interior
        g = self.cfg.furniture_wall_gap
        side = int(rng.integers(4)) if side is None else side
        lo, hi = ((ix0, ix1) if side < 2 else (iy0, iy1))
        a_lo, a_hi = lo + g + hx, hi - g - hx
        if a_lo > a_hi:
            return None
        a = float(np.clip(along, a_lo, a_hi)) if along is not None else rng.uniform(a_lo, a_hi)
        if side == 0:
            return a, iy0 + g + hy, 0.0, side
        if side == 1:
            return a, iy1 - g - hy, math.pi, side
        if side == 2:
            return ix0 + g + hy, a, -math.pi / 2, side
        return ix1 - g - hy, a, math.pi / 2, side

    def corner_pose(self, rng, hx, hy):
        side = int(rng.integers(4))
        ix0, iy0, ix1, iy1 = self.interior
        lo, hi = ((ix0, ix1) if side < 2 else (iy0, iy1))
        return self.wall_pose(rng, hx, hy, side, along=lo if rng.uniform() < 0.5 else hi)

    def free_pose(self, rng, hx, hy):
        ix0, iy0, ix1, iy1 = self.interior
        m = self.cfg.free_margin + math.hypot(hx, hy)
        if ix0 + m > ix1 - m or iy0 + m > iy1 - m:
            return None
        yaw = int(rng.integers(4)) * math.pi / 2 + rng.uniform(-0.35, 0.35)
        return rng.uniform(ix0 + m, ix1 - m), rng.uniform(iy0 + m, iy1 - m), yaw, -1

    def centre_pose(self, rng, hx, hy):
        ix0, iy0, ix1, iy1 = self.interior
        cx, cy = (ix0 + ix1) / 2 + rng.uniform(-0.3, 0.3), (iy0 + iy1) / 2 + rng.uniform(-0.3, 0.3)
        yaw = (0.0 if ix1 - ix0 >= iy1 - iy0 else math.pi / 2) + rng.uniform(-0.1, 0.1)
        return cx, cy, yaw, -1


def _local_to_world(anchor: _OBB, lx: float, ly: float) -> tuple[float, float]:
    c, s = math.cos(anchor.yaw), math.sin(anchor.yaw)
    return anchor.cx + c * lx - s * ly, anchor.cy + s * lx + c * ly


def _recentre(parts: list[_Part], supports: list[_Support]):
    """Shift a design so its xy bounding box is centred at the origin; returns half extents and height."""
    b = np.array([_part_bounds(p) for p in parts])
    ox, oy = (b[:, 0].min() + b[:, 1].max()) / 2, (b[:, 2].min() + b[:, 3].max()) / 2
    parts = [_Part(p.gtype, (p.pos[0] - ox, p.pos[1] - oy, p.pos[2]), p.size, p.role) for p in parts]
    supports = [_Support(s.cx - ox, s.cy - oy, s.hx, s.hy, s.z) for s in supports]
    hx, hy = (b[:, 1].max() - b[:, 0].min()) / 2, (b[:, 3].max() - b[:, 2].min()) / 2
    return parts, supports, hx, hy, float(b[:, 5].max())


def _candidate_poses(rng, layout: _RoomLayout, mode: str, hx, hy, placed_by_cls):
    """Yield up to a fixed number of candidate (cx, cy, yaw, side) poses for one placement mode."""
    kind, _, ref = mode.partition(":")
    anchors = placed_by_cls.get(ref, []) if ref else []
    for _ in range(24):
        pose = None
        if kind == "wall":
            pose = layout.wall_pose(rng, hx, hy)
        elif kind == "corner":
            pose = layout.corner_pose(rng, hx, hy)
        elif kind == "free":
            pose = layout.free_pose(rng, hx, hy)
        elif kind == "centre":
            pose = layout.centre_pose(rng, hx, hy)
        elif anchors:
            a = anchors[int(rng.integers(len(anchors)))]
            o = a.obb
            if kind == "beside":      # next to the anchor along the same wall, same orientation
                sx = 1 if rng.uniform() < 0.5 else -1
                lx = sx * (o.hx + 0.06 + hx)
                cx, cy = _local_to_world(o, lx, -o.hy + hy)
                pose = (cx, cy, o.yaw, a.side)
            elif kind == "at":        # in front of the anchor, facing it
                cx, cy = _local_to_world(o, rng.uniform(-0.15, 0.15) * o.hx, o.hy + 0.08 + hy)
                pose = (cx, cy, o.yaw + math.pi, -1)
            elif kind == "front":     # coffee table in front of the sofa
                cx, cy = _local_to_world(o, 0.0, o.hy + rng.uniform(0.4, 0.6) + hy)
                pose = (cx, cy, o.yaw, -1)
            elif kind == "around":    # chairs on the long sides and the ends of a table, facing it
                slot = int(rng.integers(6))
                if slot < 4:
                    sy = 1 if slot % 2 == 0 else -1
                    lx = (-0.5 if slot < 2 else 0.5) * (o.hx - hx) * rng.uniform(0.6, 1.0) if o.hx > 1.5 * hx else 0.0
                    cx, cy = _local_to_world(o, lx, sy * (o.hy + 0.08 + hy))
                    yaw = o.yaw + (math.pi if sy > 0 else 0.0)
                else:
                    sx = 1 if slot == 4 else -1
                    cx, cy = _local_to_world(o, sx * (o.hx + 0.08 + hy), 0.0)
                    yaw = o.yaw + (math.pi / 2 if sx > 0 else -math.pi / 2)
                pose = (cx, cy, yaw, -1)
            elif kind == "opposite":  # against the wall facing the anchor
                side = {0: 1, 1: 0, 2: 3, 3: 2}.get(a.side)
                if side is not None and rng.uniform() < 0.8:
                    along = (o.cx if side < 2 else o.cy) + rng.uniform(-0.3, 0.3)
                    pose = layout.wall_pose(rng, hx, hy, side, along)
                else:
                    pose = layout.wall_pose(rng, hx, hy)
        elif ref:
            # the anchor was not placed: fall back to an ordinary pose (or nothing for chairs/tables)
            if kind in ("opposite",):
                pose = layout.wall_pose(rng, hx, hy)
            elif kind == "front":
                pose = layout.free_pose(rng, hx, hy)
            else:
                return
        if pose is not None:
            yield pose


def _colour(rng, cls: str) -> dict[str, tuple[float, float, float]]:
    main, accent = CLASS_RGB[cls]
    if cls in _SMALL_CLASSES:
        jitter = rng.uniform(-0.18, 0.18, 3)
    else:
        jitter = rng.uniform(-0.05, 0.05, 3)
    scale = rng.uniform(0.88, 1.08)
    f = lambda c: tuple(float(v) for v in np.clip(np.array(c) * scale + jitter, 0.02, 1.0))
    return {"main": f(main), "accent": f(accent)}


def _emit(parts, obb: _OBB, base_z, rgb, cls, obj, room) -> list[_Geom]:
    out = []
    for p in parts:
        x, y = _local_to_world(obb, p.pos[0], p.pos[1])
        out.append(_Geom(p.gtype, np.array([x, y, base_z + p.pos[2]]), np.array(p.size, float), obb.yaw,
                         rgb[p.role], CLASS_ID[cls], obj, room))
    return out


# ----------------------------------------------------------------------------------------------
# the generator
# ----------------------------------------------------------------------------------------------
def generate_house(seed: int, cfg: SceneConfig | None = None) -> Scene:
    """A furnished multi-room house, a pure function of (seed, cfg)."""
    cfg = SceneConfig() if cfg is None else cfg
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed = {seed!r}: expected a non-negative int")
    validate_scene_config(cfg)
    rng = np.random.default_rng([int(seed), 0x5CE4E])
    n = int(rng.integers(cfg.min_rooms, cfg.max_rooms + 1))

    for _ in range(1000):
        rects = _partition(rng, n, cfg)
        if rects is None:
            continue
        doors = _choose_doors(rng, n, _adjacencies(rects, cfg), cfg)
        if doors is not None:
            break
    else:
        raise ValueError(f"SceneConfig.room_max_size = {cfg.room_max_size}: no layout of {n} rooms with sides in "
                         f"[room_min_size, room_max_size] = [{cfg.room_min_size}, {cfg.room_max_size}] found")
    kinds = _room_kinds(rng, rects)
    rooms = [Room(i, kinds[i], tuple(float(v) for v in r)) for i, r in enumerate(rects)]
    footprint = (min(r[0] for r in rects), min(r[1] for r in rects), max(r[2] for r in rects), max(r[3] for r in rects))

    geoms = _structure(rooms, doors, cfg, footprint)
    budget = _Budget(cfg)
    counts = {t: sum(g.gtype == t for g in geoms) for t in SLOT_ORDER}
    if counts[GEOM_BOX] > cfg.max_boxes:
        raise ValueError(f"SceneConfig.max_boxes = {cfg.max_boxes}: the {n}-room house needs {counts[GEOM_BOX]} boxes "
                         f"for floors, ceilings and walls alone (raise max_boxes or lower max_rooms)")
    budget.used[GEOM_BOX] = counts[GEOM_BOX]

    objects: list[SceneObject] = []
    layouts = [_RoomLayout(r, doors, cfg) for r in rooms]
    placed_all: list[_Placed] = []

    # pass 1: floor-standing furniture of every room (before small objects, so slots go to furniture first)
    for room, layout in zip(rooms, layouts):
        placed_by_cls: dict[str, list[_Placed]] = {}
        n_room = 0
        for cls, mode, prob, (cmin, cmax), variant in _ROOM_PLANS[room.kind]:
            if rng.uniform() >= prob:
                continue
            for _ in range(int(rng.integers(cmin, cmax + 1))):
                if n_room >= cfg.max_objects_per_room:
                    break
                parts, supports = _design(cls, rng, variant)
                parts, supports, hx, hy, top = _recentre(parts, supports)
                if not budget.fits(parts, len(objects)):
                    continue
                for cx, cy, yaw, side in _candidate_poses(rng, layout, mode, hx, hy, placed_by_cls):
                    obb = _OBB(cx, cy, hx, hy, yaw)
                    new_blocked = layout.accept(cls, obb)
                    if new_blocked is None:
                        continue
                    layout.blocked = new_blocked
                    oid = len(objects)
                    p = _Placed(oid, cls, obb, parts, supports, 0.0, side)
                    layout.placed.append(p)
                    placed_by_cls.setdefault(cls, []).append(p)
                    placed_all.append(p)
                    budget.take(parts)
                    geoms += _emit(parts, obb, 0.0, _colour(rng, cls), cls, oid, room.room_id)
                    objects.append(SceneObject(oid, cls, _floats(cx, cy, top / 2), _floats(2 * hx, 2 * hy, top),
                                               float(yaw), -1, room.room_id))
                    n_room += 1
                    break

    # pass 2: small objects on support surfaces
    for p in placed_all:
        if not p.supports:
            continue
        on_top: list[list[_OBB]] = [[] for _ in p.supports]
        for child, prob, cmax in _CHILDREN.get(p.cls, []):
            if rng.uniform() >= prob:
                continue
            for _ in range(int(rng.integers(1, cmax + 1))):
                cparts, _s = _design(child, rng)
                cparts, _s, hx, hy, top = _recentre(cparts, [])
                if not budget.fits(cparts, len(objects)):
                    continue
                k = int(rng.integers(len(p.supports)))
                s = p.supports[k]
                jitter = 0.15 if child in ("pillow", "cushion") else 0.5
                for _try in range(20):
                    rel_yaw = rng.uniform(-jitter, jitter)
                    local = _OBB(s.cx + rng.uniform(-s.hx, s.hx), s.cy + rng.uniform(-s.hy, s.hy), hx, hy, rel_yaw)
                    if not _obb_inside(local, (s.cx - s.hx, s.cy - s.hy, s.cx + s.hx, s.cy + s.hy)):
                        continue
                    if any(_obb_overlap(local, o, gap=0.02) for o in on_top[k]):
                        continue
                    on_top[k].append(local)
                    wx, wy = _local_to_world(p.obb, local.cx, local.cy)
                    obb = _OBB(wx, wy, hx, hy, p.obb.yaw + rel_yaw)
                    oid = len(objects)
                    base = p.base_z + s.z
                    budget.take(cparts)
                    room_id = objects[p.object_id].room
                    geoms += _emit(cparts, obb, base, _colour(rng, child), child, oid, room_id)
                    objects.append(SceneObject(oid, child, _floats(wx, wy, base + top / 2),
                                               _floats(2 * hx, 2 * hy, top), float(obb.yaw), p.object_id, room_id))
                    break

    arrays = _fill_slots(geoms, cfg)
    return Scene(seed=int(seed), cfg=cfg, rooms=rooms, objects=objects, bounds=footprint,
                 extras=dict(doors=[dict(rooms=d["rooms"], axis=d["axis"], center=d["center"], width=d["width"])
                                    for d in doors]),
                 **arrays)


def _floats(*v) -> tuple[float, ...]:
    return tuple(float(x) for x in v)


def _fill_slots(geoms: list[_Geom], cfg: SceneConfig) -> dict[str, np.ndarray]:
    counts = slot_counts(cfg)
    G = sum(counts.values())
    out = dict(
        geom_type=np.concatenate([np.full(c, t, np.int32) for t, c in counts.items()]),
        geom_pos=np.tile(np.array([0.0, 0.0, PARK_Z]), (G, 1)),
        geom_quat=np.tile(np.array([1.0, 0.0, 0.0, 0.0]), (G, 1)),
        geom_size=np.full((G, 3), UNUSED_SIZE),
        geom_rgba=np.zeros((G, 4)),
        geom_class=np.full(G, -1, np.int32),
        geom_object=np.full(G, -1, np.int32),
        geom_room=np.full(G, -1, np.int32),
        geom_mask=np.zeros(G, bool),
    )
    start, offset = 0, {}
    for t, c in counts.items():
        offset[t] = start
        start += c
    used = {t: 0 for t in counts}
    for g in geoms:
        if used[g.gtype] >= counts[g.gtype]:
            name = {GEOM_BOX: "max_boxes", GEOM_SPHERE: "max_spheres", GEOM_CAPSULE: "max_capsules",
                    GEOM_ELLIPSOID: "max_ellipsoids"}[g.gtype]
            raise ValueError(f"SceneConfig.{name} = {counts[g.gtype]}: the house needs more slots of this type")
        i = offset[g.gtype] + used[g.gtype]
        used[g.gtype] += 1
        if g.size[0] <= 0 or (g.gtype in (GEOM_BOX, GEOM_ELLIPSOID) and np.any(g.size <= 0)) or \
                (g.gtype == GEOM_CAPSULE and g.size[1] <= 0):
            raise ValueError(f"geom of class {g.cls} has a non-positive size {g.size}")
        # MuJoCo ignores the unused size entries of spheres / capsules; keep them small but positive
        size = np.where(g.size > 0, g.size, UNUSED_SIZE)
        out["geom_pos"][i] = g.pos
        out["geom_quat"][i] = _quat_of_yaw(g.yaw)
        out["geom_size"][i] = size
        out["geom_rgba"][i] = (*g.rgb, 1.0)
        out["geom_class"][i] = g.cls
        out["geom_object"][i] = g.obj
        out["geom_room"][i] = g.room
        out["geom_mask"][i] = True
    out["geom_pos"] = out["geom_pos"].astype(np.float64)
    return out


assert len(set(OBJECT_CLASSES) - set(CLASS_RGB)) == 0 and set(_ROOM_PLANS) == set(ROOM_TYPES)
