"""Readers and writers for the VLN-CE episode format (R2R_VLNCE_v1-3 style gzipped JSON).

`{split}.json.gz`: {"episodes": [...], "instruction_vocab": {...}} and `{split}_gt.json.gz`:
{episode_id: {"locations", "forward_steps", "actions"}}, field for field as docs/reference.md lists.
The reader validates every episode (and that the list is non-empty with unique ids) and names the episode and
field of the first problem it finds, so a malformed file fails at load time, not in the middle of training;
`episode_checks` adds the checks against the houses.

Coordinates: VLN-CE (habitat) is y-up with the agent looking along -z; our houses are z-up with yaw
counter-clockwise from +x. `habitat_to_world` / `world_to_habitat` convert positions (x, y, z)_hab =
(x, z_up, -y)_ours and a habitat rotation about +y by theta is our yaw theta + pi/2.
"""
from __future__ import annotations

import gzip
import json
import math
import os
import re
import tempfile
from dataclasses import dataclass, field
from typing import Any

import numpy as np

PAD_INDEX, UNK_INDEX = 0, 1
VLNCE_TOKEN_LEN = 200   # instruction_tokens are padded to 200 (docs/reference.md); the BERT-id variant to 80
ACTION_STOP, ACTION_FORWARD, ACTION_LEFT, ACTION_RIGHT = 0, 1, 2, 3


class EpisodeFormatError(ValueError):
    """A VLN-CE episode file that does not follow the format; the message names episode and field."""


@dataclass
class Episode:
    episode_id: int | str                             # as the file has it (R2R-CE: ints); str() for dict keys
    trajectory_id: int
    scene_id: str
    start_position: tuple[float, float, float]       # habitat frame (y up)
    start_rotation: tuple[float, float, float, float]  # quaternion (x, y, z, w), habitat frame
    geodesic_distance: float
    goals: list[dict]                                 # [{"position": [x, y, z], "radius": float}]
    reference_path: list[tuple[float, float, float]]
    instruction_text: str
    instruction_tokens: list[int]
    extra: dict = field(default_factory=dict)         # fields beyond the VLN-CE core (kept on round trip)


# ------------------------------------------------------------------------------------ coordinates
def world_to_habitat(xyz) -> list[float]:
    x, y, z = (float(v) for v in xyz)
    return [x, z, -y]


def habitat_to_world(xyz) -> tuple[float, float, float]:
    x, y, z = (float(v) for v in xyz)
    return (x, -z, y)


def yaw_to_habitat_quat(yaw: float) -> list[float]:
    theta = yaw - math.pi / 2
    return [0.0, math.sin(theta / 2), 0.0, math.cos(theta / 2)]


def habitat_quat_to_yaw(q) -> float:
    qx, qy, qz, qw = (float(v) for v in q)
    theta = 2.0 * math.atan2(qy, qw)
    return math.remainder(theta + math.pi / 2, 2 * math.pi)


# ---------------------------------------------------------------------------------- vocabulary
_TOKEN_RE = re.compile(r"[\w']+|[^\w\s]")


def split_words(text: str) -> list[str]:
    """VLN-CE-style word split: lower case, words and punctuation marks as separate tokens."""
    return _TOKEN_RE.findall(text.lower())


def make_vocab(texts) -> dict:
    """An `instruction_vocab` dict in the VLN-CE layout from an iterable of instruction texts."""
    words = sorted({w for t in texts for w in split_words(t)})
    word_list = ["<pad>", "<unk>"] + [w for w in words if w not in ("<pad>", "<unk>")]
    index = {w: i for i, w in enumerate(word_list)}
    return {"word_list": word_list, "word2idx_dict": index, "stoi": dict(index), "itos": list(word_list),
            "num_vocab": len(word_list), "UNK_INDEX": UNK_INDEX, "PAD_INDEX": PAD_INDEX}


def encode_instruction(text: str, vocab: dict, length: int = VLNCE_TOKEN_LEN) -> list[int]:
    ids = [vocab["word2idx_dict"].get(w, UNK_INDEX) for w in split_words(text)][:length]
    return ids + [PAD_INDEX] * (length - len(ids))


# ------------------------------------------------------------------------------------ validation
def _fail(where: str, key: str, expected: str, value: Any):
    shown = repr(value)
    shown = shown if len(shown) < 80 else shown[:77] + "..."
    raise EpisodeFormatError(f"{where}: field {key!r} must be {expected}, got {shown}")


def _number(where, key, v) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        _fail(where, key, "a number", v)
    if not math.isfinite(v):
        _fail(where, key, "a finite number", v)
    return float(v)


def _vector(where, key, v, n) -> tuple[float, ...]:
    if not isinstance(v, (list, tuple)) or len(v) != n:
        _fail(where, key, f"a list of {n} numbers", v)
    return tuple(_number(where, f"{key}[{i}]", x) for i, x in enumerate(v))


def points(where, key, v) -> np.ndarray:
    """(T, 3) float64 of a non-empty list of [x, y, z] numbers; the error names the first bad point. One NumPy
    conversion when the list is well-formed (the common case: gt files hold ~70k points)."""
    if not isinstance(v, list) or not v:
        _fail(where, key, "a non-empty list of [x, y, z]", v)
    try:
        arr = np.array(v)
    except (TypeError, ValueError):
        arr = None
    if arr is not None and arr.dtype.kind in "if" and arr.ndim == 2 and arr.shape[1] == 3 and np.isfinite(arr).all():
        return arr.astype(np.float64)
    return np.asarray([_vector(where, f"{key}[{i}]", p, 3) for i, p in enumerate(v)], np.float64)


def _require(where, container: Any, key: str, label: str | None = None):
    """container[key], or an error naming the dotted field `label` (default: key)."""
    label = label or key
    if not isinstance(container, dict):
        _fail(where, label.rsplit(".", 1)[0], "an object", container)
    if key not in container:
        raise EpisodeFormatError(f"{where}: missing field {label!r}")
    return container[key]


_CORE = {"episode_id", "trajectory_id", "scene_id", "start_position", "start_rotation", "info", "goals",
         "reference_path", "instruction"}
# SynREVERIE's fields: written under `info` (VLN-CE's top level holds its own keys only), read from there or from
# the top level (files written before), and kept at the top level of Episode.extra either way
HOISTED = ("target_object_id", "target_class", "success_viewpoints", "relation_object_id")


def parse_episode(raw: dict, index: int) -> Episode:
    """Validate one raw episode dict and convert it to an `Episode`."""
    where = f"episode #{index}"
    if not isinstance(raw, dict):
        _fail(where, "episode", "an object", raw)
    eid = _require(where, raw, "episode_id")
    if isinstance(eid, bool) or not isinstance(eid, (int, str)):
        _fail(where, "episode_id", "an int or string", eid)
    where = f"episode {eid!r} (#{index})"
    traj = _require(where, raw, "trajectory_id")
    if isinstance(traj, bool) or not isinstance(traj, int):
        _fail(where, "trajectory_id", "an int", traj)
    scene = _require(where, raw, "scene_id")
    if not isinstance(scene, str) or not scene:
        _fail(where, "scene_id", "a non-empty string", scene)
    start = _vector(where, "start_position", _require(where, raw, "start_position"), 3)
    rot = _vector(where, "start_rotation", _require(where, raw, "start_rotation"), 4)
    info = _require(where, raw, "info")
    geo = _number(where, "info.geodesic_distance", _require(where, info, "geodesic_distance", "info.geodesic_distance"))
    goals_raw = _require(where, raw, "goals")
    if not isinstance(goals_raw, list) or not goals_raw:
        _fail(where, "goals", "a non-empty list", goals_raw)
    goals = []
    for gi, g in enumerate(goals_raw):
        pos = _vector(where, f"goals[{gi}].position", _require(where, g, "position", f"goals[{gi}].position"), 3)
        radius = _number(where, f"goals[{gi}].radius", g.get("radius", 3.0))
        goals.append({"position": list(pos), "radius": radius})
    path_raw = _require(where, raw, "reference_path")
    if not isinstance(path_raw, list) or not path_raw:
        _fail(where, "reference_path", "a non-empty list of [x, y, z] points", path_raw)
    path = [_vector(where, f"reference_path[{pi}]", p, 3) for pi, p in enumerate(path_raw)]
    instr = _require(where, raw, "instruction")
    text = _require(where, instr, "instruction_text", "instruction.instruction_text")
    if not isinstance(text, str):
        _fail(where, "instruction.instruction_text", "a string", text)
    tokens = instr.get("instruction_tokens", [])
    if not isinstance(tokens, list) or any(isinstance(t, bool) or not isinstance(t, int) for t in tokens):
        _fail(where, "instruction.instruction_tokens", "a list of ints", tokens)
    extra = {k: v for k, v in raw.items() if k not in _CORE}
    extra_info = {k: v for k, v in info.items() if k != "geodesic_distance" and k not in HOISTED}
    extra.update({k: info[k] for k in HOISTED if k in info})
    if extra_info:
        extra["info"] = extra_info
    return Episode(eid, traj, scene, start, rot, geo, goals, path, text, list(tokens), extra)


def _validate_vocab(vocab: Any, path: str) -> dict:
    if not isinstance(vocab, dict):
        raise EpisodeFormatError(f"{path}: 'instruction_vocab' must be an object, got {type(vocab).__name__}")
    for key in ("word_list", "word2idx_dict", "num_vocab"):
        if key not in vocab:
            raise EpisodeFormatError(f"{path}: instruction_vocab is missing field {key!r}")
    if vocab["num_vocab"] != len(vocab["word_list"]):
        raise EpisodeFormatError(f"{path}: instruction_vocab.num_vocab ({vocab['num_vocab']}) != "
                                 f"len(word_list) ({len(vocab['word_list'])})")
    return vocab


# ------------------------------------------------------------------------------------------- I/O
def _load_json_gz(path: str) -> Any:
    try:
        with gzip.open(path, "rt", encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError:
        raise
    except (OSError, json.JSONDecodeError, EOFError) as e:
        raise EpisodeFormatError(f"{path}: not a readable gzipped JSON file ({e})") from None


def atomic_write_json_gz(path: str, obj: Any) -> None:
    """Write gzipped JSON via a temporary file in the same folder, fsync, then rename."""
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".json.gz", dir=directory)
    try:
        with os.fdopen(fd, "wb") as raw, gzip.GzipFile(fileobj=raw, mode="wb") as f:
            f.write(json.dumps(obj).encode("utf-8"))
            f.flush()
            raw.flush()
            os.fsync(raw.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; dataset files should be readable like any other
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def read_episodes(path: str) -> tuple[list[Episode], dict]:
    """Read and validate `{split}.json.gz` -> (episodes, instruction_vocab)."""
    data = _load_json_gz(path)
    if not isinstance(data, dict) or "episodes" not in data:
        raise EpisodeFormatError(f"{path}: top level must be an object with an 'episodes' list")
    if not isinstance(data["episodes"], list):
        raise EpisodeFormatError(f"{path}: 'episodes' must be a list")
    if not data["episodes"]:
        raise EpisodeFormatError(f"{path}: 'episodes' is empty (a split needs at least one episode)")
    vocab = _validate_vocab(data["instruction_vocab"], path) if "instruction_vocab" in data else {}
    try:
        episodes = [parse_episode(e, i) for i, e in enumerate(data["episodes"])]
    except EpisodeFormatError as e:
        raise EpisodeFormatError(f"{path}: {e}") from None
    first: dict[str, int] = {}
    for i, ep in enumerate(episodes):
        key = str(ep.episode_id)              # 1 and "1" are one id: gt files and predictions key by str
        if key in first:
            raise EpisodeFormatError(f"{path}: episode {ep.episode_id!r} (#{i}): field 'episode_id' must be unique, "
                                     f"got the id of episode #{first[key]} again")
        first[key] = i
    return episodes, vocab


def episode_to_dict(ep: Episode) -> dict:
    """The VLN-CE dict of an episode: its core keys, every other field under `info` (parse_episode's inverse)."""
    extra = dict(ep.extra)
    info = {"geodesic_distance": ep.geodesic_distance, **extra.pop("info", {}), **extra}
    return {
        "episode_id": ep.episode_id, "trajectory_id": ep.trajectory_id, "scene_id": ep.scene_id,
        "start_position": list(ep.start_position), "start_rotation": list(ep.start_rotation), "info": info,
        "goals": ep.goals, "reference_path": [list(p) for p in ep.reference_path],
        "instruction": {"instruction_text": ep.instruction_text, "instruction_tokens": ep.instruction_tokens},
    }


def write_episodes(path: str, episodes: list[Episode], vocab: dict) -> None:
    atomic_write_json_gz(path, {"episodes": [episode_to_dict(e) for e in episodes], "instruction_vocab": vocab})


def read_gt(path: str) -> dict[str, dict]:
    """Read and validate `{split}_gt.json.gz` -> {episode_id: {locations (T,3), forward_steps, actions}}."""
    data = _load_json_gz(path)
    if not isinstance(data, dict):
        raise EpisodeFormatError(f"{path}: top level must be an object keyed by episode_id")
    out = {}
    for eid, rec in data.items():
        where = f"{path}: gt episode {eid!r}"
        for key in ("locations", "forward_steps", "actions"):
            if not isinstance(rec, dict) or key not in rec:
                raise EpisodeFormatError(f"{where}: missing field {key!r}")
        locs = points(where, "locations", rec["locations"])
        actions = rec["actions"]
        if not isinstance(actions, list) or any(a not in (0, 1, 2, 3) or isinstance(a, bool) for a in actions):
            _fail(where, "actions", "a list of ints in {0 stop, 1 forward, 2 left, 3 right}", actions)
        steps = rec["forward_steps"]
        if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
            _fail(where, "forward_steps", "a non-negative int", steps)
        out[str(eid)] = {"locations": locs, "forward_steps": steps, "actions": list(actions)}
    return out


def write_gt(path: str, gt: dict[str, dict]) -> None:
    atomic_write_json_gz(path, {
        str(k): {"locations": np.asarray(v["locations"]).tolist(), "forward_steps": int(v["forward_steps"]),
                 "actions": [int(a) for a in v["actions"]]}
        for k, v in gt.items()})
