"""Build the benchmark data: `python -m experiments.build_dataset --config NAME [--set key=value ...]`.

Writes `data/NAME/` (layout: `envs_mjx.dataset`; `dataset_dir` names the folder: NAME for a preset's own data
settings, NAME-data-<hash of the settings> for any other settings, so a run with other settings never replaces
another's dataset): houses with their navigation graphs, visibility and pose
grids of map-semantics targets, the episodes of the three families (SynR2R-CE, SynRxR-CE, SynREVERIE) per
split in the VLN-CE format, one picture per family, and a manifest with statistics.

Atomic and resumable: everything is built in `data/.NAME.build-<hash>/` (per-file atomic writes, so an
interrupted build resumes there, keeping finished houses and embedded texts) and renamed to `data/NAME`
at the end. One build in a data root at a time (an flock on `data/` itself): a second process building the same
folder (two trainers or test workers on one fresh data root) waits, then finds it up to date. A build that would
leave a split of some family without episodes fails before anything is renamed into place. The hash covers the config sections that shape the data (`data_sections`: env.scene, the agent's size
and action step, data with its episode_seed, the model's BEV / waypoint / latent sizes and, for a random text
encoder, its sizes) and the source files that generate it, so a rerun with the same config and code only prints the summary.

The map-semantics targets go through one hook (`experiments.map_semantics`, named by data.map_target: the two
built-ins below are always built, a plug-in such as a vision-language model adds houses/NNNNNN_map.npz).
The map descriptions (`template_text` targets) are embedded here by the frozen sentence encoder
(`p3nav_jax.text`, all-MiniLM-L6-v2 or, with data.map_text_encoder='random', a small random BERT), the one
place where envs_mjx data meets p3nav_jax. When the encoder's width differs from model.map_latent_dim the
embeddings go through a fixed seeded Gaussian projection and are L2-normalised again.
"""
from __future__ import annotations

import argparse
import collections
import concurrent.futures as cf
import contextlib
import dataclasses
import fcntl
import json
import math
import multiprocessing as mp
import os
import shutil
import sys
import time
import traceback
from pathlib import Path

import numpy as np

from envs_mjx import dataset as ds
from envs_mjx import episodes as E
from envs_mjx import episodes_io as eio
from envs_mjx import instructions as I
from envs_mjx import targets as T
from experiments import map_semantics
from experiments.configs import Config, ConfigError, add_config_arguments, get_config, to_dict, with_later_fields
from experiments.user_errors import check_output_dir, cli_main
from p3nav_jax.checkpoint import config_differences

ROOT = Path(__file__).resolve().parent.parent
SOURCES = [ROOT / "envs_mjx" / f for f in ("scenes.py", "navgraph.py", "export.py", "episodes.py", "instructions.py",
                                           "targets.py", "episodes_io.py", "scene_types.py", "dataset.py", "expert.py")]
SOURCES += [ROOT / "p3nav_jax" / "text.py", ROOT / "experiments" / "map_semantics.py", Path(__file__).resolve()]
ROLES = ("seen", "val_unseen", "test_unseen")
_ROLE_SPLITS = {"seen": ("train", "val_seen"), "val_unseen": ("val_unseen",), "test_unseen": ("test_unseen",)}
_TEXT_PROJ_SEED = 0x7E47
# Genuine R2R-CE val_unseen (1,839 episodes), for the realism comparison in the summary.
R2R_CE_VAL_UNSEEN = {"episodes": 1839, "geodesic_mean": 8.9, "geodesic_p10": 5.8, "geodesic_p90": 12.8,
                     "words_mean": 26.6, "ref_path_viewpoints": "4-7"}


# ------------------------------------------------------------------------------------- config hash
_MODEL_KEYS = ("bev_size", "bev_cell", "waypoint_upsample", "waypoint_sigma", "map_latent_dim")
_TEXT_KEYS = ("text_hidden", "text_layers", "text_heads", "text_intermediate", "text_max_positions")
# the agent settings the houses' navigation graphs and the episodes' reference actions are built from; the rest of
# `env` (physics, rendering, episode limits) may change between building, training and evaluation
_AGENT_KEYS = ("radius", "height", "camera_height", "forward_step", "turn_angle_deg")
# what a stored dataset must agree on with the config of a checkpoint evaluated on it
CHECKPOINT_COMPARE = ("data", "env.scene", *(f"env.agent.{k}" for k in _AGENT_KEYS), "model")


def data_sections(cfg) -> dict:
    """The parts of a config (a Config, its to_dict, or a dataset manifest's stored sections) that shape the data:
    data, env.scene, the agent's size and action step, and the model's target sizes (not the training `seed`, the
    physics or the renderer, so `--set env.physics=kinematic` uses the same dataset)."""
    d = cfg if isinstance(cfg, dict) else to_dict(cfg)
    m, agent = d["model"], d["env"]["agent"]
    keys = _MODEL_KEYS + (_TEXT_KEYS if d["data"]["map_text_encoder"] == "random" else ())
    return {"env": {"scene": d["env"]["scene"], "agent": {k: agent[k] for k in _AGENT_KEYS if k in agent}},
            "data": d["data"], "model": {k: m[k] for k in keys if k in m}}


def config_hash(cfg: Config) -> str:
    return ds.hash_config(data_sections(cfg), [p for p in SOURCES if p.is_file()])


def settings_hash(cfg: Config) -> str:
    """sha256 of the data-shaping settings alone (not of the generator's sources): the folder's name."""
    return ds.hash_config(data_sections(cfg))


def dataset_name(cfg: Config) -> str:
    """NAME when cfg's data settings are those of the preset called NAME, else NAME-data-<settings hash>."""
    from experiments.configs import list_configs
    if cfg.name in list_configs() and data_sections(get_config(cfg.name)) == data_sections(cfg):
        return cfg.name
    return f"{cfg.name}-data-{settings_hash(cfg)[:10]}"


def dataset_dir(cfg: Config, parent=None) -> Path:
    """{parent or train.data_root}/{dataset_name(cfg)}."""
    return Path(parent if parent is not None else cfg.train.data_root) / dataset_name(cfg)


def dataset_differences(root, config: dict, compare=CHECKPOINT_COMPARE) -> list[str]:
    """Fields (dotted, both values) where the dataset in `root` was built with other settings than `config` (a
    to_dict config, e.g. a checkpoint's) under the `compare` prefixes; [] when they agree."""
    stored = with_later_fields(ds.load_manifest(root).get("config", {}))
    if {"env", "data", "model"} <= set(stored):
        stored = data_sections(stored)      # a manifest written when more of `env` was stored keeps working
    return [d.replace("checkpoint=", "dataset=", 1) for d in
            config_differences(stored, data_sections(with_later_fields(config)), compare=compare)]


# ----------------------------------------------------------------------------------- one house
def _episode_record(ctx, family, smp, text, p_idx, agent_cfg) -> dict:
    ep, gt = E.make_episode(ctx, family, smp, text, 0, 0, agent_cfg)
    return {"episode": eio.episode_to_dict(ep), "gt": gt, "path_index": int(p_idx)}


def build_house(seed: int, cfg: Config, work: str) -> dict:
    """Build one house into work/houses (skipped when its files exist). -> {'seed', 'ok', 'reason', 'time'}."""
    from envs_mjx.navgraph import build_navgraph
    from envs_mjx.scenes import generate_house

    work = Path(work)
    stem = ds.house_stem(seed)
    done, failed = work / "houses" / f"{stem}_episodes.json", work / "houses" / f"{stem}.failed.json"
    if done.is_file() and (work / "houses" / f"{stem}.json").is_file():
        return {"seed": seed, "ok": True, "reason": "", "time": 0.0, "cached": True}
    if failed.is_file():
        return {**json.loads(failed.read_text()), "cached": True}
    t0 = time.time()
    try:
        scene = generate_house(seed, cfg.env.scene)
        nav = build_navgraph(scene, agent_radius=cfg.env.agent.radius, agent_height=cfg.env.agent.height)
    except (ValueError, IndexError, RuntimeError) as e:
        # a house the generator or the navigation graph rejects is skipped (reported in the manifest)
        rec = {"seed": seed, "ok": False, "reason": f"{type(e).__name__}: {e}", "time": time.time() - t0}
        ds.atomic_write_json(failed, rec)
        return rec
    ctx = E.house_context(scene, nav, cfg.env.agent.camera_height)
    spec = T.target_spec(cfg.model, cfg.data, cfg.env.scene)
    # the map-semantics hook: V_m always (houses/NNNNNN.npz map_semantic), a plug-in's targets beside it; T is
    # embedded later over the deduplicated texts of all houses (embed_house_texts)
    encoders = {"semantic": map_semantics.make_encoder(cfg, "semantic_map").encode}
    if not map_semantics.is_builtin(cfg.data.map_target):
        encoders["map_latents"] = map_semantics.make_encoder(cfg).encode
    grid = T.build_pose_grid(scene, spec, cfg.data, navgraph=nav, encoders=encoders)
    if "map_latents" in grid:
        ds.atomic_save_npz(work / "houses" / f"{stem}_map.npz",
                           {"map_latents": grid.pop("map_latents"), "map_target": np.array(cfg.data.map_target)})
    ds.write_house(work, scene, nav, ctx.visible, ctx.distance, grid)
    roles = {}
    for role, splits in _ROLE_SPLITS.items():
        roles[role] = {}
        for fam in E.FAMILIES:
            out = E.house_episodes(ctx, fam, splits, cfg.data)
            roles[role][fam] = {sp: [_episode_record(ctx, fam, smp, text, p, cfg.env.agent) for smp, text, p in items]
                                for sp, items in out.items()}
    ds.atomic_write_json(done, roles)
    return {"seed": seed, "ok": True, "reason": "", "time": time.time() - t0, "cached": False}


def _build_house_safe(seed, cfg, work):
    try:
        return build_house(seed, cfg, work)
    except Exception:   # surfaced in the main process with the worker's traceback
        return {"seed": seed, "ok": None, "reason": traceback.format_exc()}


def build_houses(cfg: Config, work: Path, workers: int, progress: bool = True) -> tuple[list[int], list[dict]]:
    """Houses in seed order from data.house_seed_start until enough are built -> (seeds, skipped records)."""
    from tqdm import tqdm

    d = cfg.data
    need = d.train_houses + d.val_unseen_houses + d.test_unseen_houses
    results: dict[int, dict] = {}
    next_seed = d.house_seed_start
    bar = tqdm(total=need, desc="houses", unit="house", disable=not progress, file=sys.stdout)

    def n_ok_prefix():
        ok, s = 0, d.house_seed_start
        while s in results:
            ok += bool(results[s]["ok"])
            s += 1
        return ok, s

    pool = None
    if workers > 1:
        pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))
    try:
        while True:
            ok, upto = n_ok_prefix()
            if ok >= need:
                break
            wave = list(range(next_seed, next_seed + max(need - ok, 1)))
            next_seed = wave[-1] + 1
            futs = [pool.submit(_build_house_safe, s, cfg, str(work)) for s in wave] if pool else None
            for k, s in enumerate(wave):
                r = futs[k].result() if pool else _build_house_safe(s, cfg, str(work))
                if r["ok"] is None:
                    raise RuntimeError(f"house seed {s} failed to build:\n{r['reason']}")
                results[s] = r
                if r["ok"] and bar.n < need:
                    bar.update(1)
    finally:
        bar.close()
        if pool:
            pool.shutdown(cancel_futures=True)
    seeds, skipped, ok, s = [], [], 0, d.house_seed_start
    while ok < need:
        r = results[s]
        if r["ok"]:
            seeds.append(s)
            ok += 1
        else:
            skipped.append({"seed": s, "reason": r["reason"]})
        s += 1
    return seeds, skipped


# ------------------------------------------------------------------------------- text embedding
def make_embedder(cfg: Config):
    """texts -> (N, C_m) float32 L2-normalised sentence embeddings (projected when the encoder width differs)."""
    import jax
    from p3nav_jax import text as tx

    model_cfg = dataclasses.replace(cfg.model, text_encoder=cfg.data.map_text_encoder)
    params, tok = tx.build_text_encoder(jax.random.key(cfg.data.episode_seed + 17), model_cfg)
    fn = jax.jit(tx.sentence_embedding)
    dim = tx.config_of(params).hidden
    C = cfg.model.map_latent_dim
    proj = None
    if dim != C:
        proj = np.random.default_rng([_TEXT_PROJ_SEED, dim, C]).standard_normal((dim, C)) / math.sqrt(dim)

    def embed(texts: list[str]) -> np.ndarray:
        ids, mask = tx.tokenize(tok, texts)
        L = min(max(8, int(math.ceil(ids.shape[1] / 8) * 8)), cfg.data.text_max_len)   # few distinct shapes
        ids, mask = tx.tokenize(tok, texts, max_len=L)
        b = cfg.data.text_batch
        n = len(texts)
        pad = (-n) % b
        ids = np.concatenate([ids, np.repeat(ids[-1:], pad, 0)])
        mask = np.concatenate([mask, np.repeat(mask[-1:], pad, 0)])
        out = np.concatenate([np.asarray(fn(params, ids[i:i + b], mask[i:i + b])) for i in range(0, len(ids), b)])[:n]
        if proj is not None:
            out = out @ proj
            out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)
        return out.astype(np.float32)

    return embed


def embed_house_texts(cfg: Config, work: Path, seeds: list[int], progress: bool = True) -> int:
    """Embed every house's map descriptions (deduplicated over all houses, sorted by length into batches) and write
    houses/{seed}_text.npz; a cache file keeps finished chunks for a resumed build. -> number of unique texts."""
    from tqdm import tqdm

    todo = [s for s in seeds if not (work / "houses" / f"{ds.house_stem(s)}_text.npz").is_file()]
    metas = {s: json.loads((work / "houses" / f"{ds.house_stem(s)}.json").read_text()) for s in todo}
    uniq = sorted({t for m in metas.values() for t in m["map_texts"]}, key=lambda t: (len(t), t))
    if not uniq:
        return 0
    cache_path = work / "text_cache.npz"
    cache: dict[str, np.ndarray] = {}
    if cache_path.is_file():
        with np.load(cache_path, allow_pickle=False) as z:
            cache = dict(zip(z["texts"].tolist(), z["latents"]))
    missing = [t for t in uniq if t not in cache]
    if missing:
        encoder = map_semantics.make_encoder(cfg, "template_text")      # reads the text alone: deduplicated here
        embed = lambda texts: map_semantics.map_semantics(None, texts, encoder)
        chunk = 16 * cfg.data.text_batch
        bar = tqdm(total=len(missing), desc="map texts", unit="text", disable=not progress, file=sys.stdout)
        for i in range(0, len(missing), chunk):
            part = missing[i:i + chunk]
            cache.update(zip(part, embed(part)))
            keys = list(cache)
            ds.atomic_save_npz(cache_path, {"texts": np.array(keys), "latents": np.stack([cache[k] for k in keys])})
            bar.update(len(part))
        bar.close()
    for s, m in metas.items():
        lat = np.stack([cache[t] for t in m["map_texts"]]).astype(np.float16)
        ds.atomic_save_npz(work / "houses" / f"{ds.house_stem(s)}_text.npz", {"map_text_latents": lat})
    return len(uniq)


# -------------------------------------------------------------------------------------- episodes
def assemble_episodes(cfg: Config, work: Path, partition: dict[str, list[int]]) -> dict:
    """Write episodes/{family}/{split}(.json.gz|_gt.json.gz) with ids, trajectory ids and one vocabulary per
    family (over all its splits). -> statistics per family and split."""
    cache = {s: json.loads((work / "houses" / f"{ds.house_stem(s)}_episodes.json").read_text())
             for split_seeds in partition.values() for s in split_seeds}
    stats = {}
    for fam in E.FAMILIES:
        per_split = {}
        for split in E.SPLITS:
            role = "seen" if split in ("train", "val_seen") else split
            houses = partition["train"] if role == "seen" else partition[split]
            eps, gts, traj = [], {}, 0
            for s in houses:
                items = cache[s][role][fam][split]
                last = None
                for rec in items:
                    if rec["path_index"] != last:
                        traj += 1
                        last = rec["path_index"]
                    ep = eio.parse_episode(rec["episode"], len(eps))
                    ep.episode_id = len(eps) + 1
                    ep.trajectory_id = traj
                    gts[str(ep.episode_id)] = rec["gt"]
                    eps.append(ep)
            if not eps:
                raise ds.DatasetError(f"{fam} {split}: no episodes in its {len(houses)} house(s) "
                                      f"(seeds {houses[:6]}{' ...' if len(houses) > 6 else ''}); raise the "
                                      f"data.* counts or the houses of the split; nothing was published")
            per_split[split] = (eps, gts)
        vocab = eio.make_vocab(ep.instruction_text for eps, _ in per_split.values() for ep in eps)
        stats[fam] = {"vocab_size": vocab["num_vocab"], "splits": {}}
        for split, (eps, gts) in per_split.items():
            for ep in eps:
                ep.instruction_tokens = eio.encode_instruction(ep.instruction_text, vocab)
            ep_path, gt_path = ds.episode_paths(work, fam, split)
            eio.write_episodes(str(ep_path), eps, vocab)
            eio.write_gt(str(gt_path), gts)
            stats[fam]["splits"][split] = _split_stats(
                eps, role_houses=len(partition["train"] if split in ("train", "val_seen") else partition[split]))
    return stats


def _goals_by_start(eps) -> dict:
    """{start: Counter(goal -> episodes)}. A start is (house, start position to the millimetre), a goal the first
    goal position to the millimetre."""
    goals: dict = {}
    for ep in eps:
        start = (ep.scene_id, tuple(round(float(v), 3) for v in ep.start_position))
        goals.setdefault(start, collections.Counter())[tuple(round(float(v), 3) for v in ep.goals[0]["position"])] += 1
    return goals


def shared_starts(goals: dict) -> tuple[int, int]:
    """(episodes whose start viewpoint is the start of another goal's episode in the same house, distinct starts)
    of a split's `_goals_by_start`: data.r2r_goals_per_start at work. The instructions of one path share their
    start and goal, so they count only with a second goal."""
    return sum(sum(g.values()) for g in goals.values() if len(g) > 1), len(goals)


def blind_reachable(goals: dict) -> int:
    """Episodes a language-blind policy can succeed on at most, when the goals of a start are at least twice the
    success radius apart (data.goal_separation >= 2 env.success_distance: no stopping point succeeds for two of
    them): such a policy takes one route from a start pose whatever the instruction (a start's goals share its
    heading), so per start only the episodes of one goal; summed over the starts of a split's `_goals_by_start`,
    the largest such count."""
    return sum(max(g.values()) for g in goals.values())


def _split_stats(eps, role_houses: int) -> dict:
    if not eps:
        return {"houses": role_houses, "episodes": 0}
    goals = _goals_by_start(eps)
    shared, starts = shared_starts(goals)
    blind = blind_reachable(goals)
    geo = np.array([e.geodesic_distance for e in eps])
    length = np.array([e.extra["info"]["path_length"] for e in eps])
    words = np.array([I.word_count(e.instruction_text) for e in eps])
    nvp = np.array([len(e.reference_path) for e in eps])
    return {"houses": role_houses, "episodes": len(eps), "path_length_mean": float(length.mean()),
            "geodesic_mean": float(geo.mean()), "geodesic_p10": float(np.percentile(geo, 10)),
            "geodesic_p90": float(np.percentile(geo, 90)), "words_mean": float(words.mean()),
            "words_p10": float(np.percentile(words, 10)), "words_p90": float(np.percentile(words, 90)),
            "viewpoints_min": int(nvp.min()), "viewpoints_max": int(nvp.max()),
            "starts": starts, "shared_start_episodes": shared, "blind_reachable_episodes": blind,
            "viewpoints_hist": {int(k): int(v) for k, v in zip(*np.unique(nvp, return_counts=True))}}


# -------------------------------------------------------------------------------------- pictures
def _wrap_text(text: str, width: int) -> list[str]:
    lines, cur = [], ""
    for w in text.split():
        if len(cur) + len(w) + 1 > width and cur:
            lines.append(cur)
            cur = w
        else:
            cur = (cur + " " + w).strip()
    return lines + ([cur] if cur else [])


def draw_examples(cfg: Config, work: Path, partition: dict) -> dict:
    """pictures/{family}.png: the first val_unseen episode of each family on its house's top-down map (reference
    path green, ideal low-level trajectory red, agent start pose, REVERIE target circled), instruction below."""
    import cv2
    from envs_mjx.topdown import draw_topdown, save_png

    examples = {}
    for fam in E.FAMILIES:
        split = "val_unseen"
        episodes, _, gt = ds.load_split(work, fam, split)
        if not episodes:
            split = "train"
            episodes, _, gt = ds.load_split(work, fam, split)
        if not episodes:
            continue
        ep = episodes[0]
        rec = ds.load_house(work, ds.seed_of(ep.scene_id))
        scene, nav = ds.house_scene(rec, cfg.env.scene), ds.house_navgraph(rec)
        ref = np.array([eio.habitat_to_world(p)[:2] for p in ep.reference_path])
        traj = np.array([eio.habitat_to_world(p)[:2] for p in gt[str(ep.episode_id)]["locations"]])
        sx, sy, _ = eio.habitat_to_world(ep.start_position)
        yaw = eio.habitat_quat_to_yaw(ep.start_rotation)
        img = draw_topdown(scene, nav, agent_pose=(sx, sy, yaw), path=traj, ref_path=ref, show_occupancy=False)
        if "target_object_id" in ep.extra:
            o = scene.objects[ep.extra["target_object_id"]]
            x0, _, _, y1 = scene.bounds
            u, v = int(24 + (o.center[0] - x0) * 40), int(24 + (y1 - o.center[1]) * 40)
            cv2.circle(img, (u, v), 14, (255, 0, 255), 2, cv2.LINE_AA)
        if img.shape[1] < 560:   # room for the text
            img = np.concatenate([img, np.full((img.shape[0], 560 - img.shape[1], 3), 255, np.uint8)], 1)
        width = img.shape[1] // 8 - 2
        lines = _wrap_text(f"{fam} {split} episode {ep.episode_id} ({ep.scene_id}): path "
                           f"{ep.extra['info']['path_length']:.1f} m, geodesic {ep.geodesic_distance:.1f} m.", width)
        lines += _wrap_text(ep.instruction_text, width)
        band = np.full((18 * len(lines) + 10, img.shape[1], 3), 255, np.uint8)
        for k, line in enumerate(lines):
            cv2.putText(band, line, (8, 18 * (k + 1)), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        path = work / "pictures" / f"{fam}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        save_png(path, np.concatenate([img, band], 0))
        examples[fam] = {"split": split, "episode_id": ep.episode_id, "scene_id": ep.scene_id,
                         "instruction": ep.instruction_text, "path_length": ep.extra["info"]["path_length"],
                         "geodesic": ep.geodesic_distance, "viewpoints": len(ep.reference_path),
                         "picture": f"pictures/{fam}.png"}
    return examples


# --------------------------------------------------------------------------------------- summary
def summary_table(manifest: dict, success_distance: float) -> str:
    """The build's report: per family and split the counts and means, the realism line against genuine R2R-CE,
    the shared-start count and, where the goals of a start are at least 2 x success_distance (env's) apart, the
    most a language-blind policy can score on each SynR2R-CE split (`blind_reachable`)."""
    rows = [f"dataset {manifest['name']}  hash {manifest['config_hash'][:12]}  houses: "
            + ", ".join(f"{k} {len(v)}" for k, v in manifest["houses"].items())
            + f"  (skipped seeds: {len(manifest['skipped_houses'])})"]
    head = f"{'family':<12}{'split':<13}{'houses':>7}{'episodes':>9}{'path m':>8}{'geo m':>7}{'words':>7}{'vocab':>7}"
    rows += [head, "-" * len(head)]
    for fam, st in manifest["stats"].items():
        for split, s in st["splits"].items():
            if s["episodes"]:
                rows.append(f"{fam:<12}{split:<13}{s['houses']:>7}{s['episodes']:>9}{s['path_length_mean']:>8.2f}"
                            f"{s['geodesic_mean']:>7.2f}{s['words_mean']:>7.1f}{st['vocab_size']:>7}")
            else:
                rows.append(f"{fam:<12}{split:<13}{s['houses']:>7}{0:>9}")
    r = manifest["stats"].get("SynR2R-CE", {}).get("splits", {}).get("val_unseen")
    if r and r["episodes"]:
        g = R2R_CE_VAL_UNSEEN
        rows.append(f"SynR2R-CE val_unseen vs genuine R2R-CE val_unseen: episodes {r['episodes']} vs {g['episodes']}, "
                    f"geodesic mean {r['geodesic_mean']:.1f} (p10 {r['geodesic_p10']:.1f}, "
                    f"p90 {r['geodesic_p90']:.1f}) vs {g['geodesic_mean']} "
                    f"({g['geodesic_p10']}, {g['geodesic_p90']}) m, words {r['words_mean']:.1f} vs "
                    f"{g['words_mean']}, reference viewpoints {r['viewpoints_min']}-{r['viewpoints_max']} vs "
                    f"{g['ref_path_viewpoints']}")
    shared = [f"{fam} {st['splits']['train']['shared_start_episodes']} of {st['splits']['train']['episodes']} "
              f"({st['splits']['train']['starts']} starts)" for fam, st in manifest["stats"].items()
              if fam != "SynREVERIE" and "shared_start_episodes" in st["splits"].get("train", {})]
    if shared:
        rows.append("training episodes sharing their start with another goal (only the instruction tells them "
                    "apart): " + ", ".join(shared))
    if manifest["config"]["data"].get("goal_separation", 0.0) >= 2 * success_distance \
            and "SynR2R-CE" in manifest["stats"]:
        sp = manifest["stats"]["SynR2R-CE"]["splits"]
        bound = [f"{k} {100 * v['blind_reachable_episodes'] / v['episodes']:.1f} %" for k, v in sp.items()
                 if v["episodes"] and "blind_reachable_episodes" in v]
        if bound:   # manifests written before the count was kept have none
            rows.append("SynR2R-CE: a language-blind policy succeeds on at most " + ", ".join(bound)
                        + " (one route per start pose; the goals of a start are twice the success radius apart)")
    ph = ", ".join(f"{k} {v:.0f} s" for k, v in manifest.get("phase_seconds", {}).items())
    cp = ", ".join(f"{k} {v:.0f} s" for k, v in manifest.get("phase_cpu_seconds", {}).items())
    rows.append(f"map texts {manifest['map_texts']} unique; build {manifest['build_seconds']:.0f} s wall ({ph}); "
                f"CPU {cp}")
    return "\n".join(rows)


# ------------------------------------------------------------------------------------------ build
def _cpu_seconds() -> float:
    """User + system CPU time of this process and its finished worker processes."""
    import resource
    a, b = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return a.ru_utime + a.ru_stime + b.ru_utime + b.ru_stime


def build(cfg: Config, out_root="data", workers: int | None = None, force: bool = False,
          progress: bool = True, rebuild_stale: bool = True) -> Path:
    """Build (or find up to date) data/NAME (`dataset_dir`); returns its path. workers None: 1 process for up to
    12 houses (spawning workers that import jax and trimesh costs more than it saves), else min(2, CPU cores).
    A folder of the same settings built by other generator sources is rebuilt when `rebuild_stale` (a resumed
    run passes False: it keeps the data it trained on); a folder holding other settings is never replaced."""
    out_root = Path(out_root)
    if workers is None:
        n = cfg.data.train_houses + cfg.data.val_unseen_houses + cfg.data.test_unseen_houses
        workers = 1 if n <= 12 else min(2, os.cpu_count() or 1)
    final = dataset_dir(cfg, out_root)
    with build_lock(out_root):
        return _build_unlocked(cfg, out_root, final, workers, force, progress, rebuild_stale)


@contextlib.contextmanager
def build_lock(out_root: Path):
    """Hold the exclusive lock of building in data root `out_root` (an flock on the folder itself, so nothing is
    left on disk; released when the process ends however it ends): two processes building one dataset at once
    would write the same build folder and rename it twice."""
    out_root.mkdir(parents=True, exist_ok=True)
    fd = os.open(out_root, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)                    # closing the only descriptor releases the lock


def _build_unlocked(cfg: Config, out_root: Path, final: Path, workers: int, force: bool, progress: bool,
                    rebuild_stale: bool) -> Path:
    """`build` once its lock is held."""
    h = config_hash(cfg)
    if (final / ds.MANIFEST).is_file():
        m = ds.load_manifest(final)
        diffs = dataset_differences(final, to_dict(cfg), compare=None)
        if diffs:
            raise ds.DatasetError(f"{final} holds a dataset of other settings, which is never replaced ("
                                  + "; ".join(diffs[:5]) + (" ..." if len(diffs) > 5 else "")
                                  + "): move it away or set train.data_root to another folder")
        if not force and (m.get("config_hash") == h or not rebuild_stale):
            if progress:
                print(f"{final}: up to date" if m.get("config_hash") == h else
                      f"{final}: built by other generator sources; kept (the data this run was trained on)")
                print(summary_table(m, cfg.env.success_distance))
            return final
    work = out_root / f".{final.name}.build-{h[:16]}"
    (work / "houses").mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    phases, cpu = {}, {"start": _cpu_seconds()}
    seeds, skipped = build_houses(cfg, work, workers, progress)
    phases["houses"] = time.time() - t0
    cpu["houses"] = _cpu_seconds()
    d = cfg.data
    partition = E.house_partition(seeds, d.train_houses, d.val_unseen_houses, d.test_unseen_houses)
    n_texts = embed_house_texts(cfg, work, seeds, progress)
    phases["map_texts"] = time.time() - t0 - sum(phases.values())
    cpu["map_texts"] = _cpu_seconds()
    stats = assemble_episodes(cfg, work, partition)
    phases["episodes"] = time.time() - t0 - sum(phases.values())
    # drop cache files of houses this build does not use (e.g. built by a wave that overshot)
    used = {ds.house_stem(s) for s in seeds}
    for f in (work / "houses").iterdir():
        if f.name.split(".")[0].split("_")[0] not in used and not f.name.endswith(".failed.json"):
            f.unlink()
    examples = draw_examples(cfg, work, partition)
    phases["pictures"] = time.time() - t0 - sum(phases.values())
    cpu["end"] = _cpu_seconds()
    cpu_phases = {"houses": cpu["houses"] - cpu["start"], "map_texts": cpu["map_texts"] - cpu["houses"],
                  "rest": cpu["end"] - cpu["map_texts"]}
    manifest = {"name": cfg.name, "config_hash": h, "config": data_sections(cfg),
                "houses": {k: [E.house_id(s) for s in v] for k, v in partition.items()},
                "house_seeds": partition, "skipped_houses": skipped, "stats": stats, "examples": examples,
                "map_texts": n_texts, "map_target": d.map_target, "build_seconds": time.time() - t0,
                "phase_seconds": phases, "phase_cpu_seconds": cpu_phases, "workers": workers,
                "families": list(E.FAMILIES), "splits": list(E.SPLITS)}
    ds.atomic_write_json(work / ds.MANIFEST, manifest, indent=1)
    if (work / "text_cache.npz").is_file():
        (work / "text_cache.npz").unlink()
    if final.exists():
        old = out_root / f".{final.name}.old-{os.getpid()}"
        os.replace(final, old)
        os.replace(work, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(work, final)
    if progress:
        print(summary_table(manifest, cfg.env.success_distance))
    return final


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_config_arguments(ap, default=None)
    ap.add_argument("--out", default="data", help="parent folder of data/NAME")
    ap.add_argument("--workers", type=int, default=None,
                    help="house-building processes (default: 1 for up to 12 houses, else min(2, CPU cores))")
    ap.add_argument("--force", action="store_true", help="rebuild even if data/NAME is up to date")
    args = ap.parse_args(argv)
    cfg = get_config(args.config, args.set)
    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {args.workers}")
    check_output_dir(args.out)
    build(cfg, args.out, args.workers, args.force)
    return 0


if __name__ == "__main__":
    sys.exit(cli_main(main))
