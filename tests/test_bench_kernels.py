"""bench_kernels' program counts (`experiments.hlo_stats` with data-dependent loops apart) on a hand-written HLO
module and on compiled loops; bench_kernels' argument errors."""
import jax
import jax.numpy as jnp
import pytest

from experiments.bench_kernels import kernel_counts as hlo_kernel_counts, main

MODULE = """HloModule m

%fused (param_0: f32[4]) -> f32[4] {
  %param_0 = f32[4]{0} parameter(0)
  ROOT %sine = f32[4]{0} sine(%param_0)
}

%body (p: (s32[], f32[4])) -> (s32[], f32[4]) {
  %p = (s32[], f32[4]{0}) parameter(0)
  %i = s32[] get-tuple-element(%p), index=0
  %v = f32[4]{0} get-tuple-element(%p), index=1
  %fusion = f32[4]{0} fusion(%v), kind=kLoop, calls=%fused
  %one = s32[] constant(1)
  %next = s32[] add(%i, %one)
  ROOT %t = (s32[], f32[4]{0}) tuple(%next, %fusion)
}

%cond (p: (s32[], f32[4])) -> pred[] {
  %p = (s32[], f32[4]{0}) parameter(0)
  %i = s32[] get-tuple-element(%p), index=0
  %n = s32[] constant(7)
  ROOT %lt = pred[] compare(%i, %n), direction=LT
}

ENTRY %main (x: f32[4]) -> f32[4] {
  %x = f32[4]{0} parameter(0)
  %c = f32[4]{0} custom-call(%x), custom_call_target="foo"
  %z = s32[] constant(0)
  %t0 = (s32[], f32[4]{0}) tuple(%z, %x)
  %w = (s32[], f32[4]{0}) while(%t0), condition=%cond, body=%body, backend_config={"known_trip_count":{"n":"7"}}
  %u = (s32[], /*index=1*/f32[4]{0}) while(%w), condition=%cond, body=%body
  %r = f32[4]{0} get-tuple-element(%u), index=1
  ROOT %f = f32[4]{0} fusion(%r), kind=kLoop, calls=%fused
}
"""


def test_counts_of_a_hand_written_module():
    got = hlo_kernel_counts(MODULE)
    # entry: custom-call + fusion; the loops' shared body: fusion + add, condition: compare (the fused sine is not
    # apart); the text's instructions count once each
    assert got["kernels"] == 2 + 2 + 1
    # the second loop's trip count is unknown: its body counts 0 times, its condition once (it runs at least once)
    assert got["expanded"] == 2 + 7 * 2 + 8 * 1 + 1
    assert (got["while_loops"], got["data_dependent_loops"]) == (2, 1)
    assert got["data_dependent_iteration_kernels"] == [3]


def test_counts_of_compiled_loops():
    x = jnp.zeros(4)
    fixed = jax.jit(lambda v: jax.lax.fori_loop(0, 5, lambda i, v: jnp.sin(v) * v + i, v)).lower(x).compile()
    free = jax.jit(lambda v: jax.lax.while_loop(lambda v: v.sum() < 10, lambda v: jnp.sin(v) + 1, v)).lower(x)
    f, w = hlo_kernel_counts(fixed.as_text()), hlo_kernel_counts(free.compile().as_text())
    assert f["while_loops"] == 1 and f["data_dependent_loops"] == 0 and f["expanded"] >= 5
    assert w["data_dependent_loops"] == 1 and w["data_dependent_iteration_kernels"][0] >= 1


@pytest.mark.parametrize("argv, match", [
    (["--what", "matching,physics"], r"--what: expected a comma-separated list of matching, graph"),
    (["--matching-variants", "auction/scan"], r"--matching-variants: expected a comma-separated list from"),
    (["--batch", "0"], r"--batch: expected a positive integer, got 0"),
])
def test_bad_arguments_fail_before_compiling(argv, match):
    with pytest.raises(ValueError, match=match):
        main(argv)
