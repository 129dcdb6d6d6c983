"""The `Scene` record shared by the house generator, the navigation graph, the MJX model and the renderer.

Geometry is stored in the fixed slot layout of the MJX template model: boxes first, then spheres,
capsules and ellipsoids, each block padded to its configured maximum (`SceneConfig.max_*`), so that
scenes of different sizes stack into one batch and slot i of every scene is geom i of the template.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .config import SceneConfig

# MuJoCo geom type codes (mujoco.mjtGeom); cylinders are deliberately absent (mjx.ray skips them).
GEOM_SPHERE, GEOM_CAPSULE, GEOM_ELLIPSOID, GEOM_BOX = 2, 3, 4, 6
SLOT_ORDER = (GEOM_BOX, GEOM_SPHERE, GEOM_CAPSULE, GEOM_ELLIPSOID)

ROOM_TYPES = ("bedroom", "bathroom", "kitchen", "living room", "dining room", "office", "hallway", "laundry")

# Semantic classes: structure first, then furniture and small objects (>= 24 object classes).
STRUCTURE_CLASSES = ("floor", "wall", "ceiling", "door frame")
OBJECT_CLASSES = (
    "bed", "sofa", "chair", "table", "desk", "cabinet", "shelf", "toilet", "sink", "bathtub", "fridge", "stove",
    "counter", "tv", "plant", "lamp", "nightstand", "wardrobe", "pillow", "cushion", "mug", "vase", "book",
    "towel", "washing machine", "armchair", "rug", "bowl",
)
SEMANTIC_CLASSES = STRUCTURE_CLASSES + OBJECT_CLASSES
CLASS_ID = {name: i for i, name in enumerate(SEMANTIC_CLASSES)}
NUM_CLASSES = len(SEMANTIC_CLASSES)


def slot_counts(cfg: SceneConfig) -> dict[int, int]:
    """Geom slots per type, in SLOT_ORDER."""
    return {GEOM_BOX: cfg.max_boxes, GEOM_SPHERE: cfg.max_spheres, GEOM_CAPSULE: cfg.max_capsules,
            GEOM_ELLIPSOID: cfg.max_ellipsoids}


def slot_types(cfg: SceneConfig) -> np.ndarray:
    """(G,) int32 geom type of every template slot."""
    return np.concatenate([np.full(n, t, np.int32) for t, n in slot_counts(cfg).items()])


def slot_limit_mask(cfg: SceneConfig, limits: tuple[int, ...]) -> np.ndarray:
    """(G,) bool: the slots within `limits` (per type in SLOT_ORDER: the first limits[i] slots of that type's block;
    () = every slot). A house fills each type's block from its start (`scenes._fill_slots`), so the slots past a
    limit that covers every house's count are parked in all of them."""
    counts = slot_counts(cfg)
    if not limits:
        return np.ones(sum(counts.values()), bool)
    if len(limits) != len(SLOT_ORDER) or any(int(n) < 0 for n in limits):
        raise ValueError(f"render.slot_limits: expected () or {len(SLOT_ORDER)} ints >= 0 (boxes, spheres, capsules, "
                         f"ellipsoids), got {tuple(limits)}")
    return np.concatenate([np.arange(n) < int(lim) for n, lim in zip(counts.values(), limits)])


def slot_usage(geom_type: np.ndarray, geom_mask: np.ndarray) -> tuple[int, ...]:
    """Per type in SLOT_ORDER, how far into its block a house's used slots reach: the smallest slot_limits that
    renders every used slot of the house (geom_type, geom_mask (G,) in the slot layout)."""
    out = []
    for t in SLOT_ORDER:
        used = np.asarray(geom_mask, bool)[np.asarray(geom_type) == t]
        out.append(int(np.flatnonzero(used)[-1]) + 1 if used.any() else 0)
    return tuple(out)


@dataclass
class Room:
    room_id: int
    kind: str                      # one of ROOM_TYPES
    rect: tuple[float, float, float, float]   # x0, y0, x1, y1 (metres, world frame, z up)


@dataclass
class SceneObject:
    object_id: int                 # instance id (index into Scene.objects)
    cls: str                       # one of OBJECT_CLASSES
    center: tuple[float, float, float]
    size: tuple[float, float, float]          # full extents along the object's own x, y, z
    yaw: float                     # radians about z
    parent: int                    # object_id of the supporting furniture, -1 if it stands on the floor
    room: int                      # room_id


@dataclass
class Scene:
    """One generated house. Arrays are numpy; geom arrays have G = sum of the slot counts.

    geom_type (G,) int32, geom_pos (G, 3), geom_quat (G, 4) as (w, x, y, z), geom_size (G, 3) in MuJoCo's
    convention (half-extents for boxes, radius [and half-length] for spheres/capsules, semi-axes for
    ellipsoids), geom_rgba (G, 4), geom_class (G,) semantic class id, geom_object (G,) instance id (-1 for
    structure), geom_room (G,) room id (-1 outside rooms), geom_mask (G,) bool (False = unused slot).
    The navigation graph fields are filled by `envs_mjx.navgraph`.
    """
    seed: int
    cfg: SceneConfig
    rooms: list[Room]
    objects: list[SceneObject]
    geom_type: np.ndarray
    geom_pos: np.ndarray
    geom_quat: np.ndarray
    geom_size: np.ndarray
    geom_rgba: np.ndarray
    geom_class: np.ndarray
    geom_object: np.ndarray
    geom_room: np.ndarray
    geom_mask: np.ndarray
    bounds: tuple[float, float, float, float]  # x0, y0, x1, y1 of the whole house
    extras: dict = field(default_factory=dict)
