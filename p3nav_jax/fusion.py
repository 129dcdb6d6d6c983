"""Hierarchical score fusion and action selection (paper appendix C, "Details of Planning Module").

    s_local = alpha * s_isg + (1 - alpha) * s_pfe,      alpha = sigmoid(w)       over [STOP, candidates]
    s_final = beta * s_local + (1 - beta) * s_gmc,      beta  = sigmoid(v)       over the graph nodes

w and v are learnable scalars (init 0: both gates start at 0.5); the fixed-form gate is P3Nav's, the mapping of
local scores onto the global graph is BEVBert / DUET's (docs/reference.md):
- STOP (node 0) takes s_local[STOP];
- a ghost that is the node of a current candidate takes that candidate's s_local (the max if several valid
  candidates merged into the same ghost: order-independent, so permuting candidates permutes nothing else);
- every other unvisited ghost takes the "back" logit: the sum of s_local over the valid candidates that were
  localised onto a visited node other than the current one (DUET's bw_logits: going there means going back
  through visited nodes), 0 when there is none.
Choosable targets are STOP and the reachable unvisited ghosts (`graph_memory.target_mask`); every other node has
s_final = -inf, so argmax and sampling can never return it.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .layers import Params


def fusion_init() -> Params:
    """{'w', 'v'}: scalar gate logits (rank 0, so no weight decay)."""
    return {"w": jnp.zeros(()), "v": jnp.zeros(())}


def fusion_weights(params: Params) -> tuple[jax.Array, jax.Array]:
    """(alpha, beta) in [0, 1]."""
    return jax.nn.sigmoid(params["w"]), jax.nn.sigmoid(params["v"])


def fuse_local(params: Params, s_isg: jax.Array, s_pfe: jax.Array) -> jax.Array:
    """s_local (..., P + 1) = alpha s_isg + (1 - alpha) s_pfe."""
    alpha, _ = fusion_weights(params)
    return alpha * s_isg + (1.0 - alpha) * s_pfe


def local_to_nodes(s_local: jax.Array, cand_node: jax.Array, cand_mask: jax.Array, visited: jax.Array,
                   cur: jax.Array) -> jax.Array:
    """Local scores on the graph nodes.

    s_local (B, P + 1) [STOP, candidates]; cand_node (B, P) node of each candidate (-1 none); cand_mask (B, P);
    visited (B, N) bool; cur (B,) current node -> (B, N). Values at visited nodes are meaningless (masked later).
    """
    n = visited.shape[-1]
    cand = s_local[:, 1:]
    node_ok = cand_mask.astype(bool) & (cand_node >= 1)
    idx = jnp.maximum(cand_node, 0)
    cand_visited = jnp.take_along_axis(visited, idx, 1) & node_ok
    back = cand_visited & (cand_node != cur[:, None])
    bw = jnp.where(back, cand, 0.0).sum(-1)                                            # (B,)
    to_ghost = node_ok & ~cand_visited
    hit = to_ghost[..., None] & (cand_node[..., None] == jnp.arange(n))                # (B, P, N)
    best = jnp.where(hit, cand[..., None], -jnp.inf).max(1)                            # (B, N)
    out = jnp.where(hit.any(1), best, bw[:, None])
    return out.at[:, 0].set(s_local[:, 0])


def fuse_global(params: Params, local_nodes: jax.Array, s_gmc: jax.Array) -> jax.Array:
    """s_final (B, N) = beta local + (1 - beta) s_gmc (unmasked)."""
    _, beta = fusion_weights(params)
    return beta * local_nodes + (1.0 - beta) * s_gmc


def mask_scores(scores: jax.Array, allowed: jax.Array) -> jax.Array:
    """-inf where not allowed."""
    return jnp.where(allowed.astype(bool), scores, -jnp.inf)


def select_action(masked_scores: jax.Array, key=None, sample: bool = False) -> jax.Array:
    """(B, N) scores with -inf at forbidden nodes -> chosen node (B,) int32 (argmax, or a softmax sample)."""
    if sample:
        if key is None:
            raise ValueError("select_action: sampling needs a jax.random key")
        return jax.random.categorical(key, masked_scores, axis=-1).astype(jnp.int32)
    return jnp.argmax(masked_scores, axis=-1).astype(jnp.int32)
