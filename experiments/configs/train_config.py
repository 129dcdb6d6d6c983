"""Training configuration (the `train` section of `Config`): pretraining, fine-tuning, logging, checkpoints.

Defaults are the paper's values (Sec. 4.1, "Training Details"): pretraining 200k iterations at batch 12 with
AdamW at lr 1e-4 (`optim.lr`), only the two perception modules for the first 5k iterations, then MLM / SAP
(+ OG for SynREVERIE), one task sampled per mini-batch; fine-tuning 50k iterations at batch 8 and lr 1e-5 with
alternating teacher forcing (weight 0.2) and student forcing (weight 1.0), BEVBert / DUET's DAgger scheme
(docs/reference.md), only the planner trained.

The learning-rate schedule of each phase is `optim`'s (warm-up, shape, end ratio, betas, clipping) over that
phase's own number of iterations: `optim.total_steps` is not read by the trainer, the phase lengths below are.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class TrainConfig:
    family: Literal["SynR2R-CE", "SynRxR-CE", "SynREVERIE"] = "SynR2R-CE"
    data_root: str = "data"              # the dataset lives in {data_root}/{config name}
    # a trained waypoint predictor (experiments.train_waypoints: its checkpoint file or folder), the frozen candidate
    # source of model.external_waypoints configs (the Base / w/o Waypoint Decoder rows) in place of the dataset's
    # ground-truth waypoints; "" keeps those ("oracle waypoints"). Its parameters join the model's as
    # params['waypoint_predictor'], never trained, so the run's checkpoints carry the predictor they were trained with
    waypoint_predictor: str = ""
    # ------------------------------------------------------------------ pretraining
    pretrain_iters: int = 200_000
    pretrain_batch: int = 12
    perception_iters: int = 5_000        # stage 1: only backbone + BEV encoder + object and map decoders learn
    pretrain_max_steps: int = 15         # poses rendered along each ground-truth path (longer paths are cut)
    # Poses off the reference path: each pretraining pose moved by up to pose_jitter_m metres (uniform over the
    # disc, onto a free cell of the inflated occupancy grid reachable from the path pose in a straight line; the
    # path pose itself where none of JITTER_TRIES draws is) and turned by up to heading_jitter_deg, so the waypoint
    # head and the planner see the poses an agent meets when it walks rather than the viewpoints alone. The
    # targets and the expert's SAP labels are those of the moved pose. 0 and 0: the path poses exactly.
    pose_jitter_m: float = 0.0
    heading_jitter_deg: float = 0.0
    max_text_len: int = 0                # WordPiece tokens per instruction; 0: the split's longest (rounded up to a
                                         # multiple of 8, at most model.text_max_positions), as the evaluation does
    # auxiliary-task sampling weights (one task per mini-batch; OG only for SynREVERIE) and loss weights
    task_mlm: float = 1.0
    task_sap: float = 1.0
    task_og: float = 1.0
    w_intermediate: float = 1.0          # on top of the per-module model.loss_w_* weights
    w_mlm: float = 1.0
    w_sap: float = 1.0
    w_og: float = 1.0
    # ------------------------------------------------------------------ fine-tuning
    finetune_iters: int = 50_000
    finetune_batch: int = 8
    finetune_lr: float = 1e-5
    finetune_warmup: int = 0
    # Top-level modules of the parameter tree that fine-tuning trains: "planner" always (the paper: "updates
    # restricted to the planning decoder"), "text" too to fine-tune the instruction encoder with it (as ETPNav and
    # DUET fine-tune their language encoder); Model I (perception) is always frozen here.
    finetune_modules: tuple[str, ...] = ("planner",)
    finetune_max_steps: int = 15         # planning steps of an episode (ETPNav: 15 for R2R, 25 for RxR)
    # Slot refilling (experiments.finetune_rollout): each of the rollout's slots has 1 + finetune_refills episodes
    # queued per iteration; a slot whose episode ends (STOP, env.max_episode_steps or finetune_max_steps planning
    # steps) is reset in place to its next one, so the scan's steps stay busy. 0: one episode per slot (no refill).
    finetune_refills: int = 0
    finetune_scan_steps: int = 0         # planning steps of the rollout's scan, all episodes of a slot together
                                         # (0: finetune_max_steps, the one-episode rollout's length)
    teacher_weight: float = 0.2          # BEVBert / DUET DAgger: teacher-forced rollout loss weight
    student_weight: float = 1.0          # sampled rollout with online expert labels
    # Auxiliary loss weight (not the paper's): GMC's goal-distance head (planner_gmc.goal_distance) regresses every
    # graph node's geodesic distance to the goal at every counted step (Huber, targets clipped at
    # planner_gmc.GOAL_DIST_CLIP, in GOAL_DIST_UNIT), both rollout groups; 0 builds none of it
    goal_dist_weight: float = 0.0
    expert_stop_radius: float = 1.5      # the expert says STOP within this geodesic distance of the goal
    max_hops: int = 8                    # graph hops executed per planning step (continuous and discrete)
    remat: bool = True                   # jax.checkpoint around every planning step (memory bound)
    # How a pretraining step lays out its T planning steps (experiments.make_train): "packed" renders and perceives
    # every valid pose of the mini-batch in one batch and scans only the planner; "scan" renders, perceives and
    # plans inside one scan over all T steps, padding included (the earlier program; the same losses)
    pretrain_layout: Literal["packed", "scan"] = "packed"
    perceive_chunk: int = 0              # packed: poses per rematerialised perception chunk (0: all at once)
    compile_ahead: bool = True           # compile the fine-tuning step and the evaluation program in a worker
                                         # thread while pretraining compiles and runs (experiments.train)
    # XLA debug options for compiling the two steps, comma-separated KEY=VALUE ('' = XLA's defaults), e.g.
    # "xla_backend_optimization_level=0,xla_llvm_disable_expensive_passes=true" (cheap CPU code generation: the
    # tests' short runs) or "xla_gpu_autotune_level=0"; part of the persistent compile cache's key
    xla_options: str = ""
    # ------------------------------------------------------------------ wall-clock budgets (0: none)
    # Seconds of a phase's iterations (compilation excluded) after which the phase ends early, for runs that
    # must fit a fixed wall-clock allowance. The cut phase counts as complete: its last checkpoint carries the
    # phase-end name (pretrain_iters, or pretrain_iters + finetune_iters) and records `iterations_run`; its
    # learning-rate schedule, planned for the full phase, is cut short. Set perception_iters below what the
    # budget allows if stage 2 should run.
    pretrain_seconds: float = 0.0
    finetune_seconds: float = 0.0
    # ------------------------------------------------------------------ logging, checkpoints
    log_every: int = 50                  # JSONL records / progress-bar refresh
    ckpt_every: int = 2_000
    keep_checkpoints: int = 3
    evaluate: bool = True                # `make train` / run_training end with the `eval` section's evaluation
    # testing aid: multiply loss term `debug_nan_term` by NaN at global iteration `debug_nan_iter` (-1: never),
    # exercising the non-finite guard through the real compiled step
    debug_nan_iter: int = -1
    debug_nan_term: str = "total"
