"""Evaluation data on the host and its batched device form: the families, one episode (`HostEpisode`), the static
padded sizes of a batch (`Sizes`), the stacked batch (`EvalBatch`) and the per-family metric selection."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import numpy as np

from envs_mjx.env import EpisodeArrays

__all__ = ["FAMILIES", "FAMILY_ALIASES", "DISCRETE_FAMILIES", "DISCRETE_NAMES", "is_discrete", "result_family",
           "TABLE_METRICS", "canonical_family", "step_limit",
           "HostEpisode", "Sizes", "round_up", "EvalBatch", "stack_batch", "family_metrics"]

FAMILIES = ("SynR2R-CE", "SynRxR-CE", "SynREVERIE")
FAMILY_ALIASES = {"r2r": "SynR2R-CE", "rxr": "SynRxR-CE", "reverie": "SynREVERIE"}
DISCRETE_FAMILIES = ("SynREVERIE",)
# eval.discrete = 'all' (the appendix's discrete benchmarks): the CE families run on the navigation graph, and their
# results are labelled by these names (discrete R2R / RxR) so that they never mix with the continuous ones
DISCRETE_NAMES = {"SynR2R-CE": "SynR2R", "SynRxR-CE": "SynRxR"}
# metrics each family reports (paper Tables 1 and 2), all as per-episode values
TABLE_METRICS = {"SynR2R-CE": ("ne", "osr", "sr", "spl", "ndtw", "sdtw"),
                 "SynRxR-CE": ("ne", "osr", "sr", "spl", "ndtw", "sdtw"),
                 "SynREVERIE": ("sr", "spl", "rgs", "rgspl")}


def is_discrete(cfg, family: str) -> bool:
    """Whether evaluation runs the family on the navigation graph: SynREVERIE always, the CE families with
    eval.discrete = 'all'."""
    return family in DISCRETE_FAMILIES or getattr(cfg.eval, "discrete", "reverie") == "all"


def result_family(cfg, family: str) -> str:
    """The family's name in the results (tables, files): DISCRETE_NAMES for a CE family run discrete."""
    return DISCRETE_NAMES[family] if family not in DISCRETE_FAMILIES and is_discrete(cfg, family) else family


def canonical_family(family: str) -> str:
    """'r2r' | 'rxr' | 'reverie' or a full name ('SynR2R-CE', ...) -> the full family name."""
    fam = FAMILY_ALIASES.get(str(family).lower(), family)
    if fam not in FAMILIES:
        raise ValueError(f"family = {family!r}: expected one of {sorted(FAMILY_ALIASES)} or {FAMILIES}")
    return fam


# ================================================================================================ host data
@dataclass
class HostEpisode:
    """One evaluation episode on the host (numpy, world frame, z up).

    arrays: the environment's EpisodeArrays (unbatched, numpy); ref_path (n, 2) the dense ground-truth locations
    (nDTW reference); ref_viewpoints (m, 2) the reference path's viewpoints (pictures); expert_path (k, 2) the
    shortest viewpoint path start -> goal; shortest: geodesic start-goal distance l (SPL); viewpoints (V, 2),
    vp_mask (V,), adjacency (V, V) the house's navigation graph; success_vps (V,) REVERIE success viewpoints;
    target_object: REVERIE target id (-1 otherwise); obj_xy (O, 2), obj_mask (O,): object centres by object id;
    house_row: row of the house in the stacked target tables (external waypoints), -1 if none.
    """
    episode_id: str
    family: str
    scene_id: str
    instruction: str
    arrays: EpisodeArrays
    ref_path: np.ndarray
    ref_viewpoints: np.ndarray
    expert_path: np.ndarray
    shortest: float
    viewpoints: np.ndarray
    vp_mask: np.ndarray
    adjacency: np.ndarray
    success_vps: np.ndarray
    target_object: int
    obj_xy: np.ndarray
    obj_mask: np.ndarray
    house_row: int = -1


class Sizes(NamedTuple):
    """Static padded sizes of a batch (one compiled program per distinct Sizes)."""
    field_hw: tuple[int, int]
    ref_len: int
    expert_len: int
    token_len: int
    num_viewpoints: int
    num_objects: int


def round_up(n: int, m: int) -> int:
    return max(m, int(math.ceil(n / m)) * m)


class EvalBatch(NamedTuple):
    """A batch of B episodes (leading axis B on every field); see HostEpisode for the meaning of the fields.
    tokens / token_mask (B, Lt) WordPiece ids (`p3nav_jax.text.tokenize`); valid (B,) False on padding rows."""
    episode: EpisodeArrays
    tokens: jax.Array
    token_mask: jax.Array
    ref_path: jax.Array
    ref_mask: jax.Array
    expert_path: jax.Array
    expert_mask: jax.Array
    shortest: jax.Array
    viewpoints: jax.Array
    vp_mask: jax.Array
    adjacency: jax.Array
    success_vps: jax.Array
    target_object: jax.Array
    obj_xy: jax.Array
    obj_mask: jax.Array
    house: jax.Array
    valid: jax.Array


def _pad_rows(a: np.ndarray, n: int, name: str, eid: str) -> tuple[np.ndarray, np.ndarray]:
    a = np.asarray(a, np.float32).reshape(-1, 2)
    if len(a) > n:
        raise ValueError(f"episode {eid}: {name} has {len(a)} points, more than the batch's {n}")
    out = np.zeros((n, 2), np.float32)
    out[:len(a)] = a
    return out, np.arange(n) < len(a)


def stack_batch(episodes: list[HostEpisode], tokens: np.ndarray, token_mask: np.ndarray, sizes: Sizes,
                batch_size: int) -> EvalBatch:
    """Stack up to batch_size episodes (padded with copies of the first, valid False) into an EvalBatch.
    tokens / token_mask: (len(episodes), sizes.token_len)."""
    n = len(episodes)
    if not 0 < n <= batch_size:
        raise ValueError(f"episodes: expected 1..{batch_size} episodes, got {n}")
    if tokens.shape != (n, sizes.token_len) or token_mask.shape != (n, sizes.token_len):
        raise ValueError(f"tokens, token_mask: expected ({n}, {sizes.token_len}), got {tokens.shape}, "
                         f"{token_mask.shape}")
    idx = list(range(n)) + [0] * (batch_size - n)
    hg, wg = sizes.field_hw
    rows = []
    for k in idx:
        e = episodes[k]
        f = np.asarray(e.arrays.field, np.float32)
        if f.shape[0] > hg or f.shape[1] > wg:
            raise ValueError(f"episode {e.episode_id}: field {f.shape} larger than the batch's {sizes.field_hw}")
        # far rows/columns padded blocked (inf); the origin is kept, so lookups are unchanged (as env.stack_episodes)
        f = np.pad(f, ((0, hg - f.shape[0]), (0, wg - f.shape[1])), constant_values=np.inf)
        ref, ref_m = _pad_rows(e.ref_path, sizes.ref_len, "ref_path", e.episode_id)
        exp, exp_m = _pad_rows(e.expert_path, sizes.expert_len, "expert_path", e.episode_id)
        rows.append(dict(episode=e.arrays._replace(field=f), ref_path=ref, ref_mask=ref_m, expert_path=exp,
                         expert_mask=exp_m, shortest=np.float32(e.shortest),
                         viewpoints=np.asarray(e.viewpoints, np.float32), vp_mask=np.asarray(e.vp_mask, bool),
                         adjacency=np.asarray(e.adjacency, bool), success_vps=np.asarray(e.success_vps, bool),
                         target_object=np.int32(e.target_object), obj_xy=np.asarray(e.obj_xy, np.float32),
                         obj_mask=np.asarray(e.obj_mask, bool), house=np.int32(max(e.house_row, 0))))
    stacked = jax.tree_util.tree_map(lambda *x: np.stack([np.asarray(v) for v in x]), *rows)
    tok = np.asarray(tokens, np.int32)[idx]
    tmask = np.asarray(token_mask, bool)[idx]
    valid = np.arange(batch_size) < n
    return EvalBatch(tokens=tok, token_mask=tmask, valid=valid, **stacked)


def step_limit(cfg, family: str) -> int:
    e = cfg.eval
    return {"SynR2R-CE": e.max_steps_r2r, "SynRxR-CE": e.max_steps_rxr, "SynREVERIE": e.max_steps_reverie}[
        canonical_family(family)]


def family_metrics(family: str, metrics: dict) -> dict:
    """Per-episode metrics (numpy) of one family from a RolloutOutput's metrics: CE families report NE, OSR, SR,
    SPL, nDTW, SDTW (+ path length); REVERIE SR and SPL from viewpoint success, RGS, RGSPL (+ path length)."""
    fam = canonical_family(family)
    m = {k: np.asarray(v) for k, v in metrics.items()}
    if fam == "SynREVERIE":
        return {"sr": m["rev_sr"], "spl": m["rev_spl"], "rgs": m["rgs"], "rgspl": m["rgspl"],
                "path_length": m["path_length"]}
    return {k: m[k] for k in ("ne", "osr", "sr", "spl", "ndtw", "sdtw", "path_length")}
