"""Mixed precision (`model.compute_dtype`, `layers.cast_kernels`): which leaves are cast, the primitives against
float64 references of their bfloat16-rounded operands, float32 results, the gradient reaching float32 parameters,
and the bad-value error. Eager and small: nothing here compiles a model."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from p3nav_jax import attention, layers


def _bf16(x) -> np.ndarray:
    """x rounded to bfloat16, as float64."""
    return np.asarray(jnp.asarray(x, jnp.float32).astype(jnp.bfloat16).astype(jnp.float32), np.float64)


def test_cast_kernels_casts_only_matmul_kernels():
    params = {"dense": {"w": jnp.ones((3, 4)), "b": jnp.ones((4,))}, "conv": {"w": jnp.ones((3, 3, 2, 4))},
              "ln": {"scale": jnp.ones((4,))}, "emb": {"table": jnp.ones((5, 4))}, "gate": {"w": jnp.zeros(())},
              "ids": {"w": jnp.ones((2, 2), jnp.int32)}}
    out = layers.cast_kernels(params, "bfloat16")
    dtypes = jax.tree_util.tree_map(lambda x: str(x.dtype), out)
    assert dtypes == {"dense": {"w": "bfloat16", "b": "float32"}, "conv": {"w": "bfloat16"},
                      "ln": {"scale": "float32"}, "emb": {"table": "float32"}, "gate": {"w": "float32"},
                      "ids": {"w": "int32"}}
    assert layers.cast_kernels(params, "float32") is params


def test_bad_compute_dtype_is_named():
    with pytest.raises(ValueError, match=r"model.compute_dtype must be one of \('float32', 'bfloat16'\), got 'fp8'"):
        layers.cast_kernels({}, "fp8")


def test_dense_and_conv_in_bfloat16_against_float64():
    rng = np.random.default_rng(0)
    x, w, b = rng.normal(size=(5, 16)), rng.normal(size=(16, 8)), rng.normal(size=8)
    p = layers.cast_kernels({"w": jnp.asarray(w, jnp.float32), "b": jnp.asarray(b, jnp.float32)}, "bfloat16")
    y = layers.dense(p, jnp.asarray(x, jnp.float32))
    assert y.dtype == jnp.float32
    np.testing.assert_allclose(y, _bf16(x) @ _bf16(w) + b, rtol=1e-5, atol=1e-5)   # float32 accumulation
    img, k = rng.normal(size=(2, 6, 6, 3)), rng.normal(size=(3, 3, 3, 4))
    pc = layers.cast_kernels({"w": jnp.asarray(k, jnp.float32), "b": jnp.zeros(4)}, "bfloat16")
    ref = layers.conv2d({"w": jnp.asarray(_bf16(k)), "b": jnp.zeros(4)}, jnp.asarray(_bf16(img)))
    for impl in layers.CONV_IMPLS:
        out = layers.conv2d(pc, jnp.asarray(img, jnp.float32), impl=impl)
        assert out.dtype == jnp.float32
        np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-5, err_msg=impl)


def test_attention_in_bfloat16_is_close_and_float32():
    key = jax.random.key(0)
    p = attention.mha_init(key, 16, 4)
    q = jax.random.normal(jax.random.key(1), (2, 5, 16))
    mask = jnp.array([[True] * 5, [True, True, False, False, False]])
    mha = jax.jit(lambda p: attention.mha(p, q, q, 4, key_mask=mask))      # one program per dtype, not op by op
    ref, out = mha(p), mha(layers.cast_kernels(p, "bfloat16"))
    assert out.dtype == jnp.float32
    # bfloat16 keeps 8 significant bits: relative error of a few 2^-8 through two products and the projections
    np.testing.assert_allclose(out, ref, rtol=0, atol=0.05 * float(jnp.abs(ref).max()))
    assert float(jnp.abs(out - ref).max()) > 0                  # it did compute in bfloat16


def test_gradient_reaches_float32_parameters():
    p = {"w": jnp.ones((4, 3)), "b": jnp.zeros(3)}
    x = jnp.arange(8.0).reshape(2, 4)
    g = jax.grad(lambda p: layers.dense(layers.cast_kernels(p, "bfloat16"), x).sum())(p)
    assert g["w"].dtype == jnp.float32
    np.testing.assert_allclose(g["w"], np.repeat(x.sum(0)[:, None], 3, 1))    # exact in bfloat16 (small ints)
