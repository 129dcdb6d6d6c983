"""Grounded instructions: R2R-style step-by-step, RxR-style descriptive, REVERIE-style object goals.

Every instruction is made from the path's own semantics (`path_facts`): the rooms the path passes
(room interiors along the polyline), the turns at its viewpoints (heading change: straight, slight,
left/right, around), landmarks that are visible from a path viewpoint and near the walked segment,
and the object the path stops by. Word choice comes from templates and synonyms drawn with a numpy
Generator, so an instruction is a pure function of (facts, seed).

Grounding rule (tested over many episodes): every room word names a room the path passes through,
and every object word names the class of an object visible (line of sight, `visibility`) within
`LANDMARK_RANGE` of some path viewpoint, or the support (parent) of such an object. `parse_mentions`
reads the room and object words back with the same lexicon.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

from .scene_types import OBJECT_CLASSES, ROOM_TYPES, Scene

__all__ = ["ROOM_WORDS", "CLASS_WORDS", "LANDMARK_RANGE", "STOP_RANGE", "PathFacts", "room_at", "rooms_along",
           "turn_kind", "path_facts", "allowed_mentions", "r2r_instruction", "rxr_instruction",
           "reverie_instruction", "reverie_expression", "parse_mentions", "word_count"]

# Synonyms per room type and object class (the first entry is the canonical name).
ROOM_WORDS: dict[str, tuple[str, ...]] = {
    "bedroom": ("bedroom",), "bathroom": ("bathroom", "washroom"), "kitchen": ("kitchen",),
    "living room": ("living room", "lounge"), "dining room": ("dining room",), "office": ("office", "study"),
    "hallway": ("hallway", "corridor", "hall"), "laundry": ("laundry room", "laundry"),
}
CLASS_WORDS: dict[str, tuple[str, ...]] = {
    "bed": ("bed",), "sofa": ("sofa", "couch"), "chair": ("chair",), "table": ("table",), "desk": ("desk",),
    "cabinet": ("cabinet", "cupboard"), "shelf": ("shelf", "bookshelf"), "toilet": ("toilet",),
    "sink": ("sink",), "bathtub": ("bathtub", "tub"), "fridge": ("fridge", "refrigerator"),
    "stove": ("stove", "cooker"), "counter": ("counter", "countertop"), "tv": ("tv", "television"),
    "plant": ("plant", "potted plant"), "lamp": ("lamp", "floor lamp"),
    "nightstand": ("nightstand", "bedside table"), "wardrobe": ("wardrobe", "closet"), "pillow": ("pillow",),
    "cushion": ("cushion",), "mug": ("mug", "cup"), "vase": ("vase",), "book": ("book",), "towel": ("towel",),
    "washing machine": ("washing machine", "washer"), "armchair": ("armchair",), "rug": ("rug", "carpet"),
    "bowl": ("bowl",),
}
assert set(ROOM_WORDS) == set(ROOM_TYPES) and set(CLASS_WORDS) == set(OBJECT_CLASSES)

LANDMARK_RANGE = 3.0      # metres from a path viewpoint to an object's footprint for it to be mentioned
STOP_RANGE = 2.0          # the stop object is this close to the final viewpoint
PASS_RANGE = 1.6          # a "passed" landmark lies this close to the walked segment
_SMALL_LANDMARK = 0.25    # objects with a footprint diagonal below this are never landmarks (too small to see)

_LEXICON = {w: ("room", k) for k, ws in ROOM_WORDS.items() for w in ws}
_LEXICON.update({w: ("object", k) for k, ws in CLASS_WORDS.items() for w in ws})
_MAX_PHRASE = max(len(w.split()) for w in _LEXICON)
_WORD_RE = re.compile(r"[a-z']+")


# ----------------------------------------------------------------------------------------- parsing
def parse_mentions(text: str) -> list[tuple[str, str]]:
    """[(kind 'room' | 'object', canonical name)] of every lexicon phrase in `text`, longest match first
    ("bedside table" is a nightstand, not a table; "bedroom" is not a bed)."""
    words = _WORD_RE.findall(text.lower())
    out, i = [], 0
    while i < len(words):
        for n in range(min(_MAX_PHRASE, len(words) - i), 0, -1):
            hit = _LEXICON.get(" ".join(words[i:i + n]))
            if hit is not None:
                out.append(hit)
                i += n
                break
        else:
            i += 1
    return out


def word_count(text: str) -> int:
    """Whitespace words, as the R2R statistics count them."""
    return len(text.split())


# ------------------------------------------------------------------------------------------ facts
def room_at(scene: Scene, xy) -> int:
    """Room id whose interior (inside the wall faces) contains xy, else -1 (a wall line, a doorway)."""
    h = scene.cfg.wall_thickness / 2
    x, y = float(xy[0]), float(xy[1])
    for r in scene.rooms:
        x0, y0, x1, y1 = r.rect
        if x0 + h < x < x1 - h and y0 + h < y < y1 - h:
            return r.room_id
    return -1


def rooms_along(scene: Scene, points: np.ndarray, step: float = 0.1) -> list[tuple[int, int]]:
    """Rooms the polyline `points` (N, 2) passes, in order: [(room id, index of the segment where it is
    entered)]; doorway stretches (no room) are skipped and repeats collapsed."""
    seq: list[tuple[int, int]] = []
    pts = np.asarray(points, np.float64)
    for k in range(max(len(pts) - 1, 1)):
        a, b = pts[k], pts[min(k + 1, len(pts) - 1)]
        n = max(int(math.ceil(np.linalg.norm(b - a) / step)), 1)
        for t in np.linspace(0.0, 1.0, n + 1):
            r = room_at(scene, a + t * (b - a))
            if r >= 0 and (not seq or seq[-1][0] != r):
                seq.append((r, k))
    return seq


def _wrap(a: float) -> float:
    return math.remainder(a, 2 * math.pi)


def turn_kind(delta: float) -> str:
    """Heading change (radians, counter-clockwise positive) -> 'straight', 'slight left', 'left', 'around', ..."""
    d = math.degrees(_wrap(delta))
    if abs(d) <= 35:
        return "straight"
    if abs(d) >= 140:
        return "around"
    side = "left" if d > 0 else "right"
    return f"slight {side}" if abs(d) <= 60 else side


@dataclass
class PathFacts:
    """What an instruction for one viewpoint path may talk about.

    path: viewpoint indices; points (N, 2) their xy; start_yaw the agent's initial heading; rooms: the
    (room id, hop index) sequence of `rooms_along`; turns[k] the turn at viewpoint k before hop k (turns[0]
    relative to start_yaw); near[k]: objects (visible within LANDMARK_RANGE) of viewpoint k, nearest first.
    """
    path: list[int]
    points: np.ndarray
    start_yaw: float
    rooms: list[tuple[int, int]]
    turns: list[str]
    near: list[list[int]]
    hop_dirs: np.ndarray


def path_facts(scene: Scene, viewpoints: np.ndarray, visible: np.ndarray, distance: np.ndarray, path: list[int],
               start_yaw: float) -> PathFacts:
    """Facts of a viewpoint path. viewpoints (V, 2) xy; visible / distance (V, O) from `episodes.object_visibility`."""
    if len(path) < 2:
        raise ValueError(f"path must hold at least 2 viewpoints, got {path}")
    pts = np.asarray(viewpoints, np.float64)[np.asarray(path)]
    d = np.diff(pts, axis=0)
    dirs = np.arctan2(d[:, 1], d[:, 0])
    turns = [turn_kind(dirs[0] - start_yaw)] + [turn_kind(dirs[k] - dirs[k - 1]) for k in range(1, len(dirs))]
    near = []
    for v in path:
        ok = np.nonzero(visible[v] & (distance[v] <= LANDMARK_RANGE))[0]
        near.append([int(o) for o in ok[np.argsort(distance[v, ok], kind="stable")]])
    return PathFacts(list(map(int, path)), pts, float(start_yaw), rooms_along(scene, pts), turns, near, dirs)


def allowed_mentions(scene: Scene, facts: PathFacts) -> tuple[set[str], set[str]]:
    """(room kinds, object classes) an instruction of this path may name (the grounding rule)."""
    rooms = {scene.rooms[r].kind for r, _ in facts.rooms}
    objs = set()
    for lst in facts.near:
        for o in lst:
            objs.add(scene.objects[o].cls)
            if scene.objects[o].parent >= 0:
                objs.add(scene.objects[scene.objects[o].parent].cls)
    return rooms, objs


# ------------------------------------------------------------------------------------------ words
def _pick(rng: np.random.Generator, options):
    return options[int(rng.integers(len(options)))]


def _room(scene: Scene, rid: int, rng) -> str:
    return _pick(rng, ROOM_WORDS[scene.rooms[rid].kind])


def _obj(scene: Scene, oid: int, rng, with_support: bool = False) -> str:
    o = scene.objects[oid]
    name = _pick(rng, CLASS_WORDS[o.cls])
    if with_support and o.parent >= 0:
        rel = _pick(rng, ("on", "on top of", "sitting on") if o.cls not in ("pillow", "cushion", "towel")
                    else ("on", "lying on"))
        return f"{name} {rel} the {_pick(rng, CLASS_WORDS[scene.objects[o.parent].cls])}"
    return name


def _side(origin: np.ndarray, heading: float, p) -> str:
    """'left' / 'right' / 'ahead' / 'behind' of point p seen from origin facing `heading`."""
    v = np.asarray(p[:2], np.float64) - origin
    rel = math.degrees(_wrap(math.atan2(v[1], v[0]) - heading))
    if abs(rel) <= 40:
        return "ahead"
    if abs(rel) >= 140:
        return "behind"
    return "left" if rel > 0 else "right"


def _is_landmark(scene: Scene, oid: int) -> bool:
    o = scene.objects[oid]
    return o.parent < 0 and math.hypot(o.size[0], o.size[1]) >= _SMALL_LANDMARK


def _segment_distance(a: np.ndarray, b: np.ndarray, p: np.ndarray) -> tuple[float, float]:
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-12), 0.0, 1.0))
    return float(np.linalg.norm(a + t * ab - p)), float(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-12))


def _passed_landmark(scene: Scene, facts: PathFacts, k: int, used: set[int]) -> tuple[int, str] | None:
    """A furniture object visible from viewpoint k or k+1 and within PASS_RANGE of hop k -> (id, side)."""
    a, b = facts.points[k], facts.points[k + 1]
    best = None
    for o in dict.fromkeys(facts.near[k] + facts.near[k + 1]):
        if o in used or not _is_landmark(scene, o):
            continue
        c = np.asarray(scene.objects[o].center[:2])
        dist, t = _segment_distance(a, b, c)
        if dist <= PASS_RANGE and 0.2 <= t <= 1.0 and (best is None or dist < best[0]):
            best = (dist, o)
    if best is None:
        return None
    o = best[1]
    c = np.asarray(scene.objects[o].center[:2])
    cross = (b - a)[0] * (c - a)[1] - (b - a)[1] * (c - a)[0]
    return o, "left" if cross > 0 else "right"


def _towards_landmark(scene: Scene, facts: PathFacts, k: int, used: set[int]) -> int | None:
    """A furniture object visible from viewpoint k roughly straight along hop k, beyond its middle."""
    a, b = facts.points[k], facts.points[k + 1]
    ab = b - a
    L = float(np.linalg.norm(ab))
    for o in facts.near[k]:
        if o in used or not _is_landmark(scene, o):
            continue
        v = np.asarray(scene.objects[o].center[:2]) - a
        along = float(np.dot(v, ab)) / max(L, 1e-9)
        ang = abs(math.degrees(_wrap(math.atan2(v[1], v[0]) - facts.hop_dirs[k])))
        if ang <= 20 and along >= 0.6 * L:
            return o
    return None


def _stop_object(scene: Scene, facts: PathFacts, distance: np.ndarray, used: set[int]) -> int | None:
    f = facts.path[-1]
    cands = [o for o in facts.near[-1] if distance[f, o] <= STOP_RANGE and scene.objects[o].cls != "rug"]
    big = [o for o in cands if _is_landmark(scene, o) and o not in used]
    if big:
        return big[0]
    return cands[0] if cands else None


def _turn_phrase(kind: str, rng) -> str | None:
    if kind == "straight":
        return None
    if kind == "around":
        return _pick(rng, ("turn around", "turn around", "make a U-turn"))
    if kind.startswith("slight"):
        side = kind.split()[1]
        return _pick(rng, (f"turn slightly {side}", f"bear {side}", f"veer {side}"))
    return _pick(rng, (f"turn {kind}", f"turn {kind}", f"take a {kind}", f"make a {kind}"))


def _sentences(clauses: list[str], rng, max_per: int = 3) -> str:
    """Join clauses into sentences of 1..max_per clauses ('A and B.', 'A, then B.')."""
    out, i = [], 0
    while i < len(clauses):
        n = min(int(rng.integers(1, max_per + 1)), len(clauses) - i)
        part = clauses[i:i + n]
        if n == 1:
            s = part[0]
        elif n == 2:
            s = part[0] + _pick(rng, (" and ", ", then ", " and then ", ", ")) + part[1]
        else:
            s = part[0] + ", " + part[1] + _pick(rng, (" and ", ", then ", " and then ")) + part[2]
        out.append(s[0].upper() + s[1:] + ".")
        i += n
    return " ".join(out)


# --------------------------------------------------------------------------------------- R2R style
def r2r_instruction(scene: Scene, facts: PathFacts, distance: np.ndarray, rng: np.random.Generator) -> str:
    """Step-by-step: "Turn left and walk out of the bedroom. Go past the sofa and enter the kitchen. Stop next
    to the fridge." distance (V, O) viewpoint-object footprint distances.

    Every hop contributes clauses (turn, leaving / entering rooms, a passed landmark) with a priority; like
    R2R annotators, the instruction keeps only the 4-6 most important ones (room changes, then sharp turns,
    then landmarks), in path order, plus the stop clause."""
    clauses: list[tuple[int, str]] = []
    used: set[int] = set()
    entered = {k: [] for k in range(len(facts.path) - 1)}
    for r, k in facts.rooms[1:]:
        entered[k].append(r)
    start_room = facts.rooms[0][0] if facts.rooms else -1
    last_hop = len(facts.path) - 2
    left_start = False
    for k in range(len(facts.path) - 1):
        parts: list[tuple[int, str]] = []
        t = _turn_phrase(facts.turns[k], rng)
        if t is not None:
            kind = facts.turns[k]
            parts.append((3 if kind == "around" else 1 if kind.startswith("slight") else 2, t))
        turned = bool(parts)
        if entered[k]:
            if not left_start and start_room >= 0:
                parts.append((3, _pick(rng, ("walk out of the {}", "exit the {}", "leave the {}", "go out of the {}"))
                              .format(_room(scene, start_room, rng))))
                left_start = True
            last = entered[k][-1]
            if len(entered[k]) > 1:
                parts.append((2, f"go through the {_room(scene, entered[k][0], rng)} "
                                 f"into the {_room(scene, last, rng)}"))
            else:
                parts.append((4 if k == last_hop else 2,
                              _pick(rng, ("enter the {}", "go into the {}", "walk into the {}",
                                          "go through the doorway into the {}", "continue into the {}"))
                              .format(_room(scene, last, rng))))
        lm = _passed_landmark(scene, facts, k, used)
        if lm is not None and rng.uniform() < 0.6:
            o, side = lm
            used.add(o)
            name = _obj(scene, o, rng)
            parts.append((1, _pick(rng, (f"walk past the {name}", f"go past the {name}", f"pass the {name}",
                                         f"walk past the {name} on your {side}", f"keep the {name} on your {side}"))))
        elif len(parts) <= int(turned):
            o = _towards_landmark(scene, facts, k, used)
            if o is not None:
                used.add(o)
                parts.append((1, _pick(rng, ("walk towards the {}", "head towards the {}", "go toward the {}"))
                              .format(_obj(scene, o, rng))))
        if turned and len(parts) == 1 and k < last_hop:
            parts[0] = (parts[0][0], parts[0][1] + _pick(rng, (" and walk forward", " and go straight", "", "", "")))
        if not parts and k == 0:
            parts.append((0, _pick(rng, ("walk straight", "go straight ahead", "walk forward"))))
        clauses += parts
    budget = int(rng.integers(4, 7))
    order = sorted(range(len(clauses)), key=lambda i: (-clauses[i][0], i))[:budget]
    kept = [clauses[i][1] for i in sorted(order)]
    kept.append(_stop_clause(scene, facts, distance, used, rng))
    return _sentences(kept, rng)


def _stop_clause(scene: Scene, facts: PathFacts, distance, used, rng) -> str:
    o = _stop_object(scene, facts, distance, used)
    if o is not None:
        used.add(o)
        small = scene.objects[o].parent >= 0
        name = _obj(scene, o, rng, with_support=small or rng.uniform() < 0.3)
        return _pick(rng, ("stop next to the {}", "stop near the {}", "wait by the {}", "stop by the {}",
                           "wait next to the {}", "stop when you reach the {}")).format(name)
    room = facts.rooms[-1][0] if facts.rooms else -1
    if room >= 0:
        return _pick(rng, ("stop in the {}", "wait in the {}", "stop once you are inside the {}")).format(
            _room(scene, room, rng))
    return _pick(rng, ("stop there", "wait there"))


# --------------------------------------------------------------------------------------- RxR style
def _a(name: str) -> str:
    return ("an " if name[0] in "aeiou" else "a ") + name


def _distinct_classes(scene: Scene, objs, k: int) -> list[int]:
    out, seen = [], set()
    for o in objs:
        if scene.objects[o].cls not in seen:
            seen.add(scene.objects[o].cls)
            out.append(o)
        if len(out) == k:
            break
    return out


def rxr_instruction(scene: Scene, facts: PathFacts, distance: np.ndarray, rng: np.random.Generator) -> str:
    """Longer, descriptive, several sentences per stretch of the path: what surrounds the start, each turn
    with a landmark, each room entered and what it holds, and the surroundings of the goal."""
    out: list[str] = []
    used: set[int] = set()
    start_room = facts.rooms[0][0] if facts.rooms else -1
    opening = (_pick(rng, ("You are standing in the {}", "You start in the {}", "You begin in the {}"))
               .format(_room(scene, start_room, rng)) if start_room >= 0 else "You start in a doorway")
    seen = _distinct_classes(scene, [o for o in facts.near[0] if _is_landmark(scene, o)
                                     and scene.objects[o].room == start_room], 2)
    if seen:
        desc = [f"{_a(_obj(scene, o, rng))} {_where(facts.points[0], facts.start_yaw, scene.objects[o].center, rng)}"
                for o in seen]
        opening += ". There is " + " and ".join(desc)
        used.update(seen)
    out.append(opening + ".")
    entered = {k: [] for k in range(len(facts.path) - 1)}
    for r, k in facts.rooms[1:]:
        entered[k].append(r)
    for k in range(len(facts.path) - 1):
        t = _turn_phrase(facts.turns[k], rng)
        lm = _passed_landmark(scene, facts, k, used)
        tw = _towards_landmark(scene, facts, k, used) if lm is None else None
        walk = _pick(rng, ("walk forward", "move ahead", "go straight", "walk straight ahead", "keep walking"))
        if lm is not None:
            o, side = lm
            used.add(o)
            move = (f"{walk} past the {_obj(scene, o, rng)}, "
                    + _pick(rng, (f"which will be on your {side}", f"keeping it on your {side}",
                                  f"leaving it to your {side}")))
        elif tw is not None:
            used.add(tw)
            move = f"{walk} towards the {_obj(scene, tw, rng)}"
        else:
            move = walk + _pick(rng, ("", " a little", " for a few steps", " for a bit"))
        sent = (t + _pick(rng, (" and ", ", then ", " and then ")) + move) if t is not None else move
        out.append(sent[0].upper() + sent[1:] + ".")
        for r in entered[k]:
            out.append(_pick(rng, ("Go through the doorway into the {}.", "Now enter the {}.", "You will enter the {}.",
                                   "Step into the {}."))
                       .format(_room(scene, r, rng)))
            inside = _distinct_classes(scene, [o for o in facts.near[k + 1] if _is_landmark(scene, o)
                                               and scene.objects[o].room == r and o not in used], 2)
            if inside:
                used.update(inside)
                names = [_a(_obj(scene, o, rng)) for o in inside]
                out.append(_pick(rng, ("This room has {}.", "In here you can see {}.", "You will see {} in this room."))
                           .format(" and ".join(names)))
    stop = _stop_clause(scene, facts, distance, used, rng)
    out.append(stop[0].upper() + stop[1:] + ".")
    heading = float(facts.hop_dirs[-1])
    used_cls = {scene.objects[o].cls for o in used}
    extra = [o for o in facts.near[-1] if _is_landmark(scene, o) and o not in used
             and scene.objects[o].cls not in used_cls][:1]
    for o in extra:
        out.append(f"The {_obj(scene, o, rng)} should be "
                   f"{_where(facts.points[-1], heading, scene.objects[o].center, rng)}.")
    out.append(_pick(rng, ("That is your destination.", "You have reached the end of the path.",
                           "This is where you stop.", "You are done.")))
    return " ".join(out)


def _where(origin, heading, p, rng) -> str:
    side = _side(np.asarray(origin, np.float64), heading, p)
    if side == "ahead":
        return _pick(rng, ("in front of you", "ahead of you", "straight ahead"))
    if side == "behind":
        return _pick(rng, ("behind you", "at your back"))
    return _pick(rng, (f"on your {side}", f"to your {side}"))


# ----------------------------------------------------------------------------------- REVERIE style
def reverie_expression(scene: Scene, target: int, neighbour: int | None) -> tuple[str, str, str | None]:
    """(room kind, class, relation class or None) that names a REVERIE target: its support, else a neighbour."""
    o = scene.objects[target]
    rel = scene.objects[o.parent].cls if o.parent >= 0 else (scene.objects[neighbour].cls
                                                             if neighbour is not None else None)
    return scene.rooms[o.room].kind, o.cls, rel


def reverie_instruction(scene: Scene, target: int, neighbour: int | None, rng: np.random.Generator) -> str:
    """"Go to the kitchen and find the mug on the counter": the target's room, class and support relation
    (objects on furniture) or a neighbouring piece of furniture ("the lamp next to the bed")."""
    o = scene.objects[target]
    room = _room(scene, o.room, rng)
    name = _pick(rng, CLASS_WORDS[o.cls])
    if o.parent >= 0:
        rel = _pick(rng, ("on", "on top of", "sitting on") if o.cls not in ("pillow", "cushion", "towel")
                    else ("on", "lying on"))
        what = f"the {name} {rel} the {_pick(rng, CLASS_WORDS[scene.objects[o.parent].cls])}"
    elif neighbour is not None:
        rel = _pick(rng, ("next to", "beside", "near"))
        what = f"the {name} {rel} the {_pick(rng, CLASS_WORDS[scene.objects[neighbour].cls])}"
    else:
        what = f"the {name}"
    verb = _pick(rng, ("find", "bring me", "pick up", "look at", "touch", "clean", "go to", "check", "wipe"))
    forms = (f"Go to the {room} and {verb} {what}", f"Walk into the {room} and {verb} {what}",
             f"{verb.capitalize()} {what} in the {room}", f"In the {room}, {verb} {what}",
             f"Please go to the {room} and {verb} {what}", f"Head to the {room} and {verb} {what}",
             f"Go into the {room} that is nearby and {verb} {what}")
    tail = _pick(rng, ("", "", "", " for me", " please", " that is there", " and then wait there")
                 + (() if verb.startswith("bring") else (" and bring it back here", " and make sure it is clean")))
    return _pick(rng, forms) + tail + "."
