"""On-disk layout of the benchmark data and loading it into stacked arrays.

```
data/NAME/
  manifest.json                       config, config hash, house lists per split, counts, statistics, examples
  houses/000123.json                  rooms, doors, objects, bounds, map descriptions (texts) of one house
  houses/000123.npz                   geoms, navigation graph, occupancy, visibility, pose grid of targets
  houses/000123_text.npz              the embedded map descriptions
  houses/000123.glb                   the house's mesh, y-up (habitat frame, as the episodes), vertex colours
  houses/000123_episodes.json         (build cache) the house's sampled episodes for every role
  episodes/{family}/{split}.json.gz   VLN-CE episodes (episodes_io), family in episodes.FAMILIES
  episodes/{family}/{split}_gt.json.gz
  pictures/{family}.png               top-down picture of one example episode per family
```
House files are named by the house seed; an episode's scene_id is the path of its house's mesh,
"houses/000123.glb" (y-up, the episodes' frame; `write_house`). Every file is written atomically
(temporary file + rename); `experiments.build_dataset` builds into a temporary folder and renames it.

npz keys: geom_* (the Scene slot arrays), vp_xy, vp_mask, vp_room, vp_door, adjacency, vp_geodesic, occupancy,
occ_origin, visible, vis_distance (viewpoint x object), pose_origin, pose_shape, pose_valid, map_text_index
(ny, nx, A), map_semantic (ny, nx, A, C_m) float16, map_labels (ny, nx, A, S, S) uint8; houses/000123_text.npz:
map_text_latents (U, C_m) float16, the embedded map descriptions (`template_text`), row u = json map_texts[u];
houses/000123_map.npz (only with a map-semantics plug-in, `experiments.map_semantics`): map_latents (ny, nx, A, C_m)
float16 and map_target, the plug-in's name.
"""
from __future__ import annotations

import functools
import hashlib
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import episodes_io as eio
from .episode_checks import HouseGeometry, check_episodes
from .episodes import FAMILIES, SPLITS, house_id
from .scene_types import Room, Scene, SceneObject
from .targets import HouseTables, house_tables, stack_tables

__all__ = ["DatasetError", "MANIFEST", "house_stem", "atomic_write_bytes", "atomic_write_json", "atomic_save_npz",
           "write_house", "load_house", "HouseRecord", "house_scene", "house_navgraph", "load_manifest",
           "episode_paths",
           "load_split", "load_tables", "episode_arrays", "hash_config", "seed_of", "house_geometry"]

MANIFEST = "manifest.json"


class DatasetError(ValueError):
    """A dataset folder that is missing, of other settings than asked for, or would be built empty."""


def house_stem(seed: int) -> str:
    return f"{int(seed):06d}"


def seed_of(scene_id: str) -> int:
    """House seed from a scene_id 'houses/000123.glb' (or 'synhouse/000123', datasets built before the meshes)."""
    try:
        prefix, num = scene_id.split("/")
        if prefix == "houses" and num.endswith(".glb"):
            return int(num[:-4])
        if prefix != "synhouse":
            raise ValueError
        return int(num)
    except ValueError:
        raise ValueError(f"scene_id = {scene_id!r}: expected 'houses/NNNNNN.glb'") from None


# ------------------------------------------------------------------------------------------- files
def _publish(tmp: str, path) -> None:
    """Give a finished temporary file the usual permissions (mkstemp makes it 0600) and rename it into place."""
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    os.replace(tmp, path)


def _atomic_write(path, write, suffix: str = "") -> None:
    """Call write(file) on a temp file beside `path`, fsync it, then rename it over `path` (readers see the old
    file or the new one, never a part)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=suffix, dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        _publish(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path, data: bytes) -> None:
    _atomic_write(path, lambda f: f.write(data))


def atomic_write_json(path, obj, indent: int | None = None) -> None:
    atomic_write_bytes(path, json.dumps(obj, indent=indent).encode("utf-8"))


def atomic_save_npz(path, arrays: dict) -> None:
    _atomic_write(path, lambda f: np.savez_compressed(f, **arrays), suffix=".npz")


def hash_config(sections: dict, source_files=()) -> str:
    """sha256 of the JSON of the config sections that shape the data plus the bytes of the source files."""
    h = hashlib.sha256(json.dumps(sections, sort_keys=True, default=str).encode("utf-8"))
    for f in sorted(str(p) for p in source_files):
        h.update(f.encode("utf-8"))
        h.update(Path(f).read_bytes())
    return h.hexdigest()


# ------------------------------------------------------------------------------------------ houses
def _scene_meta(scene: Scene) -> dict:
    return {"seed": int(scene.seed), "bounds": [float(v) for v in scene.bounds],
            "rooms": [{"room_id": r.room_id, "kind": r.kind, "rect": [float(v) for v in r.rect]} for r in scene.rooms],
            "objects": [{"object_id": o.object_id, "cls": o.cls, "center": [float(v) for v in o.center],
                         "size": [float(v) for v in o.size], "yaw": float(o.yaw), "parent": int(o.parent),
                         "room": int(o.room)} for o in scene.objects],
            "doors": [{"rooms": [int(r) for r in d["rooms"]], "axis": int(d["axis"]),
                       "center": [float(v) for v in d["center"]], "width": float(d["width"])}
                      for d in scene.extras.get("doors", [])]}


def write_house(root, scene: Scene, navgraph, visible, distance, grid: dict, extra_meta: dict | None = None) -> None:
    """houses/{seed}.npz + .json (the json last: its presence marks a complete house)."""
    root = Path(root)
    stem = house_stem(scene.seed)
    arrays = {k: getattr(scene, k) for k in ("geom_type", "geom_pos", "geom_quat", "geom_size", "geom_rgba",
                                             "geom_class", "geom_object", "geom_room", "geom_mask")}
    arrays.update(vp_xy=navgraph.viewpoints, vp_mask=navgraph.vp_mask, vp_room=navgraph.vp_room,
                  vp_door=navgraph.vp_door if navgraph.vp_door is not None else np.full(len(navgraph.vp_mask), -1),
                  adjacency=navgraph.adjacency, vp_geodesic=navgraph.vp_geodesic, occupancy=navgraph.occupancy,
                  occ_origin=np.asarray(navgraph.origin), occ_resolution=np.float64(navgraph.resolution),
                  agent_radius=np.float64(navgraph.agent_radius), visible=visible, vis_distance=distance,
                  pose_origin=grid["origin"], pose_shape=np.asarray(grid["shape"]), pose_valid=grid["valid"],
                  map_text_index=grid["text_index"], map_semantic=grid["semantic"], map_labels=grid["labels"])
    atomic_save_npz(root / "houses" / f"{stem}.npz", arrays)
    _write_mesh(scene, root / "houses" / f"{stem}.glb")
    meta = _scene_meta(scene)
    meta["map_texts"] = list(grid["texts"])
    meta.update(extra_meta or {})
    atomic_write_json(root / "houses" / f"{stem}.json", meta)


def _write_mesh(scene: Scene, path: Path) -> None:
    """The house's y-up .glb, written atomically (the scene_id of its episodes points at it)."""
    from .export import export_scene
    tmp = path.with_name(f".tmp-{path.stem}-{os.getpid()}.glb")
    try:
        export_scene(scene, tmp, include_ceiling=False)
        _publish(str(tmp), path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


@dataclass
class HouseRecord:
    meta: dict
    arrays: dict


def load_house(root, seed: int) -> HouseRecord:
    root = Path(root)
    stem = house_stem(seed)
    meta_path = root / "houses" / f"{stem}.json"
    if not meta_path.is_file():
        raise FileNotFoundError(f"{meta_path}: house {house_id(seed)} is not in this dataset")
    meta = json.loads(meta_path.read_text())
    with np.load(root / "houses" / f"{stem}.npz") as z:
        arrays = {k: z[k] for k in z.files}
    text = root / "houses" / f"{stem}_text.npz"
    if text.is_file():
        with np.load(text) as z:
            arrays["map_text_latents"] = z["map_text_latents"]
    plug = root / "houses" / f"{stem}_map.npz"
    if plug.is_file():
        with np.load(plug) as z:
            arrays["map_latents"], arrays["map_latents_target"] = z["map_latents"], str(z["map_target"])
    return HouseRecord(meta, arrays)


def house_scene(rec: HouseRecord, scene_cfg) -> Scene:
    """The Scene of a stored house (geoms, rooms, objects, doors), identical to generate_house's."""
    m, a = rec.meta, rec.arrays
    rooms = [Room(r["room_id"], r["kind"], tuple(r["rect"])) for r in m["rooms"]]
    objects = [SceneObject(o["object_id"], o["cls"], tuple(o["center"]), tuple(o["size"]), o["yaw"], o["parent"],
                           o["room"]) for o in m["objects"]]
    doors = [dict(rooms=tuple(d["rooms"]), axis=d["axis"], center=tuple(d["center"]), width=d["width"])
             for d in m["doors"]]
    return Scene(seed=m["seed"], cfg=scene_cfg, rooms=rooms, objects=objects, bounds=tuple(m["bounds"]),
                 extras={"doors": doors}, **{k: a[k] for k in ("geom_type", "geom_pos", "geom_quat", "geom_size",
                                                                "geom_rgba", "geom_class", "geom_object",
                                                                "geom_room", "geom_mask")})


def house_navgraph(rec: HouseRecord):
    """The navgraph.NavGraph of a stored house."""
    from .navgraph import NavGraph
    a = rec.arrays
    return NavGraph(viewpoints=a["vp_xy"], vp_mask=a["vp_mask"], vp_room=a["vp_room"], adjacency=a["adjacency"],
                    vp_geodesic=a["vp_geodesic"], occupancy=a["occupancy"], origin=a["occ_origin"],
                    resolution=float(a["occ_resolution"]), agent_radius=float(a["agent_radius"]), vp_door=a["vp_door"])


# -------------------------------------------------------------------------------------- episodes
def load_manifest(root) -> dict:
    path = Path(root) / MANIFEST
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no dataset here (build it with python -m experiments.build_dataset)")
    return json.loads(path.read_text())


def episode_paths(root, family: str, split: str) -> tuple[Path, Path]:
    if family not in FAMILIES:
        raise ValueError(f"family = {family!r}: expected one of {FAMILIES}")
    if split not in SPLITS:
        raise ValueError(f"split = {split!r}: expected one of {SPLITS}")
    d = Path(root) / "episodes" / family
    return d / f"{split}.json.gz", d / f"{split}_gt.json.gz"


def load_split(root, family: str, split: str, check: bool = True):
    """(episodes, instruction_vocab, gt) of one family and split, validated by episodes_io (format) and, when
    `check`, against the dataset's houses (episode_checks: positions, geodesics, viewpoint ids)."""
    ep_path, gt_path = episode_paths(root, family, split)
    episodes, vocab = eio.read_episodes(str(ep_path))
    if check:
        check_episodes(episodes, lambda scene_id: house_geometry(root, seed_of(scene_id)), str(ep_path))
    return episodes, vocab, eio.read_gt(str(gt_path))


def house_geometry(root, seed: int) -> HouseGeometry:
    """What episode_checks needs of a stored house (read once per file version)."""
    stem = Path(root) / "houses" / house_stem(seed)
    meta_path, npz_path = stem.with_suffix(".json"), stem.with_suffix(".npz")
    if not meta_path.is_file() or not npz_path.is_file():
        raise FileNotFoundError(f"{meta_path}: house {house_id(seed)} is not in this dataset")
    return _house_geometry(str(meta_path.resolve()), str(npz_path.resolve()), meta_path.stat().st_mtime_ns,
                           npz_path.stat().st_mtime_ns)


@functools.lru_cache(maxsize=256)
def _house_geometry(meta_path: str, npz_path: str, *_mtimes) -> HouseGeometry:
    meta = json.loads(Path(meta_path).read_text())
    with np.load(npz_path) as z:      # lazy: only these arrays are read
        a = {k: z[k] for k in ("occupancy", "occ_origin", "occ_resolution", "vp_xy", "vp_mask", "vp_geodesic")}
    return HouseGeometry(tuple(meta["bounds"]), a["occupancy"], np.asarray(a["occ_origin"], np.float64),
                         float(a["occ_resolution"]), np.asarray(a["vp_xy"], np.float64), a["vp_mask"].astype(bool),
                         a["vp_geodesic"], len(meta["objects"]))


# ------------------------------------------------------------------------------------------- arrays
def load_tables(root, seeds: list[int], map_target: str, max_objects: int | None = None) -> HouseTables:
    """Stacked `targets.HouseTables` of the given houses (row k = seeds[k]); map_target picks the latent table:
    'template_text' (embedded descriptions), 'semantic_map', or a map-semantics plug-in 'package.module:NAME'
    (`experiments.map_semantics`) whose targets the build stored in houses/NNNNNN_map.npz."""
    plugin = map_target not in ("template_text", "semantic_map")
    if plugin and not (isinstance(map_target, str) and ":" in map_target):
        raise ValueError(f"data.map_target = {map_target!r}: expected 'template_text', 'semantic_map' or a plug-in "
                         f"'package.module:NAME'")
    tabs = []
    for s in seeds:
        rec = load_house(root, s)
        a = rec.arrays
        objs = house_scene(rec, None).objects
        if map_target == "template_text":
            if "map_text_latents" not in a:
                raise ValueError(f"house {house_id(s)}: no map_text_latents stored (text embedding not built)")
            lat, idx = a["map_text_latents"], a["map_text_index"]
        else:
            if plugin and a.get("map_latents_target") != map_target:
                raise ValueError(f"house {house_id(s)}: no targets of data.map_target = {map_target!r} stored "
                                 f"(found {a.get('map_latents_target')!r}); build the dataset with it")
            sem = a["map_latents"] if plugin else a["map_semantic"]
            lat = sem.reshape(-1, sem.shape[-1])
            idx = np.arange(len(lat), dtype=np.int32).reshape(sem.shape[:3])
        grid = {"origin": a["pose_origin"], "shape": tuple(int(v) for v in a["pose_shape"])}
        tabs.append(house_tables(objs, a["vp_xy"], a["vp_mask"], a["occupancy"], a["occ_origin"], grid, lat, idx))
    return stack_tables(tabs, max_objects)


def episode_arrays(episodes: list, house_rows: dict[str, int], max_path: int, max_viewpoints: int,
                   token_len: int = eio.VLNCE_TOKEN_LEN) -> dict:
    """Stack episodes into numpy arrays (world frame, z up) for the environment and the losses.

    -> house (E,) row in the stacked tables (house_rows: scene_id -> row), start (E, 3) x, y, yaw, goal (E, 2),
    geodesic (E,), ref_path (E, max_path, 2) + ref_mask (E, max_path), ref_vps (E, max_path) viewpoint ids (-1 pad),
    tokens (E, token_len) VLN-CE vocabulary ids, target_object (E,) (-1 without), success_vps (E, max_viewpoints)
    bool (REVERIE; all False otherwise). Longer reference paths raise ValueError naming the episode."""
    E = len(episodes)
    out = {"house": np.zeros(E, np.int32), "start": np.zeros((E, 3), np.float32), "goal": np.zeros((E, 2), np.float32),
           "geodesic": np.zeros(E, np.float32), "ref_path": np.zeros((E, max_path, 2), np.float32),
           "ref_mask": np.zeros((E, max_path), bool), "ref_vps": np.full((E, max_path), -1, np.int32),
           "tokens": np.zeros((E, token_len), np.int32), "target_object": np.full(E, -1, np.int32),
           "success_vps": np.zeros((E, max_viewpoints), bool)}
    for k, ep in enumerate(episodes):
        if ep.scene_id not in house_rows:
            raise ValueError(f"episode {ep.episode_id}: scene_id {ep.scene_id!r} is not among the loaded houses")
        out["house"][k] = house_rows[ep.scene_id]
        sx, sy, _ = eio.habitat_to_world(ep.start_position)
        out["start"][k] = (sx, sy, eio.habitat_quat_to_yaw(ep.start_rotation))
        gx, gy, _ = eio.habitat_to_world(ep.goals[0]["position"])
        out["goal"][k] = (gx, gy)
        out["geodesic"][k] = ep.geodesic_distance
        path = [eio.habitat_to_world(p)[:2] for p in ep.reference_path]
        if len(path) > max_path:
            raise ValueError(f"episode {ep.episode_id}: reference_path has {len(path)} points, max_path = {max_path}")
        out["ref_path"][k, :len(path)] = path
        out["ref_mask"][k, :len(path)] = True
        vps = ep.extra.get("info", {}).get("reference_viewpoints")
        if vps is not None:
            out["ref_vps"][k, :len(vps)] = vps
        toks = list(ep.instruction_tokens)[:token_len]
        out["tokens"][k, :len(toks)] = toks
        if "target_object_id" in ep.extra:
            out["target_object"][k] = ep.extra["target_object_id"]
            sv = [v for v in ep.extra.get("success_viewpoints", []) if v < max_viewpoints]
            out["success_vps"][k, sv] = True
    return out
