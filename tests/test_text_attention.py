"""The planner's attention over the instruction (`PlannerScores.text_attn`: GMC's last graph layer's text
cross-attention, heads averaged) and its drawing under each frame of the picture strip: the weights are a
distribution over the unmasked tokens of every node's row (sum 1 over valid tokens, exactly 0 on padding), asking for
them changes no score, and the strip draws the top tokens on a small hand-made episode (no rollout compiled)."""
from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np

from experiments import visualize as VZ
from p3nav_jax import model
from p3nav_jax.layers import cheap_jit
from p3nav_jax.planner_gmc import gmc, gmc_init
from param_fill import fill_params
from test_planner import CFG, B, make_features, make_text, setup  # noqa: F401  (the fixture)
from tiny_houses import navigable_houses


def _check_distribution(attn, mask):
    attn, mask = np.asarray(attn, np.float64), np.asarray(mask, bool)
    assert attn.shape[-1] == mask.shape[-1] and (attn >= 0).all()
    np.testing.assert_allclose(attn.sum(-1), 1.0, atol=1e-5)          # every row: over the valid tokens
    assert (attn * ~mask[:, None] == 0).all()                         # padding: exactly 0


def test_planner_text_attention_is_a_distribution_and_changes_no_score(setup):
    s = setup
    feats = make_features(jax.random.key(3), CFG, B)
    run = cheap_jit(lambda p, g, f, pose, t: model.plan({"planner": p}, model.AgentState(graph=g), f, pose, t, CFG,
                                                        with_og=False, text_attn=True)[1].scores)
    on = run(s["params"], s["graph"], feats, s["pose"], s["text"])
    _, _, _, _, off = s["fns"][False](s["params"], s["graph"], feats, s["pose"], s["text"])
    assert off.text_attn is None and on.text_attn.shape == (B, s["graph"].valid.shape[-1], s["text"].mask.shape[1])
    assert not np.asarray(s["text"].mask).all()                        # the fixture pads its second instruction
    _check_distribution(on.text_attn, s["text"].mask)
    for f in (f for f in off._fields if f != "text_attn"):
        np.testing.assert_array_equal(np.asarray(getattr(on, f)), np.asarray(getattr(off, f)), err_msg=f)


def test_gmc_text_attention_is_the_last_layers_with_several_layers(setup):
    """Several GMC layers (one lax.scan): the weights are the last layer's, s_gmc the same as without them."""
    s = setup
    cfg = dataclasses.replace(CFG, gmc_layers=2)
    p = fill_params(jax.eval_shape(lambda k: gmc_init(k, cfg, 2 * cfg.d_model), jax.random.key(0)),
                    jax.random.key(4))
    text = s["text"]
    both = cheap_jit(lambda p, g, pose, t, m: (gmc(p, g, pose, t, m, cfg),
                                               gmc(p, g, pose, t, m, cfg, text_attn=True)))
    plain, (s_gmc, attn) = both(p, s["graph"], s["pose"], text.feats, text.mask)
    np.testing.assert_array_equal(np.asarray(plain), np.asarray(s_gmc))
    _check_distribution(attn, text.mask)
    one = dataclasses.replace(cfg, gmc_layers=1)
    p1 = {**p, "layers": {"l0": p["layers"]["l0"]}}
    _, a1 = cheap_jit(lambda p, g, pose, t, m: gmc(p, g, pose, t, m, one, text_attn=True))(
        p1, s["graph"], s["pose"], text.feats, text.mask)
    assert not np.allclose(np.asarray(a1), np.asarray(attn))         # layer 1's input differs from layer 0's


def test_top_tokens_and_the_attention_strip():
    w = np.array([0.1, 0.5, 0.0, 0.4, 0.7])
    mask = np.array([True, True, True, True, False])                  # the heaviest is padding: never shown
    assert VZ.top_tokens(w, mask, list("abcde"), k=3) == [("b", 0.5), ("d", 0.4), ("a", 0.1)]
    img = VZ.attention_panel(VZ.top_tokens(w, mask, list("abcde")), 600)
    assert img.shape == (60, 600, 3) and (img < 250).any()
    assert VZ.attention_panel([], 300).shape == (60, 300, 3)


def test_episode_tiles_draw_the_attention_under_each_frame(tiny):
    """episode_tiles on a hand-made two-step record of a small house: each tile gains the attention strip (the
    same drawing without the record's text_attn is 60 px shorter), whose tokens are the instruction's."""
    (scene, navgraph), = navigable_houses(tiny, 1)
    m, T, L = tiny.model, 2, 12
    n, p, n_o, k, h = 16, m.num_waypoints, m.num_object_queries, 12, 3
    hh = m.bev_size * m.waypoint_upsample
    rng = np.random.default_rng(0)
    start = np.asarray(navgraph.viewpoints[0], np.float64)
    path = np.stack([start + [0.1 * i, 0.0] for i in range(4)])
    path = np.concatenate([path, np.zeros((4, 1))], 1)
    from experiments import evaluate as EV
    ids, tmask = EV.make_tokenizer(tiny)(["walk past the sofa and stop at the red door"], L)
    attn = rng.random((T, L)) * tmask
    attn /= attn.sum(-1, keepdims=True)
    rc = {"rgb": rng.integers(0, 255, (T, k, 8, 8, 3), dtype=np.uint8), "heatmap": rng.random((T, hh, hh)),
          "cand_pos": rng.normal(size=(T, p, 2)), "cand_mask": np.ones((T, p), bool), "cand_score": rng.random((T, p)),
          "cand_world": start + rng.normal(size=(T, p, 2)), "obj_boxes": np.abs(rng.normal(size=(T, n_o, 7))),
          "obj_score": rng.random((T, n_o)), "obj_cls": np.zeros((T, n_o), np.int32),
          "s_final": rng.normal(size=(T, n)), "allowed": np.ones((T, n), bool), "node": np.array([2, 0]),
          "node_valid": np.ones((T, n), bool), "node_visited": np.zeros((T, n), bool),
          "node_pos": start + rng.normal(size=(T, n, 2)), "text_attn": attn,
          "tokens": np.repeat(ids, T, 0), "token_mask": np.repeat(tmask, T, 0)}
    record = {"trace": {"pose": path[:T], "hops": np.zeros((T, h, 2)), "hop_mask": np.zeros((T, h), bool)},
              "records": rc, "path": path, "planning_steps": T, "metrics": {"sr": 0.0, "ne": 1.5}}
    ep = SimpleNamespace(family="SynR2R-CE", episode_id="7", instruction="walk past the sofa and stop at the red door",
                         ref_viewpoints=path[:, :2], arrays=SimpleNamespace(goal_xy=path[-1, :2]))
    tiles = VZ.episode_tiles(tiny, ep, record, scene, navgraph)
    plain = VZ.episode_tiles(tiny, ep, {**record, "records": {k: v for k, v in rc.items() if k != "text_attn"}},
                             scene, navgraph)
    assert len(tiles) == T and [a.shape[0] - b.shape[0] for a, b in zip(tiles, plain)] == [60, 60]
    top = VZ.top_tokens(attn[0], tmask[0], VZ._token_strings(ids[0]), 3)
    assert all(t in {"[CLS]", "[SEP]", "walk", "past", "the", "sofa", "and", "stop", "at", "red", "door"} for t, _ in top)
    assert [w for _, w in top] == sorted(attn[0][tmask[0].astype(bool)], reverse=True)[:3]
