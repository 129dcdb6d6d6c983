"""Named config presets and the top-level `Config`.

`tiny` runs on 2 CPU cores (tests, CI); `tiny-graph` (`make train`) is tiny whose planner learns the navigation
graph in a few CPU minutes; `tiny-lm` is tiny with the pretrained MiniLM instruction encoder; `paper` is the GPU
configuration. Ablations are presets derived from `paper` by changing fields (`derive`).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Callable

from envs_mjx.config import AgentConfig, DataConfig, EnvConfig, RenderConfig, SceneConfig
from p3nav_jax.config import ModelConfig, OptimConfig, PredictorConfig

from .checks import check_config
from .overrides import ConfigError, apply_overrides, from_dict, to_dict, valid_keys, with_later_fields
from .train_config import TrainConfig
from .eval_config import EvalConfig

__all__ = ["Config", "ConfigError", "get_config", "register", "list_configs", "apply_overrides", "to_dict",
           "from_dict", "valid_keys", "derive", "add_config_arguments", "check_config", "with_later_fields"]


@dataclass(frozen=True)
class Config:
    name: str = "custom"
    seed: int = 0       # parameter initialisation and training randomness; the data's is data.episode_seed
    env: EnvConfig = field(default_factory=EnvConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    predictor: PredictorConfig = field(default_factory=PredictorConfig)   # train.waypoint_predictor's network
    optim: OptimConfig = field(default_factory=OptimConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)


_REGISTRY: dict[str, Callable[[], Config]] = {}


def register(name: str):
    """Decorator registering a zero-argument function that returns a preset."""
    def wrap(fn: Callable[[], Config]):
        if name in _REGISTRY:
            raise ValueError(f"config preset {name!r} registered twice")
        _REGISTRY[name] = fn
        return fn
    return wrap


def list_configs() -> list[str]:
    return sorted(_REGISTRY)


def get_config(name: str, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """The preset `name` with `--set`-style overrides applied, range-checked (`checks.check_config`)."""
    if name not in _REGISTRY:
        raise ConfigError(f"unknown config {name!r}; available presets: {', '.join(list_configs())}")
    cfg = apply_overrides(_REGISTRY[name](), overrides)
    check_config(cfg)
    return cfg


def add_config_arguments(parser, default: str | None = "tiny", what: str = "preset name (experiments.configs)"):
    """`--config NAME` (required when default is None) and the repeatable `--set KEY=VALUE`, the two options every
    entry point reads as get_config(args.config, args.set)."""
    if default is None:
        parser.add_argument("--config", required=True, help=what)
    else:
        parser.add_argument("--config", default=default, help=f"{what} (default {default})")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="config override, repeatable (e.g. env.agent.solver_iterations=2)")


def derive(base: Config, name: str, **sections) -> Config:
    """A preset from `base` with section fields replaced: derive(paper, 'x', model=dict(bev_size=11))."""
    out = dataclasses.replace(base, name=name)
    for section, changes in sections.items():
        out = dataclasses.replace(out, **{section: dataclasses.replace(getattr(out, section), **changes)})
    return out


@register("paper")
def paper() -> Config:
    # bfloat16 matmuls on the GPU (tensor cores); the casters skip the slots every house of the dataset leaves
    # parked (about half of them); the presets derived from paper inherit both
    return Config(name="paper", model=ModelConfig(compute_dtype="bfloat16"),
                  env=EnvConfig(render=RenderConfig(slots="dataset")))


@register("tiny")
def tiny() -> Config:
    return Config(
        name="tiny",
        env=EnvConfig(
            scene=SceneConfig(min_rooms=3, max_rooms=4, max_objects_per_room=5, max_boxes=160, max_spheres=12,
                              max_capsules=12, max_ellipsoids=12, max_objects=40, max_viewpoints=48),
            agent=AgentConfig(max_move_steps=16, max_path_len=128),
            render=RenderConfig(num_views=12, height=16, width=16, slots="dataset"),
        ),
        model=ModelConfig(d_model=32, n_heads=4, dropout=0.0, bev_size=15,
                          backbone_widths=(8, 16), backbone_blocks=1, depth_bins=16, depth_max=6.0,
                          deform_points=2, ffn_dim=64, bev_layers=1, num_object_queries=16, object_layers=1,
                          map_layers=1, map_latent_dim=16, waypoint_layers=1, waypoint_upsample=2,
                          waypoint_head_hidden=16, num_scene_queries=6, scene_layers=1,
                          text_encoder="random", text_hidden=32, text_layers=2, text_heads=4,
                          text_intermediate=64, text_max_positions=256,
                          isg_layers=1, pfe_layers=1, gmc_layers=1, planner_max_steps=16,
                          graph_max_nodes=16),
        optim=OptimConfig(warmup_steps=5, total_steps=200),
        predictor=PredictorConfig(widths=(8, 16), dim=32, layers=1, heads=4, ffn_dim=64, head_hidden=64, iters=30,
                                  batch=2),
        data=DataConfig(train_houses=3, val_unseen_houses=1, test_unseen_houses=1,
                        r2r_paths_train=6, r2r_paths_val_seen=2, r2r_paths_unseen=4, r2r_instructions_per_path=2,
                        rxr_paths_train=4, rxr_paths_val_seen=1, rxr_paths_unseen=3, rxr_instructions_per_path=1,
                        reverie_targets_train=3, reverie_targets_val_seen=1, reverie_targets_unseen=2,
                        reverie_starts_per_target=1, map_text_encoder="random", text_batch=128,
                        max_target_objects=24),
        train=TrainConfig(pretrain_iters=24, pretrain_batch=2, perception_iters=6, pretrain_max_steps=7,
                          finetune_iters=12, finetune_batch=2, finetune_max_steps=6, max_hops=4,
                          log_every=2, ckpt_every=10),
        eval=EvalConfig(batch_size=4, max_steps_r2r=10, max_steps_rxr=15, max_steps_reverie=10),
    )


@register("tiny-lm")
def tiny_lm() -> Config:
    """`tiny` with the pretrained all-MiniLM-L6-v2 instruction encoder (hidden 384, 6 layers) instead of the
    2-layer random BERT of hidden 32, projected to d_model = 32 by the planner's text projection (T' =
    LN(Linear(384 -> 32)), as every preset's). Pretraining stage 2 trains the encoder with the rest (MLM included);
    fine-tuning keeps it frozen (the planner, its text projection included, is what trains). Its data are tiny's
    (data.map_text_encoder stays random). Cost on a shared 2-core CPU (2026-12-22, measured per call, not per
    training step): an encode of B 2 x L 96 tokens 365 ms (tiny's 6 ms), its gradient 1.5 s (21 ms), the MLM loss
    gradient 4.3 s (0.45 s); compiles 4-30 s, as tiny's. So some +1.5 s per pretraining iteration (+4 s on MLM
    ones) and +0.4 s per fine-tuning one at batch 2: about +1 to 1.5 min on `make train`'s 24 + 12 iterations,
    but minutes more at the hundreds of iterations a CPU run that learns needs; `tiny` keeps the random encoder."""
    t = tiny()
    return derive(t, "tiny-lm", model=dict(text_encoder="minilm", text_hidden=384, text_layers=6, text_heads=12,
                                           text_intermediate=1536, text_max_positions=512))


@register("tiny-graph")
def tiny_graph() -> Config:
    """`make train`'s preset: `tiny` whose planner alone learns to navigate the navigation graph in a few CPU
    minutes. Discrete mode with the graph's neighbours as candidates (the R2R setting), for fine-tuning and for the
    evaluation (eval.discrete='all': SynR2R-CE's episodes on the graph, reported as SynR2R); no pretraining (its
    compile alone is some 3 minutes on 2 cores), so perception and the text encoder stay at their initialisation
    and the planner reads them as fixed random features. 36 training houses (540 episodes; tiny: 3, 36) and 4
    unseen houses (88 episodes); a fixed 300 iterations, so the result does not depend on the machine's speed.
    Chosen from runs on a shared 2-core CPU (2026-12-22, SynR2R val_unseen, seed 0; experiments/results/
    2026-12-22_cpu_tiny_graph): 12 houses over-fit (SR 36.5 after 149 iterations, 19.2 after 522, on 52 episodes);
    36 houses gave SR 40.9 after 150 iterations and 46.6 after 300. With the goals of a start 3 m apart
    (data.goal_separation) and the shuffled row's donors ending beyond the success radius: SR 42.0 [31.8, 52.3],
    shuffled instructions 34.1, random waypoints 5.7; the planner does not yet follow the instruction, not even on
    its training episodes (SR 40.8, shuffled 46.7 on 120 of them). Since the goal-distance head joined the
    parameter tree (unused at its default weight 0) the same run gives 46.6 [36.4, 56.8] / 36.4 (2026-12-24): the
    logged losses agree to 1e-6 up to iteration 19 and drift apart from iteration 39, float rounding of the changed
    program (presumably the extra leaf in tree-wide sums such as the gradient norm): a measure of how far one
    300-iteration run lies from another. After the discrete-execution fix (a hop onto a viewpoint closer than 0.5
    m is a move; three of the training houses hold such pairs): 47.7 [37.5, 58.0] / 44.3 (2026-12-25)."""
    return derive(tiny(), "tiny-graph", env=dict(mode="discrete", candidates="graph"),
                  data=dict(train_houses=36, r2r_paths_train=8, val_unseen_houses=4, r2r_paths_unseen=16,
                            test_unseen_houses=2),
                  train=dict(pretrain_iters=0, finetune_batch=8, finetune_lr=1e-3, finetune_warmup=0,
                             finetune_iters=300, log_every=20, ckpt_every=50),
                  eval=dict(discrete="all", batch_size=16))


@register("small-graph")
def small_graph() -> Config:
    """Issue 40's GPU preset on the navigation graph (`CONFIG=small-graph bash experiments/gpu_graph_recipe.sh`):
    `tiny-graph` with a planner four times as wide and data in which only the instruction tells a start's goals
    apart. Model: d_model 128, 8 heads, 2 layers in each planner branch, a 2-layer random BERT of hidden 128
    trained with the planner (train.finetune_modules), dropout 0.1, the goal-distance head at weight 1; perception
    stays `tiny`'s, at its initialisation (no pretraining). Data: houses of 5-8 rooms (tiny's 3-4 leave too few
    places for a path of 5-7 viewpoints to end: another path of a house ended within 3 m of a goal 29 % of the time,
    16 % in these) with the default scene's slots; every start kept leads to exactly 3 goals at least 6 m apart
    along the floor (data.min_goals_per_start; the path counts are multiples of 3), so no stopping point lies
    within the 3 m success radius of two goals of a start and a language-blind walker succeeds on at most a third
    of the episodes of any split. 240 training houses (3,306 episodes, 551 starts, in 195 of the houses), 12
    val_unseen houses (306 episodes). Fine-tuning at batch 64, physics at 2 solver iterations (teleporting moves).
    One H200 (2026-12-25, experiments/results/2026-12-25_h200_small-graph, run B's checkpoint at 700 of 1,050
    planned iterations, seed 0): SynR2R val_unseen SR 33.7 [28.4, 38.6], shuffled instructions 18.6, same-start
    instructions 19.0; random 3.9, expert 100; val_seen SR 53.1, shuffled 13.5. One H100 (2026-12-25,
    experiments/results/2026-12-25_h100_small-graph, 694 of 800 planned iterations, seed 0): SR 32.7 [27.8, 37.9],
    shuffled 19.0, same-start 19.0; val_seen (128 episodes) SR 43.8, shuffled 16.7. With starts of 1-3 goals (the
    earlier data: --set data.min_goals_per_start=1 data.r2r_paths_train=8 data.r2r_paths_val_seen=2
    data.r2r_paths_unseen=16 data.rxr_goals_per_start=2 data.rxr_paths_train=4 data.rxr_paths_val_seen=1
    data.rxr_paths_unseen=3 data.test_unseen_houses=1; a blind walker could reach 45-53 %) one H100 gave SR 41.1
    [35.9, 46.1], shuffled 24.7, same-start 17.1 against 39.9 after 688 iterations (experiments/results/
    2026-12-25_h100_tiny-graph, run 2). Not a CPU preset: one fine-tuning iteration at batch 64 is some 10 s on 2
    cores."""
    t = tiny_graph()
    return derive(t, "small-graph",
                  env=dict(scene=dataclasses.replace(t.env.scene, min_rooms=5, max_rooms=8, max_boxes=320,
                                                     max_objects=96, max_viewpoints=96),
                           agent=dataclasses.replace(t.env.agent, solver_iterations=2)),
                  model=dict(d_model=128, n_heads=8, ffn_dim=256, isg_layers=2, pfe_layers=2, gmc_layers=2,
                             text_hidden=128, text_heads=4, text_intermediate=256, dropout=0.1),
                  data=dict(train_houses=240, val_unseen_houses=12, test_unseen_houses=4, r2r_goals_per_start=3,
                            rxr_goals_per_start=3, min_goals_per_start=3, goal_separation=6.0,
                            r2r_paths_train=9, r2r_paths_val_seen=3, r2r_paths_unseen=18,
                            rxr_paths_train=6, rxr_paths_val_seen=3, rxr_paths_unseen=6),
                  train=dict(finetune_batch=64, finetune_modules=("planner", "text"), goal_dist_weight=1.0,
                             finetune_iters=1050, ckpt_every=350, keep_checkpoints=20, log_every=25),
                  eval=dict(batch_size=64, max_episodes=0))
