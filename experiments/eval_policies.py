"""The evaluation's policies as `lax.switch` branches of one compiled rollout (`experiments.rollout`), and the
per-step state they carry.

- model:   the P3Nav agent (`p3nav_jax.model.agent_step`) with argmax actions; its hop list on the graph memory
           (at most `max_hops` hops per planning step, as in fine-tuning: `envs_mjx.agent_env.decision_hops`).
- random:  continuous: a random waypoint (heading uniform, distance uniform in [random_min, random_max]);
           discrete: a uniformly random neighbouring viewpoint; STOP with probability random_stop_prob per step.
- forward: continuous: FORWARD only (move_to toward a point FORWARD_AIM metres straight ahead, so it never turns;
           at most max_move_steps actions per planning step), STOP once a move was blocked;
           discrete: the unvisited neighbour closest to straight ahead (within +-60 deg), STOP when none.
- expert:  the shortest viewpoint path to the goal (all remaining hops at once; a hop that gets blocked is
           skipped), STOP after its last viewpoint; names the target object (REVERIE). Its SR must be about
           100 %: a check of the whole pipeline.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs_mjx import agent_env
from envs_mjx.env import NavEnv, State, wrap_angle
from p3nav_jax import model as M

from . import module_metrics
from .train_waypoints import external_source
from .eval_data import EvalBatch

__all__ = ["POLICIES", "POLICY_ID", "PolicyState", "Action", "Policies", "nearest_viewpoint", "ground_objects"]

POLICIES = ("model", "random", "forward", "expert")
POLICY_ID = {p: i for i, p in enumerate(POLICIES)}
FORWARD_CONE = math.pi / 3          # discrete forward baseline: neighbours within +-60 deg count as ahead
FORWARD_AIM = 1000.0                # metres: sliding along a wall never moves the bearing of so far a point by a turn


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


def nearest_viewpoint(batch: EvalBatch, xy: jax.Array) -> tuple[jax.Array, jax.Array]:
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


def ground_objects(obj_world: jax.Array, og_logits: jax.Array, batch: EvalBatch, radius: float) -> jax.Array:
    """The model's REVERIE answer: the object query with the highest grounding logit names the nearest scene
    object (centre within `radius` of the query's predicted box centre), else -1 (no object)."""
    q = jnp.argmax(og_logits, -1)
    xy = jnp.take_along_axis(obj_world, q[:, None, None], 1)[:, 0]                       # (B, 2)
    d = jnp.where(batch.obj_mask, jnp.linalg.norm(batch.obj_xy - xy[:, None], axis=-1), jnp.inf)
    o = jnp.argmin(d, -1).astype(jnp.int32)
    return jnp.where(jnp.take_along_axis(d, o[:, None], 1)[:, 0] <= radius, o, -1)


class Policies:
    """The four policies as lax.switch branches: (params, ps, st, batch, tables, keys, t, discrete) ->
    (ps, Action, record[, modules]) (the model's module quantities with spec.modules); keys (B,) and t (B,) are each episode's key and planning step (episodes of one batch
    may be at different steps), so an episode's decisions never depend on the rest of its batch."""

    def __init__(self, cfg, env: NavEnv, spec):
        self.cfg, self.env, self.spec = cfg, env, spec

    # --------------------------------------------------------------------------------------------- model
    def model(self, params, ps: PolicyState, st: State, batch: EvalBatch, tables, keys, t, discrete):
        nav = agent_env.NavGraph(viewpoints=batch.viewpoints, vp_mask=batch.vp_mask, adjacency=batch.adjacency)
        obs = agent_env.observation(self.env, st, self.cfg, tables, batch.house, nav=nav, discrete=discrete,
                                    external=external_source(params, self.cfg))
        # the pictures' program also returns the planner's attention over the instruction (numerics unchanged)
        agent, out = M.agent_step(params, ps.agent, obs, ps.text, self.cfg.model, text_attn=self.spec.record)
        hops, mask = agent_env.decision_hops(out.path, out.stop, agent.graph.pos, self.spec.max_hops)
        pred = ground_objects(out.obj_world, out.og_logits, batch, self.spec.grounding_radius)
        act = Action(stop=out.stop, hops=hops, hop_mask=mask, pred_object=pred)
        rec = self._model_record(obs, out, agent, batch) if self.spec.record else {}
        if not self.spec.modules:
            return ps._replace(agent=agent), act, rec
        if tables is None:
            raise ValueError("eval.module_metrics needs the target tables (experiments.evaluate.prepare loads them)")
        # Figure 3: the modules' outputs against the targets at the pose they perceived from
        mod = module_metrics.step_quantities(self.cfg, out.features, tables, batch.house, obs.pose)
        return ps._replace(agent=agent), act, rec, mod

    @staticmethod
    def _model_record(obs, out: M.StepOutput, agent: M.AgentState, batch: EvalBatch) -> dict:
        """Per-step outputs for the pictures; text_attn (B, L): the GMC text cross-attention row of the chosen node
        (`planner.PlannerScores.text_attn`), over the tokens `tokens` (B, L) with `token_mask`."""
        f = out.features
        g = agent.graph
        attn = out.scores.text_attn
        chosen = jnp.take_along_axis(attn, jnp.maximum(out.node, 0)[:, None, None], 1)[:, 0] if attn is not None \
            else jnp.zeros(batch.tokens.shape, jnp.float32)
        return {"text_attn": chosen, "tokens": batch.tokens.astype(jnp.int32), "token_mask": batch.token_mask,
                "rgb": (jnp.clip(obs.rgb, 0, 1) * 255).astype(jnp.uint8), "depth": obs.depth.astype(jnp.float16),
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
            cur, _ = nearest_viewpoint(batch, st.pose[:, :2])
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
            cur, _ = nearest_viewpoint(batch, st.pose[:, :2])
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
