"""Range checks of a parsed `Config`, run by `get_config` before anything is built or compiled.

The overrides parser checks types; this module checks meaning: counts are positive, rates lie in their
interval, every float is finite, and pairs of bounds are ordered. A failed check raises `ConfigError` naming
the dotted key, the expected form and the value, so `--set optim.lr=-1` stops in milliseconds instead of
training (or failing after a minute of XLA compilation).
"""
from __future__ import annotations

import dataclasses
import math
import re
from typing import Any, Callable

from .overrides import ConfigError

__all__ = ["check_config", "RULES"]

_Rule = tuple[Callable[[Any], bool], str]
_PLUGIN = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$")     # as experiments.map_semantics.PLUGIN_PATTERN


def _at_least(lo) -> _Rule:
    return (lambda v: v >= lo), f">= {lo}"


def _positive() -> _Rule:
    return (lambda v: v > 0), "> 0"


def _unit(closed_hi: bool = True) -> _Rule:
    if closed_hi:
        return (lambda v: 0.0 <= v <= 1.0), "in [0, 1]"
    return (lambda v: 0.0 <= v < 1.0), "in [0, 1)"


# Per-key rules (dotted key -> (predicate, expected)). Int fields not listed must be >= 0 (they are counts,
# sizes or indices); float fields not listed must be finite.
RULES: dict[str, _Rule] = {
    "seed": ((lambda v: 0 <= v < 2 ** 32), "in [0, 2**32)"),
    # optimiser
    "optim.lr": _positive(), "optim.b1": _unit(False), "optim.b2": _unit(False), "optim.eps": _positive(),
    "optim.weight_decay": _at_least(0.0), "optim.clip_norm": _at_least(0.0), "optim.total_steps": _at_least(1),
    "optim.end_lr_ratio": _unit(),
    # training
    "train.pretrain_batch": _at_least(1), "train.finetune_batch": _at_least(1),
    "train.pretrain_max_steps": _at_least(1), "train.finetune_max_steps": _at_least(1),
    "train.finetune_refills": _at_least(0), "train.finetune_scan_steps": _at_least(0),
    "train.finetune_lr": _positive(), "train.max_hops": _at_least(1), "train.log_every": _at_least(1),
    "train.ckpt_every": _at_least(1), "train.keep_checkpoints": _at_least(1), "train.debug_nan_iter": _at_least(-1),
    "train.task_mlm": _at_least(0.0), "train.task_sap": _at_least(0.0), "train.task_og": _at_least(0.0),
    "train.w_intermediate": _at_least(0.0), "train.w_mlm": _at_least(0.0), "train.w_sap": _at_least(0.0),
    "train.w_og": _at_least(0.0), "train.teacher_weight": _at_least(0.0), "train.student_weight": _at_least(0.0),
    "train.goal_dist_weight": _at_least(0.0),
    "train.expert_stop_radius": _at_least(0.0), "train.pretrain_seconds": _at_least(0.0),
    "train.finetune_seconds": _at_least(0.0), "train.pose_jitter_m": _at_least(0.0),
    "train.heading_jitter_deg": ((lambda v: 0.0 <= v <= 180.0), "in [0, 180]"),
    # evaluation
    "eval.batch_size": _at_least(1), "eval.max_steps_r2r": _at_least(1), "eval.max_steps_rxr": _at_least(1),
    "eval.max_steps_reverie": _at_least(1), "eval.grounding_radius": _positive(),
    "eval.bootstrap_samples": _at_least(1), "eval.random_stop_prob": _unit(),
    "eval.random_min_distance": _at_least(0.0),
    "eval.plan_quorum": _unit(),
    # data: every split needs houses and episodes (an empty split is refused before anything is built)
    "data.train_houses": _at_least(1), "data.val_unseen_houses": _at_least(1), "data.test_unseen_houses": _at_least(1),
    "data.r2r_paths_train": _at_least(1), "data.r2r_paths_val_seen": _at_least(1),
    "data.r2r_paths_unseen": _at_least(1),
    "data.r2r_instructions_per_path": _at_least(1), "data.rxr_paths_train": _at_least(1),
    "data.r2r_goals_per_start": _at_least(1), "data.rxr_goals_per_start": _at_least(1),
    "data.goal_separation": _at_least(0.0), "data.min_goals_per_start": _at_least(1),
    "data.rxr_paths_val_seen": _at_least(1), "data.rxr_paths_unseen": _at_least(1),
    "data.rxr_instructions_per_path": _at_least(1), "data.reverie_targets_train": _at_least(1),
    "data.reverie_targets_val_seen": _at_least(1), "data.reverie_targets_unseen": _at_least(1),
    "data.reverie_starts_per_target": _at_least(1), "data.r2r_min_hops": _at_least(1),
    "data.r2r_min_geodesic": _at_least(0.0), "data.rxr_min_length": _at_least(0.0),
    "data.rxr_min_detour": _at_least(1.0),
    "data.reverie_min_hops": _at_least(1), "data.reverie_visible_distance": _positive(),
    "data.pose_spacing": _positive(), "data.pose_headings": _at_least(1), "data.map_raster_resolution": _positive(),
    "data.semantic_pool": _at_least(1), "data.text_batch": _at_least(1), "data.text_max_len": _at_least(8),
    "data.max_target_objects": _at_least(1), "data.max_gt_waypoints": _at_least(1), "data.waypoint_radius": _positive(),
    "data.waypoint_min_distance": _at_least(0.0),
    # environment
    "env.success_distance": _positive(), "env.max_episode_steps": _at_least(1),
    "env.scene.min_rooms": _at_least(1), "env.scene.room_min_size": _positive(), "env.scene.wall_height": _positive(),
    "env.scene.wall_thickness": _positive(), "env.scene.door_width": _positive(),
    "env.scene.max_viewpoints": _at_least(2),
    "env.scene.max_objects": _at_least(1), "env.scene.viewpoint_spacing": _positive(),
    "env.scene.grid_resolution": _positive(), "env.scene.extra_door_prob": _unit(),
    "env.scene.max_edge_length": _positive(), "env.scene.door_height": _positive(),
    "env.agent.radius": _positive(), "env.agent.height": _positive(), "env.agent.camera_height": _positive(),
    "env.agent.forward_step": _positive(), "env.agent.turn_angle_deg": ((lambda v: 0 < v <= 180), "in (0, 180]"),
    "env.agent.physics_substeps": _at_least(1), "env.agent.max_move_steps": _at_least(1),
    "env.agent.max_path_len": _at_least(2), "env.agent.timestep": _positive(), "env.agent.mass": _positive(),
    "env.agent.velocity_gain": _positive(), "env.agent.solver_iterations": _at_least(1),
    "env.agent.max_contact_geoms": _at_least(1), "env.agent.contact_impedance": ((lambda v: 0 < v < 1), "in (0, 1)"),
    "env.render.num_views": _at_least(1), "env.render.height": _at_least(1), "env.render.width": _at_least(1),
    "env.render.hfov_deg": ((lambda v: 0 < v < 180), "in (0, 180)"), "env.render.max_depth": _positive(),
    "env.render.min_depth": _at_least(0.0),
    "env.render.slot_limits": ((lambda v: len(v) in (0, 4) and all(n >= 0 for n in v)),
                               "() or 4 ints >= 0 (boxes, spheres, capsules, ellipsoids)"),
    # model
    "model.d_model": _at_least(1), "model.n_heads": _at_least(1), "model.dropout": _unit(False),
    "model.bev_size": _at_least(1), "model.bev_cell": _positive(),
    "model.hfov_deg": ((lambda v: 0 < v < 180), "in (0, 180)"),
    "model.depth_norm_max": _positive(), "model.backbone_blocks": _at_least(1), "model.depth_bins": _at_least(1),
    "model.depth_min": _at_least(0.0), "model.deform_points": _at_least(1), "model.ffn_dim": _at_least(1),
    "model.num_object_queries": _at_least(1), "model.num_object_classes": _at_least(1),
    "model.map_latent_dim": _at_least(1), "model.waypoint_upsample": ((lambda v: v >= 1 and v & (v - 1) == 0),
                                                                      "a power of 2 (1, 2, 4, ...)"),
    "model.waypoint_head_hidden": _at_least(1), "model.num_waypoints": _at_least(1),
    "model.waypoint_sigma": _positive(),
    "model.waypoint_nms_radius": _at_least(0.0), "model.num_scene_queries": _at_least(1),
    "model.text_hidden": _at_least(1), "model.text_heads": _at_least(1), "model.text_layers": _at_least(1),
    "model.text_intermediate": _at_least(1), "model.text_max_positions": _at_least(8),
    "model.planner_max_steps": _at_least(1), "model.graph_max_nodes": _at_least(2),
    "model.graph_merge_radius": _at_least(0.0), "model.graph_max_dist": _positive(), "model.mlm_prob": _unit(False),
}

# (lower key, upper key, strict): cfg[lower] <= cfg[upper] (< when strict)
ORDERED = [("env.scene.min_rooms", "env.scene.max_rooms", False),
           ("env.scene.room_min_size", "env.scene.room_max_size", False),
           ("env.render.min_depth", "env.render.max_depth", True),
           ("model.depth_min", "model.depth_max", True),
           ("model.num_waypoints", "model.num_scene_queries", True),
           ("data.r2r_min_hops", "data.r2r_max_hops", False),
           ("data.min_goals_per_start", "data.r2r_goals_per_start", False),
           ("data.min_goals_per_start", "data.rxr_goals_per_start", False),
           ("data.r2r_min_geodesic", "data.r2r_max_geodesic", False),
           ("data.rxr_min_length", "data.rxr_max_length", False),
           ("data.reverie_min_hops", "data.reverie_max_hops", False),
           ("data.waypoint_min_distance", "data.waypoint_radius", True),
           ("eval.random_min_distance", "eval.random_max_distance", False)]
# (dividend key, divisor key): attention heads split the width evenly
DIVIDES = [("model.d_model", "model.n_heads"), ("model.text_hidden", "model.text_heads")]


def _leaves(cfg, prefix: str = ""):
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            yield from _leaves(value, prefix + f.name + ".")
        else:
            yield prefix + f.name, value


def _fail(key: str, expected: str, value) -> ConfigError:
    return ConfigError(f"config key {key!r} must be {expected}, got {value!r}")


def _check_leaf(key: str, value) -> None:
    if isinstance(value, float) and not math.isfinite(value):
        raise _fail(key, "a finite number", value)
    rule = RULES.get(key)
    if rule is None and isinstance(value, int) and not isinstance(value, bool):
        rule = _at_least(0)
    if rule is not None and isinstance(value, (int, float)) and not isinstance(value, bool):
        ok, expected = rule
        if not ok(value):
            raise _fail(key, expected, value)
    if isinstance(value, tuple):
        for i, v in enumerate(value):
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                _check_leaf(f"{key}[{i}]", v)


def check_config(cfg) -> None:
    """Raise ConfigError for the first out-of-range field of `cfg` (a `Config`); see RULES, ORDERED, DIVIDES."""
    values = dict(_leaves(cfg))
    for key, value in values.items():
        _check_leaf(key, value)
    for lo, hi, strict in ORDERED:
        if lo in values and hi in values:
            a, b = values[lo], values[hi]
            if a > b or (strict and a == b):
                raise ConfigError(f"config keys {lo!r} = {a!r} and {hi!r} = {b!r}: expected {lo} "
                                  f"{'<' if strict else '<='} {hi}")
    for num, den in DIVIDES:
        if num in values and den in values and values[num] % values[den]:
            raise ConfigError(f"config key {num!r} = {values[num]} must be a multiple of {den!r} = {values[den]}")
    tasks = [values.get(f"train.task_{t}", 1.0) for t in ("mlm", "sap", "og")]
    if sum(tasks) <= 0:
        raise ConfigError("config keys 'train.task_mlm', 'train.task_sap', 'train.task_og': expected at least one "
                          "positive task weight, got all 0")
    target = values.get("data.map_target")
    # a built-in map-semantics target or a plug-in encoder (experiments.map_semantics; imported by the build)
    if target is not None and target not in ("template_text", "semantic_map") and not _PLUGIN.match(str(target)):
        raise _fail("data.map_target", "'template_text', 'semantic_map' or a plug-in 'package.module:NAME'", target)
    if values.get("train.waypoint_predictor") and not values.get("model.external_waypoints"):
        raise ConfigError(f"config key 'train.waypoint_predictor' = {values['train.waypoint_predictor']!r} needs "
                          f"model.external_waypoints=true (the predictor replaces the external ground truth)")
    modules = values.get("train.finetune_modules")
    if modules is not None and ("planner" not in modules or not set(modules) <= {"planner", "text"}):
        raise _fail("train.finetune_modules", "'planner' or 'planner,text' (fine-tuning always trains the planner; "
                    "Model I stays frozen)", ",".join(modules))
    split = values.get("eval.split")
    if split is not None:
        from envs_mjx.episodes import SPLITS
        if split not in SPLITS:
            raise _fail("eval.split", f"one of {list(SPLITS)}", split)
