"""Batched MJX navigation environment (MuJoCo Playground style: pure reset / step / observe).

One template model (`envs_mjx.mjcf.template_model`) serves every house; a house enters as the
`EpisodeArrays.model` values of the jax-array model fields, so `jax.vmap(env.step)` over a batch of
states steps B different houses in one compiled program.

Low-level actions follow VLN-CE's gt files: STOP 0, FORWARD 1 (forward_step, 0.25 m), TURN_LEFT 2,
TURN_RIGHT 3 (turn_angle_deg; 15, RxR 30). An action is `physics_substeps` calls of `mjx.step`: the first
`physics_substeps - settle_substeps` command the constant velocity that covers the step exactly in free
space (dead-beat velocity actuators), the rest command zero velocity so that contacts push the capsule
back out of anything it ran into. Walls stop the agent and, contacts being frictionless (condim 1), it
slides along them, as habitat's navmesh does. `EnvConfig.physics = "kinematic"` replaces mjx.step by geometric
push-out (`envs_mjx.kinematic`): the same sliding agent without dynamics, far cheaper per action.

Broad phase: before each action `collision_keys` rewrites `geom_rbound` (which MJX uses for nothing but
its `max_geom_pairs` cull) so that MJX keeps, per geom type, the `max_contact_geoms` slots nearest to the
agent (lower-bound clearance from world bounding boxes, ignoring geoms above or below the capsule).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from mujoco import mjx

from p3nav_jax.observation import Observation

from . import kinematic, mjcf
from .config import EnvConfig
from .render import render_panorama
from .scene_types import Scene, slot_limit_mask, slot_types, slot_usage

STOP, FORWARD, TURN_LEFT, TURN_RIGHT = 0, 1, 2, 3
_FAR = 1.0e6
DISCRETE_SAME = 0.5     # metres: a discrete hop this close to, and nearest to, the current viewpoint stays


class EpisodeArrays(NamedTuple):
    """Everything per episode that jitted code reads; a pytree (stack for a batch with `stack_episodes`).

    model: dict of the mjcf.SCENE_FIELDS values (ngeom, ...); geom_class, geom_object (ngeom,) int32
    semantic class / instance id per geom (-1 past the slots and on unused slots); geom_bounds
    (ngeom, 2, 3) world bounding boxes (lo, hi) for the broad phase; start_pose (3,) (x, y, yaw);
    goal_xy (2,); field (Hg, Wg) float32 geodesic metres to the goal (inf = blocked), field_origin (2,)
    world xy of cell (0, 0), field_resolution () metres per cell (`envs_mjx.navgraph` conventions).
    """
    model: dict
    geom_class: jax.Array
    geom_object: jax.Array
    geom_bounds: jax.Array
    start_pose: jax.Array
    goal_xy: jax.Array
    field: jax.Array
    field_origin: jax.Array
    field_resolution: jax.Array


class State(NamedTuple):
    """data: mjx.Data (qpos = x, y, yaw); pose (3,) (x, y, yaw in (-pi, pi]); path (L, 3) poses after reset
    and after every executed non-STOP action, the first `path_len` valid; step_count () low-level actions
    taken (teleports count as one); done () after STOP or max_episode_steps; collided () the last
    FORWARD moved less than 99 % of forward_step; episode: this environment's EpisodeArrays."""
    data: mjx.Data
    pose: jax.Array
    path: jax.Array
    path_len: jax.Array
    step_count: jax.Array
    done: jax.Array
    collided: jax.Array
    episode: EpisodeArrays

    @property
    def path_mask(self) -> jax.Array:
        """(L,) bool: valid rows of `path`."""
        return jnp.arange(self.path.shape[-2]) < self.path_len[..., None]


class Walk(NamedTuple):
    """A walk along hops in progress (NavEnv.walk_start / walk_action / walking): state the env State; hops (H, 2)
    world positions, mask (H,); hop () the hop walked to (H once past the last); hop_actions () actions spent on
    it; going () no hop was blocked or ran out of actions; blocked () the last hop given up was blocked;
    consumed () hops reached or given up as blocked; actions () low-level actions taken."""
    state: State
    hops: jax.Array
    mask: jax.Array
    hop: jax.Array
    hop_actions: jax.Array
    going: jax.Array
    blocked: jax.Array
    consumed: jax.Array
    actions: jax.Array


def wrap_angle(a):
    """Angles mapped to (-pi, pi]."""
    return jnp.pi - jnp.mod(jnp.pi - a, 2 * jnp.pi)


def stack_episodes(episodes: list[EpisodeArrays]) -> EpisodeArrays:
    """Batch (leading axis B) of episodes; distance fields are padded (inf) at the far rows/columns to the
    largest grid among them (origins are kept, so lookups are unchanged)."""
    if not episodes:
        raise ValueError("episodes: expected a non-empty list of EpisodeArrays")
    hg = max(np.shape(e.field)[0] for e in episodes)
    wg = max(np.shape(e.field)[1] for e in episodes)
    padded = [e._replace(field=np.pad(np.asarray(e.field), ((0, hg - np.shape(e.field)[0]),
                                                             (0, wg - np.shape(e.field)[1])),
                                      constant_values=np.inf)) for e in episodes]
    return jax.tree_util.tree_map(lambda *x: jnp.stack([jnp.asarray(v) for v in x]), *padded)


class NavEnv:
    """The environment for one EnvConfig. Methods are pure functions of their arguments (the object only
    holds static things: config, template model, ids), so `jax.jit(env.step)` and `jax.vmap(env.step)`
    work directly."""

    def __init__(self, cfg: EnvConfig | None = None):
        self.cfg = cfg = cfg or EnvConfig()
        a = cfg.agent
        if not (0 <= a.settle_substeps < a.physics_substeps):
            raise ValueError(f"AgentConfig: need 0 <= settle_substeps < physics_substeps, got "
                             f"{a.settle_substeps}, {a.physics_substeps}")
        if cfg.physics not in ("mjx", "kinematic"):
            raise ValueError(f"EnvConfig.physics: expected 'mjx' or 'kinematic', got {cfg.physics!r}")
        if a.kinematic_substeps < 1 or a.kinematic_passes < 1:
            raise ValueError(f"AgentConfig.kinematic_substeps, kinematic_passes: expected ints >= 1, got "
                             f"{a.kinematic_substeps}, {a.kinematic_passes}")
        self.mj_model = mjcf.template_model(cfg.scene, a)
        self.mx = mjx.put_model(self.mj_model)
        ids = mjcf.agent_ids(self.mj_model)
        self.agent_body, self.agent_geom = ids["body"], ids["geom"]
        self.slot_types = slot_types(cfg.scene)
        self.num_slots = len(self.slot_types)
        # the slots the renderer tests (render.slot_limits); every house given to episode_arrays must fit them
        self.render_slots = slot_limit_mask(cfg.scene, cfg.render.slot_limits)
        self.agent_rbound = float(self.mj_model.geom_rbound[self.agent_geom])
        self.agent_z = (a.clearance_height, a.height)

    # ------------------------------------------------------------------------------------ host side
    def episode_arrays(self, scene: Scene, start_pose, goal_xy, navgraph=None, field=None, field_origin=None,
                       field_resolution=None) -> EpisodeArrays:
        """EpisodeArrays of one episode in `scene` (host side, numpy). The geodesic field is `field`
        (with its origin/resolution), else `navgraph.distance_field(navgraph, goal_xy)` when a navgraph is
        given, else a 2x2 zero field (no geodesics)."""
        if scene.cfg != self.cfg.scene:
            # the slot layout must be the template's
            if not np.array_equal(slot_types(scene.cfg), slot_types(self.cfg.scene)):
                raise ValueError("scene.cfg: its slot counts (max_boxes, ...) differ from the env's SceneConfig")
        limits = self.cfg.render.slot_limits
        if limits and any(u > n for u, n in zip(slot_usage(scene.geom_type, scene.geom_mask), limits)):
            raise ValueError(f"render.slot_limits = {tuple(limits)}: house {scene.seed} uses slots up to "
                             f"{slot_usage(scene.geom_type, scene.geom_mask)} (boxes, spheres, capsules, ellipsoids); "
                             f"raise the limits or leave them () for all slots")
        arrays = mjcf.scene_model_arrays(scene, self.mj_model)
        g = self.mj_model.ngeom
        cls = np.full(g, -1, np.int32)
        obj = np.full(g, -1, np.int32)
        used = np.asarray(scene.geom_mask, bool)
        cls[: self.num_slots] = np.where(used, scene.geom_class, -1)
        obj[: self.num_slots] = np.where(used, scene.geom_object, -1)
        bounds = mjcf.world_aabbs(arrays)
        if field is None and navgraph is not None:
            from . import navgraph as ng
            field = ng.distance_field(navgraph, goal_xy)
            field_origin, field_resolution = navgraph.origin, navgraph.resolution
        if field is None:
            field, field_origin, field_resolution = np.zeros((2, 2)), np.zeros(2), 1.0
        start_pose = np.asarray(start_pose, np.float32)
        if start_pose.shape != (3,):
            raise ValueError(f"start_pose: expected (3,) = (x, y, yaw), got shape {start_pose.shape}")
        goal_xy = np.asarray(goal_xy, np.float32)
        if goal_xy.shape != (2,):
            raise ValueError(f"goal_xy: expected (2,), got shape {goal_xy.shape}")
        return EpisodeArrays(model=arrays, geom_class=cls, geom_object=obj, geom_bounds=bounds,
                             start_pose=start_pose, goal_xy=goal_xy, field=np.asarray(field, np.float32),
                             field_origin=np.asarray(field_origin, np.float32),
                             field_resolution=np.float32(field_resolution))

    # ----------------------------------------------------------------------------------- jittable
    def model(self, episode: EpisodeArrays) -> mjx.Model:
        """The template mjx.Model holding this episode's house."""
        return mjcf.put_scene(self.mx, episode.model)

    def collision_keys(self, episode: EpisodeArrays, agent_xpos: jax.Array) -> jax.Array:
        """(ngeom,) geom_rbound values that make MJX's broad-phase key |xpos_g - xpos_agent| - rbound_g -
        rbound_agent equal to a lower bound of each slot's clearance to the capsule (inf-like for geoms
        outside the capsule's height range, e.g. floors, ceilings, rugs and parked slots)."""
        lo, hi = episode.geom_bounds[:, 0], episode.geom_bounds[:, 1]
        z0, z1 = self.agent_z
        overlap = (hi[:, 2] >= z0) & (lo[:, 2] <= z1)
        gap = jnp.maximum(jnp.maximum(lo[:, :2] - agent_xpos[:2], agent_xpos[:2] - hi[:, :2]), 0.0)
        clearance = jnp.where(overlap, jnp.sqrt(jnp.sum(gap * gap, -1)), _FAR)
        centre = episode.model["geom_pos"]
        span = jnp.sqrt(jnp.sum((centre - agent_xpos) ** 2, -1))
        keys = span - self.agent_rbound - clearance
        return keys.at[self.num_slots:].set(episode.model["geom_rbound"][self.num_slots:])

    def reset(self, key: jax.Array, episode: EpisodeArrays) -> State:
        """The state at `episode.start_pose` (key is reserved for start-pose noise; unused)."""
        del key
        m = self.model(episode)
        d = mjx.make_data(m)
        pose = jnp.asarray(episode.start_pose, jnp.float32)
        d = mjx.kinematics(m, d.replace(qpos=pose))
        L = self.cfg.agent.max_path_len
        path = jnp.zeros((L, 3), jnp.float32).at[0].set(pose)
        return State(data=d, pose=pose, path=path, path_len=jnp.int32(1), step_count=jnp.int32(0),
                     done=jnp.bool_(False), collided=jnp.bool_(False), episode=episode)

    def _physics(self, episode: EpisodeArrays, d: mjx.Data, velocity: jax.Array) -> mjx.Data:
        """One low-level action: move at `velocity` (3,) = (vx, vy, yaw rate) then settle; qvel ends at 0."""
        a = self.cfg.agent
        n_move = a.physics_substeps - a.settle_substeps
        m = self.model(episode)
        m = m.replace(geom_rbound=self.collision_keys(episode, d.geom_xpos[self.agent_geom]))

        def substep(d, i):
            d = d.replace(ctrl=jnp.where(i < n_move, velocity, 0.0))
            return mjx.step(m, d), None

        d, _ = jax.lax.scan(substep, d, jnp.arange(a.physics_substeps))
        qpos = d.qpos.at[2].set(wrap_angle(d.qpos[2]))
        return mjx.kinematics(m, d.replace(qpos=qpos, qvel=jnp.zeros_like(d.qvel)))

    def _kinematic(self, episode: EpisodeArrays, d: mjx.Data, fwd: jax.Array, turn: jax.Array) -> mjx.Data:
        """One low-level action without dynamics (`envs_mjx.kinematic.slide`): fwd () forward steps, turn ()
        turns (+1 left, -1 right)."""
        a = self.cfg.agent
        g = self.num_slots
        yaw = d.qpos[2]
        delta = fwd * a.forward_step * jnp.stack([jnp.cos(yaw), jnp.sin(yaw)])
        z0, z1 = self.agent_z
        xy = kinematic.slide(self.slot_types, d.qpos[:2], delta, (z0 + a.radius, z1 - a.radius), a.radius,
                             d.geom_xpos[:g], d.geom_xmat[:g], episode.model["geom_size"][:g],
                             a.kinematic_substeps, a.kinematic_passes)
        qpos = jnp.stack([xy[0], xy[1], wrap_angle(yaw + turn * math.radians(a.turn_angle_deg))])
        return mjx.kinematics(self.model(episode), d.replace(qpos=qpos, qvel=jnp.zeros_like(d.qvel)))

    def step(self, state: State, action: jax.Array) -> State:
        """Execute one low-level action (int: STOP, FORWARD, TURN_LEFT, TURN_RIGHT); no-op when done."""
        a = self.cfg.agent
        action = jnp.asarray(action, jnp.int32)
        n_move = a.physics_substeps - a.settle_substeps
        t_move = n_move * a.timestep
        yaw = state.data.qpos[2]
        fwd = (action == FORWARD).astype(jnp.float32)
        turn = (action == TURN_LEFT).astype(jnp.float32) - (action == TURN_RIGHT).astype(jnp.float32)
        velocity = jnp.stack([fwd * a.forward_step / t_move * jnp.cos(yaw),
                              fwd * a.forward_step / t_move * jnp.sin(yaw),
                              turn * math.radians(a.turn_angle_deg) / t_move])
        moves = (~state.done) & (action != STOP)
        if self.cfg.physics == "kinematic":
            act = lambda d: self._kinematic(state.episode, d, fwd, turn)
        else:
            act = lambda d: self._physics(state.episode, d, velocity)
        d = jax.lax.cond(moves, act, lambda d: d, state.data)
        pose = jnp.stack([d.qpos[0], d.qpos[1], wrap_angle(d.qpos[2])])
        moved = jnp.linalg.norm(pose[:2] - state.pose[:2])
        collided = moves & (action == FORWARD) & (moved < 0.99 * a.forward_step)
        path, path_len = _append(state.path, state.path_len, pose, moves)
        active = ~state.done
        step_count = state.step_count + active.astype(jnp.int32)
        done = state.done | (active & (action == STOP)) | (step_count >= self.cfg.max_episode_steps)
        return state._replace(data=d, pose=jnp.where(moves, pose, state.pose), path=path, path_len=path_len,
                              step_count=step_count, done=done, collided=collided)

    def render(self, state: State, episode: EpisodeArrays | None = None) -> dict:
        """Every buffer of the panorama at the state's pose (the agent's own body is invisible): rgb (K, H, W, 3)
        float32 [0, 1]; depth (K, H, W) z-depth metres; depth_norm (K, H, W) [0, 1]; semantic, instance
        (K, H, W) int32 (-1 = none), the ground truth beside what the agent sees (`render.render_panorama`)."""
        episode = state.episode if episode is None else episode
        return render_panorama(self.model(episode), state.data, state.pose, self.cfg.render,
                               self.cfg.agent.camera_height, episode.geom_class, episode.geom_object,
                               bodyexclude=self.agent_body, slots=self.render_slots)

    def observe(self, state: State, episode: EpisodeArrays | None = None) -> Observation:
        """What the agent sees: the panorama's rgb and depth and its pose (`p3nav_jax.observation.Observation`,
        unbatched; `jax.vmap(env.observe)` gives the model's batched input)."""
        out = self.render(state, episode)
        return Observation(rgb=out["rgb"], depth=out["depth"], pose=state.pose)

    def teleport(self, state: State, xy: jax.Array, yaw: jax.Array) -> State:
        """Discrete mode: put the agent at (xy, yaw) (one step, appended to the path); no-op when done."""
        xy = jnp.asarray(xy, jnp.float32)
        pose = jnp.stack([xy[0], xy[1], wrap_angle(jnp.asarray(yaw, jnp.float32))])
        m = self.model(state.episode)
        active = ~state.done
        d = mjx.kinematics(m, state.data.replace(qpos=pose, qvel=jnp.zeros_like(state.data.qvel)))
        d = jax.tree_util.tree_map(lambda new, old: jnp.where(active, new, old), d, state.data)
        path, path_len = _append(state.path, state.path_len, pose, active)
        step_count = state.step_count + active.astype(jnp.int32)
        done = state.done | (step_count >= self.cfg.max_episode_steps)
        return state._replace(data=d, pose=jnp.where(active, pose, state.pose), path=path, path_len=path_len,
                              step_count=step_count, done=done, collided=jnp.bool_(False))

    def _aim(self, state: State, target: jax.Array) -> tuple[jax.Array, jax.Array]:
        """move_to's controller -> (reached: within forward_step / 2 of target, the action toward it: a turn
        while the heading error exceeds half a turn, else FORWARD)."""
        a = self.cfg.agent
        delta = target - state.pose[:2]
        reached = jnp.linalg.norm(delta) <= a.forward_step / 2
        err = wrap_angle(jnp.arctan2(delta[1], delta[0]) - state.pose[2])
        action = jnp.where(jnp.abs(err) > math.radians(a.turn_angle_deg) / 2 + 1e-6,
                           jnp.where(err > 0, TURN_LEFT, TURN_RIGHT), FORWARD)
        return reached, action

    def _act_toward(self, state: State, target: jax.Array, action: jax.Array) -> tuple[State, jax.Array]:
        """One low-level action -> (state, blocked: a FORWARD that gained under 10 % of forward_step)."""
        s2 = self.step(state, action)
        progress = jnp.linalg.norm(target - state.pose[:2]) - jnp.linalg.norm(target - s2.pose[:2])
        return s2, (action == FORWARD) & (progress < 0.1 * self.cfg.agent.forward_step)

    def move_to(self, state: State, target_xy: jax.Array, max_steps: int | jax.Array | None = None):
        """Continuous mode: turn toward `target_xy` and step forward until within forward_step / 2 of it,
        blocked (a FORWARD that gains under 10 % of forward_step), done, or `max_steps` low-level actions
        (default AgentConfig.max_move_steps). -> (state, info) with info = {reached, blocked, num_actions}.
        Re-aims before every step (turn while the heading error exceeds half a turn). Inside jit this is a
        lax.while_loop, so a vmapped batch runs until its slowest member finishes."""
        max_steps = self.cfg.agent.max_move_steps if max_steps is None else max_steps
        target = jnp.asarray(target_xy, jnp.float32)

        def cond(c):
            s, i, reached, blocked = c
            return (~reached) & (~blocked) & (~s.done) & (i < max_steps)

        def body(c):
            s, i, _, _ = c
            s2, blocked = self._act_toward(s, target, self._aim(s, target)[1])
            return s2, i + 1, self._aim(s2, target)[0], blocked

        reached0, _ = self._aim(state, target)
        s, n, reached, blocked = jax.lax.while_loop(cond, body, (state, jnp.int32(0), reached0, jnp.bool_(False)))
        return s, dict(reached=reached, blocked=blocked, num_actions=n)

    def walk_start(self, state: State, hops_xy: jax.Array, hop_mask: jax.Array) -> Walk:
        """A walk to each hop of hops_xy (H, 2) where hop_mask (H,), in turn, not yet begun (hops already
        reached from here are skipped at once, as move_to's zero-action calls would be)."""
        hops_xy = jnp.asarray(hops_xy, jnp.float32)
        mask = jnp.asarray(hop_mask, bool)
        zero = jnp.int32(0)
        i0 = jnp.where(state.done, zero, self._next_hop(state, hops_xy, mask, zero))
        return Walk(state=state, hops=hops_xy, mask=mask, hop=i0, hop_actions=zero, going=jnp.bool_(True),
                    blocked=jnp.bool_(False), consumed=i0, actions=zero)

    def _next_hop(self, s: State, hops_xy, mask, i) -> jax.Array:
        """The first hop from i on that is not already reached from here (H when none is left)."""
        h = hops_xy.shape[0]
        k = jnp.arange(h)
        near = jnp.linalg.norm(hops_xy - s.pose[:2], axis=-1) <= self.cfg.agent.forward_step / 2
        return jnp.min(jnp.where((k >= i) & ~(near & mask), k, h)).astype(jnp.int32)

    @staticmethod
    def walking(w: Walk) -> jax.Array:
        """() bool: the walk has an action left to take."""
        h = w.hops.shape[0]
        return w.going & (w.hop < h) & w.mask[jnp.minimum(w.hop, h - 1)] & ~w.state.done

    def walk_action(self, w: Walk, max_steps: int | jax.Array | None = None) -> Walk:
        """The walk's next low-level action (call only while `walking(w)`): move_to's controller toward the
        current hop; a blocked hop, or one not reached within `max_steps` actions (default max_move_steps),
        ends the walk."""
        max_steps = self.cfg.agent.max_move_steps if max_steps is None else max_steps
        i, n = w.hop, w.hop_actions
        target = w.hops[i]
        s2, blocked = self._act_toward(w.state, target, self._aim(w.state, target)[1])
        reached = self._aim(s2, target)[0]
        out_of_steps = ~blocked & ~reached & (n + 1 >= max_steps)
        # after the episode's last action only the hop it reached counts (move_to's later calls are no-ops)
        j = jnp.where(blocked, i + 1, jnp.where(s2.done, i + reached.astype(jnp.int32),
                                                self._next_hop(s2, w.hops, w.mask, i)))
        return w._replace(state=s2, hop=j, hop_actions=jnp.where(j > i, 0, n + 1),
                          going=w.going & ~blocked & ~out_of_steps, blocked=blocked, consumed=w.consumed + (j - i),
                          actions=w.actions + 1)

    def walk_hops(self, state: State, hops_xy: jax.Array, hop_mask: jax.Array,
                  max_steps: int | jax.Array | None = None):
        """Continuous mode: move_to each hop of hops_xy (H, 2) where hop_mask (H,), in turn, as ONE loop whose
        iterations are exactly the low-level actions (walk_start, then walk_action while walking). The same
        actions as calling move_to hop after hop (each hop up to `max_steps` actions; a blocked hop, or one not
        reached within them, ends the walk; so does the episode's end), but under vmap a batch runs for its
        busiest episode's number of actions, where hop-synchronised move_to calls run for the sum over hops of
        each hop's slowest episode. -> (state, info) with info = {blocked, consumed: hops reached or given up as
        blocked, num_actions}."""
        w = jax.lax.while_loop(self.walking, lambda w: self.walk_action(w, max_steps),
                               self.walk_start(state, hops_xy, hop_mask))
        return w.state, dict(blocked=w.blocked, consumed=w.consumed, num_actions=w.actions)

    def teleport_hops(self, state: State, hops_xy: jax.Array, hop_mask: jax.Array, viewpoints: jax.Array,
                      vp_mask: jax.Array, adjacency: jax.Array):
        """Discrete mode: teleport hop by hop along navigation-graph edges, as a discrete simulator offers only
        the navigable neighbours: a hop that snaps to the viewpoint the agent stands on (that viewpoint is both
        the nearest to the hop and within DISCRETE_SAME of it) is a no-op, any other hop moves to the neighbour of
        the current viewpoint nearest to the hop position (facing along the move). Snapping, not the radius
        alone, decides a stay because a house's graph can hold two viewpoints closer than DISCRETE_SAME: a hop
        onto the other one is a move. hops_xy (H, 2), hop_mask (H,); the house's viewpoints (V, 2), vp_mask (V,),
        adjacency (V, V). -> (state, consumed () hops executed, i.e. masked in and before the episode's end)."""
        hops_xy = jnp.asarray(hops_xy, jnp.float32)
        others = jnp.arange(viewpoints.shape[0])

        def body(i, c):
            s, consumed = c
            cur = jnp.argmin(jnp.where(vp_mask, jnp.linalg.norm(viewpoints - s.pose[:2], axis=-1), jnp.inf))
            nb = adjacency[cur] & vp_mask & (others != cur)
            d = jnp.linalg.norm(viewpoints - hops_xy[i], axis=-1)
            xy = viewpoints[jnp.argmin(jnp.where(nb, d, jnp.inf))]
            on = hop_mask[i] & ~s.done
            stay = (d[cur] <= DISCRETE_SAME) & (jnp.argmin(jnp.where(vp_mask, d, jnp.inf)) == cur)
            go = on & ~stay & nb.any()
            delta = xy - s.pose[:2]
            moved = self.teleport(s, xy, jnp.arctan2(delta[1], delta[0]))
            s = jax.tree_util.tree_map(lambda new, old: jnp.where(go, new, old), moved, s)
            return s, consumed + on.astype(jnp.int32)

        return jax.lax.fori_loop(0, hops_xy.shape[0], body, (state, jnp.int32(0)))

    def geodesic_to_goal(self, state: State, xy: jax.Array | None = None) -> jax.Array:
        """Geodesic metres from `xy` (..., 2) (default: the agent) to the episode goal (navgraph field)."""
        from .navgraph import geodesic_lookup
        ep = state.episode
        xy = state.pose[:2] if xy is None else xy
        return geodesic_lookup(ep.field, ep.field_origin, ep.field_resolution, xy)


def _append(path, path_len, pose, do):
    L = path.shape[0]
    idx = jnp.minimum(path_len, L - 1)
    new = path.at[idx].set(pose)
    return jnp.where(do, new, path), jnp.where(do, jnp.minimum(path_len + 1, L), path_len)


_ENVS: dict = {}


def make_env(cfg: EnvConfig | None = None) -> NavEnv:
    """A NavEnv for `cfg`, cached so that repeated calls share the template (and jit caches)."""
    cfg = cfg or EnvConfig()
    if cfg not in _ENVS:
        _ENVS[cfg] = NavEnv(cfg)
    return _ENVS[cfg]
