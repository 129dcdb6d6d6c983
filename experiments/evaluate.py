"""Batch evaluation: `python -m experiments.evaluate --config NAME --checkpoint PATH [--split val_unseen]
[--family r2r|rxr|reverie|all] [--policy model|random|forward|expert|baselines]`.

Every episode of a split runs in parallel batches inside one compiled program (`experiments.rollout`: argmax
policy, bounded planning steps, metrics inside jit); the host aggregates them (`p3nav_jax.metrics.aggregate`,
95 % percentile bootstrap intervals over episodes for SR and SPL) and prints the paper's tables
(`experiments.tables`): SynREVERIE as Table 1 (SR, SPL, RGS, RGSPL), SynR2R-CE and SynRxR-CE as Table 2
(NE, OSR, SR, SPL | NE, SR, SPL, nDTW, SDTW). Outputs in `--out` (default runs/NAME/eval/SPLIT):
`results.json`, `tables.md`, per family and policy the per-episode metrics (`per_episode_{split}_{family}_{policy}
.json`) and their means (`stats_{split}_{family}_{policy}.json`) under VLN-CE's names (distance_to_goal, success,
spl, oracle_success, ndtw, sdtw, path_length; REVERIE: success, spl, rgs, rgspl, path_length), and one VLN-CE-style
prediction file per family and policy, which `experiments.score` scores against a gt file
(`predictions_{split}_{family}_{policy}.json`: {episode_id: [{"position": [x, y, z], "heading": h, "stop": bool}, ...]},
one entry per recorded pose, habitat frame (y up) as the episode files, heading = habitat rotation about +y).

Public API (used by `experiments.train` at the end of `make train`, keep stable):
    evaluate_split(cfg, params, split, family, ...) -> (metrics dict, per-episode records)
    format_tables(results) -> str (Markdown)
"""
from __future__ import annotations

import argparse
import functools
import json
import math
import sys
import time
from pathlib import Path
from typing import Any, Callable, Iterable, NamedTuple

import jax
import numpy as np

from envs_mjx import dataset as ds
from envs_mjx import episodes_io as eio
from envs_mjx import navgraph as ng
from envs_mjx.env import make_env
from envs_mjx.episodes import SPLITS
from p3nav_jax import metrics as MT
from p3nav_jax import model as M

from . import eval_data as D
from . import eval_policies as EP
from . import instruction_shuffle as IS
from . import module_metrics as MM
from . import rollout as R
from .configs import add_config_arguments
from .tables import format_tables, results_to_json
from .user_errors import UserError, check_output_dir, cli_main

__all__ = ["evaluate_split", "evaluate", "format_tables", "load_episodes", "data_root", "aggregate_family",
           "prepare", "Prepared", "split_sizes", "merge_sizes",
           "write_predictions", "read_predictions", "vlnce_metrics", "write_vlnce_metrics", "load_params",
           "baseline_params", "make_tokenizer", "main"]


# =============================================================================================== data
def data_root(cfg, root=None, build: bool = True) -> Path:
    """The dataset folder of cfg: `root` itself when it holds a manifest, else {root or train.data_root}/
    {build_dataset.dataset_name(cfg)}. An existing dataset is used as it is (evaluation must see the data the model
    was trained on, even when the generator's sources changed since); a missing one is built by
    experiments.build_dataset when `build`, else FileNotFoundError. A `root` that does not exist is an error
    whatever `build` says (a typo must not grow a dataset)."""
    from .build_dataset import build as build_dataset, dataset_dir
    if root is not None:
        if not Path(root).is_dir():
            raise FileNotFoundError(f"--data {root}: no such folder")
        if (Path(root) / ds.MANIFEST).is_file():
            return Path(root)
    final = dataset_dir(cfg, root)
    if (final / ds.MANIFEST).is_file():
        return final
    if not build:
        where = f"{root} holds no manifest.json and no dataset {final.name}/" if root is not None else f"no {final}"
        raise FileNotFoundError(f"dataset: {where} (build it with python -m experiments.build_dataset --config "
                                f"{cfg.name} [the same --set], or pass --build-data)")
    return Path(build_dataset(cfg, out_root=final.parent, progress=True))


def check_dataset(root: Path, checkpoint_config: dict) -> None:
    """DatasetError unless the dataset in `root` was built with the data settings of the checkpoint's config."""
    from .build_dataset import dataset_differences
    diffs = dataset_differences(root, checkpoint_config)
    if diffs:
        raise ds.DatasetError(f"dataset {root} was not built with the checkpoint's data settings ({len(diffs)} "
                              f"field(s) differ): " + "; ".join(diffs[:5]) + (" ..." if len(diffs) > 5 else ""))


class _Houses:
    """Scenes, navigation graphs and goal distance fields of the houses, loaded once per root."""

    def __init__(self, root: Path, scene_cfg):
        self.root, self.scene_cfg = Path(root), scene_cfg
        self.cache: dict[int, tuple] = {}

    def get(self, seed: int):
        if seed not in self.cache:
            rec = ds.load_house(self.root, seed)
            self.cache[seed] = (ds.house_scene(rec, self.scene_cfg), ds.house_navgraph(rec))
        return self.cache[seed]


_HOUSES: dict = {}


def _houses(root: Path, scene_cfg) -> _Houses:
    key = (str(Path(root).resolve()), scene_cfg)
    if key not in _HOUSES:
        _HOUSES[key] = _Houses(root, scene_cfg)
    return _HOUSES[key]


def _world_xy(points) -> np.ndarray:
    return np.array([eio.habitat_to_world(p)[:2] for p in points], np.float64).reshape(-1, 2)


def load_episodes(cfg, split: str, family: str, root=None, max_episodes: int = 0,
                  house_rows: dict | None = None) -> list[D.HostEpisode]:
    """The episodes of one family and split as HostEpisodes (world frame): environment arrays with the geodesic
    field to the goal, the gt file's dense locations (nDTW reference), the expert's shortest viewpoint path,
    the navigation graph, REVERIE success viewpoints and the object centres. house_rows: scene_id -> row of
    stacked target tables (external waypoints)."""
    fam = D.canonical_family(family)
    if split not in SPLITS:
        raise ValueError(f"split = {split!r}: expected one of {SPLITS}")
    root = data_root(cfg, root)
    episodes, _, gt = ds.load_split(root, fam, split)
    if max_episodes and max_episodes > 0:
        episodes = episodes[:max_episodes]
    env = make_env(R.eval_env_config(cfg.env))
    houses = _houses(root, cfg.env.scene)
    V, O = cfg.env.scene.max_viewpoints, cfg.env.scene.max_objects
    by_house: dict[str, list] = {}
    for ep in episodes:
        by_house.setdefault(ep.scene_id, []).append(ep)
    out = {}
    for scene_id, eps in by_house.items():
        scene, g = houses.get(ds.seed_of(scene_id))
        goals = np.array([eio.habitat_to_world(e.goals[0]["position"])[:2] for e in eps])
        fields = ng.distance_fields(g, goals)
        obj_xy = np.zeros((O, 2), np.float32)
        obj_mask = np.zeros(O, bool)
        if len(scene.objects) > O:
            raise ValueError(f"house {scene_id}: {len(scene.objects)} objects > env.scene.max_objects = {O}")
        for o in scene.objects:
            obj_xy[o.object_id] = o.center[:2]
            obj_mask[o.object_id] = True
        vpad = V - len(g.vp_mask)
        if vpad < 0:
            raise ValueError(f"house {scene_id}: {len(g.vp_mask)} viewpoint slots > env.scene.max_viewpoints = {V}")
        vps = np.pad(np.asarray(g.viewpoints, np.float32), ((0, vpad), (0, 0)))
        vmask = np.pad(np.asarray(g.vp_mask, bool), (0, vpad))
        adj = np.pad(np.asarray(g.adjacency, bool), ((0, vpad), (0, vpad)))
        for ep, goal, field in zip(eps, goals, fields):
            sx, sy, _ = eio.habitat_to_world(ep.start_position)
            start = np.array([sx, sy, eio.habitat_quat_to_yaw(ep.start_rotation)], np.float32)
            arrays = env.episode_arrays(scene, start, goal, field=field, field_origin=g.origin,
                                        field_resolution=g.resolution)
            ref_vp_xy = _world_xy(ep.reference_path)
            rec = gt.get(str(ep.episode_id))
            dense = _world_xy(rec["locations"]) if rec is not None else ref_vp_xy
            expert = _expert_path(g, ep, ref_vp_xy)
            success = np.zeros(V, bool)
            for v in ep.extra.get("success_viewpoints", []):
                success[int(v)] = True
            out[str(ep.episode_id)] = D.HostEpisode(
                episode_id=str(ep.episode_id), family=fam, scene_id=scene_id, instruction=ep.instruction_text,
                arrays=arrays, ref_path=dense, ref_viewpoints=ref_vp_xy, expert_path=np.asarray(expert, np.float64),
                shortest=float(ep.geodesic_distance), viewpoints=vps, vp_mask=vmask, adjacency=adj,
                success_vps=success, target_object=int(ep.extra.get("target_object_id", -1)), obj_xy=obj_xy,
                obj_mask=obj_mask, house_row=-1 if house_rows is None else int(house_rows[scene_id]))
    return [out[str(ep.episode_id)] for ep in episodes]


def _expert_path(g, ep, ref_vp_xy) -> np.ndarray:
    """(k, 2) the shortest viewpoint path from the start to the goal viewpoint (R2R-CE, RxR-CE: the reference's
    last viewpoint) or to the nearest success viewpoint (SynREVERIE: any viewpoint that sees the target, as
    REVERIE's shortest distance is to the nearest of them); the reference viewpoints when their ids are unknown."""
    vids = ep.extra.get("info", {}).get("reference_viewpoints")
    if not vids:
        return ref_vp_xy
    start = int(vids[0])
    goals = [int(v) for v in ep.extra.get("success_viewpoints", [])] or [int(vids[-1])]
    paths = [ng.shortest_viewpoint_path(g, start, v) for v in goals]
    best = min(paths, key=lambda p: ng.path_length(g, p))
    return np.asarray(g.viewpoints, np.float64)[best]


@functools.lru_cache(maxsize=1)
def _tokenizer():
    from p3nav_jax import text as text_lib
    return text_lib.load_tokenizer()


def make_tokenizer(cfg) -> Callable:
    """tokenize(texts, max_len) -> (ids, mask) numpy, with the WordPiece vocabulary of the text encoder (MiniLM's,
    shared by the random tiny encoder)."""
    from p3nav_jax import text as text_lib
    tok = _tokenizer()

    def tokenize(texts, max_len=None):
        ids, mask = text_lib.tokenize(tok, list(texts), max_len)
        return ids, mask.astype(bool)
    return tokenize


def _load_tables(cfg, root: Path, scene_ids: Iterable[str]):
    """Stacked target tables of the houses (external waypoints, module metrics) and scene_id -> row."""
    ids = sorted(set(scene_ids))
    tables = ds.load_tables(root, [ds.seed_of(s) for s in ids], cfg.data.map_target)
    return tables, {s: i for i, s in enumerate(ids)}


# =============================================================================================== params
def baseline_params(cfg):
    """Parameters of the model branch for baseline runs (never executed by them): zeros of the right shapes,
    no text-encoder weights read."""
    shapes = M.param_shapes(cfg.model)
    if cfg.model.external_waypoints and cfg.train.waypoint_predictor:      # the model's tree, predictor included
        from .train_waypoints import predictor_shapes
        shapes = {**shapes, "waypoint_predictor": predictor_shapes(cfg)}
    return jax.tree_util.tree_map(lambda s: np.zeros(s.shape, s.dtype), shapes)


def load_params(cfg, checkpoint) -> tuple[Any, dict]:
    """(params, checkpoint info {path, step, config, iterations_run}) from a checkpoint file or directory (its
    latest); iterations_run: the iterations its phase ran when a time budget cut the phase (the checkpoint then
    carries the phase end's name), else None. The model section of its config must equal cfg.model
    (p3nav_jax.checkpoint raises naming every differing field)."""
    from p3nav_jax.checkpoint import intact_checkpoint_path, load_checkpoint
    from .configs import to_dict
    checkpoint = intact_checkpoint_path(checkpoint, f"--checkpoint {checkpoint}",
                                        warn=lambda m: print(m, file=sys.stderr))
    ck = load_checkpoint(checkpoint, expected_config=to_dict(cfg), compare=("model",))
    if "waypoint_predictor" in ck["params"]:        # a Base-row model: its frozen predictor's architecture too
        from p3nav_jax.checkpoint import CheckpointError, config_differences
        from .train_waypoints import ARCHITECTURE
        diffs = config_differences(ck["config"], to_dict(cfg), compare=ARCHITECTURE)
        if diffs:
            raise CheckpointError(f"{ck['path']}: its waypoint predictor was built with other settings: "
                                  + "; ".join(diffs))
    ran = (ck.get("extra") or {}).get("iterations_run")
    return ck["params"], {"path": ck["path"], "step": ck["step"], "config": ck["config"],
                          "iterations_run": None if ran is None else int(ran)}


# =============================================================================================== metrics
def aggregate_family(family: str, per_episode: dict[str, np.ndarray], n_boot: int = 1000, seed: int = 0) -> dict:
    """Means of the family's metrics over episodes (host), plus 95 % bootstrap intervals for SR and SPL
    ('sr_ci', 'spl_ci') and the episode count 'n'."""
    fam = D.canonical_family(family)
    agg = MT.aggregate(per_episode)
    n = len(next(iter(per_episode.values())))
    out = {k: agg[k] for k in D.TABLE_METRICS[fam]}
    out["path_length"] = agg.get("path_length", float("nan"))
    for k in ("sr", "spl"):
        out[f"{k}_ci"] = list(MT.bootstrap_ci(per_episode[k], n_boot=n_boot, seed=seed))
    out["n"] = int(n)
    return out


def _episode_records(fam: str, batches, record: bool) -> list[dict]:
    recs = []
    for chunk, out in batches:
        m = D.family_metrics(fam, out.metrics)
        for i, e in enumerate(chunk):
            n = int(out.path_len[i])
            rec = {"episode_id": e.episode_id, "family": fam, "scene_id": e.scene_id,
                   "metrics": {k: float(v[i]) for k, v in m.items()},
                   "path": out.path[i, :n].astype(np.float64), "stopped": bool(out.stopped[i]),
                   "planning_steps": int(out.planning_steps[i]), "actions": int(out.actions[i]),
                   "pred_object": int(out.pred_object[i]), "target_object": int(e.target_object),
                   "final_vp": int(out.final_vp[i]), "instruction": e.instruction}
            if record:
                t = int(out.planning_steps[i])
                rec["trace"] = {k: v[:t, i] for k, v in out.trace.items()}
                rec["records"] = {k: v[:t, i] for k, v in out.records.items()}
                rec["modules"] = {k: v[:t, i] for k, v in out.modules.items()}
            recs.append(rec)
    return recs


class Prepared(NamedTuple):
    """What every evaluation of one split shares: the dataset root, the episodes per family (loaded on demand),
    the batch Sizes and rollout spec (split-level, so every family and policy of the split runs through one
    compiled program) and the target tables (external waypoints only)."""
    root: Path
    split: str
    max_episodes: int
    episodes: dict        # {family: episodes} and {(family, 'shuffled', seed, radius): (episodes, dropped)}
    sizes: D.Sizes
    spec: R.RolloutSpec
    tables: Any
    house_rows: Any


def split_sizes(cfg, root: Path, split: str, tokenize, max_episodes: int = 0) -> D.Sizes:
    """Batch Sizes covering every family's episodes of a split, from the episode files and house occupancy shapes
    alone (no geodesic fields are computed)."""
    houses = _houses(root, cfg.env.scene)
    hw, ref, texts = [], [2], []
    for fam in D.FAMILIES:
        try:
            eps, _, gt = ds.load_split(root, fam, split)
        except FileNotFoundError:
            continue
        if max_episodes and max_episodes > 0:
            eps = eps[:max_episodes]
        for ep in eps:
            rec = gt.get(str(ep.episode_id))
            ref.append(len(rec["locations"]) if rec is not None else len(ep.reference_path))
            texts.append(ep.instruction_text)
        for sid in {ep.scene_id for ep in eps}:
            hw.append(houses.get(ds.seed_of(sid))[1].occupancy.shape)
    if not texts:
        raise ValueError(f"split {split!r}: no episodes in {root}")
    counts = [int(m.sum()) for m in tokenize(texts, None)[1]]
    V = cfg.env.scene.max_viewpoints
    return D.Sizes((D.round_up(max(h for h, _ in hw), 32), D.round_up(max(w for _, w in hw), 32)),
                   D.round_up(max(ref), 32), V, min(D.round_up(max(counts), 32), cfg.model.text_max_positions),
                   V, cfg.env.scene.max_objects)


def merge_sizes(*sizes: D.Sizes) -> D.Sizes:
    """Elementwise maximum: one set of batch shapes (one compiled program) for several splits."""
    return D.Sizes((max(s.field_hw[0] for s in sizes), max(s.field_hw[1] for s in sizes)),
                   *(max(getattr(s, f) for s in sizes) for f in D.Sizes._fields[1:]))


def prepare(cfg, split: str, root=None, max_episodes: int | None = None, record: bool = False,
            tokenize=None, sizes: D.Sizes | None = None) -> Prepared:
    """The shared part of evaluating one split (see Prepared); `sizes` may only enlarge the split's own."""
    if split not in SPLITS:
        raise ValueError(f"split = {split!r}: expected one of {SPLITS}")
    root = data_root(cfg, root)
    max_episodes = cfg.eval.max_episodes if max_episodes is None else max_episodes
    tokenize = tokenize or make_tokenizer(cfg)
    own = split_sizes(cfg, root, split, tokenize, max_episodes)
    sizes = own if sizes is None else merge_sizes(own, sizes)
    spec = R.rollout_spec(cfg, D.FAMILIES, record)
    tables, rows = None, None
    if cfg.model.external_waypoints or spec.modules:
        sids = []
        for fam in D.FAMILIES:
            try:
                sids += [e.scene_id for e in ds.load_split(root, fam, split, check=False)[0]]
            except FileNotFoundError:
                continue
        tables, rows = _load_tables(cfg, root, sids)
    return Prepared(root, split, max_episodes, {}, sizes, spec, tables, rows)


def _family_episodes(cfg, prep: Prepared, fam: str) -> list[D.HostEpisode]:
    if fam not in prep.episodes:
        prep.episodes[fam] = load_episodes(cfg, prep.split, fam, prep.root, prep.max_episodes, prep.house_rows)
    return prep.episodes[fam]


def _shuffled_episodes(cfg, prep: Prepared, fam: str, mode: str = "shuffled") -> tuple[list[D.HostEpisode],
                                                                                       list[str]]:
    """(episodes with shuffled instructions, ids dropped) of the family (`instruction_shuffle.shuffle_episodes`
    from cfg.eval.seed; mode 'same_start': donors from the episode's start only), drawn once per prepared split,
    mode and shuffle settings: the tables' emptiness check and the evaluation read the same draw."""
    key = (fam, mode, cfg.eval.seed, cfg.env.success_distance)
    if key not in prep.episodes:
        prep.episodes[key] = IS.shuffle_episodes(_family_episodes(cfg, prep, fam), cfg.eval.seed,
                                                 cfg.env.success_distance, from_same_start=mode == "same_start")
    return prep.episodes[key]


def _check_prepared(prep: Prepared, split: str, record: bool) -> None:
    if prep.split != split or prep.spec.record != bool(record):
        raise ValueError(f"prepared is for split {prep.split!r}, record={prep.spec.record}; asked for "
                         f"{split!r}, record={bool(record)}")


def evaluate_split(cfg, params, split: str = "val_unseen", family: str = "r2r", *, policy: str = "model",
                   root=None, max_episodes: int | None = None, record: bool = False, key=None,
                   progress: bool = False, prepared: Prepared | None = None,
                   episode_ids: Iterable[str] | None = None, instructions: str = "true") -> tuple[dict, list[dict]]:
    """Evaluate one family on one split.

    cfg: experiments Config; params: the model's parameters (`p3nav_jax.model.init` tree; ignored by the
    baselines, pass `baseline_params(cfg)` or anything of that structure); split in envs_mjx.episodes.SPLITS;
    family 'r2r' | 'rxr' | 'reverie' (or the full names); policy in rollout.POLICIES; root: dataset folder or
    its parent (default {train.data_root}, built if missing); max_episodes (default cfg.eval.max_episodes, 0 =
    all); record: keep the model's per-step outputs in the records (pictures); prepared: `prepare(...)` of this
    split, shared between calls; episode_ids: evaluate only these episodes; instructions 'true' (the episodes' own)
    or 'shuffled' (each replaced by the instruction of another path in the same house, `instruction_shuffle`,
    from cfg.eval.seed, donors' goals farther than env.success_distance from the episode's; episodes without such a
    donor are left out and counted in 'dropped') or 'same_start' (the same, donors starting at the episode's start
    viewpoint only).
    -> (metrics: {metric: mean, 'sr_ci', 'spl_ci': [lo, hi], 'n', 'family', 'split', 'policy', 'instructions',
        'dropped', 'seconds'},
        records: one dict per episode: episode_id, metrics, path (T, 3) world poses, stopped, planning_steps,
        actions, pred_object, target_object, final_vp, instruction [, trace, records, modules]).
    With eval.module_metrics the model's metrics also hold Figure 3's (`module_metrics.summarise`: det_map,
    det_mar, wp_open, wp_chamfer, wp_hausdorff, map_cos, module_steps).
    """
    fam = D.canonical_family(family)
    tokenize = make_tokenizer(cfg)
    prep = prepared or prepare(cfg, split, root, max_episodes, record, tokenize)
    _check_prepared(prep, split, record)
    episodes = _family_episodes(cfg, prep, fam)
    if episode_ids is not None:
        wanted = [str(i) for i in episode_ids]
        by_id = {e.episode_id: e for e in episodes}
        missing = [i for i in wanted if i not in by_id]
        if missing:
            raise UserError(f"{fam} {split}: no episode(s) {missing} (episode ids of the split: "
                            f"{', '.join(list(by_id)[:5])}{' ...' if len(by_id) > 5 else ''})")
        episodes = [by_id[i] for i in wanted]
    if instructions not in IS.MODES:
        raise ValueError(f"instructions = {instructions!r}: expected one of {IS.MODES}")
    dropped: list[str] = []
    if instructions != "true" and episode_ids is None:
        episodes, dropped = _shuffled_episodes(cfg, prep, fam, instructions)
    elif instructions != "true":                      # donors from the chosen episodes alone
        episodes, dropped = IS.shuffle_episodes(episodes, cfg.eval.seed, cfg.env.success_distance,
                                                from_same_start=instructions == "same_start")
    if not episodes:
        why = f" ({len(dropped)} dropped: no other path of their house ends beyond the success radius)"
        raise ValueError(f"{fam} {split}: no episodes" + (why if dropped else ""))
    t0 = time.time()
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(episodes), desc=f"{fam} {split} {policy}", unit="ep", leave=False)
    batches = R.run_batches(cfg, params, episodes, policy, prep.spec, prep.sizes, tokenize, prep.tables, key,
                            progress=None if bar is None else bar.update)
    if bar is not None:
        bar.close()
    records = _episode_records(fam, batches, record)
    per_ep = {k: np.array([r["metrics"][k] for r in records]) for k in records[0]["metrics"]}
    metrics = aggregate_family(fam, per_ep, cfg.eval.bootstrap_samples, cfg.eval.bootstrap_seed)
    if prep.spec.modules and policy == "model":       # Figure 3 (the baselines have no modules)
        metrics.update(MM.summarise(MM.gather(batches), cfg.model))
    metrics.update(family=fam, split=split, policy=policy, instructions=instructions, dropped=len(dropped),
                   seconds=time.time() - t0)
    for r in records:
        r["instructions"] = instructions
    return metrics, records


def warm_up(cfg, split: str = "val_unseen", family: str = "r2r", *, root=None, record: bool = False,
            prepared: Prepared | None = None) -> float:
    """Compile the rollout program that `evaluate(cfg, params, split)` will use (same sizes and spec, so the same
    jit cache entry) by running one batch of the random baseline on zero parameters for a single planning step
    (the step limit is a traced argument; a full batch of continuous-mode walking costs minutes on a GPU, where
    MJX physics is latency bound); returns the seconds taken.
    The trainer calls it in a worker thread while training runs, so the evaluation at the end does not wait for
    its compile; it passes `prepared` (a `prepare(...)` of the split) and hands it on to that evaluation."""
    t0 = time.perf_counter()
    tokenize = make_tokenizer(cfg)
    prep = prepared or prepare(cfg, split, root, record=record, tokenize=tokenize)
    _check_prepared(prep, split, record)
    episodes = _family_episodes(cfg, prep, D.canonical_family(family))[:cfg.eval.batch_size]
    if episodes:
        R.run_batches(cfg, baseline_params(cfg), episodes, "random", prep.spec, prep.sizes, tokenize, prep.tables,
                      limit=1, log_steps=False)
    return time.perf_counter() - t0


def evaluate(cfg, params, split: str = "val_unseen", families=("r2r", "rxr", "reverie"), policies=("model",), *,
             root=None, max_episodes: int | None = None, record: bool = False, key=None, progress: bool = False,
             name_of: Callable[[str], str] | None = None, sizes: D.Sizes | None = None,
             prepared: Prepared | None = None, instructions: Iterable[str] = ("true",)) -> tuple[dict, dict]:
    """Every (policy, family) of one split through ONE compiled program (`sizes`: see prepare; `prepared`: a
    `prepare(...)` of this split to use instead of making one, e.g. when the caller draws pictures after).
    instructions: the model's rows, a subset of instruction_shuffle.MODES ('true', 'shuffled', 'same_start';
    `evaluate_split`); the baselines do not read the instruction and get one row each.
    -> (results {row name: {family: {split: metrics}}} for `format_tables`, records {(row, family): records});
    family: `eval_data.result_family` (SynR2R / SynRxR for the CE families with eval.discrete = 'all');
    row name = name_of(policy) (default: 'P3Nav' for the model, the policy name otherwise), with ', shuffled
    instructions' or ', same-start instructions' appended for those rows (`instruction_shuffle.row_name`)."""
    prep = prepared or prepare(cfg, split, root, max_episodes, record, sizes=sizes)
    name_of = name_of or (lambda p: "P3Nav" if p == "model" else p)
    modes = [m for m in IS.MODES if m in tuple(instructions)]
    if not modes or len(modes) != len(set(instructions)):
        raise ValueError(f"instructions = {tuple(instructions)}: expected a non-empty subset of {IS.MODES}")
    results, records = {}, {}
    for policy in policies:
        for mode in (modes if policy == "model" else ["true"]):
            row = IS.row_name(name_of(policy), mode)
            for f in families:
                fam = D.canonical_family(f)
                eps = _family_episodes(cfg, prep, fam)
                if not eps or (mode != "true" and not _shuffled_episodes(cfg, prep, fam, mode)[0]):
                    continue
                m, recs = evaluate_split(cfg, params, split, fam, policy=policy, record=record, key=key,
                                         progress=progress, prepared=prep, instructions=mode)
                label = D.result_family(cfg, fam)          # discrete R2R / RxR under names of their own
                results.setdefault(row, {}).setdefault(label, {})[split] = m
                records[(row, label)] = recs
    return results, records


# =============================================================================================== predictions
def write_predictions(path, records: list[dict]) -> None:
    """VLN-CE-style prediction file: {episode_id: [{"position": [x, y, z] habitat frame, "heading": rotation
    about +y (radians), "stop": bool}, ...]}, one entry per recorded pose (after reset and after every action);
    "stop" is True on the last entry of an episode that ended by STOP."""
    out = {}
    for r in records:
        path_ = np.asarray(r["path"])
        steps = []
        for t, (x, y, yaw) in enumerate(path_):
            steps.append({"position": eio.world_to_habitat((x, y, 0.0)), "heading": float(
                math.remainder(yaw - math.pi / 2, 2 * math.pi)), "stop": bool(r["stopped"] and t == len(path_) - 1)})
        out[str(r["episode_id"])] = steps
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ds.atomic_write_json(path, out)


# our per-episode metric names -> VLN-CE's (habitat-lab's VLN measures); REVERIE's grounding metrics keep theirs
VLNCE_NAMES = {"ne": "distance_to_goal", "sr": "success", "spl": "spl", "osr": "oracle_success", "ndtw": "ndtw",
               "sdtw": "sdtw", "path_length": "path_length", "rgs": "rgs", "rgspl": "rgspl"}


def vlnce_metrics(records: list[dict]) -> dict[str, dict]:
    """{episode_id: {VLN-CE metric name: value}} of evaluation records."""
    return {str(r["episode_id"]): {VLNCE_NAMES[k]: float(v) for k, v in r["metrics"].items() if k in VLNCE_NAMES}
            for r in records}


def write_vlnce_metrics(out_dir, stem: str, records: list[dict], extra: dict | None = None) -> tuple[Path, Path]:
    """per_episode_{stem}.json ({episode_id: metrics}) and stats_{stem}.json (the means under VLN-CE's keys and
    "episodes", plus `extra`, e.g. which instructions the agent read), as VLN-CE's evaluation writes them -> the
    two paths."""
    per = vlnce_metrics(records)
    keys = list(next(iter(per.values()))) if per else []
    stats = {k: float(np.mean([m[k] for m in per.values()])) for k in keys}
    stats["episodes"] = len(per)
    stats.update(extra or {})
    paths = Path(out_dir) / f"per_episode_{stem}.json", Path(out_dir) / f"stats_{stem}.json"
    ds.atomic_write_json(paths[0], per, indent=1)
    ds.atomic_write_json(paths[1], stats, indent=1)
    return paths


def read_predictions(path) -> dict[str, dict]:
    """Inverse of write_predictions -> {episode_id: {'path' (T, 3) world (x, y, yaw), 'stop': bool}}."""
    data = json.loads(Path(path).read_text())
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected an object keyed by episode_id")
    out = {}
    for eid, steps in data.items():
        if not isinstance(steps, list) or not steps:
            raise ValueError(f"{path}: episode {eid!r}: expected a non-empty list of steps")
        rows = []
        for i, s in enumerate(steps):
            if not isinstance(s, dict) or not {"position", "heading", "stop"} <= set(s):
                raise ValueError(f"{path}: episode {eid!r} step {i}: expected position, heading and stop")
            x, y, _ = eio.habitat_to_world(s["position"])
            rows.append((x, y, math.remainder(float(s["heading"]) + math.pi / 2, 2 * math.pi)))
        out[str(eid)] = {"path": np.array(rows, np.float64), "stop": bool(steps[-1]["stop"])}
    return out


# =============================================================================================== CLI
def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_config_arguments(ap, default=None)
    ap.add_argument("--checkpoint", default=None,
                    help="checkpoint file or directory (latest); needed for --policy model")
    ap.add_argument("--split", default=None, help="split(s), comma-separated (default eval.split, val_unseen); "
                    "Table 1 shows every split evaluated")
    ap.add_argument("--family", default="all", help="r2r | rxr | reverie | all")
    ap.add_argument("--policy", default="model", help="model | random | forward | expert | baselines (the last three)"
                    " | all; comma-separated lists work too")
    ap.add_argument("--data", default=None, help="dataset folder or its parent (default train.data_root); must exist")
    ap.add_argument("--build-data", action="store_true", help="build the config's dataset when it is missing")
    ap.add_argument("--max-episodes", type=int, default=None, help="first N episodes per family (0 = all)")
    ap.add_argument("--instructions", default="true", help="the model's rows: true (the episodes' own), shuffled "
                    "(each replaced by the instruction of another path in the same house whose goal lies beyond "
                    "env.success_distance of the episode's, from eval.seed; a row "
                    "'P3Nav, shuffled instructions'), same_start (donors from the episode's start only: "
                    "'P3Nav, same-start instructions'), or a comma-separated list (rows in one table)")
    ap.add_argument("--out", default=None, help="output folder (default {eval.out_dir}/NAME/eval/SPLIT)")
    return ap


def _policies(text: str) -> list[str]:
    out = []
    for p in text.split(","):
        p = p.strip()
        out += {"baselines": ["random", "forward", "expert"], "all": list(EP.POLICIES)}.get(p, [p])
    for p in out:
        if p not in EP.POLICY_ID:
            raise UserError(f"--policy {p!r}: expected one of {', '.join(EP.POLICIES)}, baselines or all")
    return out


def _families(text: str) -> list[str]:
    if text == "all":
        return list(D.FAMILIES)
    try:
        return [D.canonical_family(f.strip()) for f in text.split(",")]
    except ValueError as e:
        raise UserError(f"--family: {e}") from None


def _splits(text: str) -> list[str]:
    splits = [x.strip() for x in text.split(",") if x.strip()]
    bad = [s for s in splits if s not in SPLITS]
    if bad or not splits:
        raise UserError(f"--split {text!r}: expected comma-separated names out of {', '.join(SPLITS)}")
    return splits


def main(argv=None) -> dict:
    """The CLI (see the module docstring); every input is checked before anything compiles."""
    args = _parser().parse_args(argv)
    from .configs import get_config
    cfg = get_config(args.config, args.set)
    splits = _splits(args.split or cfg.eval.split)
    families = _families(args.family)
    policies = _policies(args.policy)
    modes = IS.parse_instructions(args.instructions)
    if set(modes) - {"true"} and "model" not in policies:
        raise UserError(f"--instructions {args.instructions}: shuffled instructions need --policy model (the "
                        f"baselines do not read the instruction)")
    if args.max_episodes is not None and args.max_episodes < 0:
        raise UserError(f"--max-episodes must be >= 0, got {args.max_episodes}")
    out_dir = Path(args.out) if args.out else Path(cfg.eval.out_dir) / cfg.name / "eval" / "_".join(splits)
    check_output_dir(out_dir)
    root = data_root(cfg, args.data, build=args.build_data)
    if "model" in policies and args.checkpoint is None:
        raise UserError("--checkpoint is required for --policy model")
    for split in splits:
        for fam in families:
            try:
                ds.load_split(root, fam, split)            # meaning-level checks of the episode files, now
            except FileNotFoundError:
                pass
    if "model" in policies:
        params, info = load_params(cfg, args.checkpoint)
        check_dataset(root, info["config"])
        print(f"checkpoint {info['path']} (step {info['step']})")
    else:
        params = baseline_params(cfg)
    t0 = time.time()
    results, records = {}, {}
    n_max = cfg.eval.max_episodes if args.max_episodes is None else args.max_episodes
    sizes = merge_sizes(*(split_sizes(cfg, root, s, make_tokenizer(cfg), n_max) for s in splits))
    for split in splits:
        res, recs = evaluate(cfg, params, split, families, policies, root=root, max_episodes=args.max_episodes,
                             progress=True, sizes=sizes, instructions=modes)
        for row, fams in res.items():
            for fam, by_split in fams.items():
                results.setdefault(row, {}).setdefault(fam, {}).update(by_split)
        records.update({(row, fam, split): r for (row, fam), r in recs.items()})
    # which agent physics moved the episodes (envs_mjx.env: mjx or kinematic), beside the numbers it produced
    md = f"Agent physics: env.physics={cfg.env.physics}\n\n" + format_tables(results)
    print(md)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "tables.md").write_text(md + "\n")
    ds.atomic_write_json(out_dir / "results.json", results_to_json(results, meta={
        "config": cfg.name, "splits": splits, "checkpoint": args.checkpoint, "physics": cfg.env.physics,
        "instructions": modes, "instruction_seed": cfg.eval.seed, "seconds": time.time() - t0,
        "device": str(jax.devices()[0])}))
    for (row, fam, split), recs in records.items():
        # the file names say which instructions the agent read: ..._P3Nav.json, ..._P3Nav-shuffled.json
        tag = IS.file_tag(row)
        write_predictions(out_dir / f"predictions_{split}_{fam}_{tag}.json", recs)
        m = results[row][fam][split]
        # the true rows' stats stay VLN-CE's form (metric means and "episodes"); the shuffled row's say so inside
        extra = ({"instructions": m["instructions"], "dropped_episodes": int(m.get("dropped", 0))}
                 if m.get("instructions", "true") != "true" else None)
        write_vlnce_metrics(out_dir, f"{split}_{fam}_{tag}", recs, extra=extra)
    print(f"wrote {out_dir}/tables.md, results.json, predictions_*.json, per_episode_*.json and stats_*.json "
          f"({time.time() - t0:.0f} s)")
    return results


if __name__ == "__main__":
    sys.exit(cli_main(main))
