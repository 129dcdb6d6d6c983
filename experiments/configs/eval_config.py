"""Evaluation configuration (the `eval` section of `Config`): batch rollout bounds, baselines, intervals.

Defaults follow the conventions the paper builds on (docs/reference.md): ETPNav's planning-step limits (15 for
R2R, 25 for RxR; REVERIE as R2R), VLN-CE's 500 low-level actions per episode (`env.max_episode_steps`), a
95 % percentile bootstrap over episodes for SR and SPL.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal


@dataclass(frozen=True)
class EvalConfig:
    split: str = "val_unseen"
    batch_size: int = 16                 # episodes per compiled batch (the last batch is padded, masked)
    max_episodes: int = 0                # 0: every episode of the split
    # planning-step bounds per family (ETPNav: 15 high-level steps for R2R, 25 for RxR)
    max_steps_r2r: int = 15
    max_steps_rxr: int = 25
    max_steps_reverie: int = 15
    # graph hops executed per planning step; 0: train.max_hops (same as fine-tuning)
    max_hops: int = 0
    # REVERIE grounding: the model's chosen object query names the nearest scene object within this radius
    grounding_radius: float = 1.0
    # intervals
    bootstrap_samples: int = 1000
    bootstrap_seed: int = 0
    # baselines (experiments.rollout): random waypoints (forward-until-blocked has no parameter)
    random_stop_prob: float = 0.1        # per planning step
    random_min_distance: float = 0.5     # BridgeGap waypoint range 0.5 .. 3.25 m
    random_max_distance: float = 3.25
    seed: int = 0                        # key of the random baseline (and of anything sampled)
    # reference rows printed beside the trained model at the end of a training run (rollout.POLICIES other than
    # 'model'): the random-waypoint lower bound and the geodesic expert's upper bound; () for the model alone
    train_baselines: tuple[str, ...] = ("random", "expert")
    # the trained model's rows at the end of a training run (experiments.instruction_shuffle): 'true' (its own
    # instructions) and 'shuffled' (each replaced by one of another path of the same house ending beyond the
    # success radius of its goal, from `seed`), both through the one compiled rollout program, and optionally
    # 'same_start' (donors from the episode's start viewpoint only); ("true",) for the model row alone
    train_instructions: tuple[str, ...] = ("true", "shuffled")
    out_dir: str = "runs"                # evaluation outputs go to {out_dir}/{config name}/eval
    # picture strips (PNG + MP4, experiments.visualize) of the first N model episodes that the end-of-run
    # evaluation of a training run draws into {run}/pictures; N > 0 compiles that evaluation with record=True
    # (its per-step outputs kept), so the strips cost no second program, which matters where compiling is slow
    pictures: int = 0
    # printed lines from inside the compiled rollout, one per planning round at most every rollout.StepLog.EVERY_S
    # seconds (seconds since the batch began, episodes planned and running, low-level actions of the busiest
    # episode): shows where a long evaluation's time goes and how far a cut one got (continuous mode on a GPU,
    # where MJX physics is latency bound); it compiles a program of its own
    log_steps: bool = False
    # planning schedule of a batch (experiments.rollout): a planning round runs once this fraction of the running
    # episodes waits for its next step. 0: whenever some episode's walk has ended, so no episode ever waits and the
    # batch takes as many loop iterations as its busiest episode needs (the fewest possible); 1: lock-step planning
    # steps, each as long as the batch's longest walk, but the fewest planning rounds (each runs the policy on the
    # whole batch). Values between can be worse than both (an episode that waited for the quorum may walk on alone
    # after the rest ended). Results per episode are the same for every value (tested).
    plan_quorum: float = 0.0
    # the paper's Figure 3 (experiments.module_metrics): per planning step of the model, its detections, waypoint
    # candidates and map latent against the targets at that pose, in the same compiled rollout; printed as a table
    # beside Tables 1 and 2 and stored in results.json
    module_metrics: bool = True
    # which families run on the navigation graph (teleporting between viewpoints): 'reverie' (the paper's main
    # tables: SynREVERIE discrete, SynR2R-CE / SynRxR-CE continuous) or 'all' (the appendix's discrete R2R / RxR,
    # reported as SynR2R / SynRxR; with env.candidates=graph the planner gets the graph's neighbours as candidates)
    discrete: Literal["reverie", "all"] = "reverie"
