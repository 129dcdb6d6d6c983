"""Exact minimum-cost bipartite matching inside jit (Hungarian matching for set-prediction losses).

`linear_sum_assignment` is the **contract** solver. It returns the same optimum value as
`scipy.optimize.linear_sum_assignment`; where optima tie, the pairs may differ. It has two methods:
 - "closure" (the default): successive shortest augmenting paths, each found by min-plus doubling
   (`_solve_wide_closure`). Every loop has a static trip count and no step depends on the data, so one call
   on a GPU is a fixed sequence of kernels with no host round trip, and a vmapped call solves a whole batch in
   the same n iterations.
 - "dijkstra": the shortest-augmenting-path Hungarian algorithm (Kuhn-Munkres with Jonker-Volgenant style
   potentials, O(n^2 m) for n <= m) with data-dependent `lax.while_loop`s (`_solve_wide_dijkstra`). It is the
   cheapest in operations but launches a loop iteration per column step. It stays as the benchmarks' baseline
   and as a second solver for the tests.

`masked_assignment` solves padded problems (padded ground-truth boxes or queries), see its docstring, and
`masked_assignment_batched` solves a batch of them (e.g. every pose of a mini-batch) in one call.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from .min_plus import ceil_log2, iterates

METHODS = ("closure", "dijkstra")


def _lex_relax(dist: jax.Array, hops: jax.Array, d: jax.Array, h: jax.Array) -> tuple[jax.Array, jax.Array]:
    """One min-plus product in the (length, hops) lexicographic order: walks of dist/hops (..., n, k) followed by
    walks of d/h (k, n) -> (..., n) shortest total length and, among the walks of that length, fewest hops."""
    cand = dist[..., :, None] + d                                       # (..., k, n)
    best = cand.min(-2)
    tied = cand == best[..., None, :]
    return best, jnp.where(tied, hops[..., :, None] + h, jnp.iinfo(jnp.int32).max).min(-2)


def _path_rows(parent: jax.Array, last: jax.Array) -> jax.Array:
    """(n,) bool: `last` and its ancestors under `parent` (n,) int32, a forest whose roots are their own parents
    and whose depths are < n (pointer doubling, no loop)."""
    n = parent.shape[0]
    return jnp.zeros((n,), bool).at[iterates(parent, last, n)].set(True)


def _solve_wide_closure(cost: jax.Array) -> jax.Array:
    """Column of each row for an (n, m) cost with n <= m: (n,) int32. Loop-free in the data: n iterations of
    fixed work.

    Successive shortest paths (the Hungarian method without potentials). Invariant: after rows 0..i-1 have
    entered, `col` matches them at minimum cost among all matchings of exactly those rows. Row i enters through a
    shortest augmenting path in the residual graph: row r -> free column j costs c[r, j]; row r -> row r' (taking
    the column of r', which moves on) costs W[r, r'] = c[r, col(r')] - c[r', col(r')]. Augmenting along a shortest
    such path keeps the invariant (the standard successive-shortest-path theorem), so after n rows `col` is
    optimal.

    Why static trip counts are exact. By the invariant the residual graph of rows 0..i-1 has no negative cycle (it
    would give a cheaper matching of the same rows); row i has no incoming edge (it is unmatched) and free columns
    have no outgoing edge, so shortest walks from row i are simple paths through at most the i matched rows: <= i
    <= n - 1 row-to-row edges. Min-plus doubling (the walk length bound 1, 2, 4, ..., 2^s with
    s = ceil(log2(n - 1))) therefore gives the exact distances from row i to every matched row, with s - 1
    squarings of W and s vector products, unrolled. One last product with c reaches the free columns; the
    cheapest free column j* ends the path (lowest index on ties).

    Extracting the path without a data-dependent loop. The products run in the (length, hops) lexicographic
    order, so each row gets the hop count of a fewest-hop shortest walk; its predecessor is the row of strictly
    fewer hops minimising dist + W (lowest index on ties). In exact arithmetic the predecessor attains the distance
    (the row before it on a fewest-hop shortest path has exactly one hop less), and since hops strictly decrease
    the predecessors form a tree rooted at row i (depth <= n - 1) even where zero-length cycles tie, so
    `_path_rows` finds the path's rows by pointer doubling and every row on it takes the column of its successor.

    Work per row: O(n^3 log n) for the squarings (one (n, n, n) broadcast per squaring), O(n m) for the columns.
    Costs must be finite.
    """
    n, m = cost.shape
    dtype = cost.dtype
    inf = jnp.asarray(jnp.inf, dtype)
    big_hops = 1 << 20                                      # > any hop count; sums of two stay in int32
    rows = jnp.arange(n, dtype=jnp.int32)
    same = rows[:, None] == rows[None, :]
    s = ceil_log2(n - 1)

    def add_row(i, carry):
        col, free = carry                                  # (n,) column of rows < i; (m,) columns not yet taken
        matched = rows < i
        w = jnp.take_along_axis(cost, jnp.broadcast_to(col, (n, n)), 1) - cost[rows, col][None, :]
        # Row-to-row edges from rows <= i into matched rows; rows > i have not entered and take no part.
        edge = (rows[:, None] <= i) & matched[None, :] & ~same
        d = jnp.where(edge, w, jnp.where(same & (rows[:, None] <= i), 0.0, inf)).astype(dtype)
        h = jnp.where(edge, 1, jnp.where(same, 0, big_hops)).astype(jnp.int32)
        dist, hops = d[i], h[i]                            # walks of <= 1 edge from row i
        for k in range(s):                                  # after step k: walks of <= 2^(k+1) edges
            dist, hops = _lex_relax(dist, hops, d, h)
            if k + 1 < s:
                d, h = _lex_relax(d, h, d, h)
        # Predecessor of each matched row: a row of strictly fewer hops, so the predecessors form a tree.
        fewer = (hops[:, None] < hops[None, :]) & (rows[:, None] <= i) & ~same
        pred = jnp.argmin(jnp.where(fewer, dist[:, None] + w, inf), 0).astype(jnp.int32)
        reach = jnp.where(free[None, :] & (rows[:, None] <= i), dist[:, None] + cost, inf)   # (n, m)
        j_end = jnp.argmin(reach.min(0)).astype(jnp.int32)
        last = jnp.argmin(reach[:, j_end]).astype(jnp.int32)
        parent = jnp.where(matched, pred, rows)
        on_path = _path_rows(parent, last) & matched
        # Each matched row on the path hands its column to its predecessor; the last row takes j_end.
        col = col.at[jnp.where(on_path, pred, n)].set(col, mode="drop").at[last].set(j_end)
        return col, free.at[j_end].set(False)

    col, _ = lax.fori_loop(0, n, add_row, (jnp.zeros((n,), jnp.int32), jnp.ones((m,), bool)))
    return col


def _solve_wide_dijkstra(cost: jax.Array) -> jax.Array:
    """Column of each row for an (n, m) cost with n <= m: (n,) int32 (`_dijkstra_wide`)."""
    return _dijkstra_wide(cost)[0]


def _dijkstra_wide(cost: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Column of each row for an (n, m) cost with n <= m: (n,) int32, and the iterations of the Dijkstra and
    augmentation loops for each entering row (n, 2) int32.

    Rows enter one at a time; each entry runs Dijkstra over reduced costs c - u - v from the new row
    and augments along the shortest path found (1-based indices, column 0 a virtual start).
    """
    n, m = cost.shape
    dtype = cost.dtype
    inf = jnp.asarray(jnp.inf, dtype)
    a = jnp.zeros((n + 1, m + 1), dtype).at[1:, 1:].set(cost)

    def add_row(i, carry):
        u, v, p, way, steps = carry
        p = p.at[0].set(i)

        def dijkstra_cond(st):
            j0, _, _, _, _, _, p_, it = st
            # The iteration bound only guards against non-finite costs; finite costs end in <= i steps.
            return (p_[j0] != 0) & (it <= m)

        def dijkstra_step(st):
            j0, minv, used, u_, v_, way_, p_, it = st
            used = used.at[j0].set(True)
            i0 = p_[j0]
            cur = a[i0] - u_[i0] - v_
            better = (~used) & (cur < minv)
            minv = jnp.where(better, cur, minv)
            way_ = jnp.where(better, j0, way_)
            masked = jnp.where(used, inf, minv)
            j1 = jnp.argmin(masked).astype(jnp.int32)
            delta = masked[j1]
            # Used columns' rows (distinct, p_[0] = i) rise by delta; unused columns add 0 to any row.
            u_ = u_.at[p_].add(jnp.where(used, delta, 0.0).astype(dtype))
            v_ = jnp.where(used, v_ - delta, v_)
            minv = jnp.where(used, minv, minv - delta)
            return j1, minv, used, u_, v_, way_, p_, it + 1

        init = (jnp.int32(0), jnp.full((m + 1,), inf), jnp.zeros((m + 1,), bool), u, v, way, p, jnp.int32(0))
        j0, _, _, u, v, way, p, it = lax.while_loop(dijkstra_cond, dijkstra_step, init)

        def augment_step(st):
            j0_, p_, k = st
            j1 = way[j0_]
            return j1, p_.at[j0_].set(p_[j1]), k + 1

        _, p, k = lax.while_loop(lambda st: st[0] != 0, augment_step, (j0, p, jnp.int32(0)))
        return u, v, p, way, steps.at[i - 1].set(jnp.stack([it, k]))

    carry = (jnp.zeros((n + 1,), dtype), jnp.zeros((m + 1,), dtype), jnp.zeros((m + 1,), jnp.int32),
             jnp.zeros((m + 1,), jnp.int32), jnp.zeros((n, 2), jnp.int32))
    _, _, p, _, steps = lax.fori_loop(1, n + 1, add_row, carry)
    # p[j] = row (1-based) owning column j; free columns write into the discarded slot 0.
    col_of_row = jnp.zeros((n + 1,), jnp.int32).at[p].set(jnp.arange(m + 1, dtype=jnp.int32))
    return col_of_row[1:] - 1, steps


def _check_method(method: str) -> None:
    if method not in METHODS:
        raise ValueError(f"method must be one of {', '.join(METHODS)}, got {method!r}")


def linear_sum_assignment(cost: jax.Array, method: str = "closure") -> tuple[jax.Array, jax.Array]:
    """Minimum-cost assignment of an (n, m) cost: (rows, cols), each (min(n, m),) int32, rows ascending.

    Costs must be finite (use a large finite value for forbidden pairs). Each row (n <= m) or column
    (n > m) first has its minimum subtracted, which leaves the optimum unchanged and keeps the path
    lengths (method "closure") or potentials ("dijkstra") small for large-valued costs. Integer costs
    are solved in the default float dtype.
    The result is piecewise constant in the cost, so no gradient flows into the solver.
    """
    _check_method(method)
    cost = lax.stop_gradient(jnp.asarray(cost))
    if cost.ndim != 2:
        raise ValueError(f"cost must be a 2-d (n, m) array, got shape {cost.shape}")
    if not jnp.issubdtype(cost.dtype, jnp.floating):
        cost = cost.astype(jnp.result_type(float))
    n, m = cost.shape
    k = min(n, m)
    if k == 0:
        return jnp.zeros((0,), jnp.int32), jnp.zeros((0,), jnp.int32)
    solve = _solve_wide_closure if method == "closure" else _solve_wide_dijkstra
    if n <= m:
        return jnp.arange(n, dtype=jnp.int32), solve(_wide(cost))
    # Tall problem: solve the transpose (columns become rows), then order the pairs by original row.
    rows = solve(_wide(cost))
    order = jnp.argsort(rows)
    return rows[order], jnp.arange(m, dtype=jnp.int32)[order]


def _wide(cost: jax.Array) -> jax.Array:
    """The (min, max)-shaped problem the solvers take: the cost or its transpose, less its row minima."""
    wide = cost if cost.shape[0] <= cost.shape[1] else cost.T
    return wide - wide.min(1, keepdims=True)


def _check_masks(cost: jax.Array, row_mask: jax.Array, col_mask: jax.Array) -> None:
    if cost.ndim != 2:
        raise ValueError(f"cost must be a 2-d (n, m) array, got shape {cost.shape}")
    n, m = cost.shape
    if row_mask.shape != (n,) or col_mask.shape != (m,):
        raise ValueError(f"row_mask must be ({n},) and col_mask ({m},), got {row_mask.shape} and {col_mask.shape}")


def padded_cost(cost: jax.Array, row_mask: jax.Array, col_mask: jax.Array) -> jax.Array:
    """(n, m) cost whose pairs touching padding cost more than any gain from matching them.

    Valid entries are shifted to start at 0 (range R); pairs with an invalid row or column get
    B = (R + 1) * (min(n, m) + 1). Every assignment has min(n, m) pairs, so one with a valid-valid pair
    fewer pays B more than it can save (at most R * min(n, m)): the optimum matches as many valid pairs
    as possible, min(#valid rows, #valid cols), at minimal valid cost.
    """
    cost = jnp.asarray(cost)
    _check_masks(cost, row_mask, col_mask)
    if not jnp.issubdtype(cost.dtype, jnp.floating):
        cost = cost.astype(jnp.result_type(float))
    valid = row_mask[:, None] & col_mask[None, :]
    any_valid = valid.any()
    lo = jnp.where(any_valid, jnp.min(jnp.where(valid, cost, jnp.inf)), 0.0)
    hi = jnp.where(any_valid, jnp.max(jnp.where(valid, cost, -jnp.inf)), 0.0)
    big = (hi - lo + 1.0) * (min(cost.shape) + 1)
    return jnp.where(valid, cost - lo, big).astype(cost.dtype)


def drop_padded_pairs(rows: jax.Array, cols: jax.Array, row_mask: jax.Array, col_mask: jax.Array) -> jax.Array:
    """Column matched to each row, (n,) int32, from solver pairs; -1 for padded or unmatched rows."""
    keep = row_mask[rows] & col_mask[cols]
    return jnp.full(row_mask.shape, -1, jnp.int32).at[rows].set(jnp.where(keep, cols, -1))


def masked_assignment(cost: jax.Array, row_mask: jax.Array, col_mask: jax.Array,
                      method: str = "closure") -> jax.Array:
    """Optimal matching among valid rows and columns of a padded problem: (n,) int32 column per row, -1 = none.

    cost (n, m); row_mask (n,) and col_mask (m,) bool, True = valid (e.g. real ground-truth boxes).
    Pairs touching padding get a prohibitive cost (`padded_cost`), so padding is never matched while a
    valid pair is available; pairs that still hit padding are dropped. Values in padded entries are
    ignored. `method` as in `linear_sum_assignment`.
    """
    _check_method(method)
    cost = jnp.asarray(cost)
    _check_masks(cost, row_mask, col_mask)
    if min(cost.shape) == 0:
        return jnp.full((cost.shape[0],), -1, jnp.int32)
    rows, cols = linear_sum_assignment(padded_cost(cost, row_mask, col_mask), method)
    return drop_padded_pairs(rows, cols, row_mask, col_mask)


def masked_assignment_batched(cost: jax.Array, row_mask: jax.Array, col_mask: jax.Array,
                              method: str = "closure") -> jax.Array:
    """`masked_assignment` of B independent padded problems in one call: cost (B, n, m), row_mask (B, n) and
    col_mask (B, m) bool -> (B, n) int32 column per row, -1 = none.

    With the default method the whole batch runs the same min(n, m) solver iterations (vmapped), so matching
    every pose of a mini-batch at once costs one solve's kernels, not one per pose."""
    _check_method(method)
    cost = jnp.asarray(cost)
    if cost.ndim != 3:
        raise ValueError(f"cost must be a 3-d (B, n, m) array, got shape {cost.shape}")
    b, n, m = cost.shape
    if jnp.shape(row_mask) != (b, n) or jnp.shape(col_mask) != (b, m):
        raise ValueError(f"row_mask must be ({b}, {n}) and col_mask ({b}, {m}), got {jnp.shape(row_mask)} and "
                         f"{jnp.shape(col_mask)}")
    solve = lambda c, r, k: masked_assignment(c, r, k, method)
    return jax.vmap(solve)(cost, jnp.asarray(row_mask, bool), jnp.asarray(col_mask, bool))


def dijkstra_iterations(cost: jax.Array, row_mask: jax.Array, col_mask: jax.Array) -> jax.Array:
    """(min(n, m), 2) int32: the iterations of the Dijkstra and augmentation while loops of each entering row in
    `masked_assignment(cost, row_mask, col_mask, method="dijkstra")` (how many loop steps, each a host round trip
    on a GPU, the data made it take; for benchmarks)."""
    cost = jnp.asarray(cost)
    _check_masks(cost, row_mask, col_mask)
    return _dijkstra_wide(_wide(lax.stop_gradient(padded_cost(cost, row_mask, col_mask))))[1]


# The task brief's name for the padded helper.
assignment_mask = masked_assignment
