"""Intermediate-module metrics of the evaluation (the paper's Figure 3): BEV objects, waypoints, map semantics.

Per planning step of the model policy, inside the compiled rollout (`step_quantities`, jittable, batched), at the
pose where the model perceives (the decision pose, world x, y, yaw):

- ground truth: the training targets of the intermediate losses at that pose (`envs_mjx.targets`), so the metrics
  measure what the modules were trained to predict:
  * objects: every scene object whose centre lies in the BEV extent, nearest first, up to data.max_target_objects
    (`object_targets`), class index into OBJECT_CLASSES, box (cx, cy, w, l, yaw) in the agent frame;
  * waypoints: the navigable viewpoints between data.waypoint_min_distance and data.waypoint_radius reachable in
    a straight line (`waypoint_targets`);
  * map semantics: the data.map_target latent of the nearest pose of the house's pose grid (`map_latent_at`);
- predictions: the object decoder's boxes (every query, score = its largest class probability, class = argmax),
  the candidates the planner receives (`Features.cand_pos` / `cand_mask`: NMS + depth filter, or the external
  candidates), and the map decoder's latent;
- per step: cosine similarity of the map latents (NaN when either is zero); BridgeGap's Chamfer and Hausdorff
  distances and open counts of the candidates (`p3nav_jax.metrics.waypoint_metrics`), a candidate being open when
  the straight segment from the agent to it crosses free cells only (`targets.segment_free`, the same test that
  builds the heatmap target's open-space mask).

On the host (`gather`, `summarise`), over every active model step of a family's episodes: mAP and mAR at IoU 0.5
(`p3nav_jax.detection_metrics.bev_map_mar`, each step an image), %Open pooled over candidates (BridgeGap),
Chamfer and Hausdorff means over the steps where both sets are non-empty, the mean cosine similarity. A module
the config switches off gets NaN ('–' in the table).
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx import targets as T
from p3nav_jax import detection_metrics as DM
from p3nav_jax import metrics as MT

__all__ = ["step_quantities", "gather", "summarise", "KEYS", "SUMMARY_KEYS"]

# per-step keys whose values are scalars per episode (the rest are the arrays they come from)
KEYS = ("map_cos", "chamfer", "hausdorff", "num_open", "num_pred")
SUMMARY_KEYS = ("det_map", "det_mar", "wp_open", "wp_chamfer", "wp_hausdorff", "map_cos", "module_steps")


def _box5(box7):
    """(..., 7) (cx, cy, w, l, sin, cos, h) -> (..., 5) (cx, cy, w, l, yaw)."""
    return jnp.concatenate([box7[..., :4], jnp.arctan2(box7[..., 4], box7[..., 5])[..., None]], -1)


def _cosine(a, b):
    na, nb = jnp.linalg.norm(a, axis=-1), jnp.linalg.norm(b, axis=-1)
    ok = (na > 0) & (nb > 0)
    return jnp.where(ok, jnp.sum(a * b, -1) / jnp.where(ok, na * nb, 1.0), jnp.nan)


def step_quantities(cfg, feats, tables: T.HouseTables, house, pose) -> dict:
    """Per-step module quantities of a batch: feats a `p3nav_jax.perception.Features` (B, ...), house (B,) rows of
    tables, pose (B, 3) world decision poses -> dict of (B, ...): det_box (N_o, 5), det_score (N_o,), det_cls (N_o,)
    int32; gt_box (Ng, 5), gt_cls (Ng,) int32, gt_mask (Ng,); wp_pred (P, 2), wp_pred_mask, wp_open (P,);
    wp_gt (Pg, 2), wp_gt_mask (Pg,) agent frame; map_pred, map_gt (C_m,); map_cos, chamfer, hausdorff, num_open,
    num_pred () (see the module docstring); valid () True (the other policies fill zeros)."""
    spec = T.target_spec(cfg.model, cfg.data, cfg.env.scene)
    reach = spec.extent / math.sqrt(2.0) + spec.heatmap_cell       # any point of the BEV square (open_space_mask's)

    def one(h, p, cand, cmask):
        cls, box, omask = T.object_targets(tables, h, p, spec)
        wp, wmask = T.waypoint_targets(tables, h, p, spec)
        c, s = jnp.cos(p[2]), jnp.sin(p[2])
        world = p[:2] + jnp.stack([c * cand[:, 0] - s * cand[:, 1], s * cand[:, 0] + c * cand[:, 1]], -1)
        open_ = T.segment_free(tables, h, p[:2], world, spec, reach) & cmask
        return cls, _box5(box), omask, wp, wmask, open_, T.map_latent_at(tables, h, p[:2], p[2], spec)

    pose = pose.astype(jnp.float32)
    cls, box, omask, wp, wmask, open_, map_gt = jax.vmap(one)(house, pose, feats.cand_pos, feats.cand_mask)
    wm = MT.waypoint_metrics_batch(feats.cand_pos, feats.cand_mask, wp, wmask, open_)
    probs = jax.nn.sigmoid(feats.obj_logits)                        # BEVFormer: sigmoid classes, no background
    out = {"det_box": _box5(feats.obj_boxes), "det_score": probs.max(-1),
           "det_cls": jnp.argmax(probs, -1).astype(jnp.int32), "gt_box": box, "gt_cls": cls, "gt_mask": omask,
           "wp_pred": feats.cand_pos, "wp_pred_mask": feats.cand_mask, "wp_open": open_, "wp_gt": wp,
           "wp_gt_mask": wmask, "map_pred": feats.map_latent, "map_gt": map_gt,
           "map_cos": _cosine(feats.map_latent, map_gt), "valid": jnp.ones(house.shape, bool)}
    out.update({k: wm[k] for k in ("chamfer", "hausdorff", "num_open", "num_pred")})
    return out


def gather(batches) -> dict:
    """The active model steps of rollout outputs [(episodes, RolloutOutput as numpy)] -> dict of (S, ...) arrays
    (S steps, in batch, episode, step order); {} when the outputs hold no module quantities."""
    parts = []
    for _, out in batches:
        mod = out.modules
        if not mod:
            continue
        sel = np.asarray(out.trace["active"], bool) & np.asarray(mod["valid"], bool)     # (T, B)
        sel = sel.T                                                                        # episode-major
        parts.append({k: np.swapaxes(np.asarray(v), 0, 1)[sel] for k, v in mod.items()})
    if not parts:
        return {}
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def summarise(steps: dict, model_cfg) -> dict:
    """Figure 3's numbers from gathered steps: det_map, det_mar (IoU 0.5), wp_open (pooled fraction), wp_chamfer,
    wp_hausdorff (metres), map_cos, module_steps (S); NaN for modules model_cfg switches off or with no data."""
    n = int(len(steps.get("valid", ())))
    out = {k: float("nan") for k in SUMMARY_KEYS}
    out["module_steps"] = n
    if n == 0:
        return out
    if model_cfg.use_object_decoder and steps["gt_mask"].any():
        det = DM.bev_map_mar(steps["det_box"], steps["det_score"], steps["det_cls"],
                             np.ones(steps["det_score"].shape, bool), steps["gt_box"], steps["gt_cls"],
                             steps["gt_mask"], num_classes=int(model_cfg.num_object_classes), iou_threshold=0.5)
        out["det_map"], out["det_mar"] = det["map"], det["mar"]
    if model_cfg.use_waypoint_decoder or model_cfg.external_waypoints:
        wp = MT.aggregate({k: steps[k] for k in ("chamfer", "hausdorff", "num_open", "num_pred")})
        out["wp_open"], out["wp_chamfer"], out["wp_hausdorff"] = wp["pct_open"], wp["chamfer"], wp["hausdorff"]
    if model_cfg.use_map_decoder:
        cos = np.asarray(steps["map_cos"], np.float64)
        out["map_cos"] = float(np.nanmean(cos)) if np.isfinite(cos).any() else float("nan")
    return out
