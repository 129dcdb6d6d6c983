"""Bad inputs across configs, episode files, checkpoints and paths: each one stops with a one-line message naming
the problem (status 2 through the command-line entry points), before anything is built or compiled, and no good
file changes. Everything runs in-process on a hand-made dataset folder (one 10 x 8 m house, two episodes) and
small checkpoints; two subprocesses check the real command lines."""
from __future__ import annotations

import copy
import gzip
import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from envs_mjx import dataset as ds
from envs_mjx import episodes_io as eio
from experiments import build_dataset as BD
from experiments import evaluate as EV
from experiments import score as SC
from experiments import train as TR
from experiments import visualize as VZ
from experiments.configs import get_config, to_dict
from experiments.user_errors import cli_main
from p3nav_jax.checkpoint import save_checkpoint

ROOT = Path(__file__).resolve().parent.parent
TINY = get_config("tiny")
R2R = "SynR2R-CE"
# the house: bounds 10 x 8 m, a blocked square (furniture) around (5, 6.5), viewpoints on the line y = 4
VPS = np.array([[1.0, 4.0], [3.0, 4.0], [5.0, 4.0], [7.0, 4.0], [0.0, 0.0]])
VP_MASK = np.array([True, True, True, True, False])


def _hab(x, y):
    return eio.world_to_habitat((x, y, 0.0))


def _episode(eid, vids):
    pts = [_hab(*VPS[v]) for v in vids]
    geo = float(abs(VPS[vids[-1], 0] - VPS[vids[0], 0]))
    return {"episode_id": eid, "trajectory_id": eid, "scene_id": "synhouse/000000", "start_position": pts[0],
            "start_rotation": eio.yaw_to_habitat_quat(0.0),
            "info": {"geodesic_distance": geo, "reference_viewpoints": list(vids)},
            "goals": [{"position": pts[-1], "radius": 3.0}], "reference_path": pts,
            "instruction": {"instruction_text": "walk to the end of the hall", "instruction_tokens": [2, 3]}}


GOOD = [_episode(1, [0, 1, 2]), _episode(2, [3, 2])]


def _write_house(root: Path):
    (root / "houses").mkdir(parents=True)
    meta = {"seed": 0, "bounds": [0.0, 0.0, 10.0, 8.0], "rooms": [], "doors": [], "map_texts": [],
            "objects": [{"object_id": i} for i in range(3)]}
    (root / "houses" / "000000.json").write_text(json.dumps(meta))
    occ = np.zeros((81, 101), bool)
    occ[60:71, 45:56] = True                               # x 4.5..5.5, y 6.0..7.0
    d = np.abs(VPS[:, None, 0] - VPS[None, :, 0])
    d[~VP_MASK] = np.inf
    d[:, ~VP_MASK] = np.inf
    np.savez(root / "houses" / "000000.npz", occupancy=occ, occ_origin=np.zeros(2), occ_resolution=np.float64(0.1),
             vp_xy=VPS, vp_mask=VP_MASK, vp_geodesic=d)


def _write_split(root: Path, episodes, family=R2R, split="val_unseen"):
    ep_path, gt_path = ds.episode_paths(root, family, split)
    eio.atomic_write_json_gz(str(ep_path), {"episodes": episodes})
    gt = {str(e["episode_id"]): {"locations": e["reference_path"], "forward_steps": 1, "actions": [1, 0]}
          for e in episodes if isinstance(e, dict) and "reference_path" in e}
    eio.atomic_write_json_gz(str(gt_path), gt)
    return ep_path


def _digest(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """The good files every case runs against: a dataset folder data/tiny (manifest of tiny's settings, one
    house, a SynR2R-CE val_unseen split) and checkpoints (tiny's config; model.d_model=64; data.episode_seed=5)."""
    base = tmp_path_factory.mktemp("good")
    data = base / "data" / "tiny"
    _write_house(data)
    ds.atomic_write_json(data / ds.MANIFEST, {"name": "tiny", "config_hash": "-", "config": BD.data_sections(TINY)})
    _write_split(data, GOOD)
    ck = {}
    for name, sets in (("good", []), ("model64", ["model.d_model=64"]), ("seed5", ["data.episode_seed=5"])):
        ck[name] = save_checkpoint(base / "ckpt" / name, 2, {"w": np.ones(3, np.float32)}, None,
                                   to_dict(get_config("tiny", sets)))
    (base / "a_file").write_text("not a folder")
    preds = {"1": [{"position": p, "heading": 0.0, "stop": False} for p in GOOD[0]["reference_path"]]}
    preds["1"][-1]["stop"] = True
    (base / "predictions.json").write_text(json.dumps(preds))
    return {"base": base, "data": data, "ckpt": ck, "file": base / "a_file", "digest": _digest(base),
            "gt": ds.episode_paths(data, R2R, "val_unseen")[1]}


CASES: dict[str, tuple] = {}


def case(name: str, expected: str):
    """Register a bad-input case: fn(world, tmp) -> the error message it produced; `expected` must be in it."""
    def wrap(fn):
        CASES[name] = (fn, expected)
        return fn
    return wrap


def _cli(main, argv, capsys=None) -> str:
    """Run an entry point's main in-process like the command line does -> its one-line error message."""
    rc = main(argv) if main is TR.main else cli_main(main, argv)
    err = _CAPTURE.readouterr().err.strip().splitlines()
    assert rc == 2, (rc, err)
    assert len(err) >= 1 and err[-1].startswith("error: "), err
    return err[-1]


def _raises(exc, fn, *args, **kw) -> str:
    with pytest.raises(exc) as info:
        fn(*args, **kw)
    return str(info.value)


_CAPTURE = None


# ------------------------------------------------------------------------------------- config values
def _train(w, tmp, *sets, extra=()):
    argv = ["--config", "tiny", "--out", str(tmp / "run"), "--no-eval", "--quiet",
            "--set", f"train.data_root={tmp / 'data'}"]
    for s in sets:
        argv += ["--set", s]
    return _cli(TR.main, argv + list(extra))


for _name, _set, _expected in [
        ("lr_negative", "optim.lr=-1", "'optim.lr' must be > 0, got -1.0"),
        ("lr_nan", "optim.lr=nan", "'optim.lr' must be a finite number"),
        ("lr_inf", "train.finetune_lr=inf", "'train.finetune_lr' must be a finite number"),
        ("batch_negative", "train.pretrain_batch=-2", "'train.pretrain_batch' must be >= 1, got -2"),
        ("finetune_batch_zero", "train.finetune_batch=0", "'train.finetune_batch' must be >= 1"),
        ("ckpt_every_zero", "train.ckpt_every=0", "'train.ckpt_every' must be >= 1, got 0"),
        ("log_every_zero", "train.log_every=0", "'train.log_every' must be >= 1"),
        ("keep_zero", "train.keep_checkpoints=0", "'train.keep_checkpoints' must be >= 1"),
        ("iters_negative", "train.pretrain_iters=-5", "'train.pretrain_iters' must be >= 0"),
        ("train_houses_zero", "data.train_houses=0", "'data.train_houses' must be >= 1, got 0"),
        ("val_paths_zero", "data.r2r_paths_val_seen=0", "'data.r2r_paths_val_seen' must be >= 1"),
        ("pose_jitter_negative", "train.pose_jitter_m=-0.5", "'train.pose_jitter_m' must be >= 0.0, got -0.5"),
        ("heading_jitter_above_180", "train.heading_jitter_deg=270", "'train.heading_jitter_deg' must be in [0, 180]"),
        ("goal_dist_weight_negative", "train.goal_dist_weight=-1", "'train.goal_dist_weight' must be >= 0.0"),
        ("goals_per_start_zero", "data.r2r_goals_per_start=0", "'data.r2r_goals_per_start' must be >= 1, got 0"),
        ("min_goals_above_goals", "data.min_goals_per_start=3",
         "expected data.min_goals_per_start <= data.r2r_goals_per_start"),
        ("b1_above_one", "optim.b1=1.5", "'optim.b1' must be in [0, 1)"),
        ("stop_prob_above_one", "eval.random_stop_prob=2", "'eval.random_stop_prob' must be in [0, 1]"),
        ("render_height_zero", "env.render.height=0", "'env.render.height' must be >= 1"),
        ("heads_do_not_divide", "model.d_model=30", "'model.d_model' = 30 must be a multiple of 'model.n_heads'"),
        ("upsample_not_power_of_2", "model.waypoint_upsample=3", "'model.waypoint_upsample' must be a power of 2"),
        ("rooms_unordered", "env.scene.min_rooms=5", "'env.scene.min_rooms' = 5 and 'env.scene.max_rooms' = 4"),
        ("hops_unordered", "data.r2r_min_hops=9", "expected data.r2r_min_hops <= data.r2r_max_hops"),
        ("depth_range_empty", "env.render.min_depth=10", "expected env.render.min_depth < env.render.max_depth"),
        ("eval_split_typo", "eval.split=trian", "'eval.split' must be one of"),
        ("turn_angle_zero", "env.agent.turn_angle_deg=0", "'env.agent.turn_angle_deg' must be in (0, 180]"),
        ("seed_negative", "seed=-1", "'seed' must be in [0, 2**32)"),
        ("dropout_one", "model.dropout=1", "'model.dropout' must be in [0, 1)"),
        ("episode_steps_zero", "env.max_episode_steps=0", "'env.max_episode_steps' must be >= 1"),
        ("eval_batch_zero", "eval.batch_size=0", "'eval.batch_size' must be >= 1"),
        ("radius_negative", "env.agent.radius=-0.1", "'env.agent.radius' must be > 0"),
        ("unknown_key", "model.d_modle=3", "unknown config key 'model.d_modle' (did you mean 'model.d_model'?)"),
        ("wrong_type", "optim.lr=fast", "config key 'optim.lr': cannot parse 'fast' as float"),
        ("bad_literal", "optim.schedule=exponential", "must be one of ['cosine', 'linear', 'constant']"),
        ("predictor_without_external", "train.waypoint_predictor=x", "'train.waypoint_predictor' = 'x' needs "
                                                                      "model.external_waypoints=true"),
        ("map_target_typo", "data.map_target=semantic", "'data.map_target' must be 'template_text', 'semantic_map' "
                                                         "or a plug-in 'package.module:NAME', got 'semantic'"),
        ("xla_options_garbage", "train.xla_options=garbage", "expected comma-separated KEY=VALUE XLA options"),
        ("unknown_baseline", "eval.train_baselines=nosuch", "eval.train_baselines: ['nosuch'] are not baselines")]:
    case(f"config_{_name}", _expected)(lambda w, tmp, _s=_set: _train(w, tmp, _s))

case("predictor_missing", "train.waypoint_predictor = /nonexistent/wp: no such file or folder")(
    lambda w, tmp: _train(w, tmp, "model.external_waypoints=true", "train.waypoint_predictor=/nonexistent/wp"))
case("config_no_task", "expected at least one positive task weight")(
    lambda w, tmp: _train(w, tmp, "train.task_mlm=0", "train.task_sap=0", "train.task_og=0"))
case("config_unknown_preset", "unknown config 'tinny'")(
    lambda w, tmp: _cli(TR.main, ["--config", "tinny", "--out", str(tmp / "run")]))


# ------------------------------------------------------------------------------------- run directories
@case("train_out_below_a_file", "is a file, not a folder")
def _(w, tmp):
    return _cli(TR.main, ["--config", "tiny", "--out", str(w["file"] / "run")])


@case("train_out_is_a_file", "exists and is not a folder")
def _(w, tmp):
    return _cli(TR.main, ["--config", "tiny", "--out", str(w["file"])])


def _run_with(tmp, ckpt) -> Path:
    run = tmp / "run"
    (run / "checkpoints").mkdir(parents=True)
    shutil.copy(ckpt, run / "checkpoints")
    return run


@case("train_checkpoints_without_resume", "already holds checkpoints")
def _(w, tmp):
    _run_with(tmp, w["ckpt"]["good"])
    return _train(w, tmp)


@case("train_resume_config_mismatch", "cannot resume: the checkpoint was written with a different config")
def _(w, tmp):
    _run_with(tmp, w["ckpt"]["good"])
    msg = _train(w, tmp, "model.d_model=64", extra=["--resume"])
    assert "model.d_model: checkpoint=32, expected=64" in msg
    assert not (tmp / "data").exists()                    # refused before the dataset is built
    return msg


@case("train_resume_all_checkpoints_damaged", "reads back intact")
def _(w, tmp):
    run = _run_with(tmp, w["ckpt"]["good"])
    (run / "checkpoints" / "ckpt_00000002.safetensors").write_bytes(b"\0" * 40)
    return _train(w, tmp, extra=["--resume"])


@case("train_run_directory_busy", "is in use by another process")
def _(w, tmp):
    with TR.RunDirectoryLock(tmp / "run"):
        return _train(w, tmp)


# ------------------------------------------------------------------------------------- evaluation
def _eval(w, tmp, *extra, data=None):
    argv = ["--config", "tiny", "--data", str(data or w["data"]), "--family", "r2r", "--split", "val_unseen",
            "--out", str(tmp / "ev"), "--policy", "random"]
    return _cli(EV.main, argv + list(extra))


for _name, _args, _expected in [
        ("policy_unknown", ["--policy", "nosuch"], "--policy 'nosuch': expected one of"),
        ("family_unknown", ["--family", "nosuch"], "--family: family = 'nosuch': expected one of"),
        ("split_unknown", ["--split", "val_unsen"], "--split 'val_unsen': expected comma-separated names"),
        ("max_episodes_negative", ["--max-episodes", "-1"], "--max-episodes must be >= 0, got -1"),
        ("instructions_unknown", ["--instructions", "false"],
         "--instructions 'false': expected comma-separated modes out of true, shuffled, same_start (e.g. "
         "true,shuffled)"),
        ("instructions_empty_item", ["--instructions", "true,,shuffled"], "--instructions 'true,,shuffled': expected"),
        ("instructions_shuffled_baseline", ["--instructions", "true,shuffled"],
         "--instructions true,shuffled: shuffled instructions need --policy model"),
        ("instructions_same_start_baseline", ["--instructions", "same_start"],
         "--instructions same_start: shuffled instructions need --policy model"),
        ("model_without_checkpoint", ["--policy", "model"], "--checkpoint is required for --policy model")]:
    case(f"eval_{_name}", _expected)(lambda w, tmp, _a=_args: _eval(w, tmp, *_a))


@case("eval_data_typo", "no such folder")
def _(w, tmp):
    msg = _eval(w, tmp, data=tmp / "dta")
    assert not (tmp / "dta").exists()                     # a typo grows no dataset
    return msg


@case("eval_data_without_dataset", "holds no manifest.json and no dataset tiny/")
def _(w, tmp):
    (tmp / "empty").mkdir()
    msg = _eval(w, tmp, data=tmp / "empty")
    assert not any((tmp / "empty").iterdir())             # nothing built without --build-data
    return msg


@case("eval_default_data_missing", "(build it with python -m experiments.build_dataset")
def _(w, tmp):
    return _cli(EV.main, ["--config", "tiny", "--set", f"train.data_root={tmp / 'nodata'}", "--policy", "random",
                          "--out", str(tmp / "ev")])


@case("eval_out_below_a_file", "is a file, not a folder")
def _(w, tmp):
    return _cli(EV.main, ["--config", "tiny", "--data", str(w["data"]), "--policy", "random", "--out",
                          str(w["file"] / "ev")])


def _eval_ckpt(w, tmp, ckpt):
    return _eval(w, tmp, "--policy", "model", "--checkpoint", str(ckpt))


@case("checkpoint_missing", "does not exist")
def _(w, tmp):
    return _eval_ckpt(w, tmp, tmp / "ckpt_00000001.safetensors")


@case("checkpoint_truncated", "tensor 'params.w': data offsets 0..12 do not fit the file")
def _(w, tmp):
    bad = tmp / "ckpt_00000002.safetensors"
    bad.write_bytes(Path(w["ckpt"]["good"]).read_bytes()[:-9])
    return _eval_ckpt(w, tmp, bad)


@case("checkpoint_bit_flip", "checksum mismatch: the file is corrupt")
def _(w, tmp):
    data = bytearray(Path(w["ckpt"]["good"]).read_bytes())
    data[-2] ^= 0x10
    bad = tmp / "ckpt_00000002.safetensors"
    bad.write_bytes(bytes(data))
    return _eval_ckpt(w, tmp, bad)


@case("checkpoint_foreign_file", "truncated (header of 7935391400498849128 bytes, file of 23)")
def _(w, tmp):
    bad = tmp / "ckpt_00000002.safetensors"
    bad.write_text("hello, not a checkpoint")
    return _eval_ckpt(w, tmp, bad)


@case("checkpoint_folder_empty", "no intact checkpoint (ckpt_<step>.safetensors) in this folder")
def _(w, tmp):
    (tmp / "ck").mkdir()
    return _eval_ckpt(w, tmp, tmp / "ck")


@case("checkpoint_folder_all_damaged", "no intact checkpoint")
def _(w, tmp):
    (tmp / "ck").mkdir()
    (tmp / "ck" / "ckpt_00000009.safetensors").write_bytes(b"\1" * 64)
    return _eval_ckpt(w, tmp, tmp / "ck")


@case("checkpoint_other_model", "model.d_model: checkpoint=64, expected=32")
def _(w, tmp):
    return _eval_ckpt(w, tmp, w["ckpt"]["model64"])


@case("checkpoint_other_data", "was not built with the checkpoint's data settings")
def _(w, tmp):
    msg = _eval_ckpt(w, tmp, w["ckpt"]["seed5"])
    assert "data.episode_seed: dataset=0, expected=5" in msg
    return msg


@case("visualize_fps_zero", "--fps must be a positive number, got 0.0")
def _(w, tmp):
    return _cli(VZ.main, ["--checkpoint", w["ckpt"]["good"], "--episode", "1", "--config", "tiny", "--data",
                          str(w["data"]), "--fps", "0", "--out", str(tmp / "pics")])


@case("visualize_min_score", "--min-score must be in [0, 1], got 2.0")
def _(w, tmp):
    return _cli(VZ.main, ["--checkpoint", w["ckpt"]["good"], "--episode", "1", "--config", "tiny", "--data",
                          str(w["data"]), "--min-score", "2", "--out", str(tmp / "pics")])


# ------------------------------------------------------------------------------------- episode files
def _bad_split(w, tmp, episodes, via_cli=False):
    """The dataset with its houses and manifest, SynR2R-CE val_unseen replaced by `episodes`."""
    root = tmp / "data"
    root.mkdir()
    os.symlink(w["data"] / "houses", root / "houses")
    shutil.copy(w["data"] / ds.MANIFEST, root / ds.MANIFEST)
    _write_split(root, episodes)
    if via_cli:
        return _eval(w, tmp, data=root)
    return _raises(eio.EpisodeFormatError, ds.load_split, root, R2R, "val_unseen")


def _mutated(fn, index=1):
    eps = copy.deepcopy(GOOD)
    fn(eps[index])
    return eps


_FURNITURE = _hab(5.0, 6.5)
for _name, _mutate, _expected in [
        ("start_outside", lambda e: e.update(start_position=_hab(12.0, 4.0)),
         "episode 2 (#1): field 'start_position' must be inside the house bounds"),
        ("start_in_furniture", lambda e: e.update(start_position=_FURNITURE),
         "field 'start_position' must be on free space"),
        ("goal_outside", lambda e: e["goals"][0].update(position=_hab(7.0, -3.0)),
         "field 'goals[0].position' must be inside the house bounds"),
        ("goal_in_furniture", lambda e: e["goals"][0].update(position=_FURNITURE),
         "field 'goals[0].position' must be on free space"),
        ("geodesic_negative", lambda e: e["info"].update(geodesic_distance=-1.0),
         "field 'info.geodesic_distance' must be a non-negative distance"),
        ("geodesic_below_straight_line", lambda e: e["info"].update(geodesic_distance=1.0),
         "must be at least the straight-line distance to the goal (2.000 m)"),
        ("geodesic_not_the_houses", lambda e: e["info"].update(geodesic_distance=2.5),
         "must be the house's geodesic from the start to the goal (2.000 m)"),
        ("viewpoint_out_of_range", lambda e: e["info"].update(reference_viewpoints=[3, 17]),
         "field 'info.reference_viewpoints' must be viewpoint ids of the house (0..3)"),
        ("viewpoint_is_padding", lambda e: e["info"].update(reference_viewpoints=[3, 4]),
         "must be viewpoint ids of the house"),
        ("viewpoints_count", lambda e: e["info"].update(reference_viewpoints=[3, 2, 1]),
         "must be one id per reference_path point (2)"),
        ("path_off_its_viewpoint", lambda e: e["reference_path"].__setitem__(1, _hab(5.0, 3.0)),
         "field 'reference_path[1]' must be at viewpoint 2"),
        ("path_outside", lambda e: e["reference_path"].__setitem__(1, _hab(5.0, 9.0)),
         "field 'reference_path[1]' must be inside the house bounds"),
        ("success_viewpoints", lambda e: e.update(success_viewpoints=[2, 99]),
         "field 'success_viewpoints' must be viewpoint ids of the house"),
        ("target_object", lambda e: e.update(target_object_id=7),
         "field 'target_object_id' must be an object id of the house (0..2)"),
        ("unknown_house", lambda e: e.update(scene_id="synhouse/000042"),
         "field 'scene_id' must be a house of this dataset"),
        ("scene_id_malformed", lambda e: e.update(scene_id="house7"), "field 'scene_id' must be a house"),
        ("missing_field", lambda e: e.pop("goals"), "episode 2 (#1): missing field 'goals'"),
        ("geodesic_string", lambda e: e["info"].update(geodesic_distance="4"),
         "field 'info.geodesic_distance' must be a number")]:
    case(f"episodes_{_name}", _expected)(lambda w, tmp, _m=_mutate: _bad_split(w, tmp, _mutated(_m)))

case("episodes_empty", "'episodes' is empty")(lambda w, tmp: _bad_split(w, tmp, []))
case("episodes_duplicate_id", "episode '1' (#1): field 'episode_id' must be unique, got the id of episode #0")(
    lambda w, tmp: _bad_split(w, tmp, [GOOD[0], {**copy.deepcopy(GOOD[0]), "episode_id": "1"}]))
case("episodes_through_evaluate", "field 'start_position' must be inside the house bounds")(
    lambda w, tmp: _bad_split(w, tmp, _mutated(lambda e: e.update(start_position=_hab(-4.0, 4.0))), via_cli=True))


@case("episodes_not_gzip", "not a readable gzipped JSON file")
def _(w, tmp):
    (tmp / "x.json.gz").write_text("plain text")
    return _raises(eio.EpisodeFormatError, eio.read_episodes, str(tmp / "x.json.gz"))


@case("gt_bad_action", "gt episode '1': field 'actions' must be a list of ints in")
def _(w, tmp):
    eio.atomic_write_json_gz(str(tmp / "gt.json.gz"), {"1": {"locations": [[0, 0, 0]], "forward_steps": 0,
                                                             "actions": [9]}})
    return _raises(eio.EpisodeFormatError, eio.read_gt, str(tmp / "gt.json.gz"))


@case("gt_bad_location", "gt episode '1': field 'locations[1][2]' must be a number")
def _(w, tmp):
    eio.atomic_write_json_gz(str(tmp / "gt.json.gz"), {"1": {"locations": [[0, 0, 0], [0, 0, "z"]],
                                                             "forward_steps": 0, "actions": [0]}})
    return _raises(eio.EpisodeFormatError, eio.read_gt, str(tmp / "gt.json.gz"))


# ------------------------------------------------------------------------------------- dataset builds
@case("build_over_other_settings", "holds a dataset of other settings, which is never replaced")
def _(w, tmp):
    other = tmp / "data" / "tiny"
    other.mkdir(parents=True)
    ds.atomic_write_json(other / ds.MANIFEST, {"name": "tiny", "config_hash": "-", "config": BD.data_sections(
        get_config("tiny", ["data.episode_seed=9"]))})
    before = _digest(other)
    msg = _raises(ds.DatasetError, BD.build, TINY, tmp / "data", progress=False)
    assert _digest(other) == before and sorted(p.name for p in (tmp / "data").iterdir()) == ["tiny"]
    assert "data.episode_seed: dataset=9, expected=0" in msg
    return msg


@case("build_empty_split", "SynR2R-CE train: no episodes in its 1 house(s) (seeds [0])")
def _(w, tmp):
    """A house that yields no episodes for a split: the build stops before any episode file is written (the
    dataset folder is only renamed into place after this step)."""
    from envs_mjx.episodes import FAMILIES
    roles = {"seen": ("train", "val_seen"), "val_unseen": ("val_unseen",), "test_unseen": ("test_unseen",)}
    cache = {role: {fam: {sp: [] for sp in splits} for fam in FAMILIES} for role, splits in roles.items()}
    ds.atomic_write_json(tmp / "houses" / "000000_episodes.json", cache)
    msg = _raises(ds.DatasetError, BD.assemble_episodes, TINY, tmp, {"train": [0], "val_unseen": [0],
                                                                    "test_unseen": [0]})
    assert not (tmp / "episodes").exists()
    return msg


@case("build_workers_zero", "--workers must be >= 1, got 0")
def _(w, tmp):
    return _cli(BD.main, ["--config", "tiny", "--out", str(tmp / "data"), "--workers", "0"])


@case("build_out_below_a_file", "is a file, not a folder")
def _(w, tmp):
    return _cli(BD.main, ["--config", "tiny", "--out", str(w["file"] / "data")])


@case("build_config_value", "'data.val_unseen_houses' must be >= 1, got 0")
def _(w, tmp):
    return _cli(BD.main, ["--config", "tiny", "--out", str(tmp / "data"), "--set", "data.val_unseen_houses=0"])


# ------------------------------------------------------------------------------------- scoring
def _score(w, tmp, preds=None, *extra):
    path = w["base"] / "predictions.json"
    if preds is not None:
        path = tmp / "p.json"
        path.write_text(preds if isinstance(preds, str) else json.dumps(preds))
    return _cli(SC.main, [str(path), str(w["gt"]), "--out", str(tmp / "scores"), *extra])


_STEP = {"position": [1.0, 0.0, -4.0], "heading": 0.0, "stop": True}
for _name, _preds, _expected in [
        ("not_json", "{oops", "not a JSON file"),
        ("not_an_object", "[1, 2]", "expected a non-empty object keyed by episode_id"),
        ("unknown_episode", {"1": [_STEP], "77": [_STEP]}, "predictions of episodes the gt file does not have: ['77']"),
        ("no_steps", {"1": []}, "episode '1': expected a non-empty list of steps"),
        ("step_without_position", {"1": [{"heading": 0.0}]}, "expected steps {'position', 'heading', 'stop'}"),
        ("position_not_numbers", {"1": [{"position": [1, "a", 0], "stop": True}]},
         "field 'position[0][1]' must be a number"),
        ("missing_predictions", {"1": [_STEP]}, "1 gt episode(s) have no prediction")]:
    case(f"score_{_name}", _expected)(lambda w, tmp, _p=_preds: _score(w, tmp, _p))


@case("score_predictions_missing", "predictions")
def _(w, tmp):
    msg = _cli(SC.main, [str(tmp / "nope.json"), str(w["gt"])])
    assert "does not exist" in msg
    return msg


@case("score_gt_is_a_folder", "gt file")
def _(w, tmp):
    msg = _cli(SC.main, [str(w["base"] / "predictions.json"), str(tmp)])
    assert "expected a file, got a folder" in msg
    return msg


@case("score_out_below_a_file", "is a file, not a folder")
def _(w, tmp):
    return _cli(SC.main, [str(w["base"] / "predictions.json"), str(w["gt"]), "--out", str(w["file"] / "x")])


# ------------------------------------------------------------------------------------- the cases
@pytest.fixture
def no_work(monkeypatch):
    """The first piece of real work of every entry point raises: a case that got past its check fails at once
    instead of building a dataset or compiling."""
    def work(*a, **k):
        raise AssertionError("the bad input was not caught before the work started")
    for mod, name in ((TR, "_train"), (EV, "split_sizes"), (EV, "baseline_params"), (VZ, "render_episode"),
                      (BD, "build_houses")):
        monkeypatch.setattr(mod, name, work)


@pytest.mark.parametrize("name", sorted(CASES))
def test_bad_input(name, world, tmp_path, capsys, no_work):
    global _CAPTURE
    _CAPTURE = capsys
    fn, expected = CASES[name]
    t0 = time.perf_counter()
    msg = fn(world, tmp_path)
    assert expected in msg, msg
    assert "\n" not in msg and "Traceback" not in msg
    assert time.perf_counter() - t0 < 20, "a bad input must fail before anything compiles"
    assert _digest(world["base"]) == world["digest"], "a good file changed"


def test_at_least_fifty_cases():
    assert len(CASES) >= 50


def test_good_inputs_pass_the_same_checks(world, tmp_path):
    """The checks accept the good files (so the cases above fail for their one defect)."""
    eps, _, gt = ds.load_split(world["data"], R2R, "val_unseen")
    assert [e.episode_id for e in eps] == [1, 2] and set(gt) == {"1", "2"}      # integer ids stay integers
    assert EV.data_root(TINY, world["data"], build=False) == world["data"]
    EV.check_dataset(world["data"], to_dict(TINY))
    st = SC.main([str(world["base"] / "predictions.json"), str(world["gt"]), "--out", str(tmp_path),
                  "--allow-missing"])
    assert st["success"] == 1.0 and st["episodes"] == 1
    # datasets of other settings get folders of their own
    assert BD.dataset_name(TINY) == "tiny"
    other = BD.dataset_name(get_config("tiny", ["data.episode_seed=3"]))
    assert other.startswith("tiny-data-") and other != BD.dataset_name(get_config("tiny", ["data.episode_seed=4"]))
    assert BD.dataset_name(get_config("tiny", ["seed=3", "optim.lr=1e-3"])) == "tiny"    # training-only settings
    # physics and rendering do not shape the data; the agent's size and action step do
    assert BD.dataset_name(get_config("tiny", ["env.physics=kinematic", "env.render.caster=dense",
                                               "env.agent.solver_iterations=8"])) == "tiny"
    assert BD.dataset_name(get_config("tiny", ["env.agent.forward_step=0.5"])) != "tiny"


def test_command_lines_print_one_line_and_exit_2(world, tmp_path):
    """The real entry points: status 2, one line on stderr, no traceback, in well under the time of a compile."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS="cpu")
    for argv, expected in (
            (["-m", "experiments.train", "--config", "tiny", "--set", "optim.lr=-1", "--out", str(tmp_path / "r")],
             "error: config key 'optim.lr' must be > 0, got -1.0"),
            (["-m", "experiments.evaluate", "--config", "tiny", "--data", str(tmp_path / "typo"), "--policy",
              "random"], f"error: --data {tmp_path / 'typo'}: no such folder")):
        res = subprocess.run([sys.executable, *argv], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
        assert res.returncode == 2, res.stderr
        lines = [ln for ln in res.stderr.splitlines() if ln.strip() and "warp" not in ln]
        assert lines == [expected], res.stderr
    assert not (tmp_path / "typo").exists() and not (tmp_path / "r").exists()
