"""Pretraining poses off the reference path (`train.pose_jitter_m`, `train.heading_jitter_deg`;
`envs_mjx.targets.jitter_poses`, `experiments.make_train.training_poses`): moved poses stay on free cells of the
inflated occupancy grid, within the radius, reached in a straight line, turned within the bound (checked in NumPy
on a hand-made grid); zero jitter gives the path poses exactly; the scan and packed layouts see the same poses."""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, strategies as st

from envs_mjx import targets as T
from experiments import make_train as MT
from experiments.configs import get_config

CFG = get_config("tiny")
SPEC = T.target_spec(CFG.model, CFG.data, CFG.env.scene)
RES = SPEC.occ_resolution


def _grid() -> np.ndarray:
    """(81, 101) blocked cells of a 10 x 8 m house at 0.1 m (cell centres at i * 0.1): a border, a wall at x = 5 m
    with a 1 m doorway, a 1 m block of furniture, and a pocket: one free cell inside a 1.5 m blocked square."""
    occ = np.zeros((81, 101), bool)
    occ[:3], occ[-3:], occ[:, :3], occ[:, -3:] = True, True, True, True
    occ[:, 49:52] = True
    occ[35:46, 49:52] = False                          # doorway y 3.5 .. 4.5
    occ[55:66, 20:31] = True                           # furniture x 2 .. 3, y 5.5 .. 6.5
    occ[10:26, 75:91] = True                           # the pocket's square, x 7.5 .. 9, y 1 .. 2.5
    occ[17, 82] = False                                # the pocket: (8.2, 1.7)
    return occ


OCC = _grid()
POCKET = np.array([8.2, 1.7])


def _tables() -> T.HouseTables:
    z = lambda *s: jnp.zeros((1,) + s)
    return T.HouseTables(obj_cls=z(1).astype(jnp.int32), obj_xy=z(1, 2), obj_lwh=z(1, 3), obj_yaw=z(1),
                         obj_mask=z(1).astype(bool), vp_xy=z(1, 2), vp_mask=z(1).astype(bool),
                         occ=jnp.asarray(OCC[None]), occ_origin=jnp.zeros((1, 2)),
                         pose_origin=jnp.zeros((1, 2)), pose_shape=jnp.ones((1, 2), jnp.int32),
                         pose_index=jnp.zeros((1, 1, 1, 4), jnp.int32), latents=jnp.zeros((1, 4)))


TABLES = _tables()


def np_blocked(xy) -> np.ndarray:
    """The reference free-space test: nearest cell (centres at multiples of RES), outside the grid blocked."""
    g = np.round(np.asarray(xy, np.float64) / RES).astype(int)
    inside = (g[..., 0] >= 0) & (g[..., 0] < OCC.shape[1]) & (g[..., 1] >= 0) & (g[..., 1] < OCC.shape[0])
    return np.where(inside, OCC[np.clip(g[..., 1], 0, OCC.shape[0] - 1), np.clip(g[..., 0], 0, OCC.shape[1] - 1)],
                    True)


def _free_poses(rng, n) -> np.ndarray:
    """(n, 3) poses on free cells, the pocket first."""
    out = [np.array([*POCKET, 0.3])]
    while len(out) < n:
        xy = rng.uniform([0.0, 0.0], [10.0, 8.0])
        if not np_blocked(xy):
            out.append(np.array([*xy, rng.uniform(-math.pi, math.pi)]))
    return np.stack(out).astype(np.float32)


@functools.lru_cache(maxsize=None)
def _jitter(radius, heading):
    return jax.jit(lambda p, k: T.jitter_poses(TABLES, jnp.zeros(p.shape[0], jnp.int32), p, k, SPEC, radius,
                                               heading))


@given(st.integers(0, 2 ** 31 - 1), st.sampled_from([(0.5, 30.0), (1.0, 180.0), (0.5, 0.0)]))
def test_moved_poses_stay_on_free_space_within_the_radius(seed, setting):
    radius, heading_deg = setting
    heading = math.radians(heading_deg)
    rng = np.random.default_rng(seed)
    poses = _free_poses(rng, 48)
    out = np.asarray(_jitter(radius, heading)(jnp.asarray(poses), jax.random.key(seed)), np.float64)
    d = np.linalg.norm(out[:, :2] - poses[:, :2], axis=1)
    assert (d <= radius + 1e-5).all()
    assert not np_blocked(out[:, :2]).any()
    # a straight line over free cells (sampled every half cell, past the first 0.2 m as the code's test)
    for p, q in zip(poses[:, :2].astype(np.float64), out[:, :2]):
        n = int(math.ceil(radius / (0.5 * RES))) + 1
        s = np.linspace(0.0, 1.0, n)
        pts = p + (q - p) * s[:, None]
        assert not np_blocked(pts[s * np.linalg.norm(q - p) >= 0.2]).any()
    dyaw = np.angle(np.exp(1j * (out[:, 2] - poses[:, 2])))
    assert (np.abs(dyaw) <= heading + 1e-5).all() and (np.abs(out[:, 2]) <= math.pi + 1e-6).all()
    if heading == 0:
        assert np.array_equal(out[:, 2], poses[:, 2])
    assert d[0] <= 0.5 * RES * math.sqrt(2) + 1e-6          # the pocket: no free cell around, it keeps its cell
    assert (d[1:] > 1e-4).mean() > 0.8                               # and elsewhere poses do move


def _batch():
    """Two episodes, reference paths of 3 and 5 points (Lp 6) along free cells, starts facing +y."""
    ref = np.zeros((2, 6, 2), np.float32)
    ref[0, :3] = [[1.0, 1.0], [2.0, 1.5], [3.0, 2.0]]
    ref[1, :5] = [[6.0, 4.0], [7.0, 4.2], [8.0, 4.5], [8.5, 5.5], [8.5, 6.5]]
    mask = np.arange(6)[None] < np.array([[3], [5]])
    start = np.array([[1.0, 1.0, 1.5], [6.0, 4.0, 1.5]], np.float32)
    return jnp.asarray(ref), jnp.asarray(mask), jnp.asarray(start)


def test_zero_jitter_is_the_path_and_the_layouts_agree():
    ref, mask, start = _batch()
    house = jnp.zeros(2, jnp.int32)
    key = jax.random.key(3)
    combos = [(7, 0.0, 0.0), (6, 0.0, 0.0), (7, 0.5, math.radians(20)), (6, 0.5, math.radians(20)),
              (7, 0.0, math.radians(20))]
    run = jax.jit(lambda ref, mask, start, key: [                     # one program for all, not op by op
        MT.training_poses(ref, mask, start, s, 7, TABLES, house, SPEC, key, r, h) for s, r, h in combos])
    got = dict(zip(combos, run(ref, mask, start, key)))
    tp = lambda steps, r, h: got[(steps, r, h)]
    for steps in (7, 6):
        a, va = tp(steps, 0.0, 0.0)
        b, vb = MT.ground_truth_poses(ref, mask, start, steps)
        assert np.array_equal(np.asarray(a), np.asarray(b)) and np.array_equal(np.asarray(va), np.asarray(vb))
    scan, v_scan = tp(7, 0.5, math.radians(20))
    packed, v_packed = tp(6, 0.5, math.radians(20))
    base, v_base = MT.ground_truth_poses(ref, mask, start, 7)
    assert np.array_equal(np.asarray(v_scan), np.asarray(v_base))
    np.testing.assert_array_equal(np.asarray(packed), np.asarray(scan)[:6])       # same poses in both layouts
    scan, base = np.asarray(scan), np.asarray(base)
    for b_, n in ((0, 3), (1, 5)):
        assert (scan[n:, b_] == scan[n - 1, b_]).all()                            # padding repeats the last pose
        assert np.linalg.norm(scan[:n, b_, :2] - base[:n, b_, :2], axis=1).max() <= 0.5 + 1e-5
        assert np.abs(scan[:n, b_] - base[:n, b_]).max() > 1e-3
    only_heading, _ = tp(7, 0.0, math.radians(20))
    assert np.array_equal(np.asarray(only_heading)[..., :2], base[..., :2])


def test_jitter_settings_are_checked():
    from experiments.configs import ConfigError
    for bad, msg in (("train.pose_jitter_m=-0.1", "'train.pose_jitter_m' must be >= 0.0"),
                     ("train.heading_jitter_deg=200", "'train.heading_jitter_deg' must be in [0, 180]")):
        with pytest.raises(ConfigError, match=msg.replace("[", r"\[").replace("]", r"\]")):
            get_config("tiny", [bad])
