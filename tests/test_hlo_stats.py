"""`experiments.hlo_stats` against FLOPs counted by hand for programs with a scan, a conditional and a
convolution, and its kernel count against the trip count (three small CPU programs)."""
import jax
import jax.numpy as jnp
import pytest

from experiments.hlo_stats import compiled_stats, hlo_stats


def _program(steps: int):
    def f(x, w, k):
        y, _ = jax.lax.scan(lambda c, _: (jnp.tanh(c @ w), None), x, None, length=steps)
        img = jax.lax.conv_general_dilated(y[None, :, :, None], k, (1, 1), "SAME",
                                           dimension_numbers=("NHWC", "HWIO", "NHWC"))
        return jax.lax.cond(y.sum() > 0, lambda: y @ w, lambda: y * 2).sum() + img.sum()
    args = (jnp.ones((64, 32)), jnp.ones((32, 32)), jnp.ones((3, 3, 1, 8)))
    return jax.jit(f).lower(*args).compile()


@pytest.fixture(scope="module")
def compiled():
    return {n: _program(n) for n in (4, 8, 12)}


def test_flops_count_loop_bodies_by_trip_count(compiled):
    for n, c in compiled.items():
        s = hlo_stats(c.as_text())
        matmul, branch, conv = 2 * 64 * 32 * 32, 2 * 64 * 32 * 32, 2 * (64 * 32 * 8) * (3 * 3 * 1)
        assert s.flops == n * matmul + branch + conv            # the conditional's dearer branch
        assert (s.while_loops, s.unknown_trip_counts) == (1, 0)


def test_kernels_grow_with_the_trip_count(compiled):
    k = {n: hlo_stats(c.as_text()).kernels for n, c in compiled.items()}
    assert k[8] - k[4] == k[12] - k[8] > 0                       # the same body launched once more per step


def test_compiled_stats_reports_xla_and_memory(compiled):
    out = compiled_stats(compiled[8])
    assert out["hlo_flops"] > out["xla_flops_bodies_once"] > 0   # XLA's own count visits the body once
    assert out["mem_argument"] == 4 * (64 * 32 + 32 * 32 + 72)


def test_unparseable_text_is_refused():
    with pytest.raises(ValueError, match="ENTRY"):
        hlo_stats("HloModule m\n")
