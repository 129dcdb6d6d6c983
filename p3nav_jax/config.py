"""Model and optimiser configuration (frozen dataclasses). Presets live in `experiments.configs`."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class ModelConfig:
    """Sizes of the P3Nav network. Module switches serve the paper's ablations (Tables 4-7)."""
    d_model: int = 256
    n_heads: int = 8
    dropout: float = 0.1
    # BEV grid (paper: 15 x 15 cells of 0.5 m; 11 and 21 selectable)
    bev_size: int = 15
    bev_cell: float = 0.5
    # --- perception / prediction trunk (p3nav_jax.perception). The paper gives no sizes for these
    # modules; defaults follow the references it builds on (Deformable DETR, BEVFormer, LSS, BridgeGap).
    # Camera model shared with the renderer (p3nav_jax may not import envs_mjx): pinhole, square pixels.
    hfov_deg: float = 90.0
    depth_type: Literal["z", "range"] = "z"      # z: distance along the optical axis (Habitat); range: along the ray
    depth_norm_max: float = 10.0                 # backbone input depth / this (R2R-CE normalises [0, 10] m)
    # View backbone: one stride-2 stage per width (feature stride 2 ** len), `backbone_blocks` 3x3 convs each
    backbone_widths: tuple[int, ...] = (64, 128, 256)
    backbone_blocks: int = 2
    # How convolutions compute (p3nav_jax.layers.CONV_IMPLS; the same function, different speed): im2col matmuls,
    # or XLA's convolution ops (slow kernel gradients on the CPU, see layers.py)
    conv_impl: Literal["im2col", "lax"] = "im2col"
    # Mixed precision (p3nav_jax.layers.cast_kernels): the dtype of matmuls, convolutions and attention products
    # (float32 accumulation); parameters, optimiser state, norms, softmax and losses stay float32
    compute_dtype: Literal["float32", "bfloat16"] = "float32"
    # LSS depth bins: uniform over [depth_min, depth_max) metres. Frustum points sit at bin centres; keep those
    # off the BEV cell edges (odd multiples of bev_cell / 2), as 0.125 + 0.25 k here and 0.1875 + 0.375 k in tiny.
    depth_bins: int = 32
    depth_min: float = 0.0
    depth_max: float = 8.0
    # Deformable attention / transformer sizes (Deformable DETR: 4 points, FFN 1024)
    deform_points: int = 4
    ffn_dim: int = 1024
    bev_layers: int = 3                          # L_b
    # Object decoder (BEVFormer-style detection head and loss)
    num_object_queries: int = 100                # N_o
    num_object_classes: int = 28                 # len(envs_mjx.scene_types.OBJECT_CLASSES)
    object_layers: int = 3
    focal_alpha: float = 0.25
    focal_gamma: float = 2.0
    obj_cls_weight: float = 2.0                  # focal loss weight and matching cost weight
    obj_box_weight: float = 0.25                 # L1 loss weight and matching cost weight
    # Map decoder
    map_layers: int = 2
    map_latent_dim: int = 384                    # C_m (MiniLM sentence embedding)
    map_down_convs: int = 2                      # stride-2 convs M -> m
    # Waypoint decoder and decoding
    waypoint_layers: int = 2                     # L_w
    waypoint_upsample: int = 4                   # heatmap = bev_size * this per side (power of 2)
    waypoint_head_hidden: int = 64
    num_waypoints: int = 5                       # P (BridgeGap keeps 5 peaks)
    waypoint_sigma: float = 0.25                 # metres, Gaussian of the target heatmap
    waypoint_nms_radius: float = 1.0             # metres, greedy NMS suppression radius
    waypoint_peak_threshold: float = -1e9        # BridgeGap keeps P peaks whatever their score
    waypoint_depth_filter: bool = True
    waypoint_depth_reduce: Literal["max", "median"] = "max"
    waypoint_depth_margin: float = 0.0           # metres beyond the observed depth still accepted
    external_waypoints: bool = False             # take candidates from Observation.ext_waypoints
    # Scene decoder
    num_scene_queries: int = 8                   # N_s > P
    scene_layers: int = 2
    scene_match_max_dist: float = 100.0          # metres; predicted-GT waypoint pairs farther are unmatched
    # Module switches (ablations): a switched-off module keeps its params, outputs zeros, loss 0
    use_object_decoder: bool = True
    use_map_decoder: bool = True
    use_waypoint_decoder: bool = True
    use_scene_decoder: bool = True
    # Intermediate loss weights (total = sum of weight * loss)
    loss_w_depth: float = 1.0
    loss_w_object: float = 1.0
    loss_w_map: float = 1.0
    loss_w_waypoint: float = 1.0
    loss_w_scene: float = 1.0
    # Instruction encoder (p3nav_jax.text): pretrained all-MiniLM-L6-v2, or a random BERT of the text_* sizes
    # over the same WordPiece vocabulary (tiny preset, for speed). The defaults are MiniLM's own sizes.
    text_encoder: Literal["minilm", "random"] = "minilm"
    text_hidden: int = 384
    text_layers: int = 6
    text_heads: int = 12
    text_intermediate: int = 1536
    text_max_positions: int = 512
    # --- planner, graph memory, pretraining heads (p3nav_jax.planner*, fusion, graph_memory, pretrain_heads).
    # The paper gives no sizes; layer counts follow DUET / BEVBert (4 global cross-modal layers) where they exist.
    isg_layers: int = 2                          # multi-attention layers over [O, M, W]
    isg_text_layers: int = 1                     # cross-attention to T after them
    pfe_layers: int = 2                          # graph layers over G_f
    gmc_layers: int = 4                          # graph layers over G_g (DUET / BEVBert global encoder: 4)
    planner_max_steps: int = 50                  # rows of the step embedding table (step ids clipped)
    graph_max_nodes: int = 100                   # N_max graph slots, STOP token included
    graph_merge_radius: float = 0.5              # metres (BEVBert / ETPNav merge rule)
    graph_max_dist: float = 30.0                 # DUET MAX_DIST: distance features and biases use dist / this
    graph_overflow: Literal["replace", "drop"] = "replace"   # when full: evict the farthest ghost, or drop
    modular: bool = False                        # the "modular vs end-to-end" ablation (planner.planner_inputs)
    mlm_prob: float = 0.15
    sap_w_global: float = 1.0
    sap_w_local: float = 1.0
    sap_w_fused: float = 1.0


@dataclass(frozen=True)
class PredictorConfig:
    """A BridgeGap-style waypoint predictor (`p3nav_jax.waypoint_predictor`): its own small network over the RGB-D
    panorama, trained on the waypoint heatmap targets (`experiments.train_waypoints`) and frozen, the candidate
    source of the rows without the waypoint decoder (train.waypoint_predictor)."""
    widths: tuple[int, ...] = (16, 32, 64)   # per-view convolutions (3x3, stride 2, ReLU) before global pooling
    dim: int = 128                           # view token width
    layers: int = 2                          # transformer encoder layers across the K view tokens (BridgeGap: 2)
    heads: int = 4
    ffn_dim: int = 256
    head_hidden: int = 512                   # MLP from the K flattened tokens to the heatmap
    iters: int = 2000                        # training iterations
    batch: int = 8                           # poses per iteration
    lr: float = 1e-3
    seconds: float = 0.0                     # wall-time budget of the training (0: none)


@dataclass(frozen=True)
class OptimConfig:
    """AdamW with warm-up + decay and global-norm clipping."""
    lr: float = 1e-4
    b1: float = 0.9
    b2: float = 0.98                    # BEVBert pretraining betas (docs/reference.md)
    eps: float = 1e-8
    weight_decay: float = 0.01
    clip_norm: float = 5.0
    warmup_steps: int = 1000
    total_steps: int = 100_000
    schedule: Literal["cosine", "linear", "constant"] = "cosine"
    end_lr_ratio: float = 0.0
