"""The differentiable fine-tuning rollout (DAgger-style teacher and student forcing, as BEVBert / DUET train;
docs/reference.md).

Rollout of B episodes for up to T planning steps, one `lax.scan`:

    obs    = agent_env.observation(env, state)                     (MJX ray-cast panorama, inside jit)
    F      = model.perceive(frozen params, obs)                    Model I, frozen: outside the gradient
    agent, out = model.plan(planner params, agent, F, pose, T')    jax.checkpoint: rematerialised per step
    label  = expert_node(graph, geodesic field)                    online expert over the agent's own graph
    node   = label (teacher forcing) | sample(softmax(s_final))  (student forcing)
    loss  += CE(s_final, label) on the steps where the episode is still running
    agent, out = model.act(agent, out, node)
    state  = agent_env.execute(env, state, hops of out.path)       walk (continuous) or teleport (discrete)

Teacher and student rollouts are the two halves of one batch of 2B (the same B episodes twice, a per-row
`teacher` flag), so one compiled scan body serves both; the loss is
teacher_weight * mean CE(teacher rows) + student_weight * mean CE(student rows) (DUET's train loop runs the
teacher rollout with ml_weight 0.2 and the sampled one with 1, and back-propagates their sum).
The expert is `envs_mjx.expert.expert_node`; the execution rules are `envs_mjx.agent_env`'s, the evaluation's.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs_mjx import agent_env
from envs_mjx.env import EpisodeArrays, NavEnv
from envs_mjx.expert import expert_node
from p3nav_jax import model as model_lib
from p3nav_jax.layers import cast_kernels
from .train_waypoints import external_source

__all__ = ["node_ce", "RolloutOut", "finetune_rollout"]


def node_ce(s_final: jax.Array, label: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per-row cross-entropy of the fused scores (B, N) (-inf = not choosable) against label (B,) ->
    (ce (B,), ok (B,) whether the label is choosable)."""
    picked = jnp.take_along_axis(s_final, label[:, None], 1)[:, 0]
    ok = jnp.isfinite(picked) & (label >= 0)
    logp = jax.nn.log_softmax(s_final, -1)
    ce = -jnp.take_along_axis(logp, jnp.maximum(label, 0)[:, None], 1)[:, 0]
    return jnp.where(ok, ce, 0.0), ok


class RolloutOut(NamedTuple):
    ce: jax.Array             # (T, B) per-step CE (0 where not counted)
    counted: jax.Array        # (T, B) bool: the episode was running and the expert's label was choosable
    active: jax.Array         # (T, B) bool: the episode was running at the step's start
    label: jax.Array          # (T, B) expert node
    node: jax.Array           # (T, B) executed node
    choices: jax.Array        # (T, B) int: actions the planner could choose (STOP included)
    final_geodesic: jax.Array  # (B,) geodesic distance to the goal at the end
    stopped: jax.Array        # (B,) the agent chose STOP
    low_level_steps: jax.Array  # (B,) environment actions taken


def finetune_rollout(planner_params, frozen_params, episode: EpisodeArrays, tokens, tok_mask, teacher, key, *,
                     env: NavEnv, cfg, tables=None, house=None, adjacency=None) -> RolloutOut:
    """B rollouts of up to cfg.train.finetune_max_steps planning steps (module docstring).

    planner_params: params['planner'] (the only differentiated input); frozen_params: the rest of `model.init`'s
    tree (its 'planner' entry is ignored); episode: batched EpisodeArrays (B, ...); tokens, tok_mask (B, L);
    teacher (B,) bool, True: execute the expert's label, False: sample from s_final; tables (target tables) and
    house (B,) rows: read for model.external_waypoints and, with adjacency (B, V, V), by discrete mode (the
    navigation graph: tables.vp_xy / vp_mask of each house)."""
    mcfg, tcfg = cfg.model, cfg.train
    b = tokens.shape[0]
    k_reset, k_loop = jax.random.split(key)
    # the matmul kernels in model.compute_dtype once, not per step (model's functions then cast nothing)
    planner_params = cast_kernels(planner_params, mcfg.compute_dtype)
    frozen_params = cast_kernels(frozen_params, mcfg.compute_dtype)
    params = {**frozen_params, "planner": planner_params}
    # Frozen modules (text encoder, Model I) run in evaluation mode (no dropout) and carry no gradient (the gradient
    # is taken with respect to planner_params alone); the planner, the only module that learns, runs in training
    # mode (its dropout on). The instruction's projection T' is the planner's, so it learns.
    text = model_lib.encode_instruction(params, tokens, tok_mask, mcfg)
    state = jax.vmap(env.reset)(jax.random.split(k_reset, b), episode)
    agent = model_lib.init_agent_state(mcfg, b)
    nav = None
    if env.cfg.mode == "discrete":
        if tables is None or house is None or adjacency is None:
            raise ValueError("discrete mode: finetune_rollout needs tables, house and adjacency")
        nav = agent_env.NavGraph(viewpoints=tables.vp_xy[house], vp_mask=tables.vp_mask[house], adjacency=adjacency)

    def plan_step(pp, agent, feats, pose, text, k):
        return model_lib.plan({**frozen_params, "planner": pp}, agent, feats, pose, text, mcfg, key=k, train=True,
                              with_og=False)

    if tcfg.remat:
        plan_step = jax.checkpoint(plan_step)

    def body(carry, k):
        state, agent = carry
        k_pl, k_act = jax.random.split(k)
        active = ~state.done
        obs = agent_env.observation(env, state, cfg, tables, house, nav=nav, external=external_source(params, cfg))
        feats = jax.lax.stop_gradient(model_lib.perceive(params, obs, mcfg))
        agent, out = plan_step(planner_params, agent, feats, obs.pose, text, k_pl)
        s_final = out.scores.s_final
        label = expert_node(agent.graph, out.scores.allowed, episode, obs.pose[:, :2], tcfg.expert_stop_radius,
                            env.cfg.success_distance)
        sampled = jax.random.categorical(k_act, jax.lax.stop_gradient(s_final), axis=-1).astype(jnp.int32)
        node = jnp.where(teacher, label, sampled)
        ce, ok = node_ce(s_final, label)
        counted = active & ok
        choices = out.scores.allowed.sum(-1).astype(jnp.int32)
        agent, out = model_lib.act(agent, out, node)
        hops, hop_mask = agent_env.decision_hops(out.path, out.stop, agent.graph.pos, tcfg.max_hops)
        state = agent_env.execute(env, state, hops, hop_mask, out.stop, nav)
        return (state, agent), (jnp.where(counted, ce, 0.0), counted, active, label, node, choices)

    keys = jax.random.split(k_loop, tcfg.finetune_max_steps)
    (state, agent), (ce, counted, active, label, node, choices) = jax.lax.scan(body, (state, agent), keys)
    final = jax.vmap(env.geodesic_to_goal)(state)
    return RolloutOut(ce=ce, counted=counted, active=active, label=label, node=node, choices=choices,
                      final_geodesic=final, stopped=state.done, low_level_steps=state.step_count)
