"""Jittable Hungarian matching against scipy.optimize.linear_sum_assignment."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import linear_sum_assignment as scipy_lsa

from p3nav_jax.matching import linear_sum_assignment, masked_assignment, masked_assignment_batched

lsa_jit = jax.jit(linear_sum_assignment)


def cost_batch(rng, n, m):
    """(4, n, m) float32: gaussian, integers with many ties, 1e6-scale gaussian, 1e6-scale integers with ties."""
    return np.stack([
        rng.normal(size=(n, m)),
        rng.integers(0, 3, (n, m)),
        1e6 * rng.normal(size=(n, m)),
        1e6 * rng.integers(0, 4, (n, m)) + rng.integers(-2, 3, (n, m)),
    ]).astype(np.float32)


def check_optimal(cost, rows, cols, rtol=1e-6):
    cost = np.asarray(cost, np.float64)
    rows, cols = np.asarray(rows), np.asarray(cols)
    k = min(cost.shape)
    assert rows.dtype == np.int32 and cols.dtype == np.int32
    assert rows.shape == (k,) and cols.shape == (k,)
    assert len(set(rows.tolist())) == k and len(set(cols.tolist())) == k
    assert (rows >= 0).all() and (rows < cost.shape[0]).all() and (cols >= 0).all() and (cols < cost.shape[1]).all()
    np.testing.assert_array_equal(rows, np.sort(rows))
    r, c = scipy_lsa(cost)
    want = cost[r, c].sum()
    assert abs(cost[rows, cols].sum() - want) <= rtol * np.abs(cost).sum(), (cost[rows, cols].sum(), want)


# The batched padded API serves plain problems too (all-True masks): one compiled program per shape.
solve_batch = jax.jit(masked_assignment_batched)
SHAPES = [(1, 1), (3, 7), (7, 3), (6, 6)]      # a few fixed shapes: each one is a compilation


def pairs_of(got):
    """(n,) column per row (-1 none) -> (rows, cols) int32 arrays of the matched pairs."""
    got = np.asarray(got)
    rows = np.flatnonzero(got >= 0).astype(np.int32)
    return rows, got[rows].astype(np.int32)


def check_masked(cost, row_mask, col_mask, got):
    vr, vc = np.flatnonzero(row_mask), np.flatnonzero(col_mask)
    assert got.shape == row_mask.shape and got.dtype == np.int32
    assert (got[~row_mask] == -1).all()
    hit = got >= 0
    assert col_mask[got[hit]].all()
    assert len(set(got[hit].tolist())) == hit.sum() == min(len(vr), len(vc))
    if hit.any():
        sub = cost[np.ix_(vr, vc)].astype(np.float64)
        r, c = scipy_lsa(sub)
        total = cost[np.flatnonzero(hit), got[hit]].astype(np.float64).sum()
        assert abs(total - sub[r, c].sum()) <= 1e-6 * np.abs(sub).sum(), (total, sub[r, c].sum())


@settings(max_examples=12)
@given(shape=st.sampled_from(SHAPES), seed=st.integers(0, 2**31 - 1))
def test_batched_plain_and_masked_match_scipy(shape, seed):
    n, m = shape
    rng = np.random.default_rng(seed)
    costs = cost_batch(rng, n, m)
    row_mask = rng.random((4, n)) < 0.7
    col_mask = rng.random((4, m)) < 0.6
    row_mask[0], col_mask[0] = True, True       # nothing padded: must be a full optimal matching
    # Padding entries hold tempting (very low) costs: they must still never be matched.
    padded = np.where(row_mask[:, :, None] & col_mask[:, None, :], costs, -1e3 * np.abs(costs).max())
    all_valid = np.ones((4, n), bool), np.ones((4, m), bool)
    match = np.asarray(solve_batch(jnp.asarray(np.concatenate([costs, padded])),
                                   jnp.asarray(np.concatenate([all_valid[0], row_mask])),
                                   jnp.asarray(np.concatenate([all_valid[1], col_mask]))))
    for b in range(4):
        # Integer-valued batches (1 and 3) are exact in float32: demand the exact optimum there.
        check_optimal(costs[b], *pairs_of(match[b]), rtol=0.0 if b % 2 else 1e-6)
        check_masked(padded[b], row_mask[b], col_mask[b], match[4 + b])


@pytest.mark.parametrize("shape", [(5, 5), (3, 7), (7, 3)])
def test_jit_matches_scipy(shape):
    rng = np.random.default_rng(sum(shape))
    for b, cost in enumerate(cost_batch(rng, *shape)):
        rows, cols = lsa_jit(jnp.asarray(cost))
        check_optimal(cost, rows, cols, rtol=0.0 if b % 2 else 1e-6)


def test_float64_exact_and_adversarial():
    rng = np.random.default_rng(7)
    with jax.enable_x64(True):
        f = jax.jit(linear_sum_assignment)
        # Classic worst case for greedy matching: c_ij = i * j; plus a wide-spread cost and an all-equal one.
        cases = [np.outer(np.arange(6), np.arange(8)).astype(np.float64),
                 np.exp(rng.uniform(-10, 14, (6, 8))) * rng.choice([-1, 1], (6, 8)),
                 np.full((6, 8), 3.0)]
        for cost in cases:
            for c in (cost, cost.T.copy()):
                rows, cols = f(jnp.asarray(c))
                check_optimal(c, rows, cols, rtol=1e-12)


def test_known_answer_and_orientation():
    cost = np.array([[4.0, 1.0, 3.0], [2.0, 0.0, 5.0], [3.0, 2.0, 2.0]], np.float32)
    rows, cols = lsa_jit(jnp.asarray(cost))
    np.testing.assert_array_equal(np.asarray(rows), [0, 1, 2])
    np.testing.assert_array_equal(np.asarray(cols), [1, 0, 2])     # total 5, the unique optimum
    tall = np.array([[9.0, 9.0], [1.0, 9.0], [9.0, 9.0], [9.0, 2.0]], np.float32)
    rows, cols = lsa_jit(jnp.asarray(tall))
    np.testing.assert_array_equal(np.asarray(rows), [1, 3])
    np.testing.assert_array_equal(np.asarray(cols), [0, 1])


def test_empty_and_bad_input():
    rows, cols = linear_sum_assignment(jnp.zeros((0, 4)))
    assert rows.shape == (0,) and cols.shape == (0,)
    with pytest.raises(ValueError, match="cost"):
        linear_sum_assignment(jnp.zeros((3,)))
    with pytest.raises(ValueError, match="row_mask"):
        masked_assignment(jnp.zeros((3, 4)), jnp.ones((2,), bool), jnp.ones((4,), bool))


def test_masked_assignment_all_padding_and_hand_case():
    cost = jnp.asarray([[0.0, 5.0, 1.0], [5.0, 0.0, 1.0]])
    row_masks = jnp.asarray([[False, False], [True, True], [True, True], [False, True]])
    col_masks = jnp.asarray([[True, True, True], [False, False, False], [True, False, True], [True, True, True]])
    got = jax.jit(jax.vmap(masked_assignment, (None, 0, 0)))(cost, row_masks, col_masks)
    np.testing.assert_array_equal(np.asarray(got), [
        [-1, -1],       # every row padded
        [-1, -1],       # every column padded
        [0, 2],         # column 1 padded: row 1 takes column 2 (cost 1), not its cheap padded column
        [-1, 1],        # row 0 padded: row 1 keeps its best column
    ])


def test_longest_augmenting_paths_and_solvers_agree():
    """c[r, j] = (r + 1) * j: each entering row takes column 0 and pushes every earlier row one column on, so row
    16 of 17 needs a 16-edge path, exactly the 2^4 walk bound of the doubling (one doubling fewer would fail)."""
    n = 17
    staircase = np.outer(np.arange(1, n + 1), np.arange(n)).astype(np.float32)
    rng = np.random.default_rng(3)
    costs = np.stack([staircase, rng.integers(0, 2, (n, n)), np.full((n, n), 2.0)]).astype(np.float32)
    for method in ("closure", "dijkstra"):
        rows, cols = jax.jit(jax.vmap(lambda c: linear_sum_assignment(c, method)))(jnp.asarray(costs))
        for b in range(len(costs)):
            check_optimal(costs[b], rows[b], cols[b], rtol=0.0)
        np.testing.assert_array_equal(np.asarray(cols[0]), np.arange(n)[::-1])     # the unique optimum


def test_closure_solver_has_no_data_dependent_loop():
    """The default solver's only loop is the fori_loop over rows with a static trip count (a scan), so a GPU never
    waits on the host for a loop condition; the Dijkstra solver keeps its while loops."""
    args = jnp.zeros((2, 4, 6)), jnp.ones((2, 4), bool), jnp.ones((2, 6), bool)
    closure = str(jax.make_jaxpr(masked_assignment_batched)(*args))
    dijkstra = str(jax.make_jaxpr(lambda *a: masked_assignment_batched(*a, method="dijkstra"))(*args))
    assert "while[" not in closure and "scan[" in closure
    assert "while[" in dijkstra


def test_batched_bad_input():
    with pytest.raises(ValueError, match=r"cost must be a 3-d \(B, n, m\)"):
        masked_assignment_batched(jnp.zeros((3, 4)), jnp.ones((3,), bool), jnp.ones((4,), bool))
    with pytest.raises(ValueError, match=r"row_mask must be \(2, 3\)"):
        masked_assignment_batched(jnp.zeros((2, 3, 4)), jnp.ones((3,), bool), jnp.ones((2, 4), bool))
    with pytest.raises(ValueError, match="method must be one of closure, dijkstra"):
        linear_sum_assignment(jnp.zeros((3, 4)), method="auction")
