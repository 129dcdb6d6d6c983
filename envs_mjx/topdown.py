"""Top-down pictures of a house (opencv): rooms by type, walls, furniture with class labels, the
navigation graph, an agent pose and paths. Host-side only; images are RGB uint8."""
from __future__ import annotations

import math

import cv2
import numpy as np

from .scene_types import CLASS_ID, GEOM_BOX, GEOM_CAPSULE, GEOM_ELLIPSOID, GEOM_SPHERE, Scene
from .scenes import yaw_of_quat

__all__ = ["draw_topdown", "ROOM_PICTURE_RGB", "save_png"]

# Distinct pastel colours per room type (the house's own floor colours are too similar to read).
ROOM_PICTURE_RGB = {
    "bedroom": (205, 190, 235), "bathroom": (180, 225, 240), "kitchen": (250, 235, 170), "living room": (250, 210, 180),
    "dining room": (240, 185, 185), "office": (190, 230, 190), "hallway": (225, 225, 215), "laundry": (200, 210, 245),
}
_WALL_RGB = (60, 60, 60)
_EDGE_RGB = (90, 140, 230)
_NODE_RGB = (30, 70, 200)
_DOOR_NODE_RGB = (240, 140, 20)
_PATH_RGB = (220, 30, 30)
_REF_RGB = (20, 160, 60)
_AGENT_RGB = (200, 0, 160)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


class _Canvas:
    def __init__(self, bounds, scale: float, margin: int = 24):
        self.x0, self.y0, self.x1, self.y1 = bounds
        self.s, self.m = float(scale), margin
        W = int(math.ceil((self.x1 - self.x0) * self.s)) + 2 * margin
        H = int(math.ceil((self.y1 - self.y0) * self.s)) + 2 * margin
        self.img = np.full((H, W, 3), 255, np.uint8)

    def px(self, xy) -> np.ndarray:
        """World xy (..., 2) -> integer pixel (u, v); image rows grow downwards, world y upwards."""
        xy = np.asarray(xy, np.float64)
        u = self.m + (xy[..., 0] - self.x0) * self.s
        v = self.m + (self.y1 - xy[..., 1]) * self.s
        return np.stack([u, v], -1).round().astype(np.int32)

    def text(self, s, xy, scale=0.35, rgb=(20, 20, 20), thick=1, centre=True):
        (w, h), _ = cv2.getTextSize(s, _FONT, scale, thick)
        u, v = self.px(xy)
        org = (int(u - w / 2), int(v + h / 2)) if centre else (int(u), int(v))
        cv2.putText(self.img, s, org, _FONT, scale, (255, 255, 255), thick + 2, cv2.LINE_AA)
        cv2.putText(self.img, s, org, _FONT, scale, rgb, thick, cv2.LINE_AA)


def _rect_corners(cx, cy, hx, hy, yaw) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    loc = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
    return np.array([cx, cy]) + loc @ np.array([[c, s], [-s, c]])


def _draw_geom(cv: _Canvas, gtype, pos, size, yaw, rgb, outline=None):
    if gtype == GEOM_BOX:
        poly = cv.px(_rect_corners(pos[0], pos[1], size[0], size[1], yaw))
        cv2.fillPoly(cv.img, [poly], rgb, cv2.LINE_AA)
        if outline is not None:
            cv2.polylines(cv.img, [poly], True, outline, 1, cv2.LINE_AA)
    elif gtype in (GEOM_SPHERE, GEOM_CAPSULE):
        c = tuple(int(v) for v in cv.px(pos[:2]))
        r = max(int(round(size[0] * cv.s)), 1)
        cv2.circle(cv.img, c, r, rgb, -1, cv2.LINE_AA)
        if outline is not None:
            cv2.circle(cv.img, c, r, outline, 1, cv2.LINE_AA)
    elif gtype == GEOM_ELLIPSOID:
        c = tuple(int(v) for v in cv.px(pos[:2]))
        axes = (max(int(round(size[0] * cv.s)), 1), max(int(round(size[1] * cv.s)), 1))
        ang = -math.degrees(yaw)   # image v axis points down: angles flip
        cv2.ellipse(cv.img, c, axes, ang, 0, 360, rgb, -1, cv2.LINE_AA)
        if outline is not None:
            cv2.ellipse(cv.img, c, axes, ang, 0, 360, outline, 1, cv2.LINE_AA)


def draw_topdown(scene: Scene, navgraph=None, agent_pose=None, path=None, ref_path=None,
                 scale_px_per_m: float = 40, show_occupancy: bool = True, labels: bool = True) -> np.ndarray:
    """(H, W, 3) uint8 RGB picture of the house seen from above.

    navgraph: a `navgraph.NavGraph` (nodes, edges and, with show_occupancy, the inflated obstacle margin);
    agent_pose: (x, y, yaw); path / ref_path: (N, 2) world xy polylines (red / green).
    """
    cv = _Canvas(scene.bounds, scale_px_per_m)
    img = cv.img
    for r in scene.rooms:
        x0, y0, x1, y1 = r.rect
        cv2.rectangle(img, tuple(int(v) for v in cv.px((x0, y1))), tuple(int(v) for v in cv.px((x1, y0))),
                      ROOM_PICTURE_RGB[r.kind], -1)

    if navgraph is not None and show_occupancy:
        occ = navgraph.occupancy
        H, W = occ.shape
        ys, xs = np.nonzero(occ)
        cx = navgraph.origin[0] + navgraph.resolution * xs
        cy = navgraph.origin[1] + navgraph.resolution * ys
        inside = (cx >= scene.bounds[0]) & (cx <= scene.bounds[2]) & (cy >= scene.bounds[1]) & (cy <= scene.bounds[3])
        shade = img.copy()
        h = navgraph.resolution / 2
        for x, y in zip(cx[inside], cy[inside]):
            a, b = cv.px((x - h, y + h)), cv.px((x + h, y - h))
            cv2.rectangle(shade, tuple(int(v) for v in a), tuple(int(v) for v in b), (170, 170, 170), -1)
        cv2.addWeighted(shade, 0.45, img, 0.55, 0, dst=img)

    m = scene.geom_mask
    yaw = yaw_of_quat(scene.geom_quat)
    rgb = (np.clip(scene.geom_rgba[:, :3], 0, 1) * 255).astype(int)
    wall, frame = CLASS_ID["wall"], CLASS_ID["door frame"]
    for g in np.nonzero(m & ((scene.geom_class == wall)))[0]:
        _draw_geom(cv, GEOM_BOX, scene.geom_pos[g], scene.geom_size[g], yaw[g], _WALL_RGB)
    for g in np.nonzero(m & (scene.geom_class == frame))[0]:   # doorway: a thin brown threshold line
        _draw_geom(cv, GEOM_BOX, scene.geom_pos[g], scene.geom_size[g] * np.array([1.0, 0.35, 1.0])
                   if scene.geom_size[g, 0] > scene.geom_size[g, 1]
                   else scene.geom_size[g] * np.array([0.35, 1.0, 1.0]),
                   yaw[g], (150, 100, 60))

    # objects: rugs, then furniture (low to high), then small objects on top
    objs = sorted(scene.objects, key=lambda o: (o.cls != "rug", o.parent >= 0, o.center[2] + o.size[2] / 2))
    by_obj: dict[int, list[int]] = {}
    for g in np.nonzero(m & (scene.geom_object >= 0))[0]:
        by_obj.setdefault(int(scene.geom_object[g]), []).append(int(g))
    for o in objs:
        gs = sorted(by_obj.get(o.object_id, []), key=lambda g: scene.geom_pos[g, 2] + scene.geom_size[g, 2])
        for g in gs:
            col = tuple(int(v) for v in rgb[g])
            _draw_geom(cv, int(scene.geom_type[g]), scene.geom_pos[g], scene.geom_size[g], yaw[g], col,
                       outline=(40, 40, 40) if o.parent >= 0 else None)
        if o.parent < 0:
            poly = cv.px(_rect_corners(o.center[0], o.center[1], o.size[0] / 2, o.size[1] / 2, o.yaw))
            cv2.polylines(img, [poly], True, (30, 30, 30), 1, cv2.LINE_AA)

    if navgraph is not None:
        n = len(navgraph.vp_mask)
        vp = navgraph.viewpoints
        A = navgraph.adjacency
        for i in range(n):
            for j in range(i + 1, n):
                if A[i, j]:
                    cv2.line(img, tuple(int(v) for v in cv.px(vp[i])), tuple(int(v) for v in cv.px(vp[j])),
                             _EDGE_RGB, 1, cv2.LINE_AA)
        door = navgraph.vp_door if navgraph.vp_door is not None else np.full(n, -1)
        for i in np.nonzero(navgraph.vp_mask)[0]:
            c = tuple(int(v) for v in cv.px(vp[i]))
            cv2.circle(img, c, 4, _DOOR_NODE_RGB if door[i] >= 0 else _NODE_RGB, -1, cv2.LINE_AA)
            cv2.circle(img, c, 4, (255, 255, 255), 1, cv2.LINE_AA)

    for pts, col in ((ref_path, _REF_RGB), (path, _PATH_RGB)):
        if pts is not None and len(pts) > 1:
            cv2.polylines(img, [cv.px(np.asarray(pts)[:, :2])], False, col, 2, cv2.LINE_AA)

    if labels:
        for o in objs:
            if o.parent < 0 and o.cls != "rug":
                cv.text(o.cls, o.center[:2], 0.33)
        for r in scene.rooms:
            x0, y0, x1, y1 = r.rect
            cv.text(f"{r.kind} #{r.room_id}", (x0 + 0.12, y1 - 0.12 - 14 / cv.s), 0.45, (0, 0, 120), 1, centre=False)
        u, v = cv.px((scene.bounds[0], scene.bounds[1]))
        cv2.putText(img, f"seed {scene.seed}: {len(scene.rooms)} rooms, {len(scene.objects)} objects, "
                    f"1 m = {scale_px_per_m:g} px", (int(u), int(v) + 17), _FONT, 0.4, (0, 0, 0), 1, cv2.LINE_AA)

    if agent_pose is not None:
        x, y, th = (float(v) for v in agent_pose[:3])
        a = cv.px((x, y))
        b = cv.px((x + 0.6 * math.cos(th), y + 0.6 * math.sin(th)))
        cv2.circle(img, tuple(int(v) for v in a), 6, _AGENT_RGB, -1, cv2.LINE_AA)
        cv2.arrowedLine(img, tuple(int(v) for v in a), tuple(int(v) for v in b), _AGENT_RGB, 2, cv2.LINE_AA,
                        tipLength=0.35)
    return img


def save_png(path, rgb: np.ndarray) -> None:
    """Write an RGB uint8 image (opencv wants BGR)."""
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")
