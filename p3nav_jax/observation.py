"""The one observation type: what the agent receives at a planning step (environment and model alike).

`envs_mjx.env.NavEnv.observe` returns it (unbatched; `jax.vmap` adds the leading B), the model reads it
(`p3nav_jax.model.perceive`, `perception.perceive_and_predict`), tests and benchmarks build it by hand.
"""
from __future__ import annotations

from typing import NamedTuple, Optional

import jax


class Observation(NamedTuple):
    """rgb (B, K, H, W, 3) float in [0, 1]; depth (B, K, H, W) metres (<= 0: no return); view k looks at yaw
    2*pi*k/K counter-clockwise from the heading. pose (B, 3) world (x, y, yaw): needed by the planner (graph
    memory), not by Model I, so perception-only callers may leave it None.
    ext_waypoints (B, P, 2) agent-frame metres and ext_waypoint_mask (B, P) bool: candidates from outside the
    model, read when ModelConfig.external_waypoints, or where ext_select (B,) bool is True (the rows whose predicted
    candidates they replace: a discrete simulator's navigable neighbours, `envs_mjx.agent_env.graph_candidates`).
    occupancy (B, Ho, Ho) bool, True = obstacle, agent-centred over the BEV square: an optional extra waypoint
    filter."""
    rgb: jax.Array
    depth: jax.Array
    pose: Optional[jax.Array] = None
    ext_waypoints: Optional[jax.Array] = None
    ext_waypoint_mask: Optional[jax.Array] = None
    occupancy: Optional[jax.Array] = None
    ext_select: Optional[jax.Array] = None
