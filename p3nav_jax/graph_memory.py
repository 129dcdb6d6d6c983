"""Fixed-size global graph memory G_g of visited and ghost nodes, carried across planning steps (jittable).

The graph follows BEVBert / ETPNav (docs/reference.md, "Global topological graph"): nodes are the viewpoints the agent
has stood on (visited) and frontier nodes built from predicted candidate waypoints (ghosts). Everything lives in
the world frame (x, y metres); node 0 is the STOP token, which has no position and no edges.

Slots. At most N = `cfg.graph_max_nodes` slots including STOP; `valid` marks the occupied ones. Every
function here works on ONE graph (no batch axis); `jax.vmap` them for a batch (`model` does).

Per planning step (`graph_step`): `localize` the agent, then `add_candidates`, then `update_distances`.

localize(pose, emb) decides the current node, in this priority (ETPNav's rules):
 1. the ghost committed as the previous target (`commit`) becomes the current visited node, moved to the actual
    pose; its edges are kept (the agent reached it along them), so no edge from the previous node is added
    unless the ghost has none;
 2. else the nearest visited node within `graph_merge_radius` (a revisit: position kept);
 3. else the nearest ghost within the radius (converted as in 1, plus an edge from the previous node);
 4. else a new visited node in a free slot (or in the slot of an evicted ghost, see overflow), with an edge
    from the previous node.
 The current node's embedding becomes `emb` (the latest observation) and its step id the step number t + 1.

add_candidates(cand_pos, cand_mask, cand_emb): candidates are processed in index order. A valid candidate is
 localised first among visited nodes within the radius (an edge current <-> that node; its features are not
 changed: ETPNav), else among ghosts within the radius (merge: running means of position and embedding,
 count + 1, and an edge to the current node), else it becomes a new ghost with an edge to the current node.
 "Within the radius" means Euclidean distance < graph_merge_radius; ties between nodes go to the lower index.
 The node of each candidate is returned (-1: invalid or dropped).

Overflow policy (`cfg.graph_overflow`), used when no slot is free:
 - "replace": a new ghost evicts the ghost farthest (Euclidean) from the agent's current pose, except ghosts
   that a candidate of the same step already maps to; if there is no such ghost the new ghost is dropped.
 - "drop": a new ghost is dropped.
 A new visited node (localize, case 4) always evicts the farthest ghost under both policies; if there is no
 ghost at all (every slot a visited node) the agent is localised onto the nearest visited node whatever its
 distance. Visited nodes are never evicted, moved or overwritten by candidates. An evicted ghost loses all its
 edges. `dropped` counts dropped candidates.

Distances: edges are undirected with the Euclidean length between their end nodes (recomputed from the
current positions, so running means are reflected); `update_distances` recomputes all-pairs shortest path
lengths over the N slots by min-plus squaring (`all_pairs_shortest`, O(N^3 log N), no serial loop) over paths
whose intermediate nodes are visited ones: a ghost is only ever the end of a route (ETPNav plans routes over
visited nodes; a ghost's navigability is unconfirmed).
Unreachable pairs, empty slots and every pair with STOP other than (0, 0) have distance inf.

`shortest_path` gives the hop list from the current node to a target, so the environment can execute a far
frontier (backtracking) hop by hop.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .config import ModelConfig
from .min_plus import closure, iterates

STOP = 0
NO_NODE = -1


class GraphMemory(NamedTuple):
    """One graph (a pytree; a batch of graphs has a leading axis on every field). N slots, E embedding width."""
    pos: jax.Array        # (N, 2) world-frame metres; node 0 (STOP) unused
    emb: jax.Array        # (N, E) node embedding (ghosts: running mean over merged candidates)
    count: jax.Array      # (N,) int32 observations merged into a ghost (running-mean weight); 1 for visited
    valid: jax.Array      # (N,) bool slot occupied; valid[0] (STOP) always True
    visited: jax.Array    # (N,) bool
    step: jax.Array       # (N,) int32 step id of the last visit (1-based); 0 for ghosts and STOP (DUET)
    adj: jax.Array        # (N, N) bool symmetric edges, False on the diagonal
    dist: jax.Array       # (N, N) float32 shortest-path length, inf if unreachable
    cur: jax.Array        # () int32 current node, 0 before the first localisation
    target: jax.Array     # () int32 node committed as the next target, -1 if none
    t: jax.Array          # () int32 number of localisations so far
    dropped: jax.Array    # () int32 candidates dropped for lack of room (diagnostic)


def graph_init(n_nodes: int, emb_dim: int) -> GraphMemory:
    """An empty graph: only the STOP token."""
    if n_nodes < 2:
        raise ValueError(f"graph_max_nodes must be >= 2 (STOP plus one node), got {n_nodes}")
    idx = jnp.arange(n_nodes)
    dist = jnp.where(idx[:, None] == idx[None, :], 0.0, jnp.inf).astype(jnp.float32)
    z = lambda dt: jnp.zeros((), dt)
    return GraphMemory(pos=jnp.zeros((n_nodes, 2)), emb=jnp.zeros((n_nodes, emb_dim)),
                       count=jnp.zeros(n_nodes, jnp.int32), valid=idx == STOP, visited=jnp.zeros(n_nodes, bool),
                       step=jnp.zeros(n_nodes, jnp.int32), adj=jnp.zeros((n_nodes, n_nodes), bool), dist=dist,
                       cur=z(jnp.int32), target=jnp.full((), NO_NODE, jnp.int32), t=z(jnp.int32),
                       dropped=z(jnp.int32))


def init_graphs(cfg: ModelConfig, batch: int, emb_dim: int) -> GraphMemory:
    """A batch of empty graphs: every field with a leading (batch,) axis."""
    g = graph_init(cfg.graph_max_nodes, emb_dim)
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (batch,) + x.shape), g)


# ------------------------------------------------------------------------------------------- helpers
def _physical(g: GraphMemory) -> jax.Array:
    return jnp.arange(g.valid.shape[0]) != STOP


def ghosts(g: GraphMemory) -> jax.Array:
    """(N,) bool: occupied, not visited, not STOP."""
    return g.valid & ~g.visited & _physical(g)


def visited_nodes(g: GraphMemory) -> jax.Array:
    return g.valid & g.visited & _physical(g)


def _nearest(g: GraphMemory, which: jax.Array, x: jax.Array, radius) -> tuple[jax.Array, jax.Array]:
    """(index of the nearest node among `which` to x, whether it is closer than `radius`)."""
    d = jnp.where(which, jnp.linalg.norm(g.pos - x, axis=-1), jnp.inf)
    i = jnp.argmin(d).astype(jnp.int32)
    return i, d[i] < radius


def _add_edge(adj: jax.Array, i, j, do) -> jax.Array:
    do = do & (i != j) & (i >= 1) & (j >= 1)
    adj = adj.at[i, j].set(adj[i, j] | do)
    return adj.at[j, i].set(adj[j, i] | do)


def _write(g: GraphMemory, i, do, **fields) -> GraphMemory:
    """Set fields of node i where `do` (a traced bool); other nodes unchanged."""
    upd = {}
    for name, value in fields.items():
        arr = getattr(g, name)
        upd[name] = arr.at[i].set(jnp.where(do, jnp.asarray(value, arr.dtype), arr[i]))
    return g._replace(**upd)


def _clear(g: GraphMemory, i, do) -> GraphMemory:
    """Empty slot i (where `do`): no features, no edges."""
    g = _write(g, i, do, pos=jnp.zeros(2), emb=jnp.zeros(g.emb.shape[-1]), count=0, valid=False, visited=False,
               step=0)
    row = jnp.where(do, False, g.adj[i])
    adj = g.adj.at[i, :].set(row)
    return g._replace(adj=adj.at[:, i].set(row))


def _allocate(g: GraphMemory, agent_pos: jax.Array, protect: jax.Array, may_evict) -> tuple[jax.Array, jax.Array,
                                                                                               jax.Array]:
    """A slot for a new node: (index, ok, evicts) where evicts says the slot holds a ghost to be cleared.

    The first free slot; else, when `may_evict`, the ghost farthest from `agent_pos` not in `protect` (N,)."""
    free = ~g.valid & _physical(g)
    first_free = jnp.argmax(free).astype(jnp.int32)
    victims = ghosts(g) & ~protect
    far = jnp.where(victims, jnp.linalg.norm(g.pos - agent_pos, axis=-1), -jnp.inf)
    victim = jnp.argmax(far).astype(jnp.int32)
    has_free, can_evict = free.any(), may_evict & victims.any()
    idx = jnp.where(has_free, first_free, victim)
    return idx, has_free | can_evict, ~has_free & can_evict


# ------------------------------------------------------------------------------------------ updates
def localize(g: GraphMemory, pose_xy: jax.Array, emb: jax.Array, cfg: ModelConfig) -> GraphMemory:
    """Make the node at the agent's world position `pose_xy` (2,) the current visited node (module docstring)."""
    r = cfg.graph_merge_radius
    prev = g.cur
    tgt = jnp.clip(g.target, 0, g.valid.shape[0] - 1)
    tgt_ok = (g.target >= 1) & ghosts(g)[tgt]
    near_v, has_v = _nearest(g, visited_nodes(g), pose_xy, r)
    near_g, has_g = _nearest(g, ghosts(g), pose_xy, r)
    new, ok_new, evicts = _allocate(g, pose_xy, jnp.zeros_like(g.valid), True)
    any_v, _ = _nearest(g, visited_nodes(g), pose_xy, jnp.inf)

    node = jnp.where(tgt_ok, tgt, jnp.where(has_v, near_v, jnp.where(has_g, near_g, jnp.where(ok_new, new, any_v))))
    is_new = ~tgt_ok & ~has_v & ~has_g & ok_new
    moves = tgt_ok | (~has_v & (has_g | ok_new))            # the node takes the actual pose
    g = _clear(g, node, is_new & evicts)
    g = _write(g, node, moves, pos=pose_xy)
    g = _write(g, node, True, emb=emb, count=1, valid=True, visited=True, step=g.t + 1)
    link = jnp.where(tgt_ok, ~g.adj[node].any(), True)
    g = g._replace(adj=_add_edge(g.adj, prev, node, link & (prev >= 1)))
    return g._replace(cur=node, target=jnp.full((), NO_NODE, jnp.int32), t=g.t + 1)


def add_candidates(g: GraphMemory, cand_pos: jax.Array, cand_mask: jax.Array, cand_emb: jax.Array,
                   cfg: ModelConfig) -> tuple[GraphMemory, jax.Array]:
    """Merge or insert the candidate waypoints (P, 2) world frame, mask (P,), embeddings (P, E) as ghosts.

    Returns the updated graph and the node of each candidate (P,) int32, -1 when invalid or dropped."""
    p = cand_pos.shape[0]
    if cand_pos.shape != (p, 2) or cand_mask.shape != (p,) or cand_emb.shape != (p, g.emb.shape[-1]):
        raise ValueError(f"candidates must be pos (P, 2), mask (P,), emb (P, {g.emb.shape[-1]}), got "
                         f"{cand_pos.shape}, {cand_mask.shape}, {cand_emb.shape}")
    if cfg.graph_overflow not in ("replace", "drop"):
        raise ValueError(f"graph_overflow must be 'replace' or 'drop', got {cfg.graph_overflow!r}")
    r, cur = cfg.graph_merge_radius, g.cur
    agent_pos = g.pos[cur]
    may_evict = cfg.graph_overflow == "replace"

    def insert(carry, cand):             # one candidate, in index order (lax.scan keeps the program small)
        g, protect = carry
        x, ok, e = cand
        near_v, has_v = _nearest(g, visited_nodes(g), x, r)
        near_g, has_g = _nearest(g, ghosts(g), x, r)
        new, ok_new, evicts = _allocate(g, agent_pos, protect, may_evict)
        to_v, to_g = ok & has_v, ok & ~has_v & has_g
        to_new = ok & ~has_v & ~has_g & ok_new
        dropped = ok & ~has_v & ~has_g & ~ok_new
        node = jnp.where(to_v, near_v, jnp.where(to_g, near_g, jnp.where(to_new, new, NO_NODE))).astype(jnp.int32)
        # merge into a ghost: running means
        c = g.count[near_g].astype(g.pos.dtype)
        g = _write(g, near_g, to_g, pos=(g.pos[near_g] * c + x) / (c + 1), emb=(g.emb[near_g] * c + e) / (c + 1),
                   count=g.count[near_g] + 1)
        # a new ghost (possibly in an evicted ghost's slot)
        g = _clear(g, new, to_new & evicts)
        g = _write(g, new, to_new, pos=x, emb=e, count=1, valid=True, visited=False, step=0)
        tgt = jnp.maximum(node, 0)
        g = g._replace(adj=_add_edge(g.adj, cur, tgt, node >= 1), dropped=g.dropped + dropped.astype(jnp.int32))
        return (g, protect.at[tgt].set(protect[tgt] | (node >= 1))), node

    protect = jnp.zeros_like(g.valid).at[cur].set(True)
    (g, _), nodes = jax.lax.scan(insert, (g, protect), (cand_pos, cand_mask.astype(bool), cand_emb))
    return g, nodes


def edge_weights(g: GraphMemory) -> jax.Array:
    """(N, N) Euclidean edge lengths, inf where there is no edge, 0 on the diagonal of occupied slots."""
    d = jnp.linalg.norm(g.pos[:, None] - g.pos[None], axis=-1)
    w = jnp.where(g.adj, d, jnp.inf)
    n = g.valid.shape[0]
    return jnp.where(jnp.eye(n, dtype=bool) & g.valid[:, None], 0.0, w)


def all_pairs_shortest(w: jax.Array, via: jax.Array | None = None) -> jax.Array:
    """All-pairs shortest path lengths of a (N, N) non-negative weight matrix (inf = no edge), over paths whose
    intermediate nodes all satisfy `via` (N,) bool (default: any node): `min_plus.closure`, ceil(log2(N - 1))
    vectorised squarings (7 for N = 100) with no serial loop. The same lengths as `floyd_warshall` up to
    rounding (sums are formed in another order)."""
    return closure(w, via)


def floyd_warshall(w: jax.Array, via: jax.Array | None = None) -> jax.Array:
    """`all_pairs_shortest` by Floyd-Warshall: an N-step serial loop (the benchmarks' baseline)."""
    via = jnp.ones(w.shape[0], bool) if via is None else via

    def relax(k, d):
        return jnp.where(via[k], jnp.minimum(d, d[:, k, None] + d[None, k, :]), d)
    return jax.lax.fori_loop(0, w.shape[0], relax, w)


def update_distances(g: GraphMemory) -> GraphMemory:
    """Path lengths through visited nodes only (ETPNav routes over visited nodes; a ghost is an end point,
    never a way point, as its navigability is not confirmed)."""
    return g._replace(dist=all_pairs_shortest(edge_weights(g), visited_nodes(g)))


def graph_step(g: GraphMemory, pose_xy: jax.Array, emb: jax.Array, cand_pos: jax.Array, cand_mask: jax.Array,
               cand_emb: jax.Array, cfg: ModelConfig) -> tuple[GraphMemory, jax.Array]:
    """localize -> add_candidates -> update_distances. Returns (graph, candidate nodes (P,))."""
    g = localize(g, pose_xy, emb, cfg)
    g, nodes = add_candidates(g, cand_pos, cand_mask, cand_emb, cfg)
    return update_distances(g), nodes


def commit(g: GraphMemory, node: jax.Array) -> GraphMemory:
    """Record the node the agent is sent to (used by the next `localize`); 0 (STOP) or -1 clears it."""
    return g._replace(target=jnp.asarray(node, jnp.int32))


# ------------------------------------------------------------------------------------------ queries
def target_mask(g: GraphMemory) -> jax.Array:
    """(N,) bool nodes that may be chosen: STOP, and every unvisited ghost reachable from the current node."""
    reach = jnp.isfinite(g.dist[g.cur])
    return (jnp.arange(g.valid.shape[0]) == STOP) | (ghosts(g) & reach)


def _next_hops(g: GraphMemory, t: jax.Array) -> jax.Array:
    """(N,) int32: for each node u the hop toward target t, the neighbour v minimising w(u, v) + dist(v, t) over
    the visited neighbours and t itself (lowest index on ties); t maps to itself."""
    n = g.valid.shape[0]
    is_t = jnp.arange(n) == t
    cost = jnp.where(g.adj & (g.visited | is_t)[None, :], edge_weights(g) + g.dist[:, t][None, :], jnp.inf)
    return jnp.where(is_t, t, jnp.argmin(cost, 1)).astype(jnp.int32)


def shortest_path(g: GraphMemory, target: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Hop list from the current node to `target`: (hops (N - 1,) int32 padded with -1, number of hops).

    hops[0] is the first node to move to and hops[n - 1] == target; the current node is not listed. Empty for
    STOP, for the current node itself and for unreachable targets. Each hop is the neighbour v of the node u
    minimising w(u, v) + dist(v, target) over the visited neighbours and the target itself (lowest index on
    ties): a shortest path whose intermediate nodes are all visited.

    The walk u_k = next^k(cur) comes from pointer doubling over the next-hop table of every node
    (`min_plus.iterates`: ceil(log2 N) gathers), not from N - 1 serial steps; hops[k] = u_(k+1) while u_k has not
    reached the target. It is the same list as `shortest_path_serial` (the same argmin per node)."""
    n = g.valid.shape[0]
    target = jnp.asarray(target, jnp.int32)
    t = jnp.clip(target, 0, n - 1)
    reachable = (target >= 1) & jnp.isfinite(g.dist[g.cur, t])
    walk = iterates(_next_hops(g, t), g.cur, n)                       # (N,) u_0 = cur, ..., u_(N-1)
    hops = jnp.where(reachable & (walk[:-1] != t), walk[1:], NO_NODE)
    return hops, (hops >= 0).sum().astype(jnp.int32)


def shortest_path_serial(g: GraphMemory, target: jax.Array) -> tuple[jax.Array, jax.Array]:
    """`shortest_path` by N - 1 serial steps of a scan (the benchmarks' baseline)."""
    n = g.valid.shape[0]
    target = jnp.asarray(target, jnp.int32)
    t = jnp.clip(target, 0, n - 1)
    w = edge_weights(g)
    reachable = (target >= 1) & jnp.isfinite(g.dist[g.cur, t])

    def hop(u, _):
        cost = jnp.where(g.adj[u] & (g.visited | (jnp.arange(n) == t)), w[u] + g.dist[:, t], jnp.inf)
        v = jnp.argmin(cost).astype(jnp.int32)
        done = ~reachable | (u == t)
        return jnp.where(done, u, v), jnp.where(done, NO_NODE, v)

    _, hops = jax.lax.scan(hop, g.cur, None, length=n - 1)
    return hops, (hops >= 0).sum().astype(jnp.int32)
