"""Environment configuration (frozen dataclasses). Presets live in `experiments.configs`."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal


@dataclass(frozen=True)
class SceneConfig:
    """Procedural house generation and the navigation graph built over it."""
    min_rooms: int = 3
    max_rooms: int = 8
    room_min_size: float = 2.8          # metres, shortest side of a room
    room_max_size: float = 5.5
    wall_height: float = 2.6
    wall_thickness: float = 0.1
    door_width: float = 1.0
    max_objects_per_room: int = 8
    # Fixed geom slots per primitive type in the MJX template model (mjx.ray skips cylinders: none).
    max_boxes: int = 320
    max_spheres: int = 24
    max_capsules: int = 24
    max_ellipsoids: int = 24
    max_objects: int = 96               # padded object list
    viewpoint_spacing: float = 2.0      # metres between navigation-graph viewpoints (R2R: ~2.25 m)
    max_viewpoints: int = 96
    grid_resolution: float = 0.1        # occupancy / geodesic grid cell (metres)
    door_height: float = 2.1            # doorway clear height; a lintel ("door frame") fills the rest
    extra_door_prob: float = 0.35       # chance of a door on an adjacency beyond the spanning tree
    furniture_wall_gap: float = 0.05    # gap between wall-backed furniture and the wall face
    free_margin: float = 0.5            # free-standing furniture keeps this far from walls
    door_clear_depth: float = 0.9       # furniture-free zone in front of each doorway, both sides
    layout_clearance: float = 0.25      # each room stays connected for agents up to this radius
    max_edge_length: float = 3.5        # navigation-graph edges are straight, unobstructed, this long at most


@dataclass(frozen=True)
class AgentConfig:
    """VLN-CE agent (docs/reference.md): R2R-CE radius 0.1 m, camera at 1.25 m; RxR-CE radius 0.18, turn 30 deg."""
    radius: float = 0.1
    height: float = 1.5
    camera_height: float = 1.25
    forward_step: float = 0.25
    turn_angle_deg: float = 15.0
    physics_substeps: int = 10          # mjx.step calls per low-level action
    max_move_steps: int = 40            # bound on low-level actions of one move_to
    max_path_len: int = 512             # recorded pose history (masked)
    # MJX physics of the agent (envs_mjx.mjcf / envs_mjx.env)
    timestep: float = 0.02              # seconds per mjx.step substep
    mass: float = 10.0                  # kg; the velocity actuators' kv is expressed relative to it
    settle_substeps: int = 3            # last substeps of an action command zero velocity: contacts push out
    velocity_gain: float = 1.0          # kv * timestep / mass; 1 = dead-beat velocity control (Euler integrator)
    # bottom of the collision capsule (navgraph.TRAVERSABLE_TOP): rugs are walked over
    clearance_height: float = 0.05
    collision_margin: float = 0.0       # contact margin of the capsule (MJX's capsule-box ignores margins)
    max_contact_geoms: int = 8          # MJX broad phase: nearest slots per geom type that get collision checks
    contact_impedance: float = 0.99     # MuJoCo solimp d of contacts (closer to 1 = harder walls)
    # MJX constraint solver (Newton) iterations (and line-search iterations) per substep: 2 leave the random
    # walk's penetration unchanged (8 mm) and its poses within 5 mm of 8 iterations' (docs/design.md)
    solver_iterations: int = 2
    # kinematic physics (EnvConfig.physics = "kinematic", envs_mjx.kinematic): moves per FORWARD step and
    # push-out passes after each (2 matched MJX as well as 3 over 2,000 random actions on paper houses once moves
    # ending inside an obstacle are undone: 99.7 % within 5 cm, at most 0.9 cm overlap; CPU, 2026-12-22)
    kinematic_substeps: int = 4
    kinematic_passes: int = 2


@dataclass(frozen=True)
class RenderConfig:
    """Panoramic RGB-D: K views at yaw k * 360/K deg counter-clockwise, elevation 0."""
    num_views: int = 12
    height: int = 64
    width: int = 64
    hfov_deg: float = 90.0
    max_depth: float = 10.0
    min_depth: float = 0.0              # depth is clipped to [min_depth, max_depth] (RxR-CE: 0.5, 5.0)
    views_per_pass: int = 1             # views ray-cast together (lax.map over the rest; 0 = all): bounds memory
    # dense: every ray against every slot; tiled: per-tile frustum culling, each tile tests only its nearest
    # candidates per geom type, with a full-list fallback for tiles the candidates cannot decide. Not the default:
    # rendered inside the packed pretraining batch, the tiled caster's images differ from those it renders a step
    # at a time (tests/test_pretrain_layout.py agrees with dense and not with tiled), so it is not exact in every
    # batched use yet
    caster: Literal["tiled", "dense"] = "dense"
    tile_size: int = 8                  # tiles of tile_size x tile_size pixels (a divisor of height/width if not)
    tile_candidates: tuple[int, int, int, int] = (32, 4, 4, 4)   # per tile: boxes, spheres, capsules, ellipsoids
    fallback_tiles: int = 8             # undecided tiles re-cast against every geom per loop iteration
    # Geom slots the casters test, per type (boxes, spheres, capsules, ellipsoids): the first n of each type's block;
    # () = all. Unused slots are parked and invisible, so limits that cover every house's used slots give the same
    # images for less work (paper-size houses use about half their slots; a house that needs more is refused where
    # its arrays are made, NavEnv.episode_arrays). experiments.train_data.env_config sets them from a dataset's
    # houses (`render.slots = "dataset"`)
    slot_limits: tuple[int, ...] = ()
    slots: Literal["all", "dataset"] = "all"


@dataclass(frozen=True)
class EnvConfig:
    scene: SceneConfig = field(default_factory=SceneConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    mode: Literal["continuous", "discrete"] = "continuous"
    # candidates offered to the planner in discrete mode: the model's predicted waypoints (snapped to graph
    # neighbours when executed), or the navigation graph's neighbours of the current viewpoint, as the discrete
    # benchmarks' simulator provides them (R2R, RxR, REVERIE; envs_mjx.agent_env.graph_candidates). Continuous
    # mode always uses the predicted ones; pretraining (replayed reference paths) keeps the predicted ones too
    candidates: Literal["predicted", "graph"] = "predicted"
    # mjx: the capsule is a MuJoCo body stepped by mjx.step; kinematic: it slides along obstacles by geometric
    # push-out (envs_mjx.kinematic), as VLN-CE's navmesh agent does
    physics: Literal["mjx", "kinematic"] = "mjx"
    success_distance: float = 3.0
    max_episode_steps: int = 500        # VLN-CE: an episode ends after 500 low-level actions


@dataclass(frozen=True)
class DataConfig:
    """Benchmark data: houses, the three episode families, perception/prediction targets
    (envs_mjx.episodes / instructions / targets / dataset, experiments.build_dataset). Counts are per house."""
    house_seed_start: int = 0           # house ids are generate_house seeds counted up from here
    # Episode sampling and instruction wording (and the key of the `random` map-text encoder). Not the top-level
    # training seed: training seeds of one config (ablations' --seeds) share one dataset and one evaluation split.
    episode_seed: int = 0
    train_houses: int = 72              # one house partition shared by all families: unseen houses are never
    val_unseen_houses: int = 12         # train houses of any family
    test_unseen_houses: int = 12
    # SynR2R-CE: shortest viewpoint paths
    r2r_paths_train: int = 24
    r2r_paths_val_seen: int = 3         # per train house, never a train path (either direction)
    r2r_paths_unseen: int = 16
    r2r_instructions_per_path: int = 3  # R2R: 3 instructions per path
    # Goals per start viewpoint (the r2r_paths_* counts are paths, drawn in groups of this many goals sharing one
    # start pose, so the dataset's size does not change with it). With 1 the start and the house pick the goal in
    # training (a few paths per house), and a model fits the data without reading the instruction (issue 40: the
    # shuffled-instruction SR was as high as the true one); with 2 every start leads to two goals and only the
    # instruction tells them apart. 2 rather than more: the tiny houses (48 viewpoints) have room for 2 goals of
    # 4-6 hops from most starts; a start with fewer usable goals keeps what it has (the manifest counts them).
    # 1 is the earlier sampling draw for draw.
    r2r_goals_per_start: int = 2
    # Geodesic metres between the goals of one start (R2R and RxR; issue 40). Without a limit the two goals of a
    # start in the tiny houses lay a median 2.2 m apart (geodesic; 72 % within 3 m in a straight line), so
    # stopping at either succeeded for both and the instruction was not needed to fit the data. At least the
    # success radius (env.success_distance, 3 m): stopping at one goal never succeeds for the other. 6 m (no point
    # within 3 m of both) left only 18 of 88 tiny paths in shared-start groups (3 m: 68; 12 houses, 8 paths
    # each), and in `make train`'s preset it left the planner as language-blind as 3 m (experiments/results/
    # 2026-12-24_cpu_tiny_graph). A start with no goal that far keeps the one it has. 0 is the sampling without the
    # limit, draw for draw.
    goal_separation: float = 3.0
    # Fewest goals a start keeps (R2R and RxR): a start the house cannot give this many goals, data.goal_separation
    # apart, is dropped instead of kept with fewer (1: every start is kept, as before). With the goals
    # 2 x success radius apart and every start holding k goals, a policy that ignores the instruction succeeds on
    # at most 1 / k of the episodes; starts of fewer goals raised that bound to 45-53 % with k = 3 (experiments/
    # results/2026-12-25_h100_tiny-graph), so the shuffled-instruction row could stay high on the walking prior.
    min_goals_per_start: int = 1
    r2r_min_hops: int = 4               # 5-7 viewpoints: genuine R2R-CE reference paths have 4-7, mostly 5-7
    r2r_max_hops: int = 6
    r2r_min_geodesic: float = 5.0
    r2r_max_geodesic: float = 15.0
    # SynRxR-CE: not-shortest paths through an intermediate viewpoint
    rxr_paths_train: int = 12
    rxr_paths_val_seen: int = 2
    rxr_paths_unseen: int = 10
    rxr_instructions_per_path: int = 2
    rxr_goals_per_start: int = 2        # as r2r_goals_per_start
    rxr_min_length: float = 8.0
    rxr_max_length: float = 24.0
    rxr_min_detour: float = 1.2         # path length / geodesic start-goal distance
    rxr_max_hops: int = 12
    # SynREVERIE (discrete): a remote object named by room, class and support relation
    reverie_targets_train: int = 8
    reverie_targets_val_seen: int = 2
    reverie_targets_unseen: int = 6
    reverie_starts_per_target: int = 2
    reverie_min_hops: int = 2
    reverie_max_hops: int = 6
    reverie_visible_distance: float = 3.0   # REVERIE: a target counts as visible within 3 m
    # targets: pose grid of map-semantics latents, objects, waypoints
    pose_spacing: float = 0.5           # metres between grid poses
    pose_headings: int = 4
    # map-semantics targets (experiments.map_semantics): template_text (T), semantic_map (V_m) or a plug-in
    # encoder "package.module:NAME" (e.g. a vision-language model, the paper's V_e / V_i)
    map_target: str = "template_text"
    map_text_encoder: Literal["minilm", "random"] = "minilm"
    map_raster_resolution: float = 0.1  # top-down semantic map cell (metres)
    semantic_pool: int = 5              # semantic_map latent: per-class fractions on a pool x pool grid
    template_objects: int = 3           # objects named in a map description
    text_batch: int = 256
    text_max_len: int = 40
    max_target_objects: int = 48        # objects per pose (nearest first)
    max_gt_waypoints: int = 8
    waypoint_radius: float = 3.25       # BridgeGap: waypoints up to 3.25 m
    waypoint_min_distance: float = 0.5  # the viewpoint the agent stands on is no waypoint
