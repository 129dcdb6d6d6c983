"""Object decoder (Deformable DETR decoder over the BEV) and its BEVFormer-style set-prediction loss.

Decoder: N_o learned queries, each an embedding of width 2C split into a positional part and a content part
(Deformable DETR's `query_embed`). Reference point = sigmoid(Linear(query_pos)) in normalised BEV (u, v).
Per layer (post-norm): self-attention over the queries (q = k = v = content + pos, because `attention.mha`
shares its key and value input; DETR keeps pos out of the values), deformable cross-attention to B from the
reference point, FFN. No iterative box refinement and no per-layer auxiliary losses (Deformable DETR's base
variant): the heads read the last layer only.

Box parameterisation, (..., 7): (cx, cy, w, l, sin yaw, cos yaw, h). (cx, cy) centre in the agent frame
(metres, x forward, y left, see `geometry`), l the extent along the object's heading (cos yaw, sin yaw), w across it
(`detection_metrics` convention), h the height, yaw counter-clockwise in the agent frame. The head predicts the
centre as sigmoid(inverse_sigmoid(reference) + delta) in normalised BEV coordinates (Deformable DETR), converted to
metres; sizes as logs; sin and cos unnormalised (BEVFormer). The regression loss works on the encoded box
(cx, cy, log w, log l, sin, cos, log h) (`target_encoding.encode_boxes`), as BEVFormer's `normalize_bbox`.

Loss (docs/reference.md "Detection loss"): per sample, Hungarian matching (the whole batch in one
`matching.masked_assignment_batched` call, padded GT never matched) with cost obj_cls_weight * focal cost +
obj_box_weight * L1 cost of encoded boxes; then sigmoid focal loss (gamma, alpha; weight obj_cls_weight) over all
queries and classes with the matched classes as positives, and L1 (weight obj_box_weight) over matched pairs; both
normalised by the number of valid GT boxes in the batch (at least 1), as BEVFormer's avg_factor = num_total_pos.

Classes: indices into envs_mjx.scene_types.OBJECT_CLASSES (`cfg.num_object_classes` of them), no background class
(sigmoid classification).
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from .blocks import check_bev, query_decoder_layers, query_decoder_layers_init
from .config import ModelConfig
from .geometry import normalized_to_xy
from .layers import Params, dense, dense_init, init_program, mlp, mlp_init
from .matching import masked_assignment_batched
from .target_encoding import LOG_SIZE_MAX, LOG_SIZE_MIN, encode_boxes

def inverse_sigmoid(x: jax.Array, eps: float = 1e-5) -> jax.Array:
    x = jnp.clip(x, 0.0, 1.0)
    return jnp.log(jnp.maximum(x, eps) / jnp.maximum(1.0 - x, eps))


@init_program
def object_decoder_init(key, cfg: ModelConfig) -> Params:
    kq, kr, kl, kc, kb = jax.random.split(key, 5)
    c = cfg.d_model
    layers = query_decoder_layers_init(kl, cfg, cfg.object_layers)
    cls = dense_init(kc, c, cfg.num_object_classes, init="xavier")
    cls["b"] = jnp.full((cfg.num_object_classes,), -math.log((1 - 0.01) / 0.01), jnp.float32)  # focal prior 0.01
    box = mlp_init(kb, (c, c, c, 7))
    box["l2"] = {"w": jnp.zeros_like(box["l2"]["w"]), "b": jnp.zeros((7,))}       # Deformable DETR zero init
    return {"query": jax.random.normal(kq, (cfg.num_object_queries, 2 * c)),
            "ref": dense_init(kr, c, 2, init="xavier"), "layers": layers, "cls_head": cls, "box_head": box}


def decode_boxes(raw: jax.Array, ref: jax.Array, cfg: ModelConfig) -> jax.Array:
    """Head output (..., 7) and reference (..., 2) normalised -> boxes (..., 7) (cx, cy, w, l, sin, cos, h)."""
    uv = jax.nn.sigmoid(inverse_sigmoid(ref) + raw[..., :2])
    xy = normalized_to_xy(uv, cfg.bev_size, cfg.bev_cell)
    size = jnp.exp(jnp.clip(raw[..., 2:4], LOG_SIZE_MIN, LOG_SIZE_MAX))
    h = jnp.exp(jnp.clip(raw[..., 6:7], LOG_SIZE_MIN, LOG_SIZE_MAX))
    return jnp.concatenate([xy, size, raw[..., 4:6], h], -1)


def boxes_to_bev5(boxes: jax.Array) -> jax.Array:
    """(..., 7) -> (..., 5) (cx, cy, w, l, yaw) for `detection_metrics.rotated_iou` / `bev_map_mar`."""
    yaw = jnp.arctan2(boxes[..., 4], boxes[..., 5])
    return jnp.concatenate([boxes[..., :4], yaw[..., None]], -1)


def object_decoder(params: Params, bev: jax.Array, cfg: ModelConfig, *, key=None,
                   train: bool = False) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """B (B, S*S, C) -> (O (B, N_o, C), class logits (B, N_o, num_object_classes), boxes (B, N_o, 7),
    reference points (B, N_o, 2) normalised)."""
    check_bev(bev, cfg)
    b, c = bev.shape[0], cfg.d_model
    pos, tgt = jnp.split(params["query"], 2, -1)
    ref = jnp.broadcast_to(jax.nn.sigmoid(dense(params["ref"], pos)), (b, pos.shape[0], 2))
    x = jnp.broadcast_to(tgt, (b,) + tgt.shape)
    x = query_decoder_layers(params["layers"], x, pos, ref, bev, cfg, cfg.object_layers, key=key, train=train)
    logits = dense(params["cls_head"], x)
    boxes = decode_boxes(mlp(params["box_head"], x), ref, cfg)
    return x, logits, boxes, ref


# ----------------------------------------------------------------------------------------------- loss
def sigmoid_focal_loss(logits: jax.Array, targets: jax.Array, alpha: float, gamma: float) -> jax.Array:
    """Elementwise sigmoid focal loss (mmdet `sigmoid_focal_loss`); targets in {0, 1}, same shape as logits."""
    p = jax.nn.sigmoid(logits)
    ce = jnp.maximum(logits, 0) - logits * targets + jnp.log1p(jnp.exp(-jnp.abs(logits)))
    p_t = p * targets + (1 - p) * (1 - targets)
    a_t = alpha * targets + (1 - alpha) * (1 - targets)
    return a_t * ce * (1 - p_t) ** gamma


def focal_cost(logits: jax.Array, gt_cls: jax.Array, alpha: float, gamma: float, eps: float = 1e-12) -> jax.Array:
    """mmdet FocalLossCost: logits (N, C), gt_cls (M,) -> (N, M) = pos_cost - neg_cost at the GT class."""
    p = jax.nn.sigmoid(logits)
    neg = -jnp.log(1 - p + eps) * (1 - alpha) * p ** gamma
    pos = -jnp.log(p + eps) * alpha * (1 - p) ** gamma
    return (pos - neg)[:, gt_cls]


def match_cost(logits: jax.Array, boxes: jax.Array, gt_cls: jax.Array, gt_box: jax.Array,
               cfg: ModelConfig) -> jax.Array:
    """Matching cost of one sample: logits (N, C), boxes (N, 7), gt_cls (M,), gt_box (M, 7) -> (N, M)."""
    l1 = jnp.abs(encode_boxes(boxes)[:, None, :] - encode_boxes(gt_box)[None, :, :]).sum(-1)
    return cfg.obj_cls_weight * focal_cost(logits, gt_cls, cfg.focal_alpha, cfg.focal_gamma) + cfg.obj_box_weight * l1


def match_objects(logits: jax.Array, boxes: jax.Array, gt_cls: jax.Array, gt_box: jax.Array, gt_mask: jax.Array,
                  cfg: ModelConfig) -> jax.Array:
    """Hungarian matching of a batch in one solver call: logits (B, N, C), boxes (B, N, 7), gt_cls (B, M),
    gt_box (B, M, 7), gt_mask (B, M) -> (B, N) int32 GT index per query, -1 for unmatched queries. No gradient
    flows through the matching."""
    logits, boxes = jax.lax.stop_gradient(logits), jax.lax.stop_gradient(boxes)
    cost = jax.vmap(lambda *a: match_cost(*a, cfg))(logits, boxes, gt_cls, gt_box)              # (B, N, M)
    return masked_assignment_batched(cost, jnp.ones(logits.shape[:2], bool), gt_mask.astype(bool))


def detection_loss(logits: jax.Array, boxes: jax.Array, gt_cls: jax.Array, gt_box: jax.Array, gt_mask: jax.Array,
                   cfg: ModelConfig) -> dict:
    """BEVFormer detection loss over a batch.

    logits (B, N, C), boxes (B, N, 7) decoded; gt_cls (B, M) int, gt_box (B, M, 7), gt_mask (B, M) bool.
    Returns {'obj_cls': weighted focal loss, 'obj_box': weighted L1, 'assign': (B, N) matched GT index or -1}.
    """
    if logits.ndim != 3 or boxes.shape != logits.shape[:2] + (7,):
        raise ValueError(f"logits must be (B, N, C) and boxes (B, N, 7), got {logits.shape}, {boxes.shape}")
    bsz, m = logits.shape[0], gt_cls.shape[-1]
    if gt_cls.shape != (bsz, m) or gt_box.shape != (bsz, m, 7) or gt_mask.shape != (bsz, m):
        raise ValueError(f"obj_cls must be (B, Ng), obj_box (B, Ng, 7), obj_mask (B, Ng) with B={logits.shape[0]}, "
                         f"got {gt_cls.shape}, {gt_box.shape}, {gt_mask.shape}")
    gt_mask = gt_mask.astype(bool)
    gt_cls = jnp.clip(gt_cls.astype(jnp.int32), 0, logits.shape[-1] - 1)
    assign = match_objects(logits, boxes, gt_cls, gt_box, gt_mask, cfg)
    matched = assign >= 0                                                    # (B, N)
    idx = jnp.maximum(assign, 0)
    tgt_cls = jnp.take_along_axis(gt_cls, idx, 1)                            # (B, N)
    tgt_box = jnp.take_along_axis(gt_box, idx[..., None], 1)                 # (B, N, 7)
    onehot = jax.nn.one_hot(tgt_cls, logits.shape[-1]) * matched[..., None]
    num_gt = jnp.maximum(gt_mask.sum(), 1).astype(logits.dtype)
    focal = sigmoid_focal_loss(logits, onehot, cfg.focal_alpha, cfg.focal_gamma).sum() / num_gt
    l1 = jnp.abs(encode_boxes(boxes) - encode_boxes(tgt_box)).sum(-1)
    l1 = jnp.where(matched, l1, 0.0).sum() / num_gt
    return {"obj_cls": cfg.obj_cls_weight * focal, "obj_box": cfg.obj_box_weight * l1, "assign": assign}
