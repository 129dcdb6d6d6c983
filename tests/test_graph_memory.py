"""Graph memory: merge / localisation / overflow rules against a plain-Python float64 reference on random
candidate streams, Floyd-Warshall and hop lists against scipy.sparse.csgraph."""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import assume, given, settings, strategies as st
from scipy.sparse.csgraph import shortest_path as sp_shortest_path

from experiments.configs import get_config
from p3nav_jax import graph_memory as gm

N_NODES, P, E = 10, 5, 3


def _cfg(overflow: str):
    return dataclasses.replace(get_config("tiny").model, graph_max_nodes=N_NODES, graph_overflow=overflow)


@pytest.fixture(scope="module")
def steppers():
    """Jitted graph_step per overflow policy (compiled once for the module)."""
    out = {}
    for policy in ("replace", "drop"):
        cfg = _cfg(policy)
        out[policy] = (cfg, jax.jit(lambda g, p, e, c, m, ce, cfg=cfg: gm.graph_step(g, p, e, c, m, ce, cfg)))
    return out


# --------------------------------------------------------------------------------------- reference
class RefGraph:
    """Plain-Python float64 transcription of the rules in the graph_memory docstring."""

    def __init__(self, n, radius, overflow):
        self.n, self.r, self.overflow = n, radius, overflow
        self.pos = [np.zeros(2) for _ in range(n)]
        self.emb = [np.zeros(E) for _ in range(n)]
        self.count = [0] * n
        self.valid = [i == 0 for i in range(n)]
        self.visited = [False] * n
        self.step = [0] * n
        self.edges: set[frozenset] = set()
        self.cur, self.target, self.t, self.dropped = 0, -1, 0, 0

    def ghosts(self):
        return [i for i in range(1, self.n) if self.valid[i] and not self.visited[i]]

    def visits(self):
        return [i for i in range(1, self.n) if self.valid[i] and self.visited[i]]

    def nearest(self, nodes, x):
        if not nodes:
            return None, math.inf
        d, i = min((float(np.linalg.norm(self.pos[i] - x)), i) for i in nodes)
        return i, d

    def has_edges(self, i):
        return any(i in e for e in self.edges)

    def add_edge(self, i, j):
        if i != j and i >= 1 and j >= 1:
            self.edges.add(frozenset((i, j)))

    def clear(self, i):
        self.pos[i], self.emb[i] = np.zeros(2), np.zeros(E)
        self.count[i], self.valid[i], self.visited[i], self.step[i] = 0, False, False, 0
        self.edges = {e for e in self.edges if i not in e}

    def allocate(self, agent_pos, protect, may_evict):
        free = [i for i in range(1, self.n) if not self.valid[i]]
        if free:
            return free[0]
        victims = [i for i in self.ghosts() if i not in protect]
        if may_evict and victims:
            v = max(victims, key=lambda i: (float(np.linalg.norm(self.pos[i] - agent_pos)), -i))
            self.clear(v)
            return v
        return None

    def localize(self, pose, emb):
        prev = self.cur
        link, move = True, True
        if self.target >= 1 and self.target in self.ghosts():
            node = self.target
            link = not self.has_edges(node)
        else:
            v, dv = self.nearest(self.visits(), pose)
            g, dg = self.nearest(self.ghosts(), pose)
            if dv < self.r:
                node, move = v, False
            elif dg < self.r:
                node = g
            else:
                node = self.allocate(pose, set(), True)
                if node is None:
                    node, move = self.nearest(self.visits(), pose)[0], False
        if move:
            self.pos[node] = np.array(pose, float)
        self.emb[node], self.count[node] = np.array(emb, float), 1
        self.valid[node], self.visited[node], self.step[node] = True, True, self.t + 1
        if link and prev >= 1:
            self.add_edge(prev, node)
        self.cur, self.target, self.t = node, -1, self.t + 1

    def add_candidates(self, cands, mask, embs):
        agent_pos = self.pos[self.cur].copy()
        protect, nodes = {self.cur}, []
        for x, ok, e in zip(cands, mask, embs):
            if not ok:
                nodes.append(-1)
                continue
            v, dv = self.nearest(self.visits(), x)
            g, dg = self.nearest(self.ghosts(), x)
            if dv < self.r:
                node = v
            elif dg < self.r:
                node, c = g, self.count[g]
                self.pos[g] = (self.pos[g] * c + x) / (c + 1)
                self.emb[g] = (self.emb[g] * c + e) / (c + 1)
                self.count[g] = c + 1
            else:
                node = self.allocate(agent_pos, protect, self.overflow == "replace")
                if node is None:
                    self.dropped += 1
                    nodes.append(-1)
                    continue
                self.pos[node], self.emb[node], self.count[node] = np.array(x, float), np.array(e, float), 1
                self.valid[node], self.visited[node], self.step[node] = True, False, 0
            self.add_edge(self.cur, node)
            protect.add(node)
            nodes.append(node)
        return nodes

    def dist(self):
        return route_lengths(np.stack(self.pos), self.edges, np.asarray(self.visited))


def route_lengths(pos, edges, visited):
    """Shortest path lengths whose intermediate nodes are visited, by scipy Dijkstra on a directed graph per
    source in which only visited nodes (and the source) have outgoing edges."""
    n = len(pos)
    w = np.zeros((n, n))
    for e in edges:
        i, j = tuple(e)
        w[i, j] = w[j, i] = max(np.linalg.norm(pos[i] - pos[j]), 1e-12)
    return restricted_apsp(w, visited)


def restricted_apsp(w, via):
    """All-pairs shortest paths of the undirected weights w (0 = no edge) through `via` nodes only (scipy)."""
    n = w.shape[0]
    out = np.empty((n, n))
    for s in range(n):
        keep = np.asarray(via, bool).copy()
        keep[s] = True
        out[s] = sp_shortest_path(w * keep[:, None], directed=True, indices=s)
    return out


def _compare(g: gm.GraphMemory, ref: RefGraph):
    np.testing.assert_array_equal(np.asarray(g.valid), ref.valid)
    np.testing.assert_array_equal(np.asarray(g.visited), ref.visited)
    np.testing.assert_array_equal(np.asarray(g.count), ref.count)
    np.testing.assert_array_equal(np.asarray(g.step), ref.step)
    np.testing.assert_allclose(np.asarray(g.pos), np.stack(ref.pos), atol=1e-4)
    np.testing.assert_allclose(np.asarray(g.emb), np.stack(ref.emb), atol=1e-4)
    adj = np.zeros((ref.n, ref.n), bool)
    for e in ref.edges:
        i, j = tuple(e)
        adj[i, j] = adj[j, i] = True
    np.testing.assert_array_equal(np.asarray(g.adj), adj)
    assert int(g.cur) == ref.cur and int(g.t) == ref.t and int(g.dropped) == ref.dropped
    d_ref = ref.dist()
    d_ref[0, 1:] = d_ref[1:, 0] = np.inf                       # STOP has no edges
    d_ref[~np.asarray(ref.valid), ~np.asarray(ref.valid)] = np.inf  # empty slots reach nothing, not even themselves
    np.testing.assert_allclose(np.asarray(g.dist), d_ref, rtol=1e-4, atol=1e-4)


def _stream(seed: int, n_steps: int):
    """Random steps: (pose, emb, candidates, mask, cand embs, how the target is chosen)."""
    rng = np.random.default_rng(seed)
    for _ in range(n_steps):
        yield (rng.uniform(-4, 4, 2), rng.normal(size=E), rng.uniform(-4, 4, (P, 2)), rng.random(P) < 0.8,
               rng.normal(size=(P, E)), rng.random(), rng.normal(scale=0.2, size=2), rng.random(P))


@settings(max_examples=12)
@given(seed=st.integers(0, 2 ** 31 - 1), policy=st.sampled_from(["replace", "drop"]))
def test_stream_matches_reference(steppers, seed, policy):
    cfg, step = steppers[policy]
    g = gm.graph_init(N_NODES, E)
    ref = RefGraph(N_NODES, cfg.graph_merge_radius, policy)
    visited_pos = {}
    for pose, emb, cands, mask, cembs, u, noise, snap in _stream(seed, 8):
        # Exercise every localisation and merge case: poses near existing nodes, candidates near nodes.
        existing = [i for i in range(1, N_NODES) if ref.valid[i]]
        if existing and u < 0.5:
            pose = ref.pos[existing[int(u * 1000) % len(existing)]] + noise
        for k in range(P):
            if existing and snap[k] < 0.4:
                cands[k] = ref.pos[existing[k % len(existing)]] + noise * (k + 1) / P
        g, nodes = step(g, jnp.asarray(pose, jnp.float32), jnp.asarray(emb, jnp.float32),
                        jnp.asarray(cands, jnp.float32), jnp.asarray(mask), jnp.asarray(cembs, jnp.float32))
        ref.localize(pose, emb)
        ref_nodes = ref.add_candidates(cands, mask, cembs)
        np.testing.assert_array_equal(np.asarray(nodes), ref_nodes)
        _compare(g, ref)
        # visited nodes are never evicted or moved
        for i, p in visited_pos.items():
            assert bool(g.visited[i]) and np.allclose(np.asarray(g.pos[i]), p)
        visited_pos.update({i: np.asarray(g.pos[i]) for i in range(1, N_NODES) if bool(g.visited[i])})
        # commit a target: a random allowed ghost, STOP, or nothing
        allowed = np.flatnonzero(np.asarray(gm.target_mask(g)))
        choice = int(allowed[int(u * 997) % len(allowed)]) if u > 0.2 else -1
        g, ref.target = gm.commit(g, choice), choice


def test_overflow_policies(steppers):
    """A full graph: 'replace' evicts the farthest unprotected ghost, 'drop' drops; visited survive."""
    for policy in ("replace", "drop"):
        cfg, step = steppers[policy]
        g = gm.graph_init(N_NODES, E)
        z = jnp.zeros(E)
        far = jnp.array([[3.0 * (k + 1), 0.0] for k in range(P)])
        g, n1 = step(g, jnp.zeros(2), z, far, jnp.ones(P, bool), jnp.zeros((P, E)))    # 1 visited + 5 ghosts
        near = jnp.array([[0.0, 1.0 + k] for k in range(P)])
        g, n2 = step(g, jnp.zeros(2) + 0.1, z, near, jnp.ones(P, bool), jnp.zeros((P, E)))
        # node 1 is revisited (0.1 m away); slots 7..9 are free for 3 of the 5 new ghosts
        assert int(g.cur) == 1 and int(g.visited.sum()) == 1
        if policy == "drop":
            assert list(np.asarray(n2)) == [7, 8, 9, -1, -1] and int(g.dropped) == 2
        else:   # the two farthest ghosts of the first step (x = 15, 12) are replaced
            assert list(np.asarray(n2)) == [7, 8, 9, 6, 5] and int(g.dropped) == 0
            assert np.allclose(np.asarray(g.pos[6]), [0.0, 4.0]) and np.allclose(np.asarray(g.pos[5]), [0.0, 5.0])
        assert bool(g.visited[1]) and np.allclose(np.asarray(g.pos[1]), 0.0)


def test_target_ghost_becomes_visited(steppers):
    cfg, step = steppers["replace"]
    g = gm.graph_init(N_NODES, E)
    cands = jnp.array([[2.0, 0.0], [0.0, 2.0], [-2.0, 0.0], [0.0, -2.0], [9.0, 9.0]])
    mask = jnp.array([True, True, True, True, False])
    g, nodes = step(g, jnp.zeros(2), jnp.ones(E), cands, mask, jnp.zeros((P, E)))
    assert list(np.asarray(nodes)) == [2, 3, 4, 5, -1]
    g = gm.commit(g, 3)
    g, _ = step(g, jnp.array([0.3, 1.2]), 2 * jnp.ones(E), cands, jnp.zeros(P, bool), jnp.zeros((P, E)))
    # reached the ghost only approximately (0.8 m off): it still becomes the visited node, at the actual pose
    assert int(g.cur) == 3 and bool(g.visited[3]) and int(g.step[3]) == 2
    np.testing.assert_allclose(np.asarray(g.pos[3]), [0.3, 1.2])
    np.testing.assert_allclose(float(g.dist[3, 2]), np.hypot(0.3, 1.2) + 2.0, rtol=1e-5)
    assert not bool(gm.target_mask(g)[3]) and bool(gm.target_mask(g)[0])


# ------------------------------------------------------------------------------------ shortest paths
# Both all-pairs forms in one compiled program (N = 9: 3 squarings, exactly the 8 edges of the longest path).
apsp_both = jax.jit(lambda w, via: (gm.all_pairs_shortest(w, via), gm.floyd_warshall(w, via)))


def _apsp_input(w, valid):
    """Undirected weights w (0 = no edge) -> graph_memory's form: inf = no edge, 0 / inf diagonal for occupied /
    empty slots."""
    inp = np.where(w > 0, w, np.inf)
    np.fill_diagonal(inp, np.where(valid, 0.0, np.inf))
    return jnp.asarray(inp, jnp.float32)


@settings(max_examples=20)
@given(seed=st.integers(0, 2 ** 31 - 1))
def test_all_pairs_shortest_matches_scipy(seed):
    rng = np.random.default_rng(seed)
    n = 9
    valid = rng.random(n) < 0.8                              # empty slots: no edges, inf even to themselves
    w = np.where(rng.random((n, n)) < 0.3, rng.uniform(0.1, 5.0, (n, n)), 0.0)
    w = np.triu(w, 1) * valid[:, None] * valid[None, :]
    w = w + w.T
    for via in (np.ones(n, bool), rng.random(n) < 0.5):
        want = restricted_apsp(w, via)
        want[~valid, ~valid] = np.inf
        new, old = apsp_both(_apsp_input(w, valid), jnp.asarray(via))
        np.testing.assert_allclose(np.asarray(new), want, rtol=1e-5)
        np.testing.assert_allclose(np.asarray(old), want, rtol=1e-5)


def test_all_pairs_shortest_longest_path():
    """A chain 0-1-...-8 (every node a way point): its end-to-end path has N - 1 = 8 edges, the 2^3 walk bound of
    3 squarings; one squaring fewer would leave d[0, 8] = inf."""
    n = 9
    w = np.zeros((n, n))
    w[np.arange(n - 1), np.arange(1, n)] = np.arange(1, n)
    w = w + w.T
    new, _ = apsp_both(_apsp_input(w, np.ones(n, bool)), jnp.ones(n, bool))
    np.testing.assert_allclose(np.asarray(new), sp_shortest_path(w, directed=False), rtol=1e-6)
    assert float(new[0, n - 1]) == sum(range(1, n))


def test_distances_and_paths_have_no_serial_loop():
    g = gm.graph_init(N_NODES, E)
    for fn in (lambda g: gm.update_distances(g).dist, lambda g: gm.shortest_path(g, jnp.int32(1))):
        text = str(jax.make_jaxpr(fn)(g))
        assert "while[" not in text and "scan[" not in text


@jax.jit
def paths_to_all(g):
    """Hop lists from the current node to every slot, by doubling and by the serial scan: ((N, N-1), (N,)) each."""
    targets = jnp.arange(N_NODES, dtype=jnp.int32)
    return (jax.vmap(gm.shortest_path, (None, 0))(g, targets), jax.vmap(gm.shortest_path_serial, (None, 0))(g, targets))


@settings(max_examples=10)
@given(seed=st.integers(0, 2 ** 31 - 1))
def test_hop_lists_follow_shortest_paths(steppers, seed):
    cfg, step = steppers["replace"]
    rng = np.random.default_rng(seed)
    g = gm.graph_init(N_NODES, E)
    for k in range(4):      # a walk that visits ghosts, so paths have several hops
        pose = np.asarray(g.pos[int(g.target)]) if k else rng.uniform(-3, 3, 2)
        cands = pose + rng.uniform(-3, 3, (P, 2))
        g, _ = step(g, jnp.asarray(pose, jnp.float32), jnp.zeros(E), jnp.asarray(cands, jnp.float32),
                    jnp.ones(P, bool), jnp.zeros((P, E)))
        allowed = np.flatnonzero(np.asarray(gm.target_mask(g))[1:]) + 1
        if not len(allowed):
            break
        g = gm.commit(g, int(rng.choice(allowed)))
    pos, adj, visited = np.asarray(g.pos, np.float64), np.asarray(g.adj), np.asarray(g.visited)
    ref = route_lengths(pos, {frozenset(e) for e in zip(*np.nonzero(adj))}, visited)
    assume(visited.sum() >= 3)                                 # routes with intermediate nodes exist
    cur = int(g.cur)
    (hops_all, n_all), serial = paths_to_all(g)
    # The doubling walk is the serial scan's walk, hop for hop (the same argmin per node).
    np.testing.assert_array_equal(np.asarray(hops_all), np.asarray(serial[0]))
    np.testing.assert_array_equal(np.asarray(n_all), np.asarray(serial[1]))
    for t in range(N_NODES):
        hops, n = np.asarray(hops_all[t]), int(n_all[t])
        assert (hops[n:] == -1).all() and (hops[:n] >= 1).all()
        if t == 0 or t == cur or not np.isfinite(ref[cur, t]) or not bool(g.valid[t]):
            assert n == 0
            continue
        route = [cur] + list(hops[:n])
        assert route[-1] == t and all(visited[v] for v in route[:-1])
        assert all(adj[a, b] for a, b in zip(route[:-1], route[1:]))
        length = sum(np.linalg.norm(pos[a] - pos[b]) for a, b in zip(route[:-1], route[1:]))
        np.testing.assert_allclose(length, ref[cur, t], rtol=1e-4)


def test_hop_list_ties_go_to_the_lower_index():
    """Two routes of equal length 2 from node 1 at (0, 0) to the ghost 4 at (1, 1), via visited 2 and 3: the first
    hop is the lower index, 2, whichever of the two lies on which side."""
    for p2, p3 in (([1.0, 0.0], [0.0, 1.0]), ([0.0, 1.0], [1.0, 0.0])):
        pos = jnp.zeros((N_NODES, 2)).at[1:5].set(jnp.array([[0.0, 0.0], p2, p3, [1.0, 1.0]]))
        adj = np.zeros((N_NODES, N_NODES), bool)
        for a, b in ((1, 2), (1, 3), (2, 4), (3, 4)):
            adj[a, b] = adj[b, a] = True
        idx = jnp.arange(N_NODES)
        g = gm.graph_init(N_NODES, E)._replace(pos=pos, valid=idx <= 4, visited=(idx >= 1) & (idx <= 3),
                                               adj=jnp.asarray(adj), cur=jnp.int32(1))
        g = jax.jit(gm.update_distances)(g)
        assert float(g.dist[1, 4]) == 2.0
        (hops, n), _ = paths_to_all(g)
        assert int(n[4]) == 2 and list(np.asarray(hops[4, :2])) == [2, 4]
