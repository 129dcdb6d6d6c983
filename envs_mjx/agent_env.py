"""The agent in the environment: one observation and one executor of the planner's decisions, shared by
fine-tuning (`experiments.finetune_rollout`) and evaluation (`experiments.rollout`).

A planning step's decision (`p3nav_jax.model.act`: STOP, or a node and its hop list on the agent's graph) is
carried out in three parts, so that evaluation can interleave the low-level actions of many episodes in its own
schedule while fine-tuning runs them to the end at once:

    hops, mask = decision_hops(out.path, out.stop, graph.pos, max_hops)    the first max_hops graph hops
    walk = begin_walks(env, state, hops, mask, discrete, nav)               discrete: teleported already
    walk = advance_walks(env, walk) while walking(walk) ...                 continuous: one action per call
    state = stop_episodes(walk.state, stop)                                 STOP: done, one action counted

`execute` is the whole sequence. Continuous mode (SynR2R-CE, SynRxR-CE) walks to each hop in turn with the
environment's controller (`NavEnv.walk_start` / `walk_action`: turn, step forward, at most
`agent.max_move_steps` low-level actions per hop; a hop blocked or not reached ends the walk). Discrete mode
(SynREVERIE, and `env.mode=discrete` fine-tuning) teleports along navigation-graph edges (`NavEnv.teleport_hops`:
each hop to the neighbouring viewpoint nearest the hop's position). The graph memory then localises the agent
wherever it actually arrived. Everything is batched (leading B) and jittable.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from p3nav_jax.observation import Observation

from .env import NavEnv, State, Walk
from .targets import target_spec, waypoint_targets


class NavGraph(NamedTuple):
    """The houses' navigation graphs, one row per episode: viewpoints (B, V, 2) world xy, vp_mask (B, V),
    adjacency (B, V, V) bool. Read by discrete execution only."""
    viewpoints: jax.Array
    vp_mask: jax.Array
    adjacency: jax.Array


def external_waypoints(cfg, tables, house, pose) -> tuple[jax.Array, jax.Array]:
    """Oracle candidates from outside the model (model.external_waypoints without a trained predictor: the
    ablation rows labelled "oracle waypoints"): the dataset's ground-truth waypoints at the pose
    (`targets.waypoint_targets`, navigable viewpoints within 3.25 m in a straight line), the nearest
    num_waypoints; the paper's Base model uses a separately trained predictor instead
    (`experiments.train_waypoints`, train.waypoint_predictor). tables: HouseTables; house (B,) rows; pose (B, 3)
    -> (B, P, 2) agent frame, (B, P) bool."""
    spec = target_spec(cfg.model, cfg.data, cfg.env.scene)
    p = cfg.model.num_waypoints
    pos, mask = jax.vmap(lambda h, q: waypoint_targets(tables, h, q, spec))(house, pose)
    if pos.shape[1] < p:
        pad = p - pos.shape[1]
        pos, mask = jnp.pad(pos, ((0, 0), (0, pad), (0, 0))), jnp.pad(mask, ((0, 0), (0, pad)))
    return pos[:, :p], mask[:, :p]


def graph_candidates(pose: jax.Array, nav: NavGraph, num: int) -> tuple[jax.Array, jax.Array]:
    """The navigable neighbours of the viewpoint nearest each pose, as a discrete simulator offers them (R2R's,
    REVERIE's): pose (B, 3) world x, y, yaw; nav the episodes' graphs -> (B, num, 2) agent frame (x forward,
    y left), (B, num) bool, nearest first. A viewpoint with more than num neighbours keeps its num nearest
    (model.num_waypoints candidate slots)."""
    vp = nav.viewpoints
    d = jnp.linalg.norm(vp - pose[:, None, :2], axis=-1)                              # (B, V)
    cur = jnp.argmin(jnp.where(nav.vp_mask, d, jnp.inf), -1)
    nb = (jnp.take_along_axis(nav.adjacency, cur[:, None, None], 1)[:, 0] & nav.vp_mask
          & (jnp.arange(vp.shape[1])[None] != cur[:, None]))
    k = min(num, vp.shape[1])
    _, idx = jax.lax.top_k(-jnp.where(nb, d, jnp.inf), k)
    mask = jnp.take_along_axis(nb, idx, 1)
    rel = jnp.take_along_axis(vp, idx[..., None], 1) - pose[:, None, :2]
    c, s = jnp.cos(pose[:, 2])[:, None], jnp.sin(pose[:, 2])[:, None]
    pos = jnp.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1]], -1)
    pos = jnp.where(mask[..., None], pos, 0.0)
    if k < num:
        pos, mask = jnp.pad(pos, ((0, 0), (0, num - k), (0, 0))), jnp.pad(mask, ((0, 0), (0, num - k)))
    return pos.astype(jnp.float32), mask


def observation(env: NavEnv, state: State, cfg=None, tables=None, house=None, nav: NavGraph | None = None,
                discrete=None, external=None) -> Observation:
    """Batched environment state -> the model's Observation (panorama rendered inside jit); with
    cfg.model.external_waypoints also the external candidates: external(obs) -> ((B, P, 2), (B, P)) when given
    (a trained waypoint predictor, `experiments.train_waypoints.external_source`), else the dataset's ground truth
    (`external_waypoints`: needs the target tables and house rows, the "oracle waypoints"); with
    cfg.env.candidates = 'graph', in discrete mode (discrete: a Python bool or a traced () bool, default
    env.cfg.mode == 'discrete'), the navigation graph's neighbours of the current viewpoint replace the candidates
    (`graph_candidates`, needs nav): as external candidates, or through Observation.ext_select."""
    obs = jax.vmap(env.observe)(state)
    ext = None
    if cfg is not None and cfg.model.external_waypoints:
        if external is not None:
            ext = external(obs)
        elif tables is None or house is None:
            raise ValueError("model.external_waypoints needs the target tables and the house row of each episode")
        else:
            ext = external_waypoints(cfg, tables, house, obs.pose)
        obs = obs._replace(ext_waypoints=ext[0], ext_waypoint_mask=ext[1])
    disc = env.cfg.mode == "discrete" if discrete is None else discrete
    if cfg is None or getattr(cfg.env, "candidates", "predicted") != "graph" or disc is False:
        return obs
    if nav is None:
        raise ValueError("env.candidates=graph needs the episodes' navigation graphs (nav) in discrete mode")
    b = obs.pose.shape[0]
    sel = jnp.broadcast_to(jnp.asarray(disc, bool), (b,))
    g, gm = graph_candidates(obs.pose, nav, cfg.model.num_waypoints)
    if ext is not None:           # the external source's candidates, replaced by the graph's in discrete mode
        return obs._replace(ext_waypoints=jnp.where(sel[:, None, None], g, ext[0]),
                            ext_waypoint_mask=jnp.where(sel[:, None], gm, ext[1]))
    return obs._replace(ext_waypoints=g, ext_waypoint_mask=gm, ext_select=sel)


def decision_hops(path: jax.Array, stop: jax.Array, node_pos: jax.Array, max_hops: int):
    """The positions to walk for a decision: path (B, N - 1) node ids from the current node (-1 padded, as
    `model.act` returns), stop (B,), node_pos (B, N, 2) the graph's positions -> hops (B, H, 2), mask (B, H)
    with H = min(max_hops, N - 1); nothing to walk for STOP."""
    node_pos = jax.lax.stop_gradient(node_pos)
    nodes = path[:, :min(max_hops, path.shape[1])]
    hops = jnp.take_along_axis(node_pos, jnp.maximum(nodes, 0)[..., None], 1)
    return hops, (nodes >= 0) & ~stop[:, None]


def begin_walks(env: NavEnv, state: State, hops: jax.Array, hop_mask: jax.Array, discrete, nav: NavGraph | None):
    """Start executing hops (B, H, 2) where hop_mask (B, H) -> a batch of env.Walk. discrete (a Python bool, or a
    traced () bool chosen per call with lax.cond): teleport along the graph now (the walk is over at once);
    continuous: a walk that `advance_walks` carries out action by action."""
    def teleport():
        if nav is None:
            raise ValueError("discrete execution needs the episodes' NavGraph (viewpoints, vp_mask, adjacency)")
        moved, consumed = jax.vmap(env.teleport_hops)(state, hops, hop_mask, nav.viewpoints, nav.vp_mask,
                                                      nav.adjacency)
        w = jax.vmap(env.walk_start)(moved, hops, jnp.zeros_like(hop_mask))
        return w._replace(going=jnp.zeros_like(w.going), consumed=consumed)

    def walk():
        return jax.vmap(env.walk_start)(state, hops, hop_mask)

    if isinstance(discrete, bool):
        return teleport() if discrete else walk()
    return jax.lax.cond(discrete, teleport, walk)


def walking(env: NavEnv, walk: Walk) -> jax.Array:
    """(B,) bool: the walk has an action left to take."""
    return jax.vmap(env.walking)(walk)


def select_rows(mask: jax.Array, new, old):
    """Per-episode choice between two batched pytrees: new where mask (B,), else old."""
    return jax.tree_util.tree_map(lambda a, b: jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b), new,
                                  old)


def advance_walks(env: NavEnv, walk: Walk) -> Walk:
    """One low-level action of every walking episode (the others unchanged)."""
    return select_rows(walking(env, walk), jax.vmap(env.walk_action)(walk), walk)


def stop_episodes(state: State, stop: jax.Array) -> State:
    """What `env.step(state, STOP)` does (one action counted, done set) where stop (B,) and the episode still runs,
    without its physics branch, which a vmapped lax.cond would run unconditionally."""
    on = stop & ~state.done
    count = state.step_count + on.astype(jnp.int32)
    return state._replace(step_count=count, done=state.done | on, collided=jnp.where(on, False, state.collided))


def execute(env: NavEnv, state: State, hops: jax.Array, hop_mask: jax.Array, stop: jax.Array,
            nav: NavGraph | None = None) -> State:
    """A whole decision at once (fine-tuning): the hops walked (continuous) or teleported (discrete, env.cfg.mode),
    then STOP where stop (B,). Under a batch, the loop lasts as long as the busiest episode's walk."""
    walk = begin_walks(env, state, hops, hop_mask, env.cfg.mode == "discrete", nav)
    walk = jax.lax.while_loop(lambda w: walking(env, w).any(), lambda w: advance_walks(env, w), walk)
    return stop_episodes(walk.state, stop)
