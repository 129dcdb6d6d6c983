"""VLN-CE episode files: genuine R2R-CE data, round trips, and clear errors for malformed input."""
import copy
import gzip
import json
import math
import os

import numpy as np
import pytest

from envs_mjx import episodes_io as eio

DATA = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "vlnce_r2r_v1-2")
needs_data = pytest.mark.skipif(not os.path.isdir(DATA), reason="genuine R2R-CE files not beside the repo")


@pytest.fixture(scope="module")
def real_val_unseen():
    return eio.read_episodes(os.path.join(DATA, "val_unseen.json.gz"))


@needs_data
def test_reads_genuine_r2r_ce(real_val_unseen):
    episodes, vocab = real_val_unseen
    assert len(episodes) == 1839  # the published val_unseen size
    assert vocab["num_vocab"] == len(vocab["word_list"]) and vocab["PAD_INDEX"] == 0
    geo = np.array([e.geodesic_distance for e in episodes])
    assert 8.0 < geo.mean() < 10.0
    assert all(len(e.instruction_tokens) == eio.VLNCE_TOKEN_LEN for e in episodes)
    assert all(4 <= len(e.reference_path) <= 7 for e in episodes)


@needs_data
def test_reads_genuine_gt_and_bert_variant():
    gt = eio.read_gt(os.path.join(DATA, "val_unseen_gt.json.gz"))
    rec = next(iter(gt.values()))
    assert rec["locations"].shape[1] == 3 and rec["actions"][-1] == eio.ACTION_STOP
    assert rec["forward_steps"] == sum(a == eio.ACTION_FORWARD for a in rec["actions"])
    episodes, _ = eio.read_episodes(os.path.join(DATA, "val_unseen_bertidx.json.gz"))
    assert episodes[0].instruction_tokens[0] == 101  # [CLS]


def _tiny_episode(i=0):
    return eio.Episode(
        episode_id=str(i), trajectory_id=i, scene_id="synthetic/house_0000", start_position=(1.0, 0.0, -2.0),
        start_rotation=tuple(eio.yaw_to_habitat_quat(0.3)), geodesic_distance=5.5,
        goals=[{"position": [3.0, 0.0, -4.0], "radius": 3.0}],
        reference_path=[(1.0, 0.0, -2.0), (2.0, 0.0, -3.0), (3.0, 0.0, -4.0)],
        instruction_text="Walk out of the bedroom and turn left.", instruction_tokens=[2, 3, 4, 0],
        extra={"info": {"family": "r2r"}},
    )


def test_round_trip(tmp_path):
    eps = [_tiny_episode(i) for i in range(3)]
    vocab = eio.make_vocab([e.instruction_text for e in eps])
    path = str(tmp_path / "train.json.gz")
    eio.write_episodes(path, eps, vocab)
    back, vocab2 = eio.read_episodes(path)
    assert back == eps and vocab2 == vocab
    gt = {"0": {"locations": [[0, 0, 0], [0.25, 0, 0]], "forward_steps": 1, "actions": [1, 0]}}
    eio.write_gt(str(tmp_path / "train_gt.json.gz"), gt)
    assert eio.read_gt(str(tmp_path / "train_gt.json.gz"))["0"]["actions"] == [1, 0]
    assert not [f for f in os.listdir(tmp_path) if f.startswith(".tmp-")]


def test_extras_go_under_info_and_integer_ids_stay(tmp_path):
    """VLN-CE's top level holds its own keys: SynREVERIE's fields are written under `info` and read back to the
    same Episode; an older file with them at the top level reads the same; integer episode ids stay integers."""
    ep = _tiny_episode(0)
    ep.episode_id = 7
    ep.extra = {"info": {"family": "reverie"}, "target_object_id": 3, "success_viewpoints": [1, 2]}
    raw = eio.episode_to_dict(ep)
    assert set(raw) == {"episode_id", "trajectory_id", "scene_id", "start_position", "start_rotation", "info",
                        "goals", "reference_path", "instruction"}
    assert raw["info"]["target_object_id"] == 3 and raw["episode_id"] == 7
    path = str(tmp_path / "r.json.gz")
    eio.write_episodes(path, [ep], eio.make_vocab([ep.instruction_text]))
    back = eio.read_episodes(path)[0][0]
    assert back == ep and type(back.episode_id) is int
    old = copy.deepcopy(raw)
    old.update(target_object_id=old["info"].pop("target_object_id"), success_viewpoints=old["info"].pop(
        "success_viewpoints"))
    assert eio.parse_episode(old, 0) == ep


def test_vocab_and_tokens():
    vocab = eio.make_vocab(["Turn left.", "Stop at the sofa"])
    ids = eio.encode_instruction("turn LEFT at the fridge", vocab, length=8)
    assert len(ids) == 8 and ids[-1] == eio.PAD_INDEX
    assert ids[4] == eio.UNK_INDEX  # 'fridge' is not in the vocabulary
    assert [vocab["itos"][i] for i in ids[:4]] == ["turn", "left", "at", "the"]


@pytest.mark.parametrize("yaw", [0.0, 1.0, -2.5, math.pi / 2])
def test_coordinate_conventions(yaw):
    assert math.isclose(math.remainder(eio.habitat_quat_to_yaw(eio.yaw_to_habitat_quat(yaw)) - yaw, 2 * math.pi),
                        0.0, abs_tol=1e-9)
    p = (1.5, -2.0, 0.3)
    assert np.allclose(eio.habitat_to_world(eio.world_to_habitat(p)), p)
    # habitat agents look along -z: yaw of a rotation by 0 about +y points along our +y
    assert math.isclose(eio.habitat_quat_to_yaw([0, 0, 0, 1]), math.pi / 2)


def _write_raw(tmp_path, episodes):
    path = str(tmp_path / "bad.json.gz")
    with gzip.open(path, "wt") as f:
        json.dump({"episodes": episodes}, f)
    return path


@pytest.mark.parametrize("mutate, field", [
    (lambda e: e.pop("scene_id"), "scene_id"),
    (lambda e: e.update(start_position=[0, 1]), "start_position"),
    (lambda e: e["info"].update(geodesic_distance=float("nan")), "info.geodesic_distance"),
    (lambda e: e["goals"][0].update(position="here"), "goals[0].position"),
    (lambda e: e["reference_path"].__setitem__(1, [0, "x", 0]), "reference_path[1][1]"),
    (lambda e: e["instruction"].pop("instruction_text"), "instruction.instruction_text"),
    (lambda e: e.update(trajectory_id="7"), "trajectory_id"),
])
def test_malformed_episode_names_episode_and_field(tmp_path, mutate, field):
    good = eio.episode_to_dict(_tiny_episode(5))
    bad = copy.deepcopy(good)
    mutate(bad)
    path = _write_raw(tmp_path, [good, bad])
    with pytest.raises(eio.EpisodeFormatError) as info:
        eio.read_episodes(path)
    msg = str(info.value)
    assert "episode '5' (#1)" in msg and repr(field) in msg


def test_not_gzip_is_clear_error(tmp_path):
    path = tmp_path / "x.json.gz"
    path.write_text("not gzip")
    with pytest.raises(eio.EpisodeFormatError, match="not a readable gzipped JSON"):
        eio.read_episodes(str(path))


def test_bad_gt_action(tmp_path):
    path = str(tmp_path / "gt.json.gz")
    eio.atomic_write_json_gz(path, {"3": {"locations": [[0, 0, 0]], "forward_steps": 0, "actions": [7]}})
    with pytest.raises(eio.EpisodeFormatError, match="gt episode '3'.*'actions'"):
        eio.read_gt(path)
