"""Meshes and labelled point clouds of a generated house (trimesh).

One triangle mesh per scene: boxes as boxes, spheres and ellipsoids as (scaled) icospheres, capsules
via `trimesh.creation.capsule`; vertex colours from `geom_rgba`; per-face labels (semantic class,
object instance, room, geom slot) as face attributes and in `mesh.metadata`.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from .scene_types import CLASS_ID, GEOM_BOX, GEOM_CAPSULE, GEOM_ELLIPSOID, GEOM_SPHERE, Scene

__all__ = ["scene_to_trimesh", "export_scene", "labelled_point_cloud", "FACE_LABELS"]

FACE_LABELS = ("class", "instance", "room", "geom")
_ICO_SUBDIV = 2
_CAPSULE_COUNT = (12, 12)
_UNIT_BOX = trimesh.creation.box(extents=(2.0, 2.0, 2.0))
_UNIT_SPHERE = trimesh.creation.icosphere(_ICO_SUBDIV, radius=1.0)


def _geom_mesh(gtype: int, size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of one primitive in its own frame (MuJoCo size convention)."""
    if gtype == GEOM_BOX:
        return _UNIT_BOX.vertices * size, _UNIT_BOX.faces
    if gtype == GEOM_SPHERE:
        return _UNIT_SPHERE.vertices * size[0], _UNIT_SPHERE.faces
    if gtype == GEOM_ELLIPSOID:
        return _UNIT_SPHERE.vertices * size, _UNIT_SPHERE.faces
    if gtype == GEOM_CAPSULE:
        m = trimesh.creation.capsule(height=2.0 * size[1], radius=size[0], count=list(_CAPSULE_COUNT))
        return m.vertices, m.faces
    raise ValueError(f"geom type {gtype}: expected box (6), sphere (2), capsule (3) or ellipsoid (4)")


def _rotation(quat: np.ndarray) -> np.ndarray:
    w, x, y, z = quat / np.linalg.norm(quat)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def scene_to_trimesh(scene: Scene, include_ceiling: bool = True) -> trimesh.Trimesh:
    """One mesh of every used geom slot. Face attributes (F,) int32: class, instance, room, geom."""
    verts, faces, colours = [], [], []
    labels = {k: [] for k in FACE_LABELS}
    nv = 0
    ceiling = CLASS_ID["ceiling"]
    for g in np.nonzero(scene.geom_mask)[0]:
        if not include_ceiling and scene.geom_class[g] == ceiling:
            continue
        v, f = _geom_mesh(int(scene.geom_type[g]), scene.geom_size[g])
        v = v @ _rotation(scene.geom_quat[g]).T + scene.geom_pos[g]
        verts.append(v)
        faces.append(f + nv)
        nv += len(v)
        colours.append(np.tile(np.round(np.clip(scene.geom_rgba[g], 0, 1) * 255).astype(np.uint8), (len(v), 1)))
        for k, val in zip(FACE_LABELS, (scene.geom_class[g], scene.geom_object[g], scene.geom_room[g], g)):
            labels[k].append(np.full(len(f), val, np.int32))
    if not verts:
        raise ValueError("scene.geom_mask: no used geom slots to mesh")
    attrs = {k: np.concatenate(v) for k, v in labels.items()}
    mesh = trimesh.Trimesh(vertices=np.concatenate(verts), faces=np.concatenate(faces),
                           vertex_colors=np.concatenate(colours), face_attributes=attrs, process=False)
    mesh.metadata.update({f"face_{k}": v for k, v in attrs.items()})
    mesh.metadata["seed"] = scene.seed
    return mesh


# world (x, y, z) z-up -> habitat / glTF (x, z, -y) y-up, the frame of the VLN-CE episode files
# (episodes_io.world_to_habitat), so a viewer or simulator loading the .glb sees the episodes' positions on it
Z_UP_TO_Y_UP = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0], [0, -1.0, 0, 0], [0, 0, 0, 1.0]])


def export_scene(scene: Scene, path, include_ceiling: bool = True) -> Path:
    """Write the scene mesh to `.glb` (vertex colours; y-up like glTF and the episode files: habitat (x, z, -y)
    of world (x, y, z)) or `.ply` (vertex colours and per-face labels; the world frame, z-up)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".glb", ".ply"):
        raise ValueError(f"path = {str(path)!r}: expected a .glb or .ply file name")
    mesh = scene_to_trimesh(scene, include_ceiling=include_ceiling)
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".ply":
        data = trimesh.exchange.ply.export_ply(mesh, encoding="binary", include_attributes=True)
        path.write_bytes(data)
    else:
        mesh.apply_transform(Z_UP_TO_Y_UP)
        mesh.export(path, file_type="glb")
    return path


def labelled_point_cloud(scene: Scene, spacing: float | None = 0.05, n_points: int | None = None, seed: int = 0,
                         include_ceiling: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points sampled on the scene's surfaces with their labels.

    Returns points (N, 3) float32, class_ids (N,) int32, instance_ids (N,) int32 (-1 for structure).
    Each geom gets max(1, round(area / spacing**2)) points (or, with `n_points`, its area share of about
    n_points, at least 1), uniformly over its surface (faces chosen by area, uniform barycentric
    coordinates), so every geom, however small, is represented. Ceilings are left out unless asked
    for. Faces hidden inside other geoms (e.g. a box's bottom on the floor) are sampled too.
    """
    if (spacing is None) == (n_points is None):
        raise ValueError("labelled_point_cloud: give exactly one of spacing (metres) or n_points")
    if spacing is not None and spacing <= 0:
        raise ValueError(f"spacing = {spacing}: expected > 0 metres")
    if n_points is not None and n_points <= 0:
        raise ValueError(f"n_points = {n_points}: expected > 0")
    mesh = scene_to_trimesh(scene, include_ceiling=include_ceiling)
    rng = np.random.default_rng(seed)
    geom = mesh.face_attributes["geom"]
    area = mesh.area_faces
    tri = mesh.triangles
    order = np.argsort(geom, kind="stable")
    gid, start = np.unique(geom[order], return_index=True)
    bounds = np.r_[start, len(order)]
    g_area = np.add.reduceat(area[order], start)
    if spacing is not None:
        counts = np.maximum(1, np.round(g_area / spacing ** 2)).astype(int)
    else:
        counts = np.maximum(1, np.round(n_points * g_area / g_area.sum())).astype(int)
    pts, cls, inst = [], [], []
    for k in range(len(gid)):
        faces = order[bounds[k]:bounds[k + 1]]
        p = area[faces] / area[faces].sum()
        pick = faces[rng.choice(len(faces), size=counts[k], p=p)]
        r1, r2 = rng.uniform(size=(2, counts[k], 1))
        s = np.sqrt(r1)
        t = tri[pick]
        pts.append((1 - s) * t[:, 0] + s * (1 - r2) * t[:, 1] + s * r2 * t[:, 2])
        f0 = faces[0]
        cls.append(np.full(counts[k], mesh.face_attributes["class"][f0], np.int32))
        inst.append(np.full(counts[k], mesh.face_attributes["instance"][f0], np.int32))
    return np.concatenate(pts).astype(np.float32), np.concatenate(cls), np.concatenate(inst)
