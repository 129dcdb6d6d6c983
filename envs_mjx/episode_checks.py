"""Meaning-level checks of VLN-CE episodes against the houses they name (episodes_io checks the format only).

An episode file can be well-formed and still wrong: a start outside its house or inside furniture, a negative
or impossible geodesic distance, viewpoint ids the house does not have. Each of those would run and give wrong
metrics silently, so `check_episodes` refuses them at load time with an `EpisodeFormatError` naming the file,
the episode and the field. `HouseGeometry` is the little of a house the checks need.

Checks, per episode (world frame, z up; habitat positions converted with episodes_io.habitat_to_world):
- scene_id names a house of the dataset;
- start_position, every goals[i].position and every reference_path point lie inside the house bounds, and the
  start and the goals on free space (the occupancy grid inflated by the agent radius);
- geodesic_distance >= 0 and not below the straight-line distance from the start to the nearest goal; with
  reference viewpoints it equals the house's viewpoint geodesic (to the nearest success viewpoint for REVERIE);
- info.reference_viewpoints and success_viewpoints are valid viewpoint ids of the house (in range and not
  padding), the reference path sits on them, and target_object_id is an object of the house.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .episodes_io import Episode, EpisodeFormatError, habitat_to_world

__all__ = ["HouseGeometry", "check_episodes", "GEODESIC_ATOL"]

GEODESIC_ATOL = 1e-3          # metres: stored geodesics are float32-rounded viewpoint geodesics
_ON_VIEWPOINT = 0.05          # metres: a reference-path point belongs to its viewpoint within this


@dataclass(frozen=True)
class HouseGeometry:
    """bounds (x0, y0, x1, y1) world metres; occupancy (H, W) True = blocked, cell (0, 0)'s centre at origin (2,);
    resolution m / cell; vp_xy (V, 2), vp_mask (V,), vp_geodesic (V, V); n_objects."""
    bounds: tuple
    occupancy: np.ndarray
    origin: np.ndarray
    resolution: float
    vp_xy: np.ndarray
    vp_mask: np.ndarray
    vp_geodesic: np.ndarray
    n_objects: int

    def inside(self, xy) -> bool:
        x0, y0, x1, y1 = self.bounds
        return x0 - 1e-6 <= xy[0] <= x1 + 1e-6 and y0 - 1e-6 <= xy[1] <= y1 + 1e-6

    def free(self, xy) -> bool:
        ix, iy = (int(round((xy[k] - self.origin[k]) / self.resolution)) for k in (0, 1))
        h, w = self.occupancy.shape
        return 0 <= iy < h and 0 <= ix < w and not bool(self.occupancy[iy, ix])


def _xy(p) -> np.ndarray:
    return np.asarray(habitat_to_world(p)[:2], np.float64)


def _viewpoint_ids(fail, house: HouseGeometry, key: str, ids) -> list[int]:
    if not isinstance(ids, list) or any(isinstance(v, bool) or not isinstance(v, int) for v in ids):
        fail(key, "a list of viewpoint ids (ints)", ids)
    bad = [v for v in ids if not (0 <= v < len(house.vp_mask)) or not house.vp_mask[v]]
    if bad:
        fail(key, f"viewpoint ids of the house (0..{int(house.vp_mask.sum()) - 1})", bad)
    return ids


def _check_one(ep: Episode, house: HouseGeometry, fail) -> None:
    start = _xy(ep.start_position)
    if not house.inside(start):
        fail("start_position", f"inside the house bounds {tuple(round(b, 2) for b in house.bounds)}",
             list(ep.start_position))
    if not house.free(start):
        fail("start_position", "on free space (not in a wall or furniture)", list(ep.start_position))
    goals = [_xy(g["position"]) for g in ep.goals]
    for gi, g in enumerate(goals):
        if not house.inside(g):
            fail(f"goals[{gi}].position", "inside the house bounds", ep.goals[gi]["position"])
        if not house.free(g):
            fail(f"goals[{gi}].position", "on free space (not in a wall or furniture)", ep.goals[gi]["position"])
    for pi, p in enumerate(ep.reference_path):
        if not house.inside(_xy(p)):
            fail(f"reference_path[{pi}]", "inside the house bounds", list(p))
    geo = ep.geodesic_distance
    if geo < 0:
        fail("info.geodesic_distance", "a non-negative distance", geo)
    straight = min(float(np.linalg.norm(g - start)) for g in goals)
    if geo < straight - GEODESIC_ATOL:
        fail("info.geodesic_distance", f"at least the straight-line distance to the goal ({straight:.3f} m)", geo)
    info = ep.extra.get("info", {})
    vids = info.get("reference_viewpoints") if isinstance(info, dict) else None
    success = ep.extra.get("success_viewpoints")
    if success is not None:
        success = _viewpoint_ids(fail, house, "success_viewpoints", success)
    if vids is not None:
        vids = _viewpoint_ids(fail, house, "info.reference_viewpoints", vids)
        if len(vids) != len(ep.reference_path):
            fail("info.reference_viewpoints", f"one id per reference_path point ({len(ep.reference_path)})", vids)
        for pi, (v, p) in enumerate(zip(vids, ep.reference_path)):
            if np.linalg.norm(_xy(p) - house.vp_xy[v]) > _ON_VIEWPOINT:
                fail(f"reference_path[{pi}]", f"at viewpoint {v} {house.vp_xy[v].round(3).tolist()}", list(p))
        ends = success or [vids[-1]]
        expected = min(float(house.vp_geodesic[vids[0], v]) for v in ends)
        if not math.isfinite(expected):
            fail("info.reference_viewpoints", "viewpoints connected to the goal", vids)
        if abs(geo - expected) > GEODESIC_ATOL + 1e-4 * expected:
            fail("info.geodesic_distance", f"the house's geodesic from the start to the goal ({expected:.3f} m)", geo)
    target = ep.extra.get("target_object_id")
    if target is not None and (isinstance(target, bool) or not isinstance(target, int)
                               or not 0 <= target < house.n_objects):
        fail("target_object_id", f"an object id of the house (0..{house.n_objects - 1})", target)


def check_episodes(episodes: list[Episode], house_of: Callable[[str], HouseGeometry], where: str) -> None:
    """EpisodeFormatError naming `where` (the file), the episode and the field of the first episode that does
    not fit its house (see the module docstring). house_of(scene_id) -> HouseGeometry; a FileNotFoundError or
    ValueError from it means the scene_id names no house of the dataset."""
    for index, ep in enumerate(episodes):
        label = f"{where}: episode {ep.episode_id!r} (#{index})"

        def fail(key, expected, value):
            shown = repr(value)
            shown = shown if len(shown) < 80 else shown[:77] + "..."
            raise EpisodeFormatError(f"{label}: field {key!r} must be {expected}, got {shown}")

        try:
            house = house_of(ep.scene_id)
        except (FileNotFoundError, ValueError):
            fail("scene_id", "a house of this dataset", ep.scene_id)
        _check_one(ep, house, fail)
