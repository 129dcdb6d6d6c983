"""`make_train(cfg)`: pure, jittable pretraining and fine-tuning steps in the PureJaxRL manner.

    fns = make_train(cfg)                     # closes over the static things: configs, environment, tokenizer ids
    state = fns.init(key)                     # {'params', 'opt', 'key'}
    state, metrics = fns.pretrain_step(state, data, stage, it)
    state = fns.finetune_init(state['params'], key)
    state, metrics = fns.finetune_step(state, data, it)

A step is a pure function of (state, data): the mini-batch is drawn inside jit from the state's key
(`train_data.episode_batch`), the environment is reset, stepped and rendered inside the compiled program, the
loss, its gradient and the AdamW update follow. `jit_steps` compiles them for a device mesh (`parallel`).

Pretraining (paper Sec. 4.1). Each episode of the batch is replayed along its ground-truth path: at pose t the
agent is teleported there (`env.teleport`; t = 0 is the start pose, later poses face along the incoming path
segment), the panorama is rendered, the agent step runs (Model I + graph + planner), the intermediate targets of
that pose are looked up (`envs_mjx.targets.pose_targets`) and the intermediate losses computed per episode and
step. `train.pretrain_layout` says how: "packed" (default) renders and perceives all valid poses of the
mini-batch as one batch (`pose_packing`) and scans only the planner (rematerialised per step), "scan" does all of
it inside one scan over every step, padding included; the two give the same losses (docs/design.md). The matmul
kernels are cast to model.compute_dtype once per step (`layers.cast_kernels`). Then ONE auxiliary task per
mini-batch, drawn inside jit from the `train.task_*` weights and selected with `lax.switch` (a single compiled
program; only the chosen branch runs):
  MLM  BERT masking of the instruction, decoded with cross-attention to the BEV B of one random step of the path;
  SAP  cross-entropy of the global / local / fused scores against the expert's node at every step
       (`envs_mjx.expert.expert_node`; its scores are computed along the path anyway);
  OG   (SynREVERIE only) cross-entropy of the object logits at the last pose against the target object's query:
       the query whose predicted centre is nearest the target's centre, minus the log-probability of its class
       (a one-object version of the detection matching cost).
Schedule: for the first `train.perception_iters` iterations (stage 1) only the two perception modules and what
feeds them (backbone, BEV encoder, object and map decoders) are trainable and the loss is their part of the
intermediate losses (depth + objects + map); afterwards (stage 2) everything trains on all intermediate losses
plus the sampled task. The stage is a traced argument (the optimiser's trainable mask is then traced for the
leaves that train in stage 2 only, static for the perception ones, and `optim.adamw_update` applies it
bit-exactly), so both stages share one compiled program.

Fine-tuning: `finetune_rollout.finetune_rollout` (teacher + student forcing, online expert labels); gradient with
respect to params['planner'] only, AdamW at train.finetune_lr with the trainable mask selecting the planner, so
the backbone, the intermediate modules, the text encoder and the pretraining heads stay bit-identical. Each
iteration draws train.finetune_batch * (1 + train.finetune_refills) episodes: 1 + R queued per rollout slot, a
finished episode's slot reset in place to the next (slot refilling; `finetune_rollout`'s module docstring).

Safety: a step whose loss or gradient norm is not finite returns the input state unchanged (and `finite` False
in its metrics; `adamw_update(guard=loss)`), so the trainer can stop with the last good parameters. The steps'
`poison` argument (`fault_injection`) makes a chosen term NaN at a chosen iteration, to test that path.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx import agent_env
from envs_mjx.env import NavEnv, make_env
from envs_mjx.expert import expert_node
from envs_mjx.targets import batch_targets, jitter_poses, target_spec
from p3nav_jax import model as model_lib
from p3nav_jax import text as text_lib
from p3nav_jax.config import OptimConfig
from p3nav_jax.geometry import to_world_frame
from p3nav_jax.layers import cast_kernels, check_compute_dtype, split_key
from p3nav_jax.optim import adamw_init, adamw_update, trainable_mask
from p3nav_jax.perception import Features, Targets, intermediate_losses
from p3nav_jax.pretrain_heads import mlm_loss, og_loss, sap_loss

from . import parallel
from .fault_injection import FINETUNE_TERMS, INTERMEDIATE_TERMS, PRETRAIN_TERMS, inject_nan
from .finetune_rollout import finetune_rollout
from .pose_packing import pack_indices, pack_size, packed_states
from .train_data import TrainData, env_config, episode_batch
from .train_waypoints import external_source, load_predictor

__all__ = ["TASKS", "PERCEPTION_MODULES", "TrainFns", "make_train", "jit_steps", "compiled_steps", "program_config",
           "pretrain_optim", "finetune_optim", "ground_truth_poses", "training_poses", "og_target",
           "per_example_intermediate", "sample_indices", "PRETRAIN_LAYOUTS", "PathSums", "planner_features"]

TASKS = ("mlm", "sap", "og", "none")
PRETRAIN_LAYOUTS = ("packed", "scan")
PERCEPTION_MODULES = (("perception", "backbone"), ("perception", "bev_encoder"), ("perception", "object_decoder"),
                      ("perception", "map_decoder"))


class PathSums(NamedTuple):
    """What a pretraining layout hands the loss: sums over the valid (step, episode) pairs of the intermediate
    losses (dict of ()) and the SAP terms weighted by valid episodes (dict of ()), their weight sap_n (); the BEV B
    at MLM's step (B, S*S, C); at each episode's last pose the OG logits (B, N_o), predicted object centres
    (B, N_o, 2) world and class logits (B, N_o, classes); n_valid () the number of valid pairs."""
    inter_sum: dict
    sap_sum: dict
    sap_n: jax.Array
    bev_pick: jax.Array
    og_last: jax.Array
    objw_last: jax.Array
    objl_last: jax.Array
    n_valid: jax.Array


def _zero_sap() -> dict:
    return {k: jnp.zeros(()) for k in ("sap", "sap_global", "sap_local", "sap_fused")}


class TrainFns(NamedTuple):
    init: Callable                # key -> pretraining state
    pretrain_step: Callable       # (state, data, stage, it, poison) -> (state, metrics)
    finetune_init: Callable       # (params, key) -> fine-tuning state
    finetune_step: Callable       # (state, data, it, poison) -> (state, metrics)
    masks: Callable               # params -> (stage-1, stage-2, fine-tuning) trainable masks (python-bool trees)
    pretrain_loss: Callable       # (params, episode, extras, tables, key, stage) -> (loss, metrics), the mini-batch
                                  # given (`train_data.episode_batch`); what pretrain_step differentiates
    path_sums: Callable           # (params, episode, extras, tables, 4 keys) -> PathSums, what the loss reads of
                                  # the replayed paths (train.pretrain_layout's program)
    env: NavEnv
    tasks: tuple                  # names of the auxiliary tasks in lax.switch order
    task_probs: np.ndarray        # their sampling probabilities


def pretrain_optim(cfg) -> OptimConfig:
    """optim over the pretraining iterations (lr, warm-up, schedule, clipping from cfg.optim)."""
    return dataclasses.replace(cfg.optim, total_steps=max(cfg.train.pretrain_iters, 1))


def finetune_optim(cfg) -> OptimConfig:
    t = cfg.train
    return dataclasses.replace(cfg.optim, lr=t.finetune_lr, warmup_steps=t.finetune_warmup,
                               total_steps=max(t.finetune_iters, 1))


# ----------------------------------------------------------------------------------------------- helpers
def sample_indices(key, n_episodes: int, batch: int) -> jax.Array:
    """(batch,) episode indices, without replacement when the split is large enough."""
    return jax.random.choice(key, n_episodes, (batch,), replace=n_episodes < batch).astype(jnp.int32)


def ground_truth_poses(ref_path, ref_mask, start, steps: int):
    """Poses along the reference paths -> (poses (T, B, 3), valid (T, B)). Pose 0 is the start pose; pose t >= 1
    stands on path point t facing along the segment from point t - 1; steps past the path repeat its last pose."""
    b, lp = ref_mask.shape
    n = jnp.maximum(ref_mask.sum(-1), 1)                                              # (B,)
    t = jnp.arange(steps)
    idx = jnp.minimum(t[:, None], n[None] - 1)                                        # (T, B)
    prev = jnp.maximum(idx - 1, 0)
    gather = lambda i: jnp.take_along_axis(ref_path, jnp.minimum(i, lp - 1).T[..., None], 1).transpose(1, 0, 2)
    xy, xy_prev = gather(idx), gather(prev)
    d = xy - xy_prev
    yaw = jnp.where(idx == 0, start[None, :, 2], jnp.arctan2(d[..., 1], d[..., 0]))
    xy = jnp.where((idx == 0)[..., None], start[None, :, :2], xy)
    return jnp.concatenate([xy, yaw[..., None]], -1), t[:, None] < n[None]


def training_poses(ref_path, ref_mask, start, steps: int, max_steps: int, tables, house, spec, key, radius: float,
                   heading: float):
    """The pretraining poses of a mini-batch -> (poses (steps, B, 3), valid (steps, B)): `ground_truth_poses`, each
    valid pose moved off the path by `targets.jitter_poses` (radius metres, heading radians; both 0: the path
    poses exactly, no key drawn). The jitter is drawn for all max_steps (train.pretrain_max_steps) rows and the
    first `steps` kept, and a padding step repeats its episode's last valid (moved) pose, so the scan layout
    (steps = max_steps) and the packed one (steps = min(max_steps, Lp)) see the same poses. house (B,) int."""
    if radius <= 0 and heading <= 0:
        return ground_truth_poses(ref_path, ref_mask, start, steps)        # the program of the earlier code
    poses, valid = ground_truth_poses(ref_path, ref_mask, start, max_steps)
    t, b = valid.shape
    moved = jitter_poses(tables, jnp.broadcast_to(house[None], (t, b)).reshape(-1), poses.reshape(-1, 3), key, spec,
                         radius, heading).reshape(t, b, 3)
    last = jnp.maximum(valid.sum(0) - 1, 0)                                            # (B,)
    row = jnp.minimum(jnp.arange(t)[:, None], last[None])
    poses = jnp.take_along_axis(moved, row[..., None], 0)
    return poses[:steps], valid[:steps]


def og_target(obj_world, obj_logits, target_xy, target_cls):
    """Index (B,) of the object query matched to the target: argmin over queries of |centre - target| (metres)
    - log sigmoid(class logit of the target's class)."""
    dist = jnp.linalg.norm(obj_world - target_xy[:, None], axis=-1)                   # (B, N_o)
    logit = jnp.take_along_axis(obj_logits, target_cls[:, None, None].repeat(obj_logits.shape[1], 1), 2)[..., 0]
    return jnp.argmin(dist - jax.nn.log_sigmoid(logit), -1).astype(jnp.int32)


def per_example_intermediate(feats, targets: Targets, cfg) -> dict:
    """`perception.intermediate_losses` of every batch row on its own -> dict of (B,) losses."""
    def one(f, t):
        add = lambda x: x[None]
        return intermediate_losses(jax.tree_util.tree_map(add, f), jax.tree_util.tree_map(add, t), cfg)
    return jax.vmap(one)(feats, targets)


def planner_features(feats: Features) -> Features:
    """feats with the fields only the intermediate losses read (the depth logits and targets, the candidates'
    heatmap scores) emptied to (N, 0), so the packed layout's planning scan does not carry them."""
    empty = lambda x: jnp.zeros(x.shape[:1] + (0,), x.dtype)
    return feats._replace(depth_logits=empty(feats.depth_logits), depth_bin=empty(feats.depth_bin),
                          depth_valid=empty(feats.depth_valid), cand_score=empty(feats.cand_score))


def _perception_total(losses: dict, cfg) -> jax.Array:
    """The stage-1 part of the intermediate losses: depth, objects, map (model.loss_w_* weights)."""
    return (cfg.loss_w_depth * losses["depth"] + cfg.loss_w_object * (losses["obj_cls"] + losses["obj_box"])
            + cfg.loss_w_map * losses["map"])


def _full_total(losses: dict, cfg) -> jax.Array:
    return (_perception_total(losses, cfg) + cfg.loss_w_waypoint * losses["waypoint"]
            + cfg.loss_w_scene * losses["scene"])


# ----------------------------------------------------------------------------------------------- make_train
def make_train(cfg, *, mesh=None, text_params=None) -> TrainFns:
    """Pure training functions for `cfg` (experiments.configs.Config). mesh: a `parallel.make_mesh()` mesh
    whose 'data' axis splits the mini-batch (None: no sharding constraints). text_params: the text encoder to
    start from (default: model.init's, i.e. MiniLM or a random BERT per cfg.model.text_encoder)."""
    mcfg, tcfg = cfg.model, cfg.train
    env = make_env(env_config(cfg))
    spec = target_spec(mcfg, cfg.data, cfg.env.scene)
    tok = text_lib.load_tokenizer()
    special = text_lib.special_token_ids(tok)
    special_ids = tuple(sorted({special["[PAD]"], special["[CLS]"], special["[SEP]"], special["[UNK]"],
                                special["[MASK]"]}))
    mask_id = special["[MASK]"]
    use_og = tcfg.family == "SynREVERIE"
    probs = np.array([tcfg.task_mlm, tcfg.task_sap, tcfg.task_og if use_og else 0.0], np.float64)
    if (probs < 0).any() or probs.sum() <= 0:
        raise ValueError(f"train.task_mlm / task_sap / task_og must be >= 0 with a positive sum (OG counts only for "
                         f"SynREVERIE), got {probs.tolist()}")
    probs = probs / probs.sum()
    logp = jnp.log(jnp.asarray(probs, jnp.float32))
    if mesh is not None:
        for what, b in (("train.pretrain_batch", tcfg.pretrain_batch), ("train.finetune_batch", tcfg.finetune_batch)):
            parallel.check_batch_divisible(b, mesh, what)
    def masks_for(params):
        stage1 = trainable_mask(params, include=[".".join(p) for p in PERCEPTION_MODULES])
        # a trained waypoint predictor (train.waypoint_predictor) stays frozen: no update, no weight decay
        stage2 = trainable_mask(params, exclude=("waypoint_predictor",) if "waypoint_predictor" in params else ())
        ft = trainable_mask(params, include=tcfg.finetune_modules)
        return stage1, stage2, ft

    p_optim, f_optim = pretrain_optim(cfg), finetune_optim(cfg)
    # the frozen candidate source of the Base / w/o Waypoint Decoder rows, read once on the host
    predictor = load_predictor(cfg, tcfg.waypoint_predictor) if tcfg.waypoint_predictor else None

    # ------------------------------------------------------------------------------------ init
    def init(key):
        k_params, k_state = jax.random.split(key)
        params = model_lib.init(k_params, mcfg, text_params=text_params)
        if predictor is not None:
            params = {**params, "waypoint_predictor": jax.tree_util.tree_map(jnp.asarray, predictor)}
        return {"params": params, "opt": adamw_init(params), "key": k_state}

    def finetune_init(params, key):
        return {"params": params, "opt": adamw_init(params), "key": key}

    # ------------------------------------------------------------------------------------ pretraining
    if tcfg.pretrain_layout not in PRETRAIN_LAYOUTS:
        raise ValueError(f"train.pretrain_layout must be one of {PRETRAIN_LAYOUTS}, got {tcfg.pretrain_layout!r}")
    if tcfg.pretrain_layout == "packed" and cfg.env.max_episode_steps < tcfg.pretrain_max_steps:
        raise ValueError(f"train.pretrain_layout 'packed' needs env.max_episode_steps >= train.pretrain_max_steps "
                         f"({tcfg.pretrain_max_steps}), got {cfg.env.max_episode_steps}")
    check_compute_dtype(mcfg.compute_dtype)
    if tcfg.perceive_chunk < 0:
        raise ValueError(f"train.perceive_chunk must be >= 0 (0: one chunk), got {tcfg.perceive_chunk}")

    def model_step(params, agent, obs, text, key):
        k_pp, k_pl = split_key(key, 2)
        feats = model_lib.perceive(params, obs, mcfg, key=k_pp, train=True)
        return model_lib.plan(params, agent, feats, obs.pose, text, mcfg, key=k_pl, train=True)

    def plan_step(params, agent, feats, pose, text, key):
        return model_lib.plan(params, agent, feats, pose, text, mcfg, key=key, train=True, with_og=False)

    step_fn = jax.checkpoint(model_step) if tcfg.remat else model_step
    plan_fn = jax.checkpoint(plan_step) if tcfg.remat else plan_step

    def add_sap(sap_sum, sap_n, agent, out, pose, ok, episode):
        """The step's SAP terms (expert label on the agent's graph) added, weighted by its valid episodes."""
        label = expert_node(agent.graph, out.scores.allowed, episode, pose[:, :2], tcfg.expert_stop_radius,
                            env.cfg.success_distance)
        sap = sap_loss(out.scores, out.cand_node, out.cand_mask, label, ok, mcfg)
        n_t = ok.astype(jnp.float32).sum()
        return {kk: sap_sum[kk] + sap[kk] * n_t for kk in sap_sum}, sap_n + n_t

    jit_m, jit_rad = float(tcfg.pose_jitter_m), float(np.deg2rad(tcfg.heading_jitter_deg))

    def path_poses(extras, episode, tables, steps, k_reset):
        """`training_poses` of the mini-batch; the jitter's key is folded from the reset key (a new draw from
        the loss's key split would change the draws of every existing config)."""
        return training_poses(extras.ref_path, extras.ref_mask, episode.start_pose, steps, tcfg.pretrain_max_steps,
                              tables, extras.house, spec, jax.random.fold_in(k_reset, 0x717), jit_m, jit_rad)

    def scan_layout(params, episode, extras, tables, text, k_reset, k_loop, pick, last):
        """Render, perceive and plan inside one scan over all pretrain_max_steps steps (every slot, padding
        included)."""
        b = extras.tokens.shape[0]
        state = jax.vmap(env.reset)(jax.random.split(k_reset, b), episode)
        agent = model_lib.init_agent_state(mcfg, b)
        poses, valid = path_poses(extras, episode, tables, tcfg.pretrain_max_steps, k_reset)
        zero_inter = {k: jnp.zeros(()) for k in INTERMEDIATE_TERMS}
        carry0 = (state, agent, jnp.zeros((b, mcfg.bev_size ** 2, mcfg.d_model)),
                  jnp.zeros((b, mcfg.num_object_queries)), jnp.zeros((b, mcfg.num_object_queries, 2)),
                  jnp.zeros((b, mcfg.num_object_queries, mcfg.num_object_classes)), zero_inter, _zero_sap(),
                  jnp.zeros(()))

        def body(carry, xs):
            state, agent, bev_pick, og_last, objw_last, objl_last, inter_sum, sap_sum, sap_n = carry
            t, pose, ok, k = xs
            state = jax.vmap(env.teleport)(state, pose[:, :2], pose[:, 2])
            obs = agent_env.observation(env, state, cfg, tables, extras.house, discrete=False,   # predicted cands
                                        external=external_source(params, cfg))
            agent, out = step_fn(params, agent, obs, text, k)
            f = out.features
            targets = Targets(**batch_targets(tables, extras.house, obs.pose, spec))
            inter = per_example_intermediate(f, targets, mcfg)
            w = ok.astype(jnp.float32)
            inter_sum = {kk: inter_sum[kk] + (inter[kk] * w).sum() for kk in INTERMEDIATE_TERMS}
            sap_sum, sap_n = add_sap(sap_sum, sap_n, agent, out, obs.pose, ok, episode)
            here = lambda sel, new, old: jnp.where(sel.reshape(sel.shape + (1,) * (new.ndim - 1)), new, old)
            bev_pick = here(pick == t, f.bev, bev_pick)
            og_last = here(last == t, out.og_logits, og_last)
            objw_last = here(last == t, out.obj_world, objw_last)
            objl_last = here(last == t, f.obj_logits, objl_last)
            return (state, agent, bev_pick, og_last, objw_last, objl_last, inter_sum, sap_sum, sap_n), None

        keys = jax.random.split(k_loop, tcfg.pretrain_max_steps)
        xs = (jnp.arange(tcfg.pretrain_max_steps), poses, valid, keys)
        carry, _ = jax.lax.scan(body, carry0, xs)
        _, _, bev_pick, og_last, objw_last, objl_last, inter_sum, sap_sum, sap_n = carry
        return PathSums(inter_sum, sap_sum, sap_n, bev_pick, og_last, objw_last, objl_last, valid.sum())

    def packed_layout(params, episode, extras, tables, text, k_reset, k_loop, pick, last):
        """Render and perceive every valid pose of the mini-batch as one packed batch (`pose_packing`), the
        intermediate losses over it; then only the planner in a scan over min(pretrain_max_steps, Lp) steps (no
        episode has a valid pose beyond its path's Lp points), reading each step's features from the packed ones.
        The same losses as `scan_layout` (its keys split the same way for the planner; with model.dropout > 0
        the perception trunk and the OG head draw their masks from other keys)."""
        b, lp = extras.ref_mask.shape
        steps = min(tcfg.pretrain_max_steps, lp)
        poses, valid = path_poses(extras, episode, tables, steps, k_reset)
        pk = pack_indices(valid, pack_size(b, tcfg.pretrain_max_steps, lp))
        state = packed_states(env, episode, pk.episode, poses.reshape(-1, 3)[pk.src], k_reset)
        house = extras.house[pk.episode]
        # pretraining replays reference paths with the predicted candidates (env.candidates applies from fine-tuning)
        obs = parallel.shard_batch(agent_env.observation(env, state, cfg, tables, house, discrete=False,
                                                         external=external_source(params, cfg)), mesh)
        keys = jax.random.split(k_loop, tcfg.pretrain_max_steps)             # the scan layout's step keys
        k_perceive, k_og = jax.random.split(jax.random.fold_in(k_loop, tcfg.pretrain_max_steps))
        feats = perceive_packed(params, obs, k_perceive)
        targets = Targets(**batch_targets(tables, house, obs.pose, spec))
        inter = per_example_intermediate(feats, targets, mcfg)
        w = pk.ok.astype(jnp.float32)
        inter_sum = {kk: (inter[kk] * w).sum() for kk in INTERMEDIATE_TERMS}

        step_feats = jax.tree_util.tree_map(lambda x: x[pk.slot], planner_features(feats))   # (T', B, ...)
        step_pose = obs.pose[pk.slot]

        def body(carry, xs):
            agent, sap_sum, sap_n = carry
            f, pose, ok, k = xs
            agent, out = plan_fn(params, agent, f, pose, text, split_key(k, 2)[1])
            sap_sum, sap_n = add_sap(sap_sum, sap_n, agent, out, pose, ok, episode)
            return (agent, sap_sum, sap_n), None

        carry0 = (model_lib.init_agent_state(mcfg, b), _zero_sap(), jnp.zeros(()))
        (_, sap_sum, sap_n), _ = jax.lax.scan(body, carry0, (step_feats, step_pose, valid, keys[:steps]))
        cols = jnp.arange(b)
        at_pick, at_last = pk.slot[jnp.minimum(pick, steps - 1), cols], pk.slot[jnp.minimum(last, steps - 1), cols]
        f_last = jax.tree_util.tree_map(lambda x: x[at_last], feats)
        og_last = model_lib.ground_objects(params, f_last, text, mcfg, key=k_og, train=True)
        objw_last = to_world_frame(f_last.obj_boxes[..., :2], obs.pose[at_last])
        return PathSums(inter_sum, sap_sum, sap_n, feats.bev[at_pick], og_last, objw_last, f_last.obj_logits,
                        valid.sum())

    def perceive_packed(params, obs, key):
        """model.perceive over the packed batch (P, ...): at once, or (train.perceive_chunk > 0) in chunks of that
        many entries, each rematerialised in the backward pass (its activations not kept)."""
        p, c = obs.pose.shape[0], tcfg.perceive_chunk
        if c <= 0 or c >= p:
            return model_lib.perceive(params, obs, mcfg, key=key, train=True)
        n = -(-p // c)
        rows = jnp.arange(n * c) % p                                         # the last chunk padded with repeats
        chunks = jax.tree_util.tree_map(lambda x: x[rows].reshape((n, c) + x.shape[1:]), obs)
        one = jax.checkpoint(lambda o, k: model_lib.perceive(params, o, mcfg, key=k, train=True))
        out = jax.lax.map(lambda a: one(*a), (chunks, jax.random.split(key, n)))
        return jax.tree_util.tree_map(lambda x: x.reshape((n * c,) + x.shape[2:])[:p], out)

    layout = {"scan": scan_layout, "packed": packed_layout}[tcfg.pretrain_layout]

    def path_sums(params, episode, extras, tables, keys) -> PathSums:
        """The instruction encoded and the mini-batch replayed along its paths in the configured layout.
        keys: (text dropout, reset, the steps, MLM's step)."""
        k_text, k_reset, k_loop, k_pick = keys
        b = extras.tokens.shape[0]
        text = model_lib.encode_instruction(params, extras.tokens, extras.tok_mask, mcfg, key=k_text, train=True)
        n_valid = jnp.minimum(jnp.maximum(extras.ref_mask.sum(-1), 1), tcfg.pretrain_max_steps)    # (B,)
        pick = jax.random.randint(k_pick, (b,), 0, n_valid)                            # MLM's step
        return layout(params, episode, extras, tables, text, k_reset, k_loop, pick, n_valid - 1)

    def pretrain_loss(params, episode, extras, tables, key, stage):
        params = cast_kernels(params, mcfg.compute_dtype)        # once, not per planning step
        k_text, k_reset, k_loop, k_task, k_pick, k_mlm = jax.random.split(key, 6)
        sums = path_sums(params, episode, extras, tables, (k_text, k_reset, k_loop, k_pick))
        bev_pick, og_last, objw_last, objl_last = sums.bev_pick, sums.og_last, sums.objw_last, sums.objl_last
        n_steps = jnp.maximum(sums.n_valid, 1).astype(jnp.float32)
        terms = {k: v / n_steps for k, v in sums.inter_sum.items()}
        sap_means = {k: v / jnp.maximum(sums.sap_n, 1.0) for k, v in sums.sap_sum.items()}

        # one auxiliary task per mini-batch
        task = jnp.where(stage == 1, len(TASKS) - 1, jax.random.categorical(k_task, logp)).astype(jnp.int32)
        tgt = jnp.maximum(extras.target_object, 0)
        og_valid = extras.target_object >= 0

        def mlm_branch(_):
            return tcfg.w_mlm * mlm_loss(params["text"], params["heads"]["mlm"], extras.tokens, extras.tok_mask,
                                         bev_pick, k_mlm, mcfg, special_ids=special_ids, mask_id=mask_id,
                                         train=True)

        def sap_branch(_):
            return tcfg.w_sap * sap_means["sap"]

        def og_branch(_):
            t_xy = jnp.take_along_axis(tables.obj_xy[extras.house], tgt[:, None, None], 1)[:, 0]
            t_cls = jnp.take_along_axis(tables.obj_cls[extras.house], tgt[:, None], 1)[:, 0]
            label = og_target(jax.lax.stop_gradient(objw_last), jax.lax.stop_gradient(objl_last), t_xy, t_cls)
            return tcfg.w_og * og_loss(og_last, label, og_valid)

        def none_branch(_):
            return jnp.zeros(())

        aux = jax.lax.switch(task, [mlm_branch, sap_branch, og_branch, none_branch], None)
        terms = {**terms, "aux": aux, "sap": sap_means["sap"]}
        terms["intermediate"] = jnp.where(stage == 1, _perception_total(terms, mcfg), _full_total(terms, mcfg))
        terms["total"] = tcfg.w_intermediate * terms["intermediate"] + terms["aux"]
        metrics = {**terms, **{k: v for k, v in sap_means.items() if k != "sap"}, "task": task,
                   "agent_steps": sums.n_valid.astype(jnp.float32)}
        return terms["total"], metrics

    def pretrain_step(state, data: TrainData, stage, it, poison):
        key, k_batch, k_loss = jax.random.split(state["key"], 3)
        idx = sample_indices(k_batch, data.ep_house.shape[0], tcfg.pretrain_batch)
        episode, extras = parallel.shard_batch(episode_batch(data, idx), mesh)
        params = state["params"]
        s1, s2, _ = masks_for(params)
        (loss, metrics), grads = jax.value_and_grad(pretrain_loss, has_aux=True)(params, episode, extras,
                                                                                 data.tables, k_loss, stage)
        loss, metrics = inject_nan(loss, metrics, PRETRAIN_TERMS, it, poison)
        later = stage != 1              # leaves that train in stage 2 only; the perception ones train in both
        trainable = jax.tree_util.tree_map(lambda a, b: a if a == b else (later if b else ~later), s1, s2)
        new_params, new_opt, stats = adamw_update(grads, state["opt"], params, p_optim, trainable=trainable,
                                                  guard=loss)
        return {"params": new_params, "opt": new_opt, "key": key}, {**metrics, **stats}

    # ------------------------------------------------------------------------------------ fine-tuning
    tw, sw = float(tcfg.teacher_weight), float(tcfg.student_weight)
    if tw < 0 or sw < 0 or tw + sw <= 0:
        raise ValueError(f"train.teacher_weight / student_weight must be >= 0 with a positive sum, got {tw}, {sw}")

    queue = 1 + tcfg.finetune_refills       # episodes per rollout slot (finetune_rollout's module docstring)

    def finetune_loss(trained, frozen, episode, tokens, tok_mask, house, adjacency, tables, key):
        """Inputs: B * queue pooled episodes, slot-major (row i * queue + j: slot i's j-th). Each group (teacher,
        student) rolls out the same B slots, so a slot's queue sits beside it in the 2B-slot pool (and on its
        device when the batch is sharded). ce_*: mean CE over the group's counted steps (all its episodes); sr_ and
        ne_ over the last group's scored episodes (those that ran a step); episodes_done: episodes that ended
        within the scan, both groups."""
        b = tokens.shape[0] // queue
        groups = [g for g, wgt in (("teacher", tw), ("student", sw)) if wgt > 0]
        rep = len(groups)

        def cat(x):      # (B * queue, ...) -> (rep * B * queue, ...), the copies stacked along the slot axis
            if rep == 1:
                return x
            x = x.reshape((b, queue) + x.shape[1:])
            return jnp.concatenate([x] * rep, 0).reshape((rep * b * queue,) + x.shape[2:])

        ep2 = jax.tree_util.tree_map(cat, episode)
        teacher = jnp.concatenate([jnp.full((b,), g == "teacher") for g in groups])
        ep2, tok2, mask2, house2, adj2, teacher = parallel.shard_batch(
            (ep2, cat(tokens), cat(tok_mask), cat(house), cat(adjacency), teacher), mesh)
        out = finetune_rollout(trained, frozen, ep2, tok2, mask2, teacher, key, env=env, cfg=cfg,
                               tables=tables, house=house2, adjacency=adj2)
        terms = {}
        for i, g in enumerate(groups):
            rows = slice(i * b, (i + 1) * b)
            terms[f"ce_{g}"] = out.ce[:, rows].sum() / jnp.maximum(out.counted[:, rows].sum(), 1)
        terms["total"] = sum((tw if g == "teacher" else sw) * terms[f"ce_{g}"] for g in groups)
        if tcfg.goal_dist_weight > 0:       # both groups' counted steps alike
            terms["goal_dist"] = out.goal.sum() / jnp.maximum(out.counted.sum(), 1)
            terms["total"] = terms["total"] + tcfg.goal_dist_weight * terms["goal_dist"]
        last = slice((rep - 1) * b * queue, None)           # the last group's pooled episodes
        scored = out.scored[last]
        n_scored = jnp.maximum(scored.sum(), 1)
        succ = (out.final_geodesic[last] <= env.cfg.success_distance) & out.stopped[last] & scored
        metrics = {**terms, "sr_" + groups[-1]: succ.sum() / n_scored,
                   "ne_" + groups[-1]: jnp.where(scored, out.final_geodesic[last], 0.0).sum() / n_scored,
                   "agent_steps": out.active.sum().astype(jnp.float32),
                   "episodes_done": out.finished.sum().astype(jnp.float32),
                   # STOP the only choice: such steps are counted with a CE of exactly 0, so a 0 loss with
                   # this near 1 means the waypoints, not the planner, left nothing to learn
                   "single_choice": ((out.choices <= 1) & out.counted).sum() / jnp.maximum(out.counted.sum(), 1),
                   "low_level_steps": out.low_level_steps.sum().astype(jnp.float32)}
        return terms["total"], metrics

    def finetune_step(state, data: TrainData, it, poison):
        key, k_batch, k_loss = jax.random.split(state["key"], 3)
        idx = sample_indices(k_batch, data.ep_house.shape[0], tcfg.finetune_batch * queue)
        episode, extras = episode_batch(data, idx)
        params = state["params"]
        trained = {k: v for k, v in params.items() if k in tcfg.finetune_modules}
        frozen = {k: v for k, v in params.items() if k not in tcfg.finetune_modules}
        _, _, ft = masks_for(params)
        (loss, metrics), g_trained = jax.value_and_grad(finetune_loss, has_aux=True)(
            trained, frozen, episode, extras.tokens, extras.tok_mask, extras.house, extras.adjacency,
            data.tables, k_loss)
        loss, metrics = inject_nan(loss, metrics, FINETUNE_TERMS, it, poison)
        grads = {**jax.tree_util.tree_map(jnp.zeros_like, frozen), **g_trained}
        new_params, new_opt, stats = adamw_update(grads, state["opt"], params, f_optim, trainable=ft, guard=loss)
        return {"params": new_params, "opt": new_opt, "key": key}, {**metrics, **stats}

    return TrainFns(init=init, pretrain_step=pretrain_step, finetune_init=finetune_init, finetune_step=finetune_step,
                    masks=masks_for, pretrain_loss=pretrain_loss, path_sums=path_sums, env=env, tasks=TASKS,
                    task_probs=probs)


def jit_steps(fns: TrainFns, mesh=None, donate: bool = False):
    """(pretrain_step, finetune_step) compiled with replicated state and data on `mesh` (None: default device).
    donate=True donates the input state's buffers (the trainer's loop; not for callers that reuse the state)."""
    kw = {}
    if mesh is not None:
        rep = parallel.replicated(mesh)
        kw = dict(in_shardings=None, out_shardings=rep)
    dn = (0,) if donate else ()
    pre = jax.jit(fns.pretrain_step, donate_argnums=dn, **kw)
    fin = jax.jit(fns.finetune_step, donate_argnums=dn, **kw)
    return pre, fin


# train.* fields that only the trainer's host loop reads: runs that differ in nothing else share compiled programs
LOOP_FIELDS = ("data_root", "compile_ahead", "xla_options", "pretrain_seconds", "finetune_seconds", "log_every",
               "ckpt_every", "keep_checkpoints", "evaluate", "debug_nan_iter", "debug_nan_term")


def program_config(cfg):
    """cfg with everything the step programs do not read reset to its default (the name, the seed, which only
    reaches them through the state's key, the eval section, the trainer-loop fields), so that equal program
    configs mean equal programs. The renderer's slot limits are resolved first (`train_data.env_config`): the
    dataset they come from is named by the fields reset here."""
    cfg = dataclasses.replace(cfg, env=env_config(cfg))
    tdef = type(cfg.train)()
    train = dataclasses.replace(cfg.train, **{f: getattr(tdef, f) for f in LOOP_FIELDS})
    return dataclasses.replace(cfg, name="", seed=0, train=train, eval=type(cfg.eval)())


def compiled_steps(cfg, mesh=None) -> tuple[TrainFns, Callable, Callable]:
    """(make_train(cfg), pretrain_step, finetune_step jitted with donation) for `cfg`, one per program config in a
    process: a second run in the same process (a time-budgeted run, a resumed one, the tests' runs) traces and
    compiles nothing again, since JAX caches both per jitted function."""
    return _steps(program_config(cfg), mesh)


@functools.lru_cache(maxsize=4)
def _steps(pcfg, mesh):
    fns = make_train(pcfg, mesh=mesh)
    return (fns,) + jit_steps(fns, mesh, donate=True)

