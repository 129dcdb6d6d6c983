"""Grounded instructions: every room / object word refers to something present along the path."""
import dataclasses
import math

import numpy as np
import pytest

from envs_mjx import episodes as E
from envs_mjx import instructions as I
from experiments.configs import get_config
from tiny_houses import navigable_houses

CFG = get_config("tiny")
DATA_SEED11 = dataclasses.replace(CFG.data, episode_seed=11)


@pytest.fixture(scope="module")
def episodes():
    """(ctx, family, sample, text) over several tiny houses, every family and split."""
    out = []
    for scene, nav in navigable_houses(CFG, 5):
        ctx = E.house_context(scene, nav, CFG.env.agent.camera_height)
        for fam in E.FAMILIES:
            for splits in (("train", "val_seen"), ("val_unseen",)):
                for items in E.house_episodes(ctx, fam, splits, DATA_SEED11).values():
                    out += [(ctx, fam, smp, text) for smp, text, _ in items]
    return out


# An independent reader of the lexicon: greedy longest match over the synonym lists.
_PHRASES = sorted([(tuple(w.split()), ("room", k)) for k, ws in I.ROOM_WORDS.items() for w in ws]
                  + [(tuple(w.split()), ("object", k)) for k, ws in I.CLASS_WORDS.items() for w in ws],
                  key=lambda p: -len(p[0]))


def _mentions(text):
    words = "".join(ch if ch.isalpha() or ch == "'" else " " for ch in text.lower()).split()
    out, i = [], 0
    while i < len(words):
        for ph, hit in _PHRASES:
            if tuple(words[i:i + len(ph)]) == ph:
                out.append(hit)
                i += len(ph)
                break
        else:
            i += 1
    return out


def _rooms_on_path(scene, pts):
    """Room ids whose interior a densely sampled polyline enters (independent of instructions.rooms_along)."""
    h = scene.cfg.wall_thickness / 2
    seen = set()
    for a, b in zip(pts[:-1], pts[1:]):
        for t in np.linspace(0, 1, 200):
            p = a + t * (b - a)
            for r in scene.rooms:
                x0, y0, x1, y1 = r.rect
                if x0 + h < p[0] < x1 - h and y0 + h < p[1] < y1 - h:
                    seen.add(r.room_id)
    return seen


def test_parse_mentions_longest_match():
    text = "Walk out of the bedroom past the bedside table into the living room and stop by the washing machine."
    assert I.parse_mentions(text) == _mentions(text) == [
        ("room", "bedroom"), ("object", "nightstand"), ("room", "living room"), ("object", "washing machine")]
    assert I.parse_mentions("Go past the couch, then the TV.") == [("object", "sofa"), ("object", "tv")]


def test_every_room_and_object_word_is_grounded(episodes):
    assert len(episodes) >= 60
    counts = {f: 0 for f in E.FAMILIES}
    for ctx, fam, smp, text in episodes:
        scene, nav = ctx.scene, ctx.navgraph
        pts = nav.viewpoints[np.asarray(smp.path)].astype(np.float64)
        rooms = {scene.rooms[r].kind for r in _rooms_on_path(scene, pts)}
        near = [o for v in smp.path for o in np.nonzero(ctx.visible[v] & (ctx.distance[v] <= I.LANDMARK_RANGE))[0]]
        objs = {scene.objects[o].cls for o in near} | {scene.objects[scene.objects[o].parent].cls
                                                       for o in near if scene.objects[o].parent >= 0}
        ment = _mentions(text)
        for kind, name in ment:
            if kind == "room":
                assert name in rooms, (fam, text, name, rooms)
            else:
                assert name in objs, (fam, text, name, objs)
        if fam == "SynREVERIE":
            o = scene.objects[smp.target]
            assert ("object", o.cls) in ment and ("room", scene.rooms[o.room].kind) in ment, text
            f = smp.path[-1]
            assert ctx.visible[f, o.object_id] and ctx.distance[f, o.object_id] <= CFG.data.reverie_visible_distance
        counts[fam] += bool(ment)
    assert all(c > 5 for c in counts.values()), counts


def test_grounding_check_can_fail(episodes):
    """The check above rejects a room that is not on the path."""
    ctx, fam, smp, text = next(e for e in episodes if e[1] == "SynR2R-CE")
    pts = ctx.navgraph.viewpoints[np.asarray(smp.path)].astype(np.float64)
    rooms = {ctx.scene.rooms[r].kind for r in _rooms_on_path(ctx.scene, pts)}
    absent = next(k for k in I.ROOM_WORDS if k not in rooms)
    assert ("room", absent) in _mentions(text + f" Then enter the {I.ROOM_WORDS[absent][0]}.")


def test_instruction_styles(episodes):
    words = {f: [I.word_count(t) for _, fam, _, t in episodes if fam == f] for f in E.FAMILIES}
    assert 15 <= np.mean(words["SynR2R-CE"]) <= 40          # R2R: 26.6 words on average
    assert np.mean(words["SynRxR-CE"]) >= 1.8 * np.mean(words["SynR2R-CE"])
    assert all(t.count(".") >= 3 for _, fam, _, t in episodes if fam == "SynRxR-CE")   # multi-sentence
    assert np.mean(words["SynREVERIE"]) <= 25
    for _, fam, _, t in episodes:
        assert t[0].isupper() and t.endswith(".") and "  " not in t and "{" not in t


def test_deterministic_per_seed(episodes):
    ctx, fam, smp, text = next(e for e in episodes if e[1] == "SynR2R-CE")
    a = E.instruction_for(ctx, fam, smp, np.random.default_rng([5, 1]))
    b = E.instruction_for(ctx, fam, smp, np.random.default_rng([5, 1]))
    assert a == b
    others = {E.instruction_for(ctx, fam, smp, np.random.default_rng([5, k])) for k in range(8)}
    assert len(others) > 2                                  # templates and synonyms vary


def test_turn_kinds_and_rooms_along(episodes):
    deg = math.radians
    assert [I.turn_kind(deg(a)) for a in (0, 30, -50, 90, -100, 170, -179, 400)] == [
        "straight", "straight", "slight right", "left", "right", "around", "around", "slight left"]
    ctx = episodes[0][0]
    scene = ctx.scene
    a, b = scene.rooms[0], next(r for r in scene.rooms if r.room_id != 0)
    ca = np.array([(a.rect[0] + a.rect[2]) / 2, (a.rect[1] + a.rect[3]) / 2])
    cb = np.array([(b.rect[0] + b.rect[2]) / 2, (b.rect[1] + b.rect[3]) / 2])
    seq = I.rooms_along(scene, np.stack([ca, cb, ca]))
    assert seq[0] == (a.room_id, 0) and seq[-1][0] == a.room_id and (b.room_id in [r for r, _ in seq])
    assert {r for r, _ in seq} == _rooms_on_path(scene, np.stack([ca, cb, ca]))
