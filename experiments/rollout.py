"""The evaluation rollout: a batch of episodes, any policy, one compiled program.

    out = rollout_fn(cfg, spec)(params, batch, tables, policy_id, discrete, step_limit, key, quorum)

Every planning step of an episode asks the policy for an action (STOP, or a list of hop positions in the world
frame) and the environment executes it: continuous mode (SynR2R-CE, SynRxR-CE) walks to each hop in turn
(`NavEnv.walk_start` / `walk_action`: move_to hop by hop, MJX physics, low-level FORWARD / TURN actions), discrete
mode (SynREVERIE) teleports along navigation-graph edges (each hop to the neighbouring viewpoint nearest the hop
position). Metrics are computed at the end inside the same program (`p3nav_jax.metrics.navigation_metrics_batch`,
`reverie_metrics_batch`).

Schedule: one `lax.while_loop` whose iteration is a planning round (if due) and then one low-level action of
every walking episode. A planning round decides the next step of every running episode whose last step is over;
it is due once at least `quorum` (eval.plan_quorum) of the running episodes wait, or when none walks. With
quorum 1 the batch plans in lock-step (a step lasts as long as the batch's longest walk: the time of a batch is
about the sum over steps of the slowest walk, which made continuous-mode evaluation on a GPU, where each action
is tens of milliseconds of latency-bound MJX physics, take many minutes); smaller quorums let episodes plan as
their own walks end, so the loop lasts about as long as the episode with the most actions, at the price of more
planning rounds (each one runs the policy on the whole batch). An episode's decisions depend only on its own
state, key and step (per-episode keys), so the per-episode results are the same under every quorum (tested);
only `RolloutOutput.rounds` / `iterations` change.

The policy, the mode and the step limit are traced scalars, so ONE compiled program serves every policy
(`lax.switch`: only the chosen branch runs) and every family (`lax.cond` between the two executors); only the
batch shapes (`Sizes`), the configs and the `RolloutSpec` are static. Policies (`POLICIES`):
- model:   the P3Nav agent (`p3nav_jax.model.agent_step`) with argmax actions; its hop list on the graph memory
           (at most `max_hops` hops per planning step, as in fine-tuning) is executed hop by hop.
- random:  continuous: a random waypoint (heading uniform, distance uniform in [random_min, random_max]);
           discrete: a uniformly random neighbouring viewpoint; STOP with probability random_stop_prob per step.
- forward: continuous: FORWARD only (move_to toward a point FORWARD_AIM metres straight ahead, so it never turns;
           at most max_move_steps actions per planning step), STOP once a move was blocked;
           discrete: the unvisited neighbour closest to straight ahead (within +-60 deg), STOP when none.
- expert:  the shortest viewpoint path to the goal (all remaining hops at once; a hop that gets blocked is
           skipped), STOP after its last viewpoint; names the target object (REVERIE). Its SR must be about
           100 %: a check of the whole pipeline.

Conventions: an episode ends at STOP, at the family's planning-step limit (the agent stops where it is, as in
ETPNav), or after `env.max_episode_steps` low-level actions (VLN-CE's 500). STOP is recorded by setting the
environment's `done` flag and counting one action, which is exactly what `NavEnv.step(state, STOP)` does, without
running its (vmapped, hence unconditional) physics branch. The evaluation env records every pose
(`max_path_len >= max_episode_steps + 1`), so trajectories are complete.

Metric conventions (REFERENCE.md, `p3nav_jax.metrics`): success within 3 m geodesic (`<=`, metrics.within_success);
SPL over the Euclidean executed path; nDTW against the episode's dense ground-truth locations (the gt file's
`locations`, 0.25 m apart, which is what VLN-CE's NDTW measure reads), executed positions deduplicated as VLN-CE
does; REVERIE success = the final viewpoint sees the target (`success_viewpoints`), RGS = the grounded object id
equals the target id.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import time
from dataclasses import dataclass
from typing import Any, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx import targets as T
from envs_mjx.env import EpisodeArrays, NavEnv, State, make_env, wrap_angle
from envs_mjx.episodes import REVERIE_GOAL_RADIUS
from envs_mjx.navgraph import geodesic_lookup
from p3nav_jax import metrics as MT
from p3nav_jax import model as M

__all__ = ["POLICIES", "POLICY_ID", "FAMILIES", "FAMILY_ALIASES", "canonical_family", "HostEpisode", "Sizes",
           "EvalBatch", "RolloutSpec", "RolloutOutput", "PolicyState", "Action", "eval_env_config",
           "rollout_spec", "stack_batch", "rollout_fn", "run_batches", "family_metrics",
           "TABLE_METRICS", "panorama_order"]

POLICIES = ("model", "random", "forward", "expert")
POLICY_ID = {p: i for i, p in enumerate(POLICIES)}
FAMILIES = ("SynR2R-CE", "SynRxR-CE", "SynREVERIE")
FAMILY_ALIASES = {"r2r": "SynR2R-CE", "rxr": "SynRxR-CE", "reverie": "SynREVERIE"}
DISCRETE_FAMILIES = ("SynREVERIE",)
# metrics each family reports (paper Tables 1 and 2), all as per-episode values
TABLE_METRICS = {"SynR2R-CE": ("ne", "osr", "sr", "spl", "ndtw", "sdtw"),
                 "SynRxR-CE": ("ne", "osr", "sr", "spl", "ndtw", "sdtw"),
                 "SynREVERIE": ("sr", "spl", "rgs", "rgspl")}
FORWARD_CONE = math.pi / 3          # discrete forward baseline: neighbours within +-60 deg count as ahead
FORWARD_AIM = 1000.0                # metres: sliding along a wall never moves the bearing of so far a point by a turn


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


def _round_up(n: int, m: int) -> int:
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


# ================================================================================================ static spec
class RolloutSpec(NamedTuple):
    """Static knobs of the compiled rollout (hashable)."""
    max_steps: int               # scan length: the largest planning-step limit of the families evaluated
    max_hops: int                # hops executed per planning step
    record: bool                 # also return the model's per-step outputs (pictures)
    grounding_radius: float
    random_stop_prob: float
    random_min_distance: float
    random_max_distance: float
    log_steps: bool = False      # print a line per planning step (eval.log_steps)


def step_limit(cfg, family: str) -> int:
    e = cfg.eval
    return {"SynR2R-CE": e.max_steps_r2r, "SynRxR-CE": e.max_steps_rxr, "SynREVERIE": e.max_steps_reverie}[
        canonical_family(family)]


def rollout_spec(cfg, families=FAMILIES, record: bool = False) -> RolloutSpec:
    e = cfg.eval
    hops = e.max_hops if e.max_hops > 0 else int(getattr(getattr(cfg, "train", None), "max_hops", 8))
    if hops < 1:
        raise ValueError(f"eval.max_hops = {e.max_hops} (train.max_hops = {hops}): expected >= 1")
    for f in ("max_steps_r2r", "max_steps_rxr", "max_steps_reverie", "batch_size"):
        if getattr(e, f) < 1:
            raise ValueError(f"eval.{f} = {getattr(e, f)}: expected >= 1")
    return RolloutSpec(max(step_limit(cfg, f) for f in families), min(hops, cfg.model.graph_max_nodes - 1),
                       bool(record), float(e.grounding_radius), float(e.random_stop_prob),
                       float(e.random_min_distance), float(e.random_max_distance), bool(e.log_steps))


def eval_env_config(env_cfg):
    """The environment config of evaluation: the pose history holds every action of an episode."""
    need = env_cfg.max_episode_steps + 1
    if env_cfg.agent.max_path_len >= need:
        return env_cfg
    return dataclasses.replace(env_cfg, agent=dataclasses.replace(env_cfg.agent, max_path_len=need))


# ================================================================================================ policies
class PolicyState(NamedTuple):
    """Carried across planning steps for every policy (one structure for all lax.switch branches)."""
    agent: M.AgentState          # the model's graph memory
    text: M.Instruction          # the encoded instruction
    expert_idx: jax.Array        # (B,) next expert viewpoint
    blocked: jax.Array           # (B,) the last executed hop was blocked (forward baseline)
    visited: jax.Array           # (B, V) viewpoints stood on (discrete baselines)
    pred_object: jax.Array       # (B,) grounded object id of the last active step, -1 none
    stopped: jax.Array           # (B,) the episode ended by STOP (the policy's or the step limit's)


class Action(NamedTuple):
    stop: jax.Array              # (B,) bool
    hops: jax.Array              # (B, H, 2) world-frame positions, executed in order
    hop_mask: jax.Array          # (B, H) bool
    pred_object: jax.Array       # (B,) int32 object id named by the agent (-1 none)


class RolloutOutput(NamedTuple):
    """metrics: dict of (B,) per-episode values (both navigation and REVERIE metrics; `family_metrics` picks);
    path (B, L, 3) executed poses, path_len (B,); planning_steps (B,) steps taken; actions (B,) low-level actions
    (STOP included); pred_object (B,); final_vp (B,) nearest viewpoint at the end; stopped (B,) ended by STOP (not
    by the action budget); trace: per planning step (leading axis T) pose (T, B, 3) at decision time, active (T, B),
    stop, hops, hop_mask; records: the model's per-step outputs (T, B, ...) when spec.record, else {}; rounds ()
    planning rounds and iterations () loop iterations (each one low-level action of every walking episode) the
    batch took: its schedule, which `plan_quorum` sets and the per-episode results do not depend on."""
    metrics: dict
    path: jax.Array
    path_len: jax.Array
    planning_steps: jax.Array
    actions: jax.Array
    pred_object: jax.Array
    final_vp: jax.Array
    stopped: jax.Array
    trace: dict
    records: dict
    rounds: jax.Array
    iterations: jax.Array


def _nearest_vp(batch: EvalBatch, xy: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(B,) nearest valid viewpoint to xy (B, 2) and its distance."""
    d = jnp.linalg.norm(batch.viewpoints - xy[:, None, :], axis=-1)
    d = jnp.where(batch.vp_mask, d, jnp.inf)
    i = jnp.argmin(d, -1).astype(jnp.int32)
    return i, jnp.take_along_axis(d, i[:, None], 1)[:, 0]


def _single_hop(target: jax.Array, hops: int, stop: jax.Array) -> tuple[jax.Array, jax.Array]:
    b = target.shape[0]
    pos = jnp.zeros((b, hops, 2), jnp.float32).at[:, 0].set(target)
    mask = jnp.zeros((b, hops), bool).at[:, 0].set(~stop)
    return pos, mask


def _ground_objects(obj_world: jax.Array, og_logits: jax.Array, batch: EvalBatch, radius: float) -> jax.Array:
    """The model's REVERIE answer: the object query with the highest grounding logit names the nearest scene
    object (centre within `radius` of the query's predicted box centre), else -1 (no object)."""
    q = jnp.argmax(og_logits, -1)
    xy = jnp.take_along_axis(obj_world, q[:, None, None], 1)[:, 0]                       # (B, 2)
    d = jnp.where(batch.obj_mask, jnp.linalg.norm(batch.obj_xy - xy[:, None], axis=-1), jnp.inf)
    o = jnp.argmin(d, -1).astype(jnp.int32)
    return jnp.where(jnp.take_along_axis(d, o[:, None], 1)[:, 0] <= radius, o, -1)


def panorama_order(num_views: int) -> np.ndarray:
    """View indices left to right for a panorama strip with the forward view in the middle (view k looks at
    yaw 2 pi k / K counter-clockwise, so larger k is further left)."""
    k = num_views
    return np.array([(k // 2 - i) % k for i in range(k)])


class _Policies:
    """The four policies as lax.switch branches: (params, ps, st, batch, tables, keys, t, discrete) ->
    (ps, Action, record); keys (B,) and t (B,) are each episode's key and planning step (episodes of one batch
    may be at different steps), so an episode's decisions never depend on the rest of its batch."""

    def __init__(self, cfg, env: NavEnv, spec: RolloutSpec):
        self.cfg, self.env, self.spec = cfg, env, spec
        self.tspec = T.target_spec(cfg.model, cfg.data, cfg.env.scene) if cfg.model.external_waypoints else None

    # --------------------------------------------------------------------------------------------- model
    def _observe(self, st: State):
        return jax.vmap(self.env.observe)(st)

    def _external(self, st: State, batch: EvalBatch, tables):
        """External candidates (the ablations without our waypoint decoder): the dataset's ground-truth waypoints
        (`targets.waypoint_targets`: navigable viewpoints within 3.25 m in a straight line), standing in for the
        external BridgeGap predictor the paper uses; the nearest num_waypoints, agent frame."""
        p = self.cfg.model.num_waypoints
        pos, mask = jax.vmap(lambda h, pose: T.waypoint_targets(tables, h, pose, self.tspec))(batch.house, st.pose)
        if pos.shape[1] < p:
            pad = p - pos.shape[1]
            pos, mask = jnp.pad(pos, ((0, 0), (0, pad), (0, 0))), jnp.pad(mask, ((0, 0), (0, pad)))
        return pos[:, :p], mask[:, :p]

    def model(self, params, ps: PolicyState, st: State, batch: EvalBatch, tables, keys, t, discrete):
        obs = self._observe(st)
        ext = self._external(st, batch, tables) if self.cfg.model.external_waypoints else (None, None)
        aobs = M.AgentObs(rgb=obs.rgb, depth=obs.depth, pose=obs.pose, ext_waypoints=ext[0], ext_waypoint_mask=ext[1])
        agent, out = M.agent_step(params, ps.agent, aobs, ps.text, self.cfg.model)
        h = self.spec.max_hops
        nodes = out.path[:, :h]
        hops = jnp.take_along_axis(agent.graph.pos, jnp.maximum(nodes, 0)[..., None], 1)
        mask = (nodes >= 0) & ~out.stop[:, None]
        pred = _ground_objects(out.obj_world, out.og_logits, batch, self.spec.grounding_radius)
        act = Action(stop=out.stop, hops=hops, hop_mask=mask, pred_object=pred)
        return ps._replace(agent=agent), act, self._model_record(obs, out, agent) if self.spec.record else {}

    @staticmethod
    def _model_record(obs, out: M.StepOutput, agent: M.AgentState) -> dict:
        f = out.features
        g = agent.graph
        return {"rgb": (jnp.clip(obs.rgb, 0, 1) * 255).astype(jnp.uint8), "depth": obs.depth.astype(jnp.float16),
                "heatmap": f.heatmap, "cand_pos": f.cand_pos, "cand_world": out.cand_world, "cand_mask": out.cand_mask,
                "cand_score": f.cand_score, "cand_node": out.cand_node, "obj_world": out.obj_world,
                "obj_boxes": f.obj_boxes, "obj_score": jax.nn.sigmoid(f.obj_logits).max(-1),
                "obj_cls": jnp.argmax(f.obj_logits, -1).astype(jnp.int32), "og_logits": out.og_logits,
                "s_local": out.scores.s_local, "s_final": out.scores.s_final, "allowed": out.scores.allowed,
                "node_pos": g.pos, "node_valid": g.valid, "node_visited": g.visited, "cur_node": out.cur_node,
                "node": out.node}

    # -------------------------------------------------------------------------------------------- random
    def random(self, params, ps, st, batch, tables, keys, t, discrete):
        s = self.spec
        b = st.pose.shape[0]
        ks = jax.vmap(lambda k: jax.random.split(k, 4))(keys)            # per episode: its draws depend on
        uniform = jax.vmap(lambda k, lo, hi: jax.random.uniform(k, minval=lo, maxval=hi), (0, None, None))
        stop = uniform(ks[:, 0], 0.0, 1.0) < s.random_stop_prob          # (episode, step) alone, not on the batch

        def cont():
            ang = st.pose[:, 2] + uniform(ks[:, 1], -math.pi, math.pi)
            d = uniform(ks[:, 2], s.random_min_distance, s.random_max_distance)
            return st.pose[:, :2] + d[:, None] * jnp.stack([jnp.cos(ang), jnp.sin(ang)], -1), stop

        def disc():
            cur, _ = _nearest_vp(batch, st.pose[:, :2])
            nb = jnp.take_along_axis(batch.adjacency, cur[:, None, None], 1)[:, 0] & batch.vp_mask
            logits = jnp.where(nb, 0.0, -jnp.inf)
            v = jax.vmap(jax.random.categorical)(ks[:, 3], jnp.where(nb.any(-1, keepdims=True), logits, 0.0))
            xy = jnp.take_along_axis(batch.viewpoints, v[:, None, None], 1)[:, 0]
            return xy, stop | ~nb.any(-1)

        target, stop = jax.lax.cond(discrete, disc, cont)
        hops, mask = _single_hop(target, s.max_hops, stop)
        return ps, Action(stop, hops, mask, jnp.full((b,), -1, jnp.int32)), {}

    # ------------------------------------------------------------------------------------------- forward
    def forward(self, params, ps, st, batch, tables, keys, t, discrete):
        s = self.spec
        b = st.pose.shape[0]
        yaw = st.pose[:, 2]

        def cont():
            ahead = st.pose[:, :2] + FORWARD_AIM * jnp.stack([jnp.cos(yaw), jnp.sin(yaw)], -1)
            return ahead, ps.blocked

        def disc():
            cur, _ = _nearest_vp(batch, st.pose[:, :2])
            nb = (jnp.take_along_axis(batch.adjacency, cur[:, None, None], 1)[:, 0] & batch.vp_mask & ~ps.visited)
            v = batch.viewpoints - st.pose[:, None, :2]
            dev = jnp.abs(wrap_angle(jnp.arctan2(v[..., 1], v[..., 0]) - yaw[:, None]))
            dev = jnp.where(nb, dev, jnp.inf)
            j = jnp.argmin(dev, -1)
            ok = jnp.take_along_axis(dev, j[:, None], 1)[:, 0] <= FORWARD_CONE
            return jnp.take_along_axis(batch.viewpoints, j[:, None, None], 1)[:, 0], ~ok

        target, stop = jax.lax.cond(discrete, disc, cont)
        hops, mask = _single_hop(target, s.max_hops, stop)
        return ps, Action(stop, hops, mask, jnp.full((b,), -1, jnp.int32)), {}

    # -------------------------------------------------------------------------------------------- expert
    def expert(self, params, ps, st, batch, tables, keys, t, discrete):
        """All remaining viewpoints of the shortest path as hops. The executor advances expert_idx past every hop
        it reached, or gave up on as blocked (the expert then heads straight for the following viewpoint)."""
        h = self.spec.max_hops
        le = batch.expert_path.shape[1]
        idx = ps.expert_idx
        n = batch.expert_mask.sum(-1)
        stop = idx >= n
        sel = jnp.clip(idx[:, None] + jnp.arange(h)[None], 0, le - 1)
        hops = jnp.take_along_axis(batch.expert_path, sel[..., None], 1)
        mask = ((idx[:, None] + jnp.arange(h)[None]) < n[:, None]) & ~stop[:, None]
        return ps, Action(stop, hops, mask, batch.target_object), {}


# ================================================================================================ execution
def _select(mask, new, old):
    """Per-episode choice between two batched pytrees: new where mask (B,), else old."""
    return jax.tree_util.tree_map(lambda a, b: jnp.where(_bcast(mask, a), a, b), new, old)


def _bcast(mask, x):
    return mask.reshape(mask.shape + (1,) * (x.ndim - mask.ndim))


# ================================================================================================ program
class _Loop(NamedTuple):
    """The rollout loop's carry. walk: the batch's walks (env.Walk, leading axis B), whose `state` is the
    environment state of every episode; pending (B,) a planning step was decided and its walk has not been
    concluded; pend_stop, pend_final (B,) that step's STOP and whether it was the episode's last allowed step;
    t (B,) planning steps taken; trace / records (T, B, ...) per planning step, written at (t, episode)."""
    walk: Any
    ps: PolicyState
    pending: jax.Array
    pend_stop: jax.Array
    pend_final: jax.Array
    t: jax.Array
    trace: dict
    records: dict
    rounds: jax.Array
    iterations: jax.Array


def _zeros_like_shapes(shapes):
    return jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)


def _write_step(arrays: dict, values: dict, t: jax.Array, mask: jax.Array) -> dict:
    """arrays (T, B, ...) with values (B, ...) written at row t (B,) of the episodes where mask (B,)."""
    rows = jnp.where(mask, t, next(iter(arrays.values())).shape[0]) if arrays else t
    cols = jnp.arange(t.shape[0])
    return {k: a.at[rows, cols].set(values[k].astype(a.dtype), mode="drop") for k, a in arrays.items()}


def _build(cfg, spec: RolloutSpec):
    env = make_env(eval_env_config(cfg.env))
    pol = _Policies(cfg, env, spec)
    branches = (pol.model, pol.random, pol.forward, pol.expert)
    max_move = cfg.env.agent.max_move_steps
    walk_start = jax.vmap(env.walk_start)
    walk_action = jax.vmap(lambda w: env.walk_action(w, max_move))
    walking = jax.vmap(env.walking)
    teleport_hops = jax.vmap(env.teleport_hops)

    def run(params, batch: EvalBatch, tables, policy_id, discrete, limit, key, quorum):
        b = batch.valid.shape[0]
        policy_id = jnp.asarray(policy_id, jnp.int32)
        discrete = jnp.asarray(discrete, bool)
        limit = jnp.asarray(limit, jnp.int32)
        quorum = jnp.asarray(quorum, jnp.float32)
        k_reset, k_loop = jax.random.split(key)
        st = jax.vmap(env.reset)(jax.random.split(k_reset, b), batch.episode)
        st = st._replace(done=st.done | ~batch.valid)          # padding rows never move
        text = M.encode_instruction(params, batch.tokens, batch.token_mask, cfg.model)
        cur, _ = _nearest_vp(batch, st.pose[:, :2])
        visited = (jnp.arange(batch.viewpoints.shape[1])[None] == cur[:, None]) & discrete
        ps = PolicyState(agent=M.init_agent_state(cfg.model, b), text=text, expert_idx=jnp.zeros((b,), jnp.int32),
                         blocked=jnp.zeros((b,), bool), visited=visited, pred_object=jnp.full((b,), -1, jnp.int32),
                         stopped=jnp.zeros((b,), bool))
        t0 = jnp.zeros((b,), jnp.int32)
        keys0 = jax.random.split(k_loop, b)
        # per-step model outputs (pictures): the other branches return zeros of the same shapes
        rec_shape = jax.eval_shape(lambda p, s, e, bt, tb, k: pol.model(p, s, e, bt, tb, k, t0, discrete)[2],
                                   params, ps, st, batch, tables, keys0) if spec.record else {}

        def pad_record(fn):
            def wrapped(*a):
                ps2, act, rec = fn(*a)
                return ps2, act, rec if rec else _zeros_like_shapes(rec_shape)
            return wrapped

        wrapped = [pad_record(f) for f in branches]
        h = spec.max_hops
        trace_shape = {"pose": ((3,), jnp.float32), "active": ((), bool), "stop": ((), bool),
                       "hops": ((h, 2), jnp.float32), "hop_mask": ((h,), bool)}
        trace0 = {k: jnp.zeros((spec.max_steps, b) + shp, dt) for k, (shp, dt) in trace_shape.items()}
        records0 = {k: jnp.zeros((spec.max_steps,) + r.shape, r.dtype) for k, r in rec_shape.items()}
        no_hops = jnp.zeros((b, h, 2), jnp.float32), jnp.zeros((b, h), bool)
        c0 = _Loop(walk=walk_start(st, *no_hops), ps=ps, pending=jnp.zeros((b,), bool),
                   pend_stop=jnp.zeros((b,), bool), pend_final=jnp.zeros((b,), bool), t=t0, trace=trace0,
                   records=records0, rounds=jnp.int32(0), iterations=jnp.int32(0))

        def plan(c: _Loop) -> _Loop:
            """A planning round: every running episode whose last step is concluded decides its next one."""
            st = c.walk.state
            need = ~st.done & batch.valid & ~c.pending
            keys = jax.vmap(jax.random.fold_in)(keys0, c.t)
            ps2, act, rec = jax.lax.switch(policy_id, wrapped, params, c.ps, st, batch, tables, keys, c.t, discrete)
            hop_mask = act.hop_mask & ~act.stop[:, None] & need[:, None]

            def teleport():     # along navigation-graph edges
                s2, consumed = teleport_hops(st, act.hops, hop_mask, batch.viewpoints, batch.vp_mask,
                                             batch.adjacency)
                return c.walk._replace(state=s2, going=jnp.zeros((b,), bool), blocked=jnp.zeros((b,), bool),
                                       consumed=consumed)

            walk = jax.lax.cond(discrete, teleport, lambda: _select(need, walk_start(st, act.hops, hop_mask),
                                                                   c.walk))
            ps2 = _select(need, ps2._replace(pred_object=act.pred_object), c.ps)
            trace = _write_step(c.trace, {"pose": st.pose, "active": need, "stop": act.stop & need,
                                          "hops": act.hops, "hop_mask": hop_mask}, c.t, need)
            records = _write_step(c.records, rec, c.t, need)
            if spec.log_steps:
                jax.debug.callback(_log_round, c.rounds, need.sum(), (~st.done & batch.valid).sum(),
                                   jnp.max(jnp.where(need, c.t, -1)), st.step_count.max())
            return c._replace(walk=walk, ps=ps2, pending=c.pending | need,
                              pend_stop=jnp.where(need, act.stop, c.pend_stop),
                              pend_final=jnp.where(need, c.t >= limit - 1, c.pend_final),
                              t=c.t + need.astype(jnp.int32), trace=trace, records=records, rounds=c.rounds + 1)

        def conclude(c: _Loop) -> _Loop:
            """Episodes whose step's walk is over: STOP (the policy's, or the step limit's) and the policy state
            that the walk's outcome feeds (blocked, expert progress, visited viewpoints)."""
            w, ps = c.walk, c.ps
            st = w.state
            fin = c.pending & ~walking(w)
            stop_now = fin & ~st.done & (c.pend_stop | c.pend_final)
            st = st._replace(done=st.done | stop_now, step_count=st.step_count + stop_now.astype(jnp.int32))
            cur, _ = _nearest_vp(batch, st.pose[:, :2])
            here = jnp.arange(batch.viewpoints.shape[1])[None] == cur[:, None]
            ps = ps._replace(blocked=jnp.where(fin, w.blocked, ps.blocked),
                             visited=ps.visited | (here & discrete & fin[:, None]),
                             expert_idx=ps.expert_idx + jnp.where(fin, w.consumed, 0), stopped=ps.stopped | stop_now)
            return c._replace(walk=w._replace(state=st), ps=ps, pending=c.pending & ~fin)

        def iteration(c: _Loop) -> _Loop:
            running = ~c.walk.state.done & batch.valid
            waiting = running & ~c.pending
            on = walking(c.walk)
            n_run = running.sum()
            # plan once enough of the running episodes wait (quorum 1: all of them, i.e. lock-step planning steps);
            # always when none walks, else nothing could move
            go_plan = waiting.any() & ((waiting.sum() >= quorum * n_run) | ~on.any())
            c = jax.lax.cond(go_plan, plan, lambda c: c, c)
            on = walking(c.walk)
            walk = jax.lax.cond(on.any(), lambda w: _select(on, walk_action(w), w), lambda w: w, c.walk)
            return conclude(c._replace(walk=walk, iterations=c.iterations + 1))

        # every iteration plans for some episode or moves every walking one: a finite bound, for safety only
        bound = b * spec.max_steps + env.cfg.max_episode_steps + 2
        c = jax.lax.while_loop(lambda c: jnp.any(~c.walk.state.done & batch.valid) & (c.iterations < bound),
                               iteration, c0)
        st, ps, trace = c.walk.state, c.ps, c.trace

        traj = st.path[..., :2]
        mask = st.path_mask
        geo = jax.vmap(lambda ep, xy: geodesic_lookup(ep.field, ep.field_origin, ep.field_resolution, xy))(
            st.episode, traj)
        final_geo = jax.vmap(lambda ep, xy: geodesic_lookup(ep.field, ep.field_origin, ep.field_resolution, xy))(
            st.episode, st.pose[:, :2])
        nav = MT.navigation_metrics_batch(traj, mask, final_geo, geo, batch.shortest, batch.ref_path, batch.ref_mask)
        final_vp, vp_dist = _nearest_vp(batch, st.pose[:, :2])
        rev_success = jnp.take_along_axis(batch.success_vps, final_vp[:, None], 1)[:, 0] & (
            vp_dist <= REVERIE_GOAL_RADIUS)
        rev = MT.reverie_metrics_batch(rev_success, ps.pred_object, batch.target_object, nav["path_length"],
                                       batch.shortest)
        metrics = dict(nav)
        metrics.update({"rev_sr": rev["sr"], "rev_spl": rev["spl"], "rgs": rev["rgs"], "rgspl": rev["rgspl"]})
        return RolloutOutput(metrics=metrics, path=st.path, path_len=st.path_len, planning_steps=c.t,
                             actions=st.step_count, pred_object=ps.pred_object, final_vp=final_vp,
                             stopped=ps.stopped, trace=trace, records=c.records if spec.record else {},
                             rounds=c.rounds, iterations=c.iterations)

    return jax.jit(run)


_PROGRAMS: dict = {}
_STEP_LOG = {"start": 0.0, "on": True, "last": -1e9}   # the running batch's host clock, whether it is told, last line
LOG_EVERY_S = 5.0                                        # seconds between two step-log lines of a batch


def _log_round(r, planned, running, step, actions):
    now = time.perf_counter()
    if _STEP_LOG["on"] and running > 0 and (r == 0 or now - _STEP_LOG["last"] >= LOG_EVERY_S):
        _STEP_LOG["last"] = now
        print(f"  eval planning round {int(r) + 1}: {int(planned)} of {int(running)} running episodes planned "
              f"(their step {int(step) + 1} at most), busiest at {int(actions)} low-level actions, "
              f"{now - _STEP_LOG['start']:.1f} s into the batch", flush=True)


def rollout_fn(cfg, spec: RolloutSpec):
    """The jitted rollout program for (cfg.env, cfg.model, cfg.data, spec), cached so that every policy, family
    and batch of the same shapes reuses one compiled program:
        fn(params, batch: EvalBatch, tables (HouseTables or None), policy_id, discrete, step_limit, key, quorum)
            -> RolloutOutput
    tables are read only when cfg.model.external_waypoints (pass None otherwise)."""
    key = (cfg.env, cfg.model, cfg.data, spec)
    if key not in _PROGRAMS:
        _PROGRAMS[key] = _build(cfg, spec)
    return _PROGRAMS[key]


def family_metrics(family: str, metrics: dict) -> dict:
    """Per-episode metrics (numpy) of one family from a RolloutOutput's metrics: CE families report NE, OSR, SR,
    SPL, nDTW, SDTW (+ path length); REVERIE SR and SPL from viewpoint success, RGS, RGSPL (+ path length)."""
    fam = canonical_family(family)
    m = {k: np.asarray(v) for k, v in metrics.items()}
    if fam == "SynREVERIE":
        return {"sr": m["rev_sr"], "spl": m["rev_spl"], "rgs": m["rgs"], "rgspl": m["rgspl"],
                "path_length": m["path_length"]}
    return {k: m[k] for k in ("ne", "osr", "sr", "spl", "ndtw", "sdtw", "path_length")}


def run_batches(cfg, params, episodes: list[HostEpisode], policy: str, spec: RolloutSpec, sizes: Sizes,
                tokenize, tables=None, key=None, progress=None, limit: int | None = None, log_steps: bool = True,
                quorum: float | None = None) -> list[tuple[list[HostEpisode], Any]]:
    """Run every episode (one family) in batches of cfg.eval.batch_size through the compiled program.
    tokenize(texts, max_len) -> (ids, mask) numpy; limit: planning-step limit (default the family's; a traced
    argument, so any value runs the same program); log_steps: False silences a spec.log_steps program's lines
    (a warm-up); quorum: the planning schedule (default cfg.eval.plan_quorum; traced, so any value runs the same
    program). -> [(episodes of the batch, RolloutOutput as numpy)]."""
    if policy not in POLICY_ID:
        raise ValueError(f"policy = {policy!r}: expected one of {POLICIES}")
    quorum = cfg.eval.plan_quorum if quorum is None else quorum
    if not 0.0 <= quorum <= 1.0:
        raise ValueError(f"eval.plan_quorum = {quorum}: expected a fraction in [0, 1]")
    fams = {e.family for e in episodes}
    if len(fams) != 1:
        raise ValueError(f"episodes: expected one family per call, got {sorted(fams)}")
    fam = fams.pop()
    fn = rollout_fn(cfg, spec)
    bs = cfg.eval.batch_size
    key = jax.random.key(cfg.eval.seed) if key is None else key
    limit = min(step_limit(cfg, fam) if limit is None else limit, spec.max_steps)
    params = jax.device_put(params)          # once, not per batch (checkpoints load as numpy)
    tables = None if tables is None else jax.device_put(tables)
    out = []
    for i in range(0, len(episodes), bs):
        chunk = episodes[i:i + bs]
        ids, mask = tokenize([e.instruction for e in chunk], sizes.token_len)
        batch = stack_batch(chunk, ids, mask, sizes, bs)
        _STEP_LOG.update(start=time.perf_counter(), on=log_steps, last=-1e9)
        res = fn(params, batch, tables, POLICY_ID[policy], fam in DISCRETE_FAMILIES, limit, jax.random.fold_in(key, i),
                 quorum)
        out.append((chunk, jax.tree_util.tree_map(np.asarray, res)))
        if spec.log_steps and log_steps:
            r = out[-1][1]
            print(f"  eval batch {i // bs + 1}: {len(chunk)} episodes, {int(r.rounds)} planning rounds, "
                  f"{int(r.iterations)} loop iterations (busiest episode {int(r.actions.max())} low-level actions), "
                  f"{time.perf_counter() - _STEP_LOG['start']:.1f} s", flush=True)
        if progress is not None:
            progress(len(chunk))
    return out
