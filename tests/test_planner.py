"""Planner (ISG, PFE, GMC, fusion) on synthetic Model I features: fusion against a float64 NumPy transcription of
the appendix formulas and BEVBert's node mapping, masking of forbidden nodes, candidate-permutation
equivariance, gradients into the gates, and the modular variant's exact gradient cut."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from experiments.configs import get_config
from p3nav_jax import fusion, graph_memory as gm, model, pretrain_heads
from p3nav_jax.layers import cheap_jit
from p3nav_jax.perception import Features
from p3nav_jax.planner import planner_init, planner_inputs
from param_fill import fill_params

CFG = get_config("tiny").model
B = 2
FLOAT_FIELDS = ("bev", "obj", "obj_logits", "obj_boxes", "map", "map_latent", "wp", "heatmap", "scene",
                "scene_latent")


def make_features(key, cfg, b: int, cand_pos=None, cand_mask=None) -> Features:
    s2, c, p, n_o = cfg.bev_size ** 2, cfg.d_model, cfg.num_waypoints, cfg.num_object_queries
    hh = cfg.bev_size * cfg.waypoint_upsample
    k = jax.random.split(key, 12)
    if cand_pos is None:     # well separated: distinct BEV cells, > 0.5 m apart
        ang = jnp.linspace(0, 2 * jnp.pi, p, endpoint=False) + jax.random.uniform(k[0], (b, 1), maxval=0.5)
        rad = 1.0 + 2.0 * jax.random.uniform(k[1], (b, p))
        cand_pos = jnp.stack([rad * jnp.cos(ang), rad * jnp.sin(ang)], -1)
    if cand_mask is None:
        cand_mask = jnp.ones((b, p), bool)
    boxes = jnp.concatenate([jax.random.normal(k[2], (b, n_o, 2)), jnp.exp(jax.random.normal(k[3], (b, n_o, 2))),
                             jax.random.normal(k[4], (b, n_o, 2)), jnp.ones((b, n_o, 1))], -1)
    return Features(bev=jax.random.normal(k[5], (b, s2, c)), obj=jax.random.normal(k[6], (b, n_o, c)),
                    obj_logits=jax.random.normal(k[7], (b, n_o, cfg.num_object_classes)), obj_boxes=boxes,
                    map=jax.random.normal(k[8], (b, s2, c)),
                    map_latent=jax.random.normal(k[9], (b, cfg.map_latent_dim)),
                    wp=jax.random.normal(k[10], (b, s2, c)), heatmap=jax.random.uniform(k[11], (b, hh, hh)) * 10,
                    cand_pos=cand_pos, cand_score=jnp.zeros((b, p)), cand_mask=cand_mask,
                    scene=jax.random.normal(k[0], (b, p, c)) * cand_mask[..., None],
                    scene_latent=jax.random.normal(k[1], (b, p, cfg.map_latent_dim)) * cand_mask[..., None],
                    depth_logits=jnp.zeros((b, 1, 1, 1, 2)), depth_bin=jnp.zeros((b, 1, 1, 1), jnp.int32),
                    depth_valid=jnp.zeros((b, 1, 1, 1), bool))


def make_text(key, cfg, b: int, length: int = 7):
    feats = jax.random.normal(key, (b, length, cfg.d_model))
    mask = jnp.arange(length)[None] < jnp.array([length, length - 3] * b)[:b, None]
    return model.Instruction(hidden=jnp.zeros((b, length, cfg.text_hidden)), mask=mask, feats=feats)


def _plan(p, graph, feats, pose, text, cfg):
    """model.plan on planner parameters p and a bare graph -> (graph, None, cand_node, cand_world, scores)."""
    state, out = model.plan({"planner": p}, model.AgentState(graph=graph), feats, pose, text, cfg, with_og=False)
    return state.graph, None, out.cand_node, out.cand_world, out.scores


@pytest.fixture(scope="module")
def setup():
    params = fill_params(jax.eval_shape(lambda k: planner_init(k, CFG), jax.random.key(0)), jax.random.key(9))
    fns = {}
    for modular in (False, True):
        cfg = dataclasses.replace(CFG, modular=modular)
        # cheap code generation here and in the gradient-reach tests (qualitative checks of programs that run a
        # few times: XLA's optimisation would be compile time only); not in the float64 finite-difference test
        fns[modular] = cheap_jit(lambda p, g, f, pose, t, cfg=cfg: _plan(p, g, f, pose, t, cfg))
    text = make_text(jax.random.key(5), CFG, B)
    # history: one step at pose0, then move onto the first candidate's ghost
    pose0 = jnp.array([[0.5, -1.0, 0.4], [2.0, 1.0, -2.0]])
    g0 = model.init_agent_state(CFG, B).graph
    g1, _, nodes1, world1, _ = fns[False](params, g0, make_features(jax.random.key(1), CFG, B), pose0, text)
    g1 = jax.vmap(gm.commit)(g1, nodes1[:, 0])
    pose1 = jnp.concatenate([world1[:, 0] + 0.1, pose0[:, 2:] + 0.7], 1)
    return dict(params=params, fns=fns, text=text, graph=g1, pose=pose1)


# ------------------------------------------------------------------------------------------ fusion
def _np_local_to_nodes(s_local, cand_node, cand_mask, visited, cur):
    """DUET's loop, transcribed: candidates on ghosts add their score (max on duplicates), other ghosts the
    back logit (sum over candidates on visited nodes other than the current one)."""
    b, n = visited.shape
    out = np.zeros((b, n))
    for i in range(b):
        bw, tmp = 0.0, {}
        for k, node in enumerate(cand_node[i]):
            if not cand_mask[i, k] or node < 1:
                continue
            if visited[i, node]:
                bw += s_local[i, k + 1] if node != cur[i] else 0.0
            else:
                tmp[node] = max(tmp.get(node, -np.inf), s_local[i, k + 1])
        for j in range(n):
            out[i, j] = tmp.get(j, bw)
        out[i, 0] = s_local[i, 0]
    return out


@settings(max_examples=20)
@given(seed=st.integers(0, 2 ** 31 - 1), w=st.floats(-60, 60), v=st.floats(-60, 60))
def test_fusion_matches_appendix_formula(seed, w, v):
    rng = np.random.default_rng(seed)
    b, p, n = 3, 5, 9
    s_isg, s_pfe, s_gmc = rng.normal(size=(b, p + 1)), rng.normal(size=(b, p + 1)), rng.normal(size=(b, n))
    cand_node = rng.integers(-1, n, (b, p))
    cand_mask = rng.random((b, p)) < 0.8
    visited = rng.random((b, n)) < 0.4
    cur = rng.integers(1, n, b)
    visited[np.arange(b), cur] = True
    prm = {"w": jnp.float32(w), "v": jnp.float32(v)}
    alpha, beta = (float(x) for x in fusion.fusion_weights(prm))
    assert 0.0 <= alpha <= 1.0 and 0.0 <= beta <= 1.0
    s_local = np.asarray(fusion.fuse_local(prm, jnp.asarray(s_isg, jnp.float32), jnp.asarray(s_pfe, jnp.float32)))
    a64, b64 = 1 / (1 + np.exp(-w)), 1 / (1 + np.exp(-v))
    np.testing.assert_allclose(s_local, a64 * s_isg + (1 - a64) * s_pfe, atol=1e-5)
    nodes = np.asarray(fusion.local_to_nodes(jnp.asarray(s_local), jnp.asarray(cand_node), jnp.asarray(cand_mask),
                                             jnp.asarray(visited), jnp.asarray(cur)))
    ref_nodes = _np_local_to_nodes(s_local.astype(np.float64), cand_node, cand_mask, visited, cur)
    np.testing.assert_allclose(nodes[~visited], ref_nodes[~visited], atol=1e-5)
    final = np.asarray(fusion.fuse_global(prm, jnp.asarray(nodes), jnp.asarray(s_gmc, jnp.float32)))
    np.testing.assert_allclose(final, b64 * nodes + (1 - b64) * s_gmc, atol=1e-5)


def test_gate_gradients_match_finite_differences():
    rng = np.random.default_rng(0)
    s_isg, s_pfe, s_gmc = rng.normal(size=(2, 6)), rng.normal(size=(2, 6)), rng.normal(size=(2, 8))
    cand_node = np.array([[2, 3, 4, 5, 6], [2, 3, -1, 1, 7]])
    visited = np.zeros((2, 8), bool)
    visited[:, 1] = True
    cur = np.array([1, 1])
    label = np.array([3, 7])

    def loss(prm):
        s_local = fusion.fuse_local(prm, s_isg, s_pfe)
        nodes = fusion.local_to_nodes(s_local, cand_node, np.ones((2, 5), bool), visited, cur)
        final = fusion.mask_scores(fusion.fuse_global(prm, nodes, s_gmc), ~visited)
        return pretrain_heads.masked_cross_entropy(final, label, np.ones(2, bool))[0]

    with jax.enable_x64(True):
        prm = {"w": jnp.float64(0.3), "v": jnp.float64(-0.8)}
        grad = jax.jit(jax.grad(loss))(prm)
        f, eps = jax.jit(loss), 1e-6
        for name in ("w", "v"):
            up = f({**prm, name: prm[name] + eps})
            dn = f({**prm, name: prm[name] - eps})
            fd = (up - dn) / (2 * eps)
            assert abs(float(grad[name])) > 1e-4
            np.testing.assert_allclose(float(grad[name]), float(fd), rtol=1e-6)


@jax.jit
def _draws(masked, key):
    """64 softmax samples of the (B, N) masked scores."""
    return jax.vmap(lambda k: fusion.select_action(masked, k, sample=True))(jax.random.split(key, 64))


@settings(max_examples=25)
@given(seed=st.integers(0, 2 ** 31 - 1))
def test_masked_nodes_never_chosen_fusion(seed):
    rng = np.random.default_rng(seed)
    scores = jnp.asarray(rng.normal(size=(4, 12)) * 5, jnp.float32)
    allowed = rng.random((4, 12)) < 0.3
    allowed[:, 0] = True
    masked = fusion.mask_scores(scores, jnp.asarray(allowed))
    picks = [fusion.select_action(masked)] + list(_draws(masked, jax.random.key(seed)))
    for pick in picks:
        assert allowed[np.arange(4), np.asarray(pick)].all()


# ------------------------------------------------------------------------------------------ planner
def test_planner_masks_forbidden_nodes(setup):
    fn = setup["fns"][False]
    feats = make_features(jax.random.key(2), CFG, B)
    g, _, cand_node, _, sc = fn(setup["params"], setup["graph"], feats, setup["pose"], setup["text"])
    n = CFG.graph_max_nodes
    dist = np.asarray(g.dist)
    cur = np.asarray(g.cur)
    ref_allowed = np.zeros((B, n), bool)
    for i in range(B):
        for j in range(n):
            ref_allowed[i, j] = j == 0 or (bool(g.valid[i, j]) and not bool(g.visited[i, j])
                                           and np.isfinite(dist[i, cur[i], j]))
    assert (~ref_allowed).sum() > 0 and np.asarray(g.visited).sum() >= 2 * B      # both kinds present
    np.testing.assert_array_equal(np.asarray(sc.allowed), ref_allowed)
    final = np.asarray(sc.s_final)
    assert np.isneginf(final[~ref_allowed]).all() and np.isfinite(final[ref_allowed]).all()
    keys = jax.random.split(jax.random.key(3), 200)
    draws = np.asarray(jax.vmap(lambda k: fusion.select_action(sc.s_final, k, sample=True))(keys))
    assert ref_allowed[np.arange(B)[None], draws].all()
    assert ref_allowed[np.arange(B), np.asarray(fusion.select_action(sc.s_final))].all()


def test_permuting_candidates_permutes_scores(setup):
    fn = setup["fns"][False]
    feats = make_features(jax.random.key(4), CFG, B)
    perm = np.array([3, 0, 4, 1, 2])
    pfeats = feats._replace(**{f: getattr(feats, f)[:, perm] for f in ("cand_pos", "cand_score", "cand_mask",
                                                                        "scene", "scene_latent")})
    args = (setup["params"], setup["graph"])
    _, _, node_a, _, a = fn(*args, feats, setup["pose"], setup["text"])
    _, _, node_b, _, b = fn(*args, pfeats, setup["pose"], setup["text"])
    assert (np.asarray(node_a) >= 1).all()
    lp = np.concatenate([[0], perm + 1])
    for name in ("s_isg", "s_pfe", "s_local"):
        np.testing.assert_allclose(np.asarray(getattr(b, name)), np.asarray(getattr(a, name))[:, lp], atol=1e-5)
    per_cand = lambda s, nodes: np.take_along_axis(np.asarray(s), np.asarray(nodes), 1)
    for name in ("s_gmc", "s_final"):
        np.testing.assert_allclose(per_cand(getattr(b, name), node_b),
                                   per_cand(getattr(a, name), node_a)[:, perm], atol=1e-5)
    np.testing.assert_allclose(np.asarray(b.s_final[:, 0]), np.asarray(a.s_final[:, 0]), atol=1e-5)


def _sap_loss_fn(setup, modular: bool):
    """SAP loss of one planning step as a function of (planner params, the float Model I outputs)."""
    cfg = dataclasses.replace(CFG, modular=modular)
    feats = make_features(jax.random.key(6), cfg, B)

    def loss(params, diff):
        f = feats._replace(**diff)
        _, _, cand_node, _, sc = _plan(params, setup["graph"], f, setup["pose"], setup["text"], cfg)
        target = jnp.stack([cand_node[0, 1], jnp.int32(0)])          # a candidate ghost, and STOP
        return pretrain_heads.sap_loss(sc, cand_node, f.cand_mask, target, jnp.ones(B, bool), cfg)["sap"]

    return loss, {f: getattr(feats, f) for f in FLOAT_FIELDS}


_nonzero = lambda t: any(np.abs(np.asarray(x)).max() > 0 for x in jax.tree_util.tree_leaves(t))


def test_planner_gradients_end_to_end(setup):
    """Gradients reach the gates w, v, every planner module and the Model I features; the unused modular
    re-encoders get none."""
    loss, diff = _sap_loss_fn(setup, modular=False)
    gp, gf = cheap_jit(jax.grad(loss, argnums=(0, 1)))(setup["params"], diff)
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves((gp, gf)))
    for name in ("w", "v"):
        assert abs(float(gp["fusion"][name])) > 0
    for name in ("isg", "pfe", "gmc"):
        assert _nonzero(gp[name]), name
    for f in ("bev", "obj", "map", "wp", "scene"):
        assert np.abs(np.asarray(gf[f])).max() > 0, f
    assert not _nonzero(gp["modular"])


def test_modular_cuts_gradient_into_model_one(setup):
    """Modular: the SAP loss is finite and passes exactly zero gradient into every Model I output (so none into
    the decoders), while the re-encoders that replace them do learn."""
    loss, diff = _sap_loss_fn(setup, modular=True)
    value, gf = cheap_jit(jax.value_and_grad(loss, argnums=1))(setup["params"], diff)
    assert np.isfinite(float(value))
    for f in FLOAT_FIELDS:
        assert not np.asarray(gf[f]).any(), f
    cfg = dataclasses.replace(CFG, modular=True)
    feats = make_features(jax.random.key(6), cfg, B)
    probe = lambda mp: sum(jnp.sum(jnp.sin(x)) for x in planner_inputs({**setup["params"], "modular": mp}, feats, cfg))
    g = cheap_jit(jax.grad(probe))(setup["params"]["modular"])
    for name in ("obj", "map", "wp", "scene", "map_pos", "wp_pos"):
        assert _nonzero(g[name]), name


def test_sap_local_label():
    cand_node = jnp.array([[3, 4, 5, 4], [2, 1, -1, 6], [7, 8, 9, 10]])
    cand_mask = jnp.array([[True, False, True, True], [True, True, False, True], [True] * 4])
    target = jnp.array([4, 0, 11])
    np.testing.assert_array_equal(np.asarray(pretrain_heads.local_label(target, cand_node, cand_mask)), [4, 0, -1])


def test_masked_cross_entropy_reference():
    rng = np.random.default_rng(1)
    logits = rng.normal(size=(5, 6))
    logits[1, 2] = logits[3, :4] = -np.inf
    label = np.array([1, 2, 5, 4, -1])
    ok = np.array([True, True, True, False, True])
    loss, n = pretrain_heads.masked_cross_entropy(jnp.asarray(logits), jnp.asarray(label), jnp.asarray(ok))
    rows = [0, 2]                                    # row 1: label at -inf; row 3: not ok; row 4: no label
    ref = np.mean([-(logits[r, label[r]] - np.log(np.exp(logits[r][np.isfinite(logits[r])]).sum())) for r in rows])
    assert int(n) == 2
    np.testing.assert_allclose(float(loss), ref, rtol=1e-5)
