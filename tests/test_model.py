"""The whole agent step (tiny preset): parameter tree, batch-1 vs batch-4 equality under jit over two steps,
action invariants, and the MLM / OG heads."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.configs import get_config
from p3nav_jax import graph_memory as gm, model, pretrain_heads, text as text_lib
from p3nav_jax.layers import cheap_jit
from p3nav_jax.observation import Observation
from p3nav_jax.planner import planner_init
from p3nav_jax.pretrain_heads import mlm_init, og_init

CFG = get_config("tiny").model
K, HW, L = 4, 16, 9          # views, image side, instruction length


@pytest.fixture(scope="module")
def agent(tiny_params):
    params = tiny_params
    # cheap code generation: each program runs a few times, so XLA's optimisation is compile time only
    step = cheap_jit(lambda p, s, o, t: model.agent_step(p, s, o, t, CFG))
    enc = cheap_jit(lambda p, tok, m: model.encode_instruction(p, tok, m, CFG))
    return params, step, enc


def make_obs(key, b: int, pose=None) -> Observation:
    k = jax.random.split(key, 3)
    if pose is None:
        pose = jnp.concatenate([jax.random.uniform(k[2], (b, 2), minval=-3, maxval=3),
                                jax.random.uniform(k[2], (b, 1), minval=-3, maxval=3)], 1)
    return Observation(rgb=jax.random.uniform(k[0], (b, K, HW, HW, 3)),
                       depth=0.5 + 4.0 * jax.random.uniform(k[1], (b, K, HW, HW)), pose=pose)


def make_tokens(key, b: int):
    tokens = jax.random.randint(key, (b, L), 1000, 5000).at[:, 0].set(101)
    lengths = jnp.array([L, 6, 8, 5])[:b]
    mask = (jnp.arange(L)[None] < lengths[:, None]).astype(jnp.int32)
    tokens = jnp.where(jnp.arange(L)[None] == lengths[:, None] - 1, 102, tokens)
    return jnp.where(mask > 0, tokens, 0), mask


def test_planner_and_head_init(agent):
    """The real initialisers of the planner and heads: the tree `model.init` builds (`param_shapes` traces it),
    finite values, gates at 0 (alpha = beta = 0.5)."""
    params, _, _ = agent
    shapes = model.param_shapes(CFG)
    assert set(shapes) == {"text", "perception", "planner", "heads"}
    assert jax.tree_util.tree_structure(params) == jax.tree_util.tree_structure(shapes)
    table = params["text"]["embeddings"]["word"]["table"]
    real = jax.jit(lambda k: {"planner": planner_init(k, CFG),
                              "heads": {"mlm": mlm_init(k, CFG, table), "og": og_init(k, CFG)}})(
        jax.random.key(0, impl="rbg"))
    for name in ("planner", "heads"):
        assert jax.tree_util.tree_structure(real[name]) == jax.tree_util.tree_structure(shapes[name])
        for p, s in zip(jax.tree_util.tree_leaves(real[name]), jax.tree_util.tree_leaves(shapes[name])):
            assert p.shape == s.shape and p.dtype == s.dtype and np.isfinite(np.asarray(p)).all()
    assert float(real["planner"]["fusion"]["w"]) == 0.0 and float(real["planner"]["fusion"]["v"]) == 0.0


def _rollout(agent, obs0, text):
    """Two planning steps; the second observation is taken at the first step's target."""
    params, step, _ = agent
    state = model.init_agent_state(CFG, obs0.pose.shape[0])
    state, out1 = step(params, state, obs0, text)
    pose = jnp.concatenate([out1.target_pos, obs0.pose[:, 2:] + 0.5], 1)
    obs1 = obs0._replace(pose=pose, rgb=obs0.rgb[:, ::-1], depth=obs0.depth[:, ::-1])
    state, out2 = step(params, state, obs1, text)
    return state, (out1, out2), (obs0, obs1)


@pytest.fixture(scope="module")
def rollout4(agent):
    params, _, enc = agent
    tokens, mask = make_tokens(jax.random.key(3), 4)
    obs = make_obs(jax.random.key(4), 4)
    text = enc(params, tokens, mask)
    return obs, text, _rollout(agent, obs, text)


def test_batch1_equals_batch4(agent, rollout4):
    obs, text, (state4, outs4, _) = rollout4
    for i in range(4):
        item = lambda x: x[i:i + 1]
        state1, outs1, _ = _rollout(agent, jax.tree_util.tree_map(item, obs), jax.tree_util.tree_map(item, text))
        pairs = [(state4, state1)] + list(zip(outs4, outs1))
        for big, small in pairs:
            for a, c in zip(jax.tree_util.tree_leaves(big), jax.tree_util.tree_leaves(small)):
                a = np.asarray(a)
                if a.ndim == 0:      # batch-independent scalars (the fusion gates)
                    np.testing.assert_allclose(a, np.asarray(c), atol=1e-6)
                elif a.dtype.kind in "biu":
                    np.testing.assert_array_equal(a[i:i + 1], np.asarray(c))
                else:
                    np.testing.assert_allclose(a[i:i + 1], np.asarray(c), rtol=1e-4, atol=1e-4)


def test_step_outputs_are_consistent(rollout4):
    _, _, (state, (out1, out2), (obs0, obs1)) = rollout4
    g = state.graph
    assert np.asarray(out1.cand_mask).any()
    for out, obs in ((out1, obs0), (out2, obs1)):
        node = np.asarray(out.node)
        allowed = np.asarray(out.scores.allowed)
        assert allowed[np.arange(4), node].all()
        assert (np.asarray(out.scores.s_final)[~allowed] == -np.inf).all()
        # candidates in the world frame: pose + R(yaw) p (float64 NumPy)
        pose = np.asarray(obs.pose, np.float64)
        c, s = np.cos(pose[:, 2])[:, None], np.sin(pose[:, 2])[:, None]
        p = np.asarray(out.features.cand_pos, np.float64)
        ref = np.stack([c * p[..., 0] - s * p[..., 1], s * p[..., 0] + c * p[..., 1]], -1) + pose[:, None, :2]
        np.testing.assert_allclose(np.asarray(out.cand_world), ref, atol=1e-4)
    # the second step stands on the ghost chosen by the first one (when it was not STOP), now visited
    for i in range(4):
        n1 = int(out1.node[i])
        if n1 > 0:
            assert int(out2.cur_node[i]) == n1 and bool(g.visited[i, n1])
            np.testing.assert_allclose(np.asarray(g.pos[i, n1]), np.asarray(obs1.pose[i, :2]), atol=1e-5)
        n2 = int(out2.node[i])
        if n2 > 0:
            np.testing.assert_allclose(np.asarray(out2.target_pos[i]), np.asarray(g.pos[i, n2]), atol=1e-6)
            k = int(out2.path_len[i])
            assert k >= 1 and int(out2.path[i, k - 1]) == n2 and int(g.target[i]) == n2
        else:
            assert bool(out2.stop[i]) and int(out2.path_len[i]) == 0


def test_forced_action_goes_back_along_the_graph(rollout4):
    """Teacher forcing: `act` with another allowed node (a ghost of the first step) re-plans the hop list."""
    _, _, (state, (out1, out2), _) = rollout4
    allowed = np.asarray(out2.scores.allowed)
    g = state.graph
    for i in range(4):
        old = [j for j in np.flatnonzero(allowed[i])
               if 0 < j <= int(out1.cand_node[i].max()) and j != int(out2.node[i])]
        if not old:
            continue
        node = np.asarray(out2.node).copy()
        node[i] = old[0]
        st2, o = model.act(state, out2, jnp.asarray(node))
        hops, n = gm.shortest_path(jax.tree_util.tree_map(lambda x: x[i], g), jnp.int32(old[0]))
        np.testing.assert_array_equal(np.asarray(o.path[i]), np.asarray(hops))
        assert int(st2.graph.target[i]) == old[0] and int(n) >= 1
        return
    pytest.skip("no earlier ghost left to go back to")


def test_mlm_and_og_heads(agent):
    params, _, _ = agent
    tokens, mask = make_tokens(jax.random.key(7), 2)
    bev = jax.random.normal(jax.random.key(8), (2, CFG.bev_size ** 2, CFG.d_model))
    obj = jax.random.normal(jax.random.key(10), (2, CFG.num_object_queries, CFG.d_model))
    special = (0, 100, 101, 102, 103)
    key = jax.random.key(9)
    vocab = params["text"]["embeddings"]["word"]["table"].shape[0]

    @jax.jit
    def run(p):
        loss = lambda mp: pretrain_heads.mlm_loss(p["text"], mp, tokens, mask, bev, key, CFG, special_ids=special)
        value, grads = jax.value_and_grad(loss)(p["heads"]["mlm"])
        k_mask, _ = jax.random.split(key)
        masked, labels, sel = text_lib.mask_tokens(k_mask, tokens, mask, special, vocab, CFG.mlm_prob)
        logits = pretrain_heads.mlm_logits(p["text"], p["heads"]["mlm"], masked, mask, bev, CFG)
        text = model.encode_instruction(p, tokens, mask, CFG)
        og = pretrain_heads.og_logits(p["heads"]["og"], obj, text.feats, text.mask, CFG)
        og_l = pretrain_heads.og_loss(og, jnp.array([3, -1]), jnp.ones(2, bool))
        return value, grads, logits, labels, sel, og, og_l

    value, g_mlm, logits, labels, sel, og, og_l = run(params)
    # reference: cross-entropy over the masked positions, recomputed from the logits in float64 NumPy
    logits, sel = np.asarray(logits, np.float64), np.asarray(sel)
    assert sel.any()
    top = logits.max(-1, keepdims=True)
    lse = np.log(np.exp(logits - top).sum(-1)) + top[..., 0]
    nll = lse - np.take_along_axis(logits, np.asarray(labels)[..., None], -1)[..., 0]
    np.testing.assert_allclose(float(value), nll[sel].mean(), rtol=1e-4)
    assert np.abs(np.asarray(g_mlm["head"]["transform"]["w"])).max() > 0
    assert np.abs(np.asarray(g_mlm["cross"]["cross_attn"]["q"]["w"])).max() > 0     # the BEV is read
    # OG: one logit per object query; CE against the target query of the one labelled sample
    og = np.asarray(og, np.float64)
    assert og.shape == (2, CFG.num_object_queries)
    ref = -(og[0, 3] - np.log(np.exp(og[0] - og[0].max()).sum()) - og[0].max())
    np.testing.assert_allclose(float(og_l), ref, rtol=1e-5)
