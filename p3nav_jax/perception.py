"""Perception and prediction trunk of P3Nav: observation -> B, O, M, m, W, heatmap, candidates, S_hat, and the
intermediate losses (paper Sec. 3.1-3.2).

    rgb, depth --backbone--> context, depth logits --LSS splat--> BEV --deformable encoder--> B
    B --object decoder--> O, class logits, boxes          B --map decoder--> M, m
    [B, O, M] --waypoint decoder--> W, heatmap --NMS + depth filter--> candidates (or external ones)
    M + candidates --scene decoder--> S_hat, future latents

Frames and cell indexing: see `geometry` (agent frame x forward, y left; BEV row 0 farthest forward, column 0 farthest
left, agent in the centre cell). Box parameterisation: see `object_decoder`.

Switches (`ModelConfig.use_*_decoder`): a switched-off module keeps its parameters (same tree and shapes) but is
not run; its outputs are zeros and its losses 0, so the gradients into it are exactly zero. Downstream modules
then see zeros in its place. Without the waypoint decoder, candidates come from the external input when
`external_waypoints` is set, else there are none (mask all False). `external_waypoints` with the decoder on keeps
the heatmap (and its loss) but hands the external candidates to the scene decoder and the planner, which is also
how the scene decoder can be trained on ground-truth waypoints.

Everything is batched with a leading B, jittable, and vmappable (a vmapped call sees B as an inner batch).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .backbone import backbone, backbone_init
from .bev_encoder import bev_encoder, bev_encoder_init
from .config import ModelConfig
from .layers import Params, init_program, split_key
from .lss import depth_loss, depth_targets, splat
from .map_decoder import map_decoder, map_decoder_init, map_loss
from .object_decoder import detection_loss, object_decoder, object_decoder_init
from .observation import Observation
from .scene_decoder import check_scene_sizes, scene_decoder, scene_decoder_init, scene_loss
from .waypoint_decoder import decode_waypoints, heatmap_grid, heatmap_loss, waypoint_decoder, waypoint_decoder_init


class Features(NamedTuple):
    """Everything the losses and the planner read. S = bev_size, C = d_model, Hh = S * waypoint_upsample."""
    bev: jax.Array            # B (B, S*S, C)
    obj: jax.Array            # O (B, N_o, C)
    obj_logits: jax.Array     # (B, N_o, num_object_classes)
    obj_boxes: jax.Array      # (B, N_o, 7) (cx, cy, w, l, sin, cos, h)
    map: jax.Array            # M (B, S*S, C)
    map_latent: jax.Array     # m (B, C_m)
    wp: jax.Array             # W (B, S*S, C)
    heatmap: jax.Array        # (B, Hh, Hh)
    cand_pos: jax.Array       # (B, P, 2) agent-frame metres
    cand_score: jax.Array     # (B, P) heatmap value at the peak (0 for external candidates)
    cand_mask: jax.Array      # (B, P) bool
    scene: jax.Array          # S_hat (B, P, C), zero rows for invalid candidates
    scene_latent: jax.Array   # (B, P, C_m)
    depth_logits: jax.Array   # (B, K, h, w, D)
    depth_bin: jax.Array      # (B, K, h, w) int32 target bin from the depth sensor
    depth_valid: jax.Array    # (B, K, h, w) bool


class Targets(NamedTuple):
    """Supervision of the intermediate modules (built by the data pipeline; pad + mask).

    obj_cls (B, Ng) int index into OBJECT_CLASSES; obj_box (B, Ng, 7) (cx, cy, w, l, sin yaw, cos yaw, h) in the
    agent frame, metres; obj_mask (B, Ng) bool; map_latent (B, C_m) map semantics at the current pose;
    wp_heatmap (B, Hh, Hh) (`waypoint_decoder.heatmap_target`); wp_pos (B, Pg, 2) agent-frame metres and
    wp_mask (B, Pg) bool, the GT waypoints; future_latent (B, Pg, C_m) map semantics at each GT waypoint.
    """
    obj_cls: jax.Array
    obj_box: jax.Array
    obj_mask: jax.Array
    map_latent: jax.Array
    wp_heatmap: jax.Array
    wp_pos: jax.Array
    wp_mask: jax.Array
    future_latent: jax.Array


@init_program
def perception_init(key, cfg: ModelConfig) -> Params:
    """{'backbone', 'bev_encoder', 'object_decoder', 'map_decoder', 'waypoint_decoder', 'scene_decoder'}, all present
    whatever the switches."""
    check_scene_sizes(cfg)
    k = jax.random.split(key, 6)
    return {"backbone": backbone_init(k[0], cfg), "bev_encoder": bev_encoder_init(k[1], cfg),
            "object_decoder": object_decoder_init(k[2], cfg), "map_decoder": map_decoder_init(k[3], cfg),
            "waypoint_decoder": waypoint_decoder_init(k[4], cfg), "scene_decoder": scene_decoder_init(k[5], cfg)}


def _external_candidates(obs: Observation, b: int, cfg: ModelConfig) -> tuple[jax.Array, jax.Array]:
    pos, mask = getattr(obs, "ext_waypoints", None), getattr(obs, "ext_waypoint_mask", None)
    p = cfg.num_waypoints
    if pos is None or mask is None or pos.shape != (b, p, 2) or mask.shape != (b, p):
        raise ValueError(f"cfg.external_waypoints needs obs.ext_waypoints (B, P, 2) = {(b, p, 2)} and "
                         f"obs.ext_waypoint_mask (B, P), got {None if pos is None else pos.shape}, "
                         f"{None if mask is None else mask.shape}")
    return jax.lax.stop_gradient(pos.astype(jnp.float32)), mask.astype(bool)


def perceive_and_predict(params: Params, obs: Observation, cfg: ModelConfig, *, key=None,
                         train: bool = False) -> Features:
    """Run the trunk on one batch of observations (`observation.Observation`; its pose is not read). `key` is
    needed when train and dropout > 0."""
    if train and cfg.dropout > 0 and key is None:
        raise ValueError("key must be a jax.random key when train=True and cfg.dropout > 0")
    rgb, depth = obs.rgb, obs.depth
    if depth.ndim != 4:
        raise ValueError(f"obs.depth must be (B, K, H, W), got {depth.shape}")
    b, _, hi, wi = depth.shape
    ks = split_key(key if train else None, 6)
    c, s2, p = cfg.d_model, cfg.bev_size ** 2, cfg.num_waypoints

    context, depth_logits = backbone(params["backbone"], rgb, depth, cfg)
    feat_hw = depth_logits.shape[2:4]
    bins, valid = depth_targets(depth, cfg, feat_hw)
    bev = bev_encoder(params["bev_encoder"], splat(depth_logits, context, cfg, (hi, wi)), cfg, key=ks[0], train=train)

    n_o = cfg.num_object_queries
    if cfg.use_object_decoder:
        obj, logits, boxes, _ = object_decoder(params["object_decoder"], bev, cfg, key=ks[1], train=train)
    else:
        obj, logits = jnp.zeros((b, n_o, c)), jnp.zeros((b, n_o, cfg.num_object_classes))
        boxes = jnp.zeros((b, n_o, 7))

    if cfg.use_map_decoder:
        mapf, m = map_decoder(params["map_decoder"], bev, cfg, key=ks[2], train=train)
    else:
        mapf, m = jnp.zeros((b, s2, c)), jnp.zeros((b, cfg.map_latent_dim))

    hh, _ = heatmap_grid(cfg)
    if cfg.use_waypoint_decoder:
        wp, heatmap = waypoint_decoder(params["waypoint_decoder"], bev, obj, mapf, cfg, key=ks[3], train=train)
        cand_pos, cand_score, cand_mask = decode_waypoints(heatmap, depth, cfg, getattr(obs, "occupancy", None))
    else:
        wp, heatmap = jnp.zeros((b, s2, c)), jnp.zeros((b, hh, hh))
        cand_pos, cand_score, cand_mask = jnp.zeros((b, p, 2)), jnp.zeros((b, p)), jnp.zeros((b, p), bool)
    if cfg.external_waypoints:
        cand_pos, cand_mask = _external_candidates(obs, b, cfg)
        cand_score = jnp.zeros((b, p))
    elif getattr(obs, "ext_select", None) is not None:
        # per row: a discrete simulator's candidates (the graph's neighbours) instead of the predicted ones
        ext_pos, ext_mask = _external_candidates(obs, b, cfg)
        sel = jnp.asarray(obs.ext_select, bool).reshape(b, 1)
        cand_pos = jnp.where(sel[..., None], ext_pos, cand_pos)
        cand_mask = jnp.where(sel, ext_mask, cand_mask)
        cand_score = jnp.where(sel, 0.0, cand_score)

    if cfg.use_scene_decoder:
        scene, scene_latent = scene_decoder(params["scene_decoder"], mapf, cand_pos, cand_mask, cfg, key=ks[4],
                                            train=train)
    else:
        scene, scene_latent = jnp.zeros((b, p, c)), jnp.zeros((b, p, cfg.map_latent_dim))

    return Features(bev=bev, obj=obj, obj_logits=logits, obj_boxes=boxes, map=mapf, map_latent=m, wp=wp,
                    heatmap=heatmap, cand_pos=cand_pos, cand_score=cand_score, cand_mask=cand_mask, scene=scene,
                    scene_latent=scene_latent, depth_logits=depth_logits, depth_bin=bins, depth_valid=valid)


def intermediate_losses(features: Features, targets: Targets, cfg: ModelConfig) -> dict:
    """Scalar losses {'depth', 'obj_cls', 'obj_box', 'map', 'waypoint', 'scene', 'total'}; a switched-off module's
    losses are 0. total = loss_w_depth * depth + loss_w_object * (obj_cls + obj_box) + loss_w_map * map
    + loss_w_waypoint * waypoint + loss_w_scene * scene. obj_cls / obj_box already carry the BEVFormer weights."""
    f, t = features, targets
    zero = jnp.zeros(())
    out = {"depth": depth_loss(f.depth_logits, f.depth_bin, f.depth_valid)}
    if cfg.use_object_decoder:
        det = detection_loss(f.obj_logits, f.obj_boxes, t.obj_cls, t.obj_box, t.obj_mask, cfg)
        out["obj_cls"], out["obj_box"] = det["obj_cls"], det["obj_box"]
    else:
        out["obj_cls"] = out["obj_box"] = zero
    out["map"] = map_loss(f.map_latent, t.map_latent) if cfg.use_map_decoder else zero
    out["waypoint"] = heatmap_loss(f.heatmap, t.wp_heatmap) if cfg.use_waypoint_decoder else zero
    if cfg.use_scene_decoder:
        out["scene"] = scene_loss(f.scene_latent, f.cand_pos, f.cand_mask, t.wp_pos, t.wp_mask, t.future_latent, cfg)
    else:
        out["scene"] = zero
    out["total"] = (cfg.loss_w_depth * out["depth"] + cfg.loss_w_object * (out["obj_cls"] + out["obj_box"])
                    + cfg.loss_w_map * out["map"] + cfg.loss_w_waypoint * out["waypoint"]
                    + cfg.loss_w_scene * out["scene"])
    return out
