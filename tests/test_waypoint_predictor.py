"""The BridgeGap-style waypoint predictor (`p3nav_jax.waypoint_predictor`): shapes, and that it learns the heatmap
target of a fixed panorama (MSE falls, NMS finds the target's waypoints), decoded exactly as the waypoint
decoder's heatmap is."""
import jax
import jax.numpy as jnp
import numpy as np

from p3nav_jax import waypoint_predictor as WP
from p3nav_jax.config import OptimConfig
from p3nav_jax.layers import cheap_jit
from p3nav_jax.optim import adamw_init, adamw_update
from p3nav_jax.waypoint_decoder import decode_waypoints, heatmap_target


def test_predictor_learns_a_heatmap_target(tiny):
    mcfg, pcfg, r = tiny.model, tiny.predictor, tiny.env.render
    rng = np.random.default_rng(0)
    rgb = jnp.asarray(rng.random((2, r.num_views, r.height, r.width, 3)), jnp.float32)
    depth = jnp.asarray(rng.uniform(2.0, 6.0, (2, r.num_views, r.height, r.width)), jnp.float32)
    wp = jnp.asarray([[[2.0, 0.0], [0.0, -2.0]], [[-1.5, 1.5], [1.0, 1.0]]], jnp.float32)
    target = heatmap_target(wp, jnp.ones((2, 2), bool), mcfg)
    params = WP.init(jax.random.key(0), pcfg, mcfg, r.num_views)
    hh = mcfg.bev_size * mcfg.waypoint_upsample
    assert WP.heatmap(params, rgb, depth, pcfg, mcfg).shape == (2, hh, hh)
    ocfg = OptimConfig(lr=3e-3, warmup_steps=1, total_steps=250, schedule="constant", weight_decay=0.0)

    @cheap_jit                       # a few dozen tiny steps: compile time dominates
    def step(p, o):
        loss, g = jax.value_and_grad(WP.loss)(p, rgb, depth, target, pcfg, mcfg)
        p, o, _ = adamw_update(g, o, p, ocfg)
        return p, o, loss

    opt, losses = adamw_init(params), []
    for _ in range(250):
        params, opt, loss = step(params, opt)
        losses.append(float(loss))
    assert np.isfinite(losses).all() and losses[-1] < 0.25 * losses[0], losses[::25]
    pos, score, mask = WP.candidates(params, rgb, depth, pcfg, mcfg)
    want = decode_waypoints(WP.heatmap(params, rgb, depth, pcfg, mcfg), depth, mcfg)
    for a, b in zip((pos, score, mask), want):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    found = np.asarray(pos)[:, :2][np.asarray(mask)[:, :2]].reshape(2, 2, 2)     # the two strongest peaks
    for k in range(2):
        d = np.linalg.norm(found[k][:, None] - np.asarray(wp[k])[None], axis=-1)
        assert d.min(0).max() < 0.5, (found[k], wp[k])                           # each target waypoint found
