"""Loop-free building blocks for shortest paths inside jit: min-plus doubling of walk lengths and pointer doubling
of successor functions. Each replaces a serial loop of up to n steps by ceil(log2 n) vectorised steps, so a GPU
runs a few wide kernels instead of one small kernel (and loop iteration) per step."""
from __future__ import annotations

import jax
import jax.numpy as jnp


def ceil_log2(x: int) -> int:
    """Smallest s >= 0 with 2**s >= x (0 for x <= 1)."""
    return max(x - 1, 0).bit_length()


def closure(w: jax.Array, via: jax.Array | None = None) -> jax.Array:
    """All-pairs shortest walk lengths of a (N, N) non-negative weight matrix (inf = no edge; w[a, a] = 0 where a
    node may stay put) over walks whose intermediate nodes all satisfy `via` (N,) bool (default: any node).

    Exact by induction: after k squarings D[a, b] is the shortest walk a -> b of <= 2^k edges whose intermediate
    nodes are in `via` (a longer walk splits at its middle intermediate node c, in `via`, into two walks of <= 2^k
    edges each, and every such pair joins into one walk). Non-negative weights make shortest walks simple paths of
    <= N - 1 edges, so ceil(log2(N - 1)) squarings suffice: 7 for N = 100. Each squaring reduces an (N, N, N)
    broadcast (1e6 elements for N = 100, times the batch when vmapped), which XLA fuses into the reduction."""
    n = w.shape[0]
    via = jnp.ones((n,), bool) if via is None else via
    d = w
    for _ in range(ceil_log2(n - 1)):
        second = jnp.where(via[:, None], d, jnp.inf)        # a walk may only be split at a `via` node
        d = jnp.minimum(d, (d[:, :, None] + second[None, :, :]).min(1))
    return d


def iterates(step: jax.Array, start, count: int) -> jax.Array:
    """(count,) int32: step^k(start) for k = 0..count-1, for a successor function `step` (N,) int32, by pointer
    doubling: ceil(log2 count) gathers instead of count - 1 serial steps (k is written in binary; jump = step^(2^b))."""
    k = jnp.arange(count)
    node, jump = jnp.full((count,), start, jnp.int32), step.astype(jnp.int32)
    for b in range(ceil_log2(count)):
        node = jnp.where((k >> b) & 1, jump[node], node)
        jump = jump[jump]
    return node
