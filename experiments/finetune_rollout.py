"""The differentiable fine-tuning rollout (DAgger, BEVBert / DUET, REFERENCE.md) and the pieces it shares with
pretraining: the agent step split into perception and planning, the online expert, and the execution of a
chosen graph node in the MJX environment.

Rollout of B episodes for up to T planning steps, one `lax.scan`:

    obs    = env.observe(state)                                  (MJX ray-cast panorama, inside jit)
    F      = perceive(frozen params, obs)                         Model I, frozen: outside the gradient
    graph, scores = plan(planner params, graph, F, pose, T')      jax.checkpoint: rematerialised per step
    label  = expert(graph, geodesic field)                        online expert over the agent's own graph
    node   = label (teacher forcing) | sample(softmax(s_final))  (student forcing)
    loss  += CE(s_final, label) on the steps where the episode is still running
    state  = execute(state, node)                                 graph hops via env.walk_hops / env.teleport_hops

Teacher and student rollouts are the two halves of one batch of 2B (the same B episodes twice, a per-row
`teacher` flag), so one compiled scan body serves both; the loss is
teacher_weight * mean CE(teacher rows) + student_weight * mean CE(student rows) (DUET's train loop runs the
teacher rollout with ml_weight 0.2 and the sampled one with 1, and back-propagates their sum).

Expert (REFERENCE.md, ETPNav / BEVBert sampled-rollout labels): among the choosable ghosts v (STOP and the
reachable unvisited ghosts: the planner's `allowed`), the one minimising d(cur, v) + d(v, goal), with d(cur, v)
the path length on the agent's graph (what executing v costs) and d(v, goal) the geodesic distance of v's
position to the goal (the episode's distance field). STOP when the agent is within `expert_stop_radius` of the
goal (geodesic), when no ghost is choosable, or when it is inside the success radius and no ghost is closer to
the goal than where it stands.

Execution (`execute`, the evaluation rollout's rules, experiments.rollout): STOP ends the episode (the done flag
and one action, as env.step(STOP)); any other node is reached along the graph's hop list
(`graph_memory.shortest_path`, so a far frontier means going back through visited nodes), at most `max_hops`
hops: continuous mode walks with the environment's controller (`env.walk_hops`, env.move_to hop by hop:
turn, step forward, at most `agent.max_move_steps` low-level actions per hop, walls stop or slide the agent; a
hop blocked or not reached ends the walk), discrete mode teleports along navigation-graph edges (each hop to the
neighbouring viewpoint nearest the hop's position). The graph then localises the agent wherever it actually
arrived (model.act committed the target node).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs_mjx.env import EpisodeArrays, NavEnv, State
from envs_mjx.navgraph import geodesic_lookup
from envs_mjx.targets import target_spec, waypoint_targets
from p3nav_jax import model as model_lib
from p3nav_jax import text as text_lib
from p3nav_jax.graph_memory import STOP, GraphMemory, ghosts
from p3nav_jax.model import AgentObs, AgentState, Instruction, StepOutput, step_keys
from p3nav_jax.perception import Features, perceive_and_predict
from p3nav_jax.planner import project_text
from p3nav_jax.pretrain_heads import og_logits

__all__ = ["perceive", "plan", "model_observe", "external_waypoints", "agent_obs", "node_geodesics",
           "expert_node", "execute", "stop_episodes", "node_ce", "RolloutOut", "finetune_rollout",
           "rollout_agent_steps"]


# --------------------------------------------------------------------------------- the agent step, split
def perceive(params, obs, cfg, *, key=None, train: bool = False) -> Features:
    """Model I on one step's observation (model.observe step 1); `key` is the perception key of `step_keys`."""
    return perceive_and_predict(params["perception"], obs, cfg, key=key, train=train)


def plan(params, agent_state: AgentState, feats: Features, pose, text: Instruction, cfg, *, keys=(None, None),
         train: bool = False, with_og: bool = True) -> tuple[AgentState, StepOutput]:
    """model.observe steps 2-4 on given Model I features: planner inputs, graph update, scores (and OG logits).

    Identical to `model.observe` (tests/test_train.py checks it), split so that fine-tuning can keep the frozen
    perception outside the gradient and the rematerialisation. keys = (planner key, OG key)."""
    k_pl, k_og = keys
    pose = pose.astype(jnp.float32)
    graph, inputs, cand_node, cand_world, scores = model_lib.plan(params["planner"], agent_state.graph, feats, pose,
                                                                  text, cfg, key=k_pl, train=train)
    if with_og:
        og = og_logits(params["heads"]["og"], inputs.obj, text.feats, text.mask, cfg, key=k_og, train=train)
    else:
        og = jnp.zeros(feats.obj.shape[:2])
    return AgentState(graph=graph), model_lib.step_output(feats, graph, inputs, cand_node, cand_world, scores, og,
                                                          pose)


def model_observe(params, agent_state: AgentState, obs, text: Instruction, cfg, *, key=None, train: bool = False):
    """perceive + plan = `model.observe` (same keys, same outputs)."""
    k_pp, k_pl, k_og = step_keys(key)
    feats = perceive(params, obs, cfg, key=k_pp, train=train)
    return plan(params, agent_state, feats, obs.pose, text, cfg, keys=(k_pl, k_og), train=train)


def external_waypoints(cfg, tables, house, pose) -> tuple[jax.Array, jax.Array]:
    """Candidates from outside the model (configs with model.external_waypoints: the ablations without our
    waypoint decoder): the dataset's ground-truth waypoints at the pose (`targets.waypoint_targets`, navigable
    viewpoints within 3.25 m in a straight line), standing in for the external BridgeGap predictor the paper uses;
    the nearest num_waypoints, agent frame -> (B, P, 2), (B, P). Same rule as the evaluation rollout."""
    spec = target_spec(cfg.model, cfg.data, cfg.env.scene)
    p = cfg.model.num_waypoints
    pos, mask = jax.vmap(lambda h, q: waypoint_targets(tables, h, q, spec))(house, pose)
    if pos.shape[1] < p:
        pad = p - pos.shape[1]
        pos, mask = jnp.pad(pos, ((0, 0), (0, pad), (0, 0))), jnp.pad(mask, ((0, 0), (0, pad)))
    return pos[:, :p], mask[:, :p]


def agent_obs(env: NavEnv, state: State, cfg=None, tables=None, house=None) -> AgentObs:
    """Batched environment state -> the model's observation (panorama rendered inside jit); with
    cfg.model.external_waypoints also the external candidates (needs the target tables and house rows)."""
    obs = jax.vmap(env.observe)(state)
    if cfg is not None and cfg.model.external_waypoints:
        if tables is None or house is None:
            raise ValueError("model.external_waypoints needs the target tables and the house row of each episode")
        ext, ext_mask = external_waypoints(cfg, tables, house, obs.pose)
        return AgentObs(rgb=obs.rgb, depth=obs.depth, pose=obs.pose, ext_waypoints=ext, ext_waypoint_mask=ext_mask)
    return AgentObs(rgb=obs.rgb, depth=obs.depth, pose=obs.pose)


# ------------------------------------------------------------------------------------------------ expert
def node_geodesics(graph: GraphMemory, episode: EpisodeArrays) -> jax.Array:
    """(B, N) geodesic metres from every graph slot's position to the goal."""
    return jax.vmap(geodesic_lookup)(episode.field, episode.field_origin, episode.field_resolution, graph.pos)


def expert_node(graph: GraphMemory, allowed: jax.Array, episode: EpisodeArrays, pose_xy: jax.Array,
                stop_radius: float, success_radius: float) -> jax.Array:
    """The expert's node (B,) int32 (0 = STOP) on the agent's graph (module docstring)."""
    graph = jax.lax.stop_gradient(graph)
    n = graph.valid.shape[-1]
    d_goal = node_geodesics(graph, episode)                                             # (B, N)
    d_cur = jnp.take_along_axis(graph.dist, graph.cur[:, None, None], 1)[:, 0]          # (B, N) graph path length
    ghost = allowed.astype(bool) & jax.vmap(ghosts)(graph) & (jnp.arange(n) != STOP)
    cost = jnp.where(ghost, d_cur + d_goal, jnp.inf)
    best = jnp.argmin(cost, -1).astype(jnp.int32)
    here = jax.vmap(geodesic_lookup)(episode.field, episode.field_origin, episode.field_resolution, pose_xy)
    closest_ghost = jnp.where(ghost, d_goal, jnp.inf).min(-1)
    stop = ((here <= stop_radius) | ~ghost.any(-1) | ((here <= success_radius) & (closest_ghost >= here)))
    return jnp.where(stop, STOP, best).astype(jnp.int32)


# --------------------------------------------------------------------------------------------- execution

def stop_episodes(env: NavEnv, state: State, stop: jax.Array) -> State:
    """What `env.step(state, STOP)` does (one action counted, done set), without its physics branch, which a
    vmapped lax.cond would run unconditionally. stop (B,) bool."""
    on = stop & ~state.done
    count = state.step_count + on.astype(jnp.int32)
    return state._replace(step_count=count, done=state.done | on, collided=jnp.where(on, False, state.collided))


def _walk(env: NavEnv, state: State, hops_xy, hop_ok, max_move_steps: int) -> State:
    """Continuous: walk to each hop (B, H, 2) where hop_ok (B, H) in turn (env.walk_hops, as the evaluation
    rollout); a hop not reached (blocked, or out of max_move_steps actions) ends this step's walk."""
    return jax.vmap(env.walk_hops, in_axes=(0, 0, 0, None))(state, hops_xy, hop_ok, max_move_steps)[0]


def execute(env: NavEnv, state: State, out: StepOutput, node_pos: jax.Array, max_hops: int, *, viewpoints=None,
            vp_mask=None, adjacency=None) -> State:
    """Carry out `model.act`'s decision for a batch, with the evaluation rollout's rules (experiments.rollout):
    STOP ends the episode; otherwise the first `max_hops` hops of out.path (graph positions node_pos (B, N, 2))
    are walked with env.walk_hops (continuous) or teleported along navigation-graph edges with env.teleport_hops
    (discrete: needs the episode's viewpoints (B, V, 2), vp_mask and adjacency)."""
    node_pos = jax.lax.stop_gradient(node_pos)
    h = min(max_hops, out.path.shape[1])
    nodes = out.path[:, :h]
    hops_xy = jnp.take_along_axis(node_pos, jnp.maximum(nodes, 0)[..., None], 1)
    hop_ok = (nodes >= 0) & ~out.stop[:, None]
    if env.cfg.mode == "continuous":
        state = _walk(env, state, hops_xy, hop_ok, env.cfg.agent.max_move_steps)
    else:
        if viewpoints is None or vp_mask is None or adjacency is None:
            raise ValueError("discrete mode needs the episodes' viewpoints, vp_mask and adjacency")
        state = jax.vmap(env.teleport_hops)(state, hops_xy, hop_ok, viewpoints, vp_mask, adjacency)[0]
    return stop_episodes(env, state, out.stop)


def node_ce(s_final: jax.Array, label: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per-row cross-entropy of the fused scores (B, N) (-inf = not choosable) against label (B,) ->
    (ce (B,), ok (B,) whether the label is choosable)."""
    picked = jnp.take_along_axis(s_final, label[:, None], 1)[:, 0]
    ok = jnp.isfinite(picked) & (label >= 0)
    logp = jax.nn.log_softmax(s_final, -1)
    ce = -jnp.take_along_axis(logp, jnp.maximum(label, 0)[:, None], 1)[:, 0]
    return jnp.where(ok, ce, 0.0), ok


# ------------------------------------------------------------------------------------- fine-tuning rollout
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
    params = {**frozen_params, "planner": planner_params}
    # Frozen modules (text encoder, Model I) run in evaluation mode (no dropout) and carry no gradient; the
    # planner, the only module that learns, runs in training mode (its dropout on).
    hidden = jax.lax.stop_gradient(text_lib.encode(frozen_params["text"], tokens, tok_mask))
    text = Instruction(hidden=hidden, mask=jnp.asarray(tok_mask) > 0, feats=project_text(planner_params, hidden))
    state = jax.vmap(env.reset)(jax.random.split(k_reset, b), episode)
    agent = model_lib.init_agent_state(mcfg, b)
    nav = {}
    if env.cfg.mode == "discrete":
        if tables is None or house is None or adjacency is None:
            raise ValueError("discrete mode: finetune_rollout needs tables, house and adjacency")
        nav = dict(viewpoints=tables.vp_xy[house], vp_mask=tables.vp_mask[house], adjacency=adjacency)

    def plan_step(pp, graph, feats, pose, text, k_pl):
        return plan({**frozen_params, "planner": pp}, AgentState(graph=graph), feats, pose, text, mcfg,
                     keys=(k_pl, None), train=True, with_og=False)

    if tcfg.remat:
        plan_step = jax.checkpoint(plan_step)

    def body(carry, k):
        state, agent = carry
        _, k_pl, _ = step_keys(k)
        k_act = jax.random.fold_in(k, 7)
        active = ~state.done
        obs = agent_obs(env, state, cfg, tables, house)
        feats = jax.lax.stop_gradient(perceive(params, obs, mcfg))
        agent, out = plan_step(planner_params, agent.graph, feats, obs.pose, text, k_pl)
        s_final = out.scores.s_final
        label = expert_node(agent.graph, out.scores.allowed, episode, obs.pose[:, :2], tcfg.expert_stop_radius,
                            env.cfg.success_distance)
        sampled = jax.random.categorical(k_act, jax.lax.stop_gradient(s_final), axis=-1).astype(jnp.int32)
        node = jnp.where(teacher, label, sampled)
        ce, ok = node_ce(s_final, label)
        counted = active & ok
        choices = out.scores.allowed.sum(-1).astype(jnp.int32)
        agent, out = model_lib.act(agent, out, node)
        state = execute(env, state, out, agent.graph.pos, tcfg.max_hops, **nav)
        return (state, agent), (jnp.where(counted, ce, 0.0), counted, active, label, node, choices)

    keys = jax.random.split(k_loop, tcfg.finetune_max_steps)
    (state, agent), (ce, counted, active, label, node, choices) = jax.lax.scan(body, (state, agent), keys)
    final = jax.vmap(env.geodesic_to_goal)(state)
    return RolloutOut(ce=ce, counted=counted, active=active, label=label, node=node, choices=choices,
                      final_geodesic=final, stopped=state.done, low_level_steps=state.step_count)


def rollout_agent_steps(out: RolloutOut) -> jax.Array:
    """Planning steps the agents actually took (episodes still running at the step's start)."""
    return out.active.sum()
