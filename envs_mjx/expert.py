"""The expert: the geodesic oracle that labels the planner's choices, and ideal low-level actions along a path.

`expert_node` runs inside jit (teacher-forcing actions and labels per planning step, pretraining's SAP target).
`reference_actions` is host code that builds VLN-CE ground-truth action files ({split}_gt.json.gz: locations,
forward_steps, actions with 0 stop, 1 forward, 2 left, 3 right) with the same action semantics as `envs_mjx.env`.
"""
from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from p3nav_jax.graph_memory import ghosts

from .config import AgentConfig
from .env import FORWARD, STOP, TURN_LEFT, TURN_RIGHT, EpisodeArrays
from .navgraph import geodesic_lookup


def node_geodesics(graph, episode: EpisodeArrays) -> jax.Array:
    """(B, N) geodesic metres from every slot of the agents' graphs (p3nav_jax GraphMemory, batched) to the goal."""
    return jax.vmap(geodesic_lookup)(episode.field, episode.field_origin, episode.field_resolution, graph.pos)


def expert_node(graph, allowed: jax.Array, episode: EpisodeArrays, pose_xy: jax.Array, stop_radius: float,
                success_radius: float) -> jax.Array:
    """The expert's choice (B,) int32 (0 = STOP) on the agent's own graph memory (batched GraphMemory).

    Among the choosable ghosts v (allowed (B, N): STOP and the reachable unvisited ghosts, the planner's
    `allowed`), the one minimising d(cur, v) + d(v, goal): d(cur, v) the path length on the agent's graph (what
    executing v costs), d(v, goal) the geodesic distance of v's position to the goal (the episode's distance
    field; the sampled-rollout labels of ETPNav / BEVBert, docs/reference.md). STOP when the agent at pose_xy
    (B, 2) is within stop_radius of the goal (geodesic), when no ghost is choosable, or when it is inside
    success_radius and no ghost is closer to the goal than where it stands."""
    graph = jax.lax.stop_gradient(graph)
    d_goal = node_geodesics(graph, episode)                                             # (B, N)
    d_cur = jnp.take_along_axis(graph.dist, graph.cur[:, None, None], 1)[:, 0]          # (B, N) graph path length
    ghost = allowed.astype(bool) & jax.vmap(ghosts)(graph)
    cost = jnp.where(ghost, d_cur + d_goal, jnp.inf)
    best = jnp.argmin(cost, -1).astype(jnp.int32)
    here = jax.vmap(geodesic_lookup)(episode.field, episode.field_origin, episode.field_resolution, pose_xy)
    closest_ghost = jnp.where(ghost, d_goal, jnp.inf).min(-1)
    stop = ((here <= stop_radius) | ~ghost.any(-1) | ((here <= success_radius) & (closest_ghost >= here)))
    return jnp.where(stop, STOP, best).astype(jnp.int32)


def _free_segment(navgraph, a, b) -> bool:
    """Whether every point of the segment a-b (2,) lies in a free cell of the inflated occupancy."""
    if navgraph is None:
        return True
    occ, origin, res = navgraph.occupancy, np.asarray(navgraph.origin, np.float64), navgraph.resolution
    n = max(int(np.ceil(np.linalg.norm(b - a) / (0.25 * res))), 1) + 1
    pts = a[None] + np.linspace(0, 1, n)[:, None] * (b - a)[None]
    cell = np.rint((pts - origin) / res).astype(int)
    H, W = occ.shape
    inside = (cell[:, 0] >= 0) & (cell[:, 0] < W) & (cell[:, 1] >= 0) & (cell[:, 1] < H)
    if not inside.all():
        return False
    return not occ[cell[:, 1], cell[:, 0]].any()


def _detour(navgraph, a, b) -> np.ndarray:
    """Polyline a -> b through free space: the geodesic grid path, shortened by keeping the farthest point
    in straight free view (string pulling). Falls back to [a, b] when b is unreachable."""
    from . import navgraph as ng
    field = ng.distance_field(navgraph, b)
    cells = ng.grid_path(navgraph, field, a)
    if len(cells) == 0:
        return np.stack([a, b])
    pts = np.concatenate([a[None], cells, b[None]])
    out, i = [pts[0]], 0
    while i < len(pts) - 1:
        j = len(pts) - 1
        while j > i + 1 and not _free_segment(navgraph, pts[i], pts[j]):
            j -= 1
        out.append(pts[j])
        i = j
    return np.array(out)


def reference_actions(navgraph, reference_path, agent: AgentConfig | None = None, start_yaw: float = 0.0,
                      max_actions: int = 10_000) -> dict:
    """Low-level actions that follow `reference_path` (N, 2 or 3) world xy[z] from its first point, in the
    VLN-CE gt form: {'locations': (T, 2) xy at the start and after every FORWARD, 'forward_steps': int,
    'actions': list[int] (0 stop, 1 forward, 2 left, 3 right) ending with STOP, 'final_yaw': float}.

    Same semantics as envs_mjx.env: TURN_LEFT/RIGHT rotate by turn_angle_deg, FORWARD moves forward_step
    along the heading. Toward each next point: turn while the heading error exceeds half a turn, else step
    forward, until within forward_step / 2 (or a step would not get closer). With a navigation graph,
    a segment that crosses the inflated occupancy is replaced by a free detour (grid geodesic path, string
    pulled), so the actions are executable in the physics environment; navgraph None follows the path
    as given (idealised kinematics).
    """
    agent = agent or AgentConfig()
    pts = np.asarray(reference_path, np.float64)
    if pts.ndim != 2 or pts.shape[0] < 1 or pts.shape[1] not in (2, 3):
        raise ValueError(f"reference_path: expected (N, 2) or (N, 3) points with N >= 1, got shape {pts.shape}")
    pts = pts[:, :2]
    polyline = [pts[0]]
    for a, b in zip(pts[:-1], pts[1:]):
        seg = np.stack([a, b]) if _free_segment(navgraph, a, b) else _detour(navgraph, a, b)
        polyline.extend(seg[1:])
    step, turn = agent.forward_step, math.radians(agent.turn_angle_deg)
    pos, yaw = pts[0].copy(), float(start_yaw)
    locations, actions = [pos.copy()], []
    for target in polyline[1:]:
        while len(actions) < max_actions:
            v = target - pos
            dist = float(np.hypot(v[0], v[1]))
            if dist <= step / 2:
                break
            err = math.remainder(math.atan2(v[1], v[0]) - yaw, 2 * math.pi)
            if abs(err) > turn / 2 + 1e-6:
                actions.append(TURN_LEFT if err > 0 else TURN_RIGHT)
                yaw = math.remainder(yaw + (turn if err > 0 else -turn), 2 * math.pi)
                continue
            new = pos + step * np.array([math.cos(yaw), math.sin(yaw)])
            if np.hypot(*(target - new)) >= dist:
                break
            pos = new
            locations.append(pos.copy())
            actions.append(FORWARD)
    actions.append(STOP)
    return {"locations": np.array(locations), "forward_steps": int(sum(a == FORWARD for a in actions)),
            "actions": actions, "final_yaw": yaw}
