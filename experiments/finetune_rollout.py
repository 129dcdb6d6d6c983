"""The differentiable fine-tuning rollout (DAgger-style teacher and student forcing, as BEVBert / DUET train;
docs/reference.md).

Rollout of B episodes for up to T planning steps, one `lax.scan`:

    obs    = agent_env.observation(env, state)                     (MJX ray-cast panorama, inside jit)
    F      = model.perceive(frozen params, obs)                    Model I, frozen: outside the gradient
    agent, out = model.plan(planner params, agent, F, pose, T')    jax.checkpoint: rematerialised per step
    label  = expert_node(graph, geodesic field)                    online expert over the agent's own graph
    node   = label (teacher forcing) | sample(softmax(s_final))  (student forcing)
    loss  += CE(s_final, label) on the steps where the episode is still running
    goal  += Huber(out.goal_dist, geodesic of every graph node to the goal)   (train.goal_dist_weight > 0)
    agent, out = model.act(agent, out, node)
    state  = agent_env.execute(env, state, hops of out.path)       walk (continuous) or teleport (discrete)

Teacher and student rollouts are the two halves of one batch of 2B (the same B episodes twice, a per-row
`teacher` flag), so one compiled scan body serves both; the loss is
teacher_weight * mean CE(teacher rows) + student_weight * mean CE(student rows) (DUET's train loop runs the
teacher rollout with ml_weight 0.2 and the sampled one with 1, and back-propagates their sum).
The expert is `envs_mjx.expert.expert_node`; the execution rules are `envs_mjx.agent_env`'s, the evaluation's.

Slot refilling (train.finetune_refills = R). Each of the B rows is a *slot* with a queue of Q = 1 + R episodes
(the inputs hold P = B * Q pooled episodes, slot-major: row i * Q + j is slot i's j-th). All P episodes are reset,
and their instructions encoded, once before the scan. A slot runs its current episode while it is *active*: not
done and fewer than train.finetune_max_steps planning steps into it (a per-slot step counter, so each episode is
still cut at its own budget). When the episode ends at a step (STOP, env.max_episode_steps, or the budget) and the
slot has a queued episode left, the slot is reset in place at the end of that step by `jnp.where` row selects:
the next pooled env state, a fresh `model.init_agent_state` row, the next instruction's features and navigation
graph, the same teacher flag. No data-dependent Python control flow and no while_loop: every select is computed
every step (a GPU while_loop would sync with the host each iteration).

The scan length T is train.finetune_scan_steps, 0 meaning train.finetune_max_steps whatever R is: the rollout's
work per iteration stays today's and refilling fills its idle slot-steps. A scan of finetune_max_steps * (1 + R)
would not: each slot would run its queue back to back and then idle, the same busy fraction as R = 0 (every
episode's length has the same distribution wherever it sits in the queue). The price is that episodes started
late are cut by the scan's end before their own budget; they count as the R = 0 rollout's unfinished episodes do
(their counted steps in the loss, their success and NE at the scan's end). A refill at the scan's last step never
runs and is not scored. Slot-steps after a slot's queue is exhausted are inactive and leave the env state as it was.

Keys: the scan's per-step keys and queue position 0's reset keys are the R = 0 rollout's (`split(key)`, then
`split(k_reset, B)`), and queue position j >= 1 of slot i resets with fold_in(split(k_reset, B)[i], j): a function
of (slot, position) alone, not of the step the refill happens at, nor of B (with jax_threefry_partitionable, the
default, split(k, n)[i] does not depend on n). The env's reset reserves its key for start-pose noise (unused so
far). The planner's dropout and the student's sampling draw (B, ...)-shaped noise from the per-step keys, as
without refilling.

Metrics (`make_train.finetune_loss`): the loss is the mean CE over counted steps, whichever episode they belong to;
sr_ / ne_ average over scored episodes (those that ran a step: finished ones and those the scan's end cut);
agent_steps counts active slot-steps; episodes_done counts episodes that ended within the scan.

R = 0 builds no refill selects (there is never a queued episode), so the program is the one-episode rollout's.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs_mjx import agent_env
from envs_mjx.env import EpisodeArrays, NavEnv
from envs_mjx.expert import expert_node, node_geodesics
from p3nav_jax import model as model_lib
from p3nav_jax.graph_memory import STOP
from p3nav_jax.layers import cast_kernels
from p3nav_jax.planner_gmc import GOAL_DIST_CLIP, GOAL_DIST_UNIT
from .train_waypoints import external_source

__all__ = ["node_ce", "goal_dist_loss", "RolloutOut", "finetune_rollout", "scan_steps", "pool_reset_keys"]


def node_ce(s_final: jax.Array, label: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per-row cross-entropy of the fused scores (B, N) (-inf = not choosable) against label (B,) ->
    (ce (B,), ok (B,) whether the label is choosable)."""
    picked = jnp.take_along_axis(s_final, label[:, None], 1)[:, 0]
    ok = jnp.isfinite(picked) & (label >= 0)
    logp = jax.nn.log_softmax(s_final, -1)
    ce = -jnp.take_along_axis(logp, jnp.maximum(label, 0)[:, None], 1)[:, 0]
    return jnp.where(ok, ce, 0.0), ok


def goal_dist_loss(pred: jax.Array, graph, episode: EpisodeArrays) -> jax.Array:
    """Per-row mean Huber loss (delta 1) of the goal-distance head's prediction pred (B, N) (GOAL_DIST_UNIT)
    against each graph node's geodesic distance to the goal (clipped at GOAL_DIST_CLIP), over the valid nodes but
    STOP -> (B,); 0 for a row without such a node. graph: the batched GraphMemory the prediction was made on."""
    graph = jax.lax.stop_gradient(graph)
    target = jnp.minimum(node_geodesics(graph, episode), GOAL_DIST_CLIP) / GOAL_DIST_UNIT
    on = graph.valid.astype(bool) & (jnp.arange(pred.shape[-1]) != STOP)[None]
    err = jnp.abs(pred - target)
    huber = jnp.where(err < 1.0, 0.5 * err ** 2, err - 0.5)
    return jnp.where(on, huber, 0.0).sum(-1) / jnp.maximum(on.sum(-1), 1)


class RolloutOut(NamedTuple):
    """Per step t and slot b (T, B); per pooled episode (P,) = (B * (1 + R),), slot-major (module docstring)."""
    ce: jax.Array             # (T, B) per-step CE (0 where not counted)
    goal: jax.Array           # (T, B) per-step goal-distance loss (0 where not counted or goal_dist_weight is 0)
    counted: jax.Array        # (T, B) bool: the episode was running and the expert's label was choosable
    active: jax.Array         # (T, B) bool: the slot's episode was running at the step's start
    label: jax.Array          # (T, B) expert node
    node: jax.Array           # (T, B) executed node
    choices: jax.Array        # (T, B) int: actions the planner could choose (STOP included)
    final_geodesic: jax.Array  # (P,) geodesic distance to the goal at the episode's end or the scan's (NaN: unscored)
    stopped: jax.Array        # (P,) the episode's env state was done (STOP or env.max_episode_steps)
    low_level_steps: jax.Array  # (P,) environment actions taken
    queue: jax.Array          # (T, B) int: queue position j of the slot's episode at the step's start
    scored: jax.Array         # (P,) bool: the episode ran at least one planning step (its finals count)
    finished: jax.Array       # (P,) bool: it ended within the scan (STOP, env.max_episode_steps, or its budget)


def scan_steps(tcfg) -> int:
    """Planning steps T of the fine-tuning scan: train.finetune_scan_steps, 0 = train.finetune_max_steps."""
    return tcfg.finetune_scan_steps or tcfg.finetune_max_steps


def pool_reset_keys(k_reset: jax.Array, b: int, queue: int) -> jax.Array:
    """(B * queue,) reset keys, slot-major: position 0 of slot i split(k_reset, B)[i] (the one-episode rollout's),
    position j >= 1 fold_in of it with j (independent of B and of when the refill happens)."""
    first = jax.random.split(k_reset, b)
    if queue == 1:
        return first
    later = jax.vmap(lambda k: jax.vmap(lambda j: jax.random.fold_in(k, j))(jnp.arange(1, queue)))(first)
    return jnp.concatenate([first[:, None], later], 1).reshape((b * queue,) + first.shape[1:])


def _slots(pool, b: int, queue: int):
    """Pooled pytree (B * queue, ...) slot-major -> (B, queue, ...)."""
    return jax.tree_util.tree_map(lambda a: a.reshape((b, queue) + a.shape[1:]), pool)


def _pick(slots, j: jax.Array):
    """Row i of slots (B, Q, ...) at queue position j[i] (B,) -> (B, ...); a static slice when Q = 1."""
    if jax.tree_util.tree_leaves(slots)[0].shape[1] == 1:
        return jax.tree_util.tree_map(lambda a: a[:, 0], slots)
    return jax.vmap(lambda row, k: jax.tree_util.tree_map(lambda a: a[k], row))(slots, j)


def _record(table: jax.Array, j: jax.Array, on: jax.Array, value: jax.Array) -> jax.Array:
    """table (B, Q) with column j[i] of row i set to value[i] where on[i]."""
    col = (jnp.arange(table.shape[1])[None] == j[:, None]) & on[:, None]
    return jnp.where(col, value[:, None], table)


def finetune_rollout(trained_params, frozen_params, episode: EpisodeArrays, tokens, tok_mask, teacher, key, *,
                     env: NavEnv, cfg, tables=None, house=None, adjacency=None) -> RolloutOut:
    """B slots of 1 + R queued episodes over T = scan_steps(cfg.train) planning steps, each episode cut at
    cfg.train.finetune_max_steps (module docstring).

    trained_params: the top-level modules of `model.init`'s tree that fine-tuning differentiates
    (train.finetune_modules: {'planner': ...}, and 'text' where the instruction encoder learns too);
    frozen_params: the rest (entries named in trained_params are ignored); episode: batched EpisodeArrays (P, ...),
    P = B * (1 + R) slot-major;
    tokens, tok_mask (P, L); teacher (B,) bool per slot, True: execute the expert's label, False: sample from
    s_final; tables (target tables) and house (P,) rows: read for model.external_waypoints and, with adjacency
    (P, V, V), by discrete mode (the navigation graph: tables.vp_xy / vp_mask of each house)."""
    mcfg, tcfg = cfg.model, cfg.train
    b, q_n = teacher.shape[0], 1 + tcfg.finetune_refills
    if tokens.shape[0] != b * q_n:
        raise ValueError(f"finetune_rollout: {tokens.shape[0]} pooled episodes for {b} slots of "
                         f"1 + train.finetune_refills = {q_n}, expected {b * q_n}")
    max_steps = tcfg.finetune_max_steps
    k_reset, k_loop = jax.random.split(key)
    # the matmul kernels in model.compute_dtype once, not per step (model's functions then cast nothing)
    trained_params = cast_kernels(trained_params, mcfg.compute_dtype)
    frozen_params = cast_kernels(frozen_params, mcfg.compute_dtype)
    params = {**frozen_params, **trained_params}
    planner_params = trained_params["planner"]
    # Model I runs in evaluation mode (no dropout) and carries no gradient (stop_gradient below; the gradient is
    # taken with respect to trained_params alone); the planner runs in training mode (its dropout on). The
    # instruction is encoded once per episode, before the scan, in evaluation mode; it carries the gradient into
    # the text encoder where trained_params holds 'text', and the instruction's projection T' is the planner's.
    texts = _slots(model_lib.encode_instruction(params, tokens, tok_mask, mcfg), b, q_n)
    # every pooled episode reset once here: a refill is then a row select, not an MJX reset inside the scan
    starts = _slots(jax.vmap(env.reset)(pool_reset_keys(k_reset, b, q_n), episode), b, q_n)
    pools = _slots((episode, house), b, q_n)
    fresh = model_lib.init_agent_state(mcfg, b)
    navs = None
    if env.cfg.mode == "discrete":
        if tables is None or house is None or adjacency is None:
            raise ValueError("discrete mode: finetune_rollout needs tables, house and adjacency")
        navs = _slots(agent_env.NavGraph(viewpoints=tables.vp_xy[house], vp_mask=tables.vp_mask[house],
                                         adjacency=adjacency), b, q_n)

    def plan_step(pp, agent, feats, pose, text, k):
        return model_lib.plan({**frozen_params, "planner": pp}, agent, feats, pose, text, mcfg, key=k, train=True,
                              with_og=False)

    if tcfg.remat:
        plan_step = jax.checkpoint(plan_step)

    def record_finals(tabs, q, on, state):
        """(geodesic, stopped, low-level steps) tabs (B, Q): state's values into column q where on (B,)."""
        now = (jax.vmap(env.geodesic_to_goal)(state), state.done, state.step_count)
        return tuple(_record(t, q, on, v) for t, v in zip(tabs, now))

    def body(carry, k):
        state, agent, q, t_ep, rec = carry
        queue = q                                    # the slot's queue position at the step's start
        k_pl, k_act = jax.random.split(k)
        text, nav = _pick(texts, q), (None if navs is None else _pick(navs, q))
        ep, house_q = _pick(pools, q)
        active = ~state.done & (t_ep < max_steps)
        obs = agent_env.observation(env, state, cfg, tables, house_q, nav=nav,
                                    external=external_source(params, cfg))
        feats = jax.lax.stop_gradient(model_lib.perceive(params, obs, mcfg))
        agent, out = plan_step(planner_params, agent, feats, obs.pose, text, k_pl)
        s_final = out.scores.s_final
        label = expert_node(agent.graph, out.scores.allowed, ep, obs.pose[:, :2], tcfg.expert_stop_radius,
                            env.cfg.success_distance)
        sampled = jax.random.categorical(k_act, jax.lax.stop_gradient(s_final), axis=-1).astype(jnp.int32)
        node = jnp.where(teacher, label, sampled)
        ce, ok = node_ce(s_final, label)
        counted = active & ok
        goal = goal_dist_loss(out.scores.goal_dist, agent.graph, ep) if tcfg.goal_dist_weight > 0 else \
            jnp.zeros_like(ce)
        choices = out.scores.allowed.sum(-1).astype(jnp.int32)
        agent, out = model_lib.act(agent, out, node)
        hops, hop_mask = agent_env.decision_hops(out.path, out.stop, agent.graph.pos, tcfg.max_hops)
        # a slot past its episode's budget (queue exhausted, not done) must not walk on: its finals are read at the
        # scan's end (no hops, so a continuous walk spends no loop iterations on it, and its state row kept). Done
        # rows are left to execute, which leaves them as they are (the R = 0 rollout's program)
        hold = ~active & ~state.done
        moved = agent_env.execute(env, state, hops, hop_mask & ~hold[:, None], out.stop, nav)
        state = agent_env.select_rows(hold, state, moved)
        t_ep = t_ep + active.astype(jnp.int32)
        ends = active & (state.done | (t_ep >= max_steps))
        scored, finished, *fin = rec
        scored, finished = _record(scored, q, active, active), _record(finished, q, ends, ends)
        if q_n > 1:     # R = 0: never a queued episode, so no selects are built
            refill = ends & (q + 1 < q_n)
            fin = record_finals(fin, q, refill, state)  # the outgoing episode's, before its slot is reset
            q = q + refill.astype(jnp.int32)
            state = agent_env.select_rows(refill, _pick(starts, q), state)
            agent = agent_env.select_rows(refill, fresh, agent)
            t_ep = jnp.where(refill, 0, t_ep)
        rec = (scored, finished, *fin)
        return (state, agent, q, t_ep, rec), (jnp.where(counted, ce, 0.0), jnp.where(counted, goal, 0.0), counted,
                                              active, label, node, choices, queue)

    no = jnp.zeros((b, q_n), bool)
    rec = (no, no, jnp.full((b, q_n), jnp.nan, jnp.float32), no, jnp.zeros((b, q_n), jnp.int32))
    zero = jnp.zeros((b,), jnp.int32)
    keys = jax.random.split(k_loop, scan_steps(tcfg))
    carry = (_pick(starts, zero), fresh, zero, zero, rec)
    (state, _, q, _, rec), (ce, goal, counted, active, label, node, choices, queue) = jax.lax.scan(body, carry, keys)
    scored, finished, *fin = rec
    # each slot's current episode: its finals at the scan's end (R = 0: every episode's, as before refilling)
    geo, stopped, low = record_finals(fin, q, jnp.take_along_axis(scored, q[:, None], 1)[:, 0], state)
    flat = lambda a: a.reshape(b * q_n)
    return RolloutOut(ce=ce, goal=goal, counted=counted, active=active, label=label, node=node, choices=choices,
                      final_geodesic=flat(geo), stopped=flat(stopped), low_level_steps=flat(low), queue=queue,
                      scored=flat(scored), finished=flat(finished))
