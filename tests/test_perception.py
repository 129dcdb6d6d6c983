"""The whole perception/prediction trunk: shapes (tiny, and paper via eval_shape), per-loss gradient reach,
module switches (exactly zero gradients, unchanged parameter shapes), external waypoints, vmap."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.configs import get_config
from p3nav_jax import perception as P
from p3nav_jax.observation import Observation
from p3nav_jax.layers import cheap_jit
from p3nav_jax.waypoint_decoder import heatmap_target

CFG = get_config("tiny").model
B, K, H, W = 2, 12, 16, 16
NG, PG = 4, 3
LOSSES = ("depth", "obj_cls", "obj_box", "map", "waypoint", "scene")
MODULES = ("backbone", "bev_encoder", "object_decoder", "map_decoder", "waypoint_decoder", "scene_decoder")
# Which modules each loss must reach (candidates come from an argmax, so the scene loss does not reach the
# waypoint decoder; the depth logits come straight from the backbone).
REACH = {
    "depth": {"backbone"},
    "obj_cls": {"backbone", "bev_encoder", "object_decoder"},
    "obj_box": {"backbone", "bev_encoder", "object_decoder"},
    "map": {"backbone", "bev_encoder", "map_decoder"},
    "waypoint": {"backbone", "bev_encoder", "object_decoder", "map_decoder", "waypoint_decoder"},
    "scene": {"backbone", "bev_encoder", "map_decoder", "scene_decoder"},
}
# Leaves whose gradient is zero at initialisation by design (Deformable DETR zero-initialised offset /
# attention-weight projections make positional embeddings that only feed them inert; the zero-initialised
# last box layer blocks the earlier box layers). They must get gradients once those weights move.
INIT_ZERO = {"['bev_encoder']['pos']", "['map_decoder']['pos']", "['object_decoder']['box_head']['l0']['w']",
             "['object_decoder']['box_head']['l0']['b']", "['object_decoder']['box_head']['l1']['w']",
             "['object_decoder']['box_head']['l1']['b']"}


def make_batch(cfg, k=K, h=H, w=W, seed=0):
    rng = np.random.default_rng(seed)
    f32 = lambda x: jnp.asarray(x, jnp.float32)
    wp = f32(rng.uniform(-3, 3, (B, PG, 2)))
    wm = jnp.array([[1, 1, 0], [1, 0, 0]], bool)
    ext = f32(rng.uniform(-3, 3, (B, cfg.num_waypoints, 2)))
    obs = Observation(rgb=f32(rng.uniform(size=(B, k, h, w, 3))), depth=f32(rng.uniform(0.3, 5, (B, k, h, w))),
                      ext_waypoints=ext, ext_waypoint_mask=jnp.asarray(rng.random((B, cfg.num_waypoints)) < 0.6))
    tg = P.Targets(obj_cls=jnp.asarray(rng.integers(0, cfg.num_object_classes, (B, NG))),
                   obj_box=f32(rng.uniform(0.2, 2, (B, NG, 7))),
                   obj_mask=jnp.array([[1, 1, 1, 0], [1, 1, 0, 0]], bool),
                   map_latent=f32(rng.normal(size=(B, cfg.map_latent_dim))), wp_heatmap=heatmap_target(wp, wm, cfg),
                   wp_pos=wp, wp_mask=wm, future_latent=f32(rng.normal(size=(B, PG, cfg.map_latent_dim))))
    return obs, tg


def weighted_total(cfg):
    """Loss weights as a traced argument: one compiled gradient serves every single-loss gradient."""
    def f(params, weights, obs, tg):
        feats = P.perceive_and_predict(params, obs, cfg)
        losses = P.intermediate_losses(feats, tg, cfg)
        return sum(weights[i] * losses[k] for i, k in enumerate(LOSSES)), (losses, feats)
    return f


@pytest.fixture(scope="module")
def full():
    params = P.perception_init(jax.random.PRNGKey(0), CFG)
    obs, tg = make_batch(CFG)
    # cheap code generation: these programs run once or twice, so XLA's optimisation is compile time only
    grad_fn = cheap_jit(jax.grad(weighted_total(CFG), has_aux=True))
    return params, obs, tg, grad_fn


@pytest.fixture(scope="module")
def full_run(full):
    params, obs, tg, grad_fn = full
    grads, (losses, feats) = grad_fn(params, jnp.ones(len(LOSSES)), obs, tg)
    return grads, losses, feats


@pytest.fixture(scope="module")
def moved_params(full):
    """Parameters after a random step: the zero-initialised weights no longer block any path."""
    rng = np.random.default_rng(1)
    return jax.tree.map(lambda x: jnp.asarray(np.asarray(x) + 0.05 * rng.normal(size=x.shape), x.dtype), full[0])


def leaves_with_paths(tree):
    return [(jax.tree_util.keystr(p), np.asarray(v)) for p, v in jax.tree_util.tree_flatten_with_path(tree)[0]]


def test_feature_shapes_tiny(full_run):
    _, _, f = full_run
    c, s2, p, n_o, cm = CFG.d_model, CFG.bev_size ** 2, CFG.num_waypoints, CFG.num_object_queries, CFG.map_latent_dim
    hh = CFG.bev_size * CFG.waypoint_upsample
    expect = dict(bev=(B, s2, c), obj=(B, n_o, c), obj_logits=(B, n_o, CFG.num_object_classes), obj_boxes=(B, n_o, 7),
                  map=(B, s2, c), map_latent=(B, cm), wp=(B, s2, c), heatmap=(B, hh, hh), cand_pos=(B, p, 2),
                  cand_score=(B, p), cand_mask=(B, p), scene=(B, p, c), scene_latent=(B, p, cm),
                  depth_logits=(B, K, 4, 4, CFG.depth_bins), depth_bin=(B, K, 4, 4), depth_valid=(B, K, 4, 4))
    assert {k: v.shape for k, v in f._asdict().items()} == expect
    assert f.cand_mask.dtype == jnp.bool_ and f.depth_bin.dtype == jnp.int32
    assert all(np.isfinite(np.asarray(v)).all() for v in f if v.dtype != jnp.bool_)
    # candidates are NMS peaks of the heatmap, in decreasing order
    assert (np.diff(np.asarray(f.cand_score), axis=1) <= 0).all()
    np.testing.assert_array_equal(np.asarray(f.scene)[~np.asarray(f.cand_mask)], 0.0)


def test_losses_finite_and_total(full_run):
    _, losses, _ = full_run
    assert set(losses) == set(LOSSES) | {"total"}
    vals = {k: float(v) for k, v in losses.items()}
    assert all(np.isfinite(v) and v > 0 for v in vals.values()), vals
    total = (CFG.loss_w_depth * vals["depth"] + CFG.loss_w_object * (vals["obj_cls"] + vals["obj_box"])
             + CFG.loss_w_map * vals["map"] + CFG.loss_w_waypoint * vals["waypoint"] + CFG.loss_w_scene * vals["scene"])
    assert vals["total"] == pytest.approx(total, rel=1e-5)


def test_each_loss_reaches_exactly_its_modules(full, moved_params):
    _, obs, tg, grad_fn = full
    for i, name in enumerate(LOSSES):
        grads, _ = grad_fn(moved_params, jnp.zeros(len(LOSSES)).at[i].set(1.0), obs, tg)
        for mod in MODULES:
            leaves = leaves_with_paths(grads[mod])
            assert all(np.isfinite(g).all() for _, g in leaves), (name, mod)
            norm = sum(float(np.abs(g).sum()) for _, g in leaves)
            if mod in REACH[name]:
                assert norm > 0, f"loss {name} must reach {mod}"
            else:
                assert norm == 0.0, f"loss {name} must not reach {mod}"


def test_parameters_are_strongly_typed(full):
    # a weak-typed leaf would turn strong after the first optimiser step and force a recompilation
    assert not [p for p, v in jax.tree_util.tree_flatten_with_path(full[0])[0] if v.weak_type]


def test_every_parameter_gets_a_gradient(full, full_run, moved_params):
    _, obs, tg, grad_fn = full
    grads, _, _ = full_run
    assert all(np.isfinite(g).all() for _, g in leaves_with_paths(grads))
    zero = {p for p, g in leaves_with_paths(grads) if not g.any()}
    assert zero <= INIT_ZERO, zero - INIT_ZERO
    grads2, _ = grad_fn(moved_params, jnp.ones(len(LOSSES)), obs, tg)
    zero2 = [p for p, g in leaves_with_paths(grads2) if not g.any()]
    assert not zero2, zero2
    assert all(np.isfinite(g).all() for _, g in leaves_with_paths(grads2))


# ----------------------------------------------------------------------------------------- switches
OFF = dataclasses.replace(CFG, use_object_decoder=False, use_map_decoder=False, use_waypoint_decoder=False,
                          use_scene_decoder=False, external_waypoints=True)


@pytest.fixture(scope="module")
def off_run():
    params = P.perception_init(jax.random.PRNGKey(0), OFF)
    obs, tg = make_batch(OFF)

    def total(p):
        feats = P.perceive_and_predict(p, obs, OFF)
        losses = P.intermediate_losses(feats, tg, OFF)
        return losses["total"], (losses, feats)

    grads, (losses, feats) = cheap_jit(jax.grad(total, has_aux=True))(params)
    return params, obs, grads, losses, feats


def test_switches_keep_parameter_shapes(off_run):
    params_on = jax.eval_shape(lambda: P.perception_init(jax.random.PRNGKey(0), CFG))
    assert jax.tree.structure(params_on) == jax.tree.structure(off_run[0])
    assert [x.shape for x in jax.tree.leaves(params_on)] == [x.shape for x in jax.tree.leaves(off_run[0])]


def test_switched_off_modules_zero_outputs_losses_and_gradients(off_run):
    _, obs, grads, losses, f = off_run
    for mod in ("object_decoder", "map_decoder", "waypoint_decoder", "scene_decoder"):
        assert all((g == 0).all() for _, g in leaves_with_paths(grads[mod])), mod
    # only the depth loss is left: it reaches the backbone, and nothing reads B any more
    assert any(np.abs(g).sum() > 0 for _, g in leaves_with_paths(grads["backbone"]))
    assert all((g == 0).all() for _, g in leaves_with_paths(grads["bev_encoder"]))
    for k in ("obj_cls", "obj_box", "map", "waypoint", "scene"):
        assert float(losses[k]) == 0.0
    assert float(losses["total"]) == pytest.approx(float(losses["depth"])) and float(losses["depth"]) > 0
    for name in ("obj", "obj_logits", "obj_boxes", "map", "map_latent", "wp", "heatmap", "scene", "scene_latent"):
        assert (np.asarray(getattr(f, name)) == 0).all(), name
    # external candidates are passed through unchanged
    np.testing.assert_array_equal(np.asarray(f.cand_pos), np.asarray(obs.ext_waypoints))
    np.testing.assert_array_equal(np.asarray(f.cand_mask), np.asarray(obs.ext_waypoint_mask))


# ----------------------------------------------------------------------------------- paper, vmap, errors
def test_paper_preset_shapes_by_eval_shape():
    cfg = get_config("paper").model
    params = jax.eval_shape(lambda: P.perception_init(jax.random.PRNGKey(0), cfg))
    obs, tg = jax.eval_shape(lambda: make_batch(cfg, k=12, h=64, w=64))
    f = jax.eval_shape(lambda p, o: P.perceive_and_predict(p, o, cfg, key=jax.random.PRNGKey(0), train=True),
                       params, obs)
    s2, hh = cfg.bev_size ** 2, cfg.bev_size * cfg.waypoint_upsample
    assert f.bev.shape == (B, s2, 256) and f.map.shape == (B, 225, 256) and f.wp.shape == (B, 225, 256)
    assert f.obj.shape == (B, cfg.num_object_queries, 256) and f.obj_boxes.shape == (B, cfg.num_object_queries, 7)
    assert f.heatmap.shape == (B, hh, hh) == (B, 60, 60)
    assert f.map_latent.shape == (B, 384) and f.scene_latent.shape == (B, 5, 384) and f.scene.shape == (B, 5, 256)
    assert f.depth_logits.shape == (B, 12, 8, 8, cfg.depth_bins)
    losses = jax.eval_shape(lambda ff, t: P.intermediate_losses(ff, t, cfg), f, tg)
    assert all(v.shape == () for v in losses.values())
    n = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params))
    assert 1e6 < n < 5e7


@pytest.mark.parametrize("size", [11, 21])
def test_other_bev_sizes_trace(size):
    cfg = dataclasses.replace(CFG, bev_size=size)
    params = jax.eval_shape(lambda: P.perception_init(jax.random.PRNGKey(0), cfg))
    obs, _ = jax.eval_shape(lambda: make_batch(cfg))
    f = jax.eval_shape(lambda p, o: P.perceive_and_predict(p, o, cfg), params, obs)
    assert f.bev.shape == (B, size * size, CFG.d_model) and f.heatmap.shape == (B, 2 * size, 2 * size)


def test_vmap_over_an_outer_batch():
    params = jax.eval_shape(lambda: P.perception_init(jax.random.PRNGKey(0), CFG))
    obs, _ = jax.eval_shape(lambda: make_batch(CFG))
    stacked = jax.tree.map(lambda x: jax.ShapeDtypeStruct((3,) + x.shape, x.dtype), obs)
    f = jax.eval_shape(jax.vmap(lambda o, p: P.perceive_and_predict(p, o, CFG), in_axes=(0, None)), stacked, params)
    assert f.heatmap.shape == (3, B, 30, 30) and f.cand_pos.shape == (3, B, CFG.num_waypoints, 2)


def test_bad_inputs_raise():
    cfg = dataclasses.replace(CFG, dropout=0.1)
    params = jax.eval_shape(lambda: P.perception_init(jax.random.PRNGKey(0), cfg))
    obs, _ = jax.eval_shape(lambda: make_batch(cfg))
    with pytest.raises(ValueError, match="key"):
        jax.eval_shape(lambda p, o: P.perceive_and_predict(p, o, cfg, train=True), params, obs)
    bad = obs._replace(rgb=jax.ShapeDtypeStruct((B, K, 18, 18, 3), jnp.float32),
                       depth=jax.ShapeDtypeStruct((B, K, 18, 18), jnp.float32))
    with pytest.raises(ValueError, match="divisible"):
        jax.eval_shape(lambda p, o: P.perceive_and_predict(p, o, cfg), params, bad)
    ext = dataclasses.replace(CFG, external_waypoints=True)
    with pytest.raises(ValueError, match="ext_waypoints"):
        jax.eval_shape(lambda p, o: P.perceive_and_predict(p, o, ext), params, obs._replace(ext_waypoints=None))
    with pytest.raises(ValueError, match="bev_size must be odd"):
        P.perception_init(jax.random.PRNGKey(0), dataclasses.replace(CFG, bev_size=14))
    with pytest.raises(ValueError, match="num_scene_queries"):
        P.perception_init(jax.random.PRNGKey(0), dataclasses.replace(CFG, num_scene_queries=5))
