"""Discrete benchmarks with graph candidates (env.candidates=graph): the candidates offered to the planner are the
navigation graph's neighbours of the current viewpoint (`envs_mjx.agent_env.graph_candidates`, against a NumPy
reference on random graphs), the model's perception hands them on where Observation.ext_select says so, and the
observation carries them only in discrete mode."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, strategies as st

from envs_mjx import agent_env
from experiments.configs import apply_overrides
from p3nav_jax import perception
from p3nav_jax.layers import cheap_jit
from p3nav_jax.observation import Observation

P = 5
_cands = jax.jit(lambda pose, vp, m, adj: agent_env.graph_candidates(pose, agent_env.NavGraph(vp, m, adj), P))


def np_graph_candidates(pose, vp, mask, adj, num):
    """World positions of the num nearest neighbours of the viewpoint nearest pose (float64)."""
    d = np.where(mask, np.linalg.norm(vp - pose[:2], axis=1), np.inf)
    cur = int(np.argmin(d))
    nb = [j for j in range(len(vp)) if adj[cur, j] and mask[j] and j != cur]
    nb.sort(key=lambda j: d[j])
    return cur, nb[:num]


@given(st.integers(0, 2 ** 31 - 1), st.integers(3, 12))
def test_candidates_are_the_current_viewpoints_neighbours(seed, V):
    rng = np.random.default_rng(seed)
    vp = rng.uniform(-6, 6, (V, 2))
    mask = rng.random(V) < 0.85
    mask[0] = True
    adj = rng.random((V, V)) < 0.5
    adj = adj | adj.T
    at = rng.integers(V) if mask.any() else 0
    at = int(np.flatnonzero(mask)[at % mask.sum()])
    pose = np.array([*(vp[at] + rng.normal(0, 0.05, 2)), rng.uniform(-math.pi, math.pi)])
    pos, m = (np.asarray(a) for a in _cands(jnp.asarray(pose[None], jnp.float32), jnp.asarray(vp[None], jnp.float32),
                                             jnp.asarray(mask[None]), jnp.asarray(adj[None])))
    cur, want = np_graph_candidates(pose, vp, mask, adj, P)
    assert m[0].sum() == len(want) and not m[0, len(want):].any()
    c, s = math.cos(pose[2]), math.sin(pose[2])
    world = pose[:2] + np.stack([c * pos[0, :, 0] - s * pos[0, :, 1], s * pos[0, :, 0] + c * pos[0, :, 1]], -1)
    np.testing.assert_allclose(world[:len(want)], vp[want], atol=1e-4)      # each a neighbour, nearest first
    assert all(adj[cur, j] and j != cur for j in want)
    assert (pos[0][~m[0]] == 0).all()


def test_perception_takes_them_where_selected(tiny, tiny_params):
    """Two copies of one observation: the selected row's candidates are the external ones (score 0), the other
    row keeps the predicted ones."""
    cfg = tiny.model
    rng = np.random.default_rng(0)
    r = tiny.env.render
    obs1 = dict(rgb=rng.random((1, r.num_views, r.height, r.width, 3)).astype(np.float32),
                depth=rng.uniform(0.5, 5, (1, r.num_views, r.height, r.width)).astype(np.float32))
    ext = np.zeros((2, cfg.num_waypoints, 2), np.float32)
    ext[:, :2] = [[1.5, 0.25], [-0.5, 2.0]]
    ext_mask = np.zeros((2, cfg.num_waypoints), bool)
    ext_mask[:, :2] = True
    obs = Observation(rgb=np.repeat(obs1["rgb"], 2, 0), depth=np.repeat(obs1["depth"], 2, 0),
                      pose=np.zeros((2, 3), np.float32), ext_waypoints=ext, ext_waypoint_mask=ext_mask,
                      ext_select=np.array([True, False]))
    f = cheap_jit(lambda p, o: perception.perceive_and_predict(p["perception"], o, cfg))(tiny_params, obs)
    np.testing.assert_array_equal(np.asarray(f.cand_pos[0]), ext[0])
    np.testing.assert_array_equal(np.asarray(f.cand_mask[0]), ext_mask[0])
    assert (np.asarray(f.cand_score[0]) == 0).all()
    pred_mask = np.asarray(f.cand_mask[1])
    assert pred_mask.any() and (np.asarray(f.cand_score[1])[pred_mask] > 0).all()     # the heatmap's peaks
    assert not np.array_equal(np.asarray(f.cand_pos[1]), ext[1])


def test_bad_setting_and_missing_graph(tiny):
    from experiments.configs import ConfigError
    with pytest.raises(ConfigError, match="env.candidates"):
        apply_overrides(tiny, ["env.candidates=neighbours"])


def test_observation_carries_them_in_discrete_mode_only(tiny):
    """agent_env.observation's wiring, with a stand-in for the renderer: graph candidates (and ext_select) exactly
    where the traced discrete flag is on, nothing with env.candidates=predicted, an error without the graph."""
    from types import SimpleNamespace
    cfg = apply_overrides(tiny, ["env.candidates=graph"])
    env = SimpleNamespace(cfg=SimpleNamespace(mode="continuous"),
                          observe=lambda s: Observation(rgb=jnp.zeros((1, 2, 2, 3)), depth=jnp.zeros((1, 2, 2)),
                                                        pose=s))
    vp = jnp.asarray([[[0.0, 0.0], [2.0, 0.0], [0.0, 2.0], [5.0, 5.0]]] * 2)
    adj = jnp.asarray([[[0, 1, 1, 0], [1, 0, 0, 1], [1, 0, 0, 0], [0, 1, 0, 0]]] * 2, bool)
    nav = agent_env.NavGraph(vp, jnp.ones((2, 4), bool), adj)
    pose = jnp.asarray([[0.1, 0.0, 0.0], [1.9, 0.1, math.pi / 2]])
    obs = jax.jit(lambda d: agent_env.observation(env, pose, cfg, nav=nav, discrete=d))(True)
    assert np.asarray(obs.ext_select).all()
    want = agent_env.graph_candidates(pose, nav, cfg.model.num_waypoints)
    np.testing.assert_array_equal(np.asarray(obs.ext_waypoints), np.asarray(want[0]))
    assert np.asarray(obs.ext_waypoint_mask).sum(1).tolist() == [2, 2]           # {1, 2} and {0, 3}
    np.testing.assert_allclose(np.asarray(obs.ext_waypoints[0, 0]), [1.9, 0.0], atol=1e-6)   # viewpoint 1 ahead
    off = jax.jit(lambda d: agent_env.observation(env, pose, cfg, nav=nav, discrete=d))(False)
    assert not np.asarray(off.ext_select).any()                                   # traced: the flag decides
    assert agent_env.observation(env, pose, cfg, nav=nav).ext_select is None      # continuous env, Python flag
    assert agent_env.observation(env, pose, tiny, nav=nav, discrete=True).ext_select is None     # predicted
    with pytest.raises(ValueError, match="env.candidates=graph needs the episodes' navigation graphs"):
        agent_env.observation(env, pose, cfg, discrete=True)
