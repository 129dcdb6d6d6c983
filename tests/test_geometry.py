"""The frames and the BEV grid of `geometry`: agent <-> world transforms against NumPy, cell indexing by hand."""
import jax.numpy as jnp
import numpy as np

from p3nav_jax import geometry


def test_frames_roundtrip():
    rng = np.random.default_rng(0)
    pose = jnp.asarray(rng.uniform(-3, 3, (3, 3)), jnp.float32)
    xy = jnp.asarray(rng.uniform(-5, 5, (3, 7, 2)), jnp.float32)
    a = np.asarray(geometry.to_agent_frame(xy, pose), np.float64)
    p = np.asarray(pose, np.float64)
    d = np.asarray(xy, np.float64) - p[:, None, :2]
    fwd = np.stack([np.cos(p[:, 2]), np.sin(p[:, 2])], -1)[:, None]
    left = np.stack([-np.sin(p[:, 2]), np.cos(p[:, 2])], -1)[:, None]
    np.testing.assert_allclose(a, np.stack([(d * fwd).sum(-1), (d * left).sum(-1)], -1), atol=1e-5)
    back = geometry.to_world_frame(jnp.asarray(a, jnp.float32), pose)
    np.testing.assert_allclose(np.asarray(back), np.asarray(xy), atol=1e-5)


def test_cell_convention_by_hand():
    # forward 1.3 m and slightly right: row 7 - 3 = 4 ([1.25, 1.75) m ahead), centre column
    idx, inside = geometry.xy_to_cell(np.array([1.3, -0.1]), 15, 0.5)
    assert inside and divmod(int(idx), 15) == (4, 7)
    idx, inside = geometry.xy_to_cell(np.array([-0.3, 2.0]), 15, 0.5)   # behind-left
    assert inside and divmod(int(idx), 15) == (8, 3)
    _, inside = geometry.xy_to_cell(np.array([3.8, 0.0]), 15, 0.5)
    assert not inside
    c = geometry.cell_centres_xy(15, 0.5)
    assert np.allclose(c[0], [3.5, 3.5]) and np.allclose(c[7 * 15 + 7], [0, 0])
    uv = geometry.xy_to_normalized(c, 15, 0.5)
    assert np.allclose(uv[16], [1.5 / 15, 1.5 / 15])
    assert np.allclose(geometry.normalized_to_xy(uv, 15, 0.5), c)
