"""The kinematic agent's slide (`envs_mjx.kinematic.slide`) in hand-built corridors, against float64 NumPy
distances: it passes a corridor wider than its diameter, and stops at the mouth of one narrower than that instead of
squeezing in (push-outs alone shuttle it between the walls and leave it some centimetres inside one)."""
import jax.numpy as jnp
import numpy as np
import pytest

from envs_mjx import kinematic
from envs_mjx.scene_types import GEOM_BOX

RADIUS, Z = 0.1, (0.15, 1.4)          # the agent's radius and the height range of its capsule axis


def _corridor(width: float):
    """Two 1.5 m long wall boxes along x from x = 0.5, their inner faces at y = +-width / 2, taller than the agent."""
    half = np.array([[0.75, 0.05, 1.0], [0.75, 0.05, 1.0]])
    centre = np.array([[1.25, width / 2 + 0.05, 1.0], [1.25, -width / 2 - 0.05, 1.0]])
    return centre, half


def _overlap(xy, centre, half) -> float:
    """float64: the agent's deepest overlap with the (upright, axis-aligned) boxes at xy (radius minus the
    horizontal distance from its axis to the nearest box)."""
    d = np.linalg.norm(np.maximum(np.abs(np.asarray(xy, np.float64) - centre[:, :2]) - half[:, :2], 0.0), axis=-1)
    return float(RADIUS - d.min())


def _walk(width: float, start, steps: int = 10, substeps: int = 4, passes: int = 3):
    centre, half = _corridor(width)
    args = (np.array([GEOM_BOX, GEOM_BOX]),)
    geoms = (jnp.asarray(centre, jnp.float32), jnp.tile(jnp.eye(3), (2, 1, 1)), jnp.asarray(half, jnp.float32))
    xy, path = jnp.asarray(start, jnp.float32), []
    for _ in range(steps):
        xy = kinematic.slide(*args, xy, jnp.array([0.25, 0.0]), Z, RADIUS, *geoms, substeps, passes)
        path.append(np.asarray(xy, np.float64))
    return np.array(path), centre, half


@pytest.mark.parametrize("offset", [0.0, 0.02])
def test_stops_at_the_mouth_of_a_corridor_narrower_than_the_agent(offset):
    path, centre, half = _walk(0.14, (0.0, offset))
    overlaps = [_overlap(p, centre, half) for p in path]
    assert max(overlaps) <= kinematic.ACCEPT_OVERLAP + 1e-6, overlaps
    assert path[-1, 0] < 0.5                                     # it never got in
    assert path[-1, 0] > 0.3                                     # but walked up to the mouth


def test_passes_a_corridor_wider_than_the_agent():
    path, centre, half = _walk(0.3, (0.0, 0.05))
    assert path[-1, 0] == pytest.approx(2.5, abs=1e-4)          # 10 steps of 0.25 m, unhindered along x
    assert max(_overlap(p, centre, half) for p in path) <= 1e-4
