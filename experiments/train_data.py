"""Training data on the device: one split of one family as stacked arrays, and a jittable mini-batch gather.

Everything a training step reads lives in one `TrainData` pytree (replicated on every device), so a step is a
pure function of (train state, data): the mini-batch indices come from the state's PRNG key, the environment
arrays of those episodes are gathered inside jit, nothing crosses the host per step.

Memory: the MJX model fields, geom labels and target tables are stored once per house; geodesic distance
fields once per distinct goal set (the instructions of one path share it); the rest per episode.

Host side (`load_train_data`): reads `data/NAME` (`envs_mjx.dataset`), rebuilds each house's Scene and
navigation graph, computes the goal fields (`navgraph.distance_fields`; a SynREVERIE episode's field is the
minimum over its success viewpoints, so the expert heads for the nearest place the target is visible from)
and tokenises the instruction texts with the model's WordPiece tokenizer (`p3nav_jax.text.tokenize`; the
VLN-CE vocabulary ids of the files are for other readers).
"""
from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx import dataset as ds
from envs_mjx import episodes_io as eio
from envs_mjx.env import EpisodeArrays, NavEnv
from envs_mjx.navgraph import distance_fields
from envs_mjx.targets import HouseTables

__all__ = ["TrainData", "EpisodeExtras", "load_train_data", "episode_batch", "data_dir", "num_episodes",
           "text_length", "env_config"]


class TrainData(NamedTuple):
    """H houses, G goal fields, E episodes; Lp reference-path points; L instruction tokens.

    house_model: dict of (H, ngeom, ...) MJX model fields (`mjcf.SCENE_FIELDS`); adjacency (H, V, V) bool navigation
    graph edges (viewpoints: tables.vp_xy / vp_mask); geom_class, geom_object (H, ngeom);
    geom_bounds (H, ngeom, 2, 3); fields (G, Hg, Wg) geodesic metres (inf blocked / padding), field_origin (G, 2),
    field_resolution (G,); ep_house, ep_field (E,) int32; start (E, 3) (x, y, yaw); goal (E, 2); geodesic (E,);
    ref_path (E, Lp, 2) + ref_mask (E, Lp); tokens, tok_mask (E, L) int32 WordPiece ids / 1 on real tokens;
    target_object (E,) int32 object index of the house (SynREVERIE; -1 otherwise); tables: stacked target tables
    (row = house)."""
    house_model: dict
    adjacency: jax.Array
    geom_class: jax.Array
    geom_object: jax.Array
    geom_bounds: jax.Array
    fields: jax.Array
    field_origin: jax.Array
    field_resolution: jax.Array
    ep_house: jax.Array
    ep_field: jax.Array
    start: jax.Array
    goal: jax.Array
    geodesic: jax.Array
    ref_path: jax.Array
    ref_mask: jax.Array
    tokens: jax.Array
    tok_mask: jax.Array
    target_object: jax.Array
    tables: HouseTables


class EpisodeExtras(NamedTuple):
    """Per-episode training inputs beyond the environment's (a mini-batch: leading B)."""
    house: jax.Array          # (B,) row in the tables
    adjacency: jax.Array      # (B, V, V) navigation-graph edges of the episode's house
    ref_path: jax.Array       # (B, Lp, 2)
    ref_mask: jax.Array       # (B, Lp)
    tokens: jax.Array         # (B, L)
    tok_mask: jax.Array       # (B, L)
    target_object: jax.Array  # (B,)
    geodesic: jax.Array       # (B,)


def data_dir(cfg) -> Path:
    from .build_dataset import dataset_dir
    return dataset_dir(cfg)


def env_config(cfg, root=None):
    """cfg.env with its renderer's slot limits resolved: for env.render.slots = 'dataset' (and no explicit
    env.render.slot_limits) the smallest limits that cover every house of the dataset in data/NAME (or root), all
    splits, so the casters skip the slots every house leaves parked; otherwise cfg.env as it is. The compiled
    programs (training, evaluation) build their NavEnv from this."""
    import dataclasses
    render = cfg.env.render
    if render.slots != "dataset" or render.slot_limits:
        return cfg.env
    root = Path(root) if root is not None else data_dir(cfg)
    return dataclasses.replace(cfg.env, render=dataclasses.replace(render, slot_limits=dataset_slot_usage(root)))


_SLOT_USAGE: dict = {}


def dataset_slot_usage(root) -> tuple[int, ...]:
    """Per slot type (envs_mjx.scene_types.SLOT_ORDER) the furthest slot any house of the dataset in root uses
    (`scene_types.slot_usage`, maximised over its houses), cached per manifest version."""
    from envs_mjx.scene_types import slot_usage
    manifest = Path(root) / ds.MANIFEST
    if not manifest.is_file():
        raise FileNotFoundError(f"{manifest}: env.render.slots = 'dataset' needs the dataset built first "
                                f"(python -m experiments.build_dataset)")
    key = (str(Path(root).resolve()), manifest.stat().st_mtime_ns)
    if key not in _SLOT_USAGE:
        seeds = sorted({int(s) for v in ds.load_manifest(root)["house_seeds"].values() for s in v})
        limits = np.zeros(4, int)
        for s in seeds:
            with np.load(Path(root) / "houses" / f"{ds.house_stem(s)}.npz") as z:
                limits = np.maximum(limits, slot_usage(z["geom_type"], z["geom_mask"]))
        _SLOT_USAGE[key] = tuple(int(n) for n in limits)
    return _SLOT_USAGE[key]


def num_episodes(data: TrainData) -> int:
    return int(data.ep_house.shape[0])


def text_length(cfg, tokenizer, texts: list[str]) -> int:
    """Static instruction length: train.max_text_len, or (0) the longest tokenised instruction rounded up to a
    multiple of 8, capped at model.text_max_positions."""
    from p3nav_jax import text as text_lib
    if cfg.train.max_text_len > 0:
        return int(cfg.train.max_text_len)
    _, mask = text_lib.tokenize(tokenizer, texts)
    longest = int(np.asarray(mask).sum(1).max())
    return int(min(-(-longest // 8) * 8, cfg.model.text_max_positions))


def _goal_sets(ep) -> list[tuple[float, float]]:
    """World xy of every goal position of an episode (REVERIE: the success viewpoints)."""
    return [tuple(float(v) for v in eio.habitat_to_world(g["position"])[:2]) for g in ep.goals]


def load_train_data(cfg, split: str = "train", family: str | None = None, root=None, *,
                    max_episodes: int = 0) -> TrainData:
    """The episodes of `family` (default cfg.train.family) / `split` in data/NAME as a TrainData (numpy leaves;
    `jax.device_put` them, or `parallel.replicate`). max_episodes > 0 keeps the first ones only."""
    from p3nav_jax import text as text_lib

    family = family or cfg.train.family
    root = Path(root) if root is not None else data_dir(cfg)
    episodes, _, _ = ds.load_split(root, family, split)
    if max_episodes > 0:
        episodes = episodes[:max_episodes]
    if not episodes:
        raise ValueError(f"{root}: family {family!r} split {split!r} has no episodes")
    seeds = sorted({ds.seed_of(ep.scene_id) for ep in episodes})
    rows = {ds.house_stem(s): k for k, s in enumerate(seeds)}
    house_rows = {ep.scene_id: rows[ds.house_stem(ds.seed_of(ep.scene_id))] for ep in episodes}

    env = NavEnv(env_config(cfg, root))
    model_fields, gclass, gobj, gbounds, navs = [], [], [], [], []
    for s in seeds:
        rec = ds.load_house(root, s)
        scene, nav = ds.house_scene(rec, cfg.env.scene), ds.house_navgraph(rec)
        arr = env.episode_arrays(scene, np.zeros(3), np.zeros(2))   # house-level parts only
        model_fields.append(arr.model)
        gclass.append(arr.geom_class)
        gobj.append(arr.geom_object)
        gbounds.append(arr.geom_bounds)
        navs.append(nav)

    # one geodesic field per (house, goal set)
    field_key, fields, forigin, fres, ep_field = {}, [], [], [], []
    for ep in episodes:
        h = house_rows[ep.scene_id]
        goals = _goal_sets(ep)
        key = (h, tuple(goals))
        if key not in field_key:
            nav = navs[h]
            f = distance_fields(nav, np.asarray(goals)).min(0)
            field_key[key] = len(fields)
            fields.append(f)
            forigin.append(np.asarray(nav.origin, np.float32))
            fres.append(np.float32(nav.resolution))
        ep_field.append(field_key[key])
    hg = max(f.shape[0] for f in fields)
    wg = max(f.shape[1] for f in fields)
    fields = np.stack([np.pad(f, ((0, hg - f.shape[0]), (0, wg - f.shape[1])), constant_values=np.inf)
                       for f in fields]).astype(np.float32)

    max_path = max(len(ep.reference_path) for ep in episodes)
    arrays = ds.episode_arrays(episodes, house_rows, max_path, cfg.env.scene.max_viewpoints)
    tok = text_lib.load_tokenizer()
    texts = [ep.instruction_text for ep in episodes]
    ids, mask = text_lib.tokenize(tok, texts, max_len=text_length(cfg, tok, texts))
    tables = ds.load_tables(root, seeds, cfg.data.map_target, cfg.env.scene.max_objects)
    del rows

    stack = lambda xs: np.stack([np.asarray(x) for x in xs])
    return TrainData(
        house_model={k: stack([m[k] for m in model_fields]) for k in model_fields[0]},
        adjacency=_stack_adjacency([n.adjacency for n in navs], tables.vp_xy.shape[1]),
        geom_class=stack(gclass).astype(np.int32), geom_object=stack(gobj).astype(np.int32),
        geom_bounds=stack(gbounds).astype(np.float32), fields=fields, field_origin=np.stack(forigin),
        field_resolution=np.asarray(fres, np.float32), ep_house=arrays["house"].astype(np.int32),
        ep_field=np.asarray(ep_field, np.int32), start=arrays["start"], goal=arrays["goal"],
        geodesic=arrays["geodesic"], ref_path=arrays["ref_path"], ref_mask=arrays["ref_mask"],
        tokens=np.asarray(ids, np.int32), tok_mask=np.asarray(mask, np.int32),
        target_object=arrays["target_object"].astype(np.int32), tables=jax.tree_util.tree_map(np.asarray, tables))


def _stack_adjacency(adjs: list, v: int) -> np.ndarray:
    out = np.zeros((len(adjs), v, v), bool)
    for k, a in enumerate(adjs):
        n = min(len(a), v)
        out[k, :n, :n] = np.asarray(a, bool)[:n, :n]
    return out


def episode_batch(data: TrainData, idx: jax.Array) -> tuple[EpisodeArrays, EpisodeExtras]:
    """Gather episodes `idx` (B,) -> (batched EpisodeArrays for the environment, EpisodeExtras). Jittable."""
    h, f = data.ep_house[idx], data.ep_field[idx]
    take = lambda x: jnp.take(x, h, axis=0)
    episode = EpisodeArrays(model=jax.tree_util.tree_map(take, data.house_model), geom_class=take(data.geom_class),
                            geom_object=take(data.geom_object), geom_bounds=take(data.geom_bounds),
                            start_pose=data.start[idx], goal_xy=data.goal[idx], field=data.fields[f],
                            field_origin=data.field_origin[f], field_resolution=data.field_resolution[f])
    extras = EpisodeExtras(house=h, adjacency=data.adjacency[h], ref_path=data.ref_path[idx],
                           ref_mask=data.ref_mask[idx],
                           tokens=data.tokens[idx], tok_mask=data.tok_mask[idx],
                           target_object=data.target_object[idx], geodesic=data.geodesic[idx])
    return episode, extras
