"""Kernel counts and times of the training step's serial pieces, old code path beside the new one in one run:
`python -m experiments.bench_kernels [--config paper] [--batch 12] [--poses 15] [--graphs 12] [--repeats 3]
[--what matching,graph] [--matching-variants ...] [--out bench_kernels.json]`.

matching  Hungarian matching of the detection loss at the config's padded sizes: cost (num_object_queries,
          max_target_objects) per pose, batch x poses poses with random numbers of valid ground-truth boxes.
          Variants (method/layout): dijkstra/scan (the old path: the while-loop solver once per planning step
          over the batch, steps in a lax.scan), closure/scan (the new solver in the same layout), closure/batched
          (the new solver over every pose at once, `masked_assignment_batched`), dijkstra/batched. Every variant's
          optimum is checked against scipy's `linear_sum_assignment` (float64, on the host) problem by problem:
          `max_rel_optimum_diff` and `wrong_problems` (relative gap > 1e-5) per row; a wrong variant is reported,
          not fatal (on an H100 the dijkstra solver got 12 of 180 problems wrong, 2026-12-22, while closure, the
          training default, was exact on all).
graph     graph memory at graph_max_nodes slots, `graphs` random graphs (vmapped): all-pairs distances by
          Floyd-Warshall (old) and min-plus squaring (new); hop lists by the serial scan (old) and pointer
          doubling (new), to a random target per graph. Results are checked to agree.

Each row: compile time (trace + lower + XLA) apart from the call time (mean of `repeats` calls after one warm-up),
and from `compiled.as_text()` the kernel-like instructions, the kernels one call launches (`expanded`: loop
bodies times their trip counts; a lower bound where a loop's trip count depends on the data), and the while
loops (data-dependent ones: a host round trip per iteration on a GPU); see `experiments.hlo_stats`. The table
ends with old / new ratios; the JSON holds every figure.
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import jax
import jax.numpy as jnp
import numpy as np

from .configs import add_config_arguments
from .hlo_stats import hlo_stats

MATCHING_VARIANTS = ("dijkstra/scan", "closure/scan", "closure/batched", "dijkstra/batched")


def kernel_counts(text: str) -> dict:
    """The row's program fields from `hlo_stats` with data-dependent loops run zero times: kernels (kernel-like
    instructions in the text), expanded (kernels one call launches outside data-dependent loops), while_loops,
    data_dependent_loops and data_dependent_iteration_kernels (per such loop: kernels of one iteration)."""
    s = hlo_stats(text, unknown_trips=0)
    return {"kernels": s.instructions, "expanded": s.kernels, "while_loops": s.while_loops,
            "data_dependent_loops": s.unknown_trip_counts,
            "data_dependent_iteration_kernels": [int(k) for k in s.loop_iteration_kernels], "hlo_flops": s.flops}


def _measure(name: str, fn, args: tuple, repeats: int) -> tuple[dict, object]:
    """Compile `fn` at `args` (timed apart), count its kernels, time `repeats` calls -> (row, output)."""
    from .bench import _timed
    from .compile_timing import compile_timed
    compiled, times = compile_timed(jax.jit(fn), args)
    first, call, out = _timed(compiled, *args, repeats=max(repeats, 1))
    row = {"name": name, "compile_s": times["compile_s"], "xla_compile_s": times["xla_compile_s"],
           "first_call_s": first, "call_s": call, **kernel_counts(compiled.as_text())}
    print(json.dumps(row), flush=True)
    return row, out


# ------------------------------------------------------------------------------------------ matching
def matching_inputs(n_queries: int, n_gt: int, batch: int, poses: int, seed: int = 0):
    """Costs (poses, batch, n_queries, n_gt) float32 (detection-like: positive, spread), query mask (all valid),
    GT mask with a random number (0..n_gt) of valid boxes per pose, first ones valid."""
    rng = np.random.default_rng(seed)
    cost = rng.gamma(2.0, 1.0, (poses, batch, n_queries, n_gt)).astype(np.float32)
    counts = rng.integers(0, n_gt + 1, (poses, batch))
    gt_mask = np.arange(n_gt) < counts[..., None]
    return jnp.asarray(cost), jnp.ones((poses, batch, n_queries), bool), jnp.asarray(gt_mask)


def matching_program(variant: str):
    """(cost (T, B, n, m), row_mask (T, B, n), col_mask (T, B, m)) -> assignments (T, B, n) for a variant."""
    from p3nav_jax.matching import masked_assignment_batched
    method, layout = variant.split("/")
    solve = lambda c, r, k: masked_assignment_batched(c, r, k, method)
    if layout == "batched":
        def run(cost, rm, cm):
            t, b = cost.shape[:2]
            flat = lambda x: x.reshape((t * b,) + x.shape[2:])
            return solve(flat(cost), flat(rm), flat(cm)).reshape(rm.shape)
        return run
    return lambda cost, rm, cm: jax.lax.scan(lambda _, x: (None, solve(*x)), None, (cost, rm, cm))[1]


def matched_total(cost: np.ndarray, assign: np.ndarray) -> np.ndarray:
    """Per problem, the summed cost of the matched pairs (float64)."""
    cost, assign = np.asarray(cost, np.float64), np.asarray(assign)
    picked = np.take_along_axis(cost, np.maximum(assign, 0)[..., None], -1)[..., 0]
    return np.where(assign >= 0, picked, 0.0).sum(-1)


def dijkstra_loop_runs(args, layout: str) -> dict:
    """Iterations the old solver's two data-dependent loops (Dijkstra, augmentation) run in one call of a layout:
    a vmapped while loop runs until its slowest problem is done, so per entering row the maximum over the poses
    solved together (the batch of a planning step for 'scan', every pose for 'batched'), summed over rows (and
    steps). host_syncs: loop conditions read back, one per iteration plus the final one per loop run."""
    from p3nav_jax.matching import dijkstra_iterations
    steps = np.asarray(jax.jit(jax.vmap(jax.vmap(dijkstra_iterations)))(*args))       # (T, B, k, 2)
    per_run = steps.max(1) if layout == "scan" else steps.max((0, 1))[None]          # (runs, k, 2)
    iters = per_run.sum((0, 1))
    return {"dijkstra_iterations": int(iters[0]), "augment_iterations": int(iters[1]),
            "host_syncs": int(iters.sum() + 2 * per_run.shape[0] * per_run.shape[1])}


def estimated_launches(row: dict) -> int | None:
    """Kernels launched by one call: the known-trip part plus each data-dependent loop's kernels per iteration
    times its iterations (the Dijkstra step, the larger body, runs at least as often as the augmentation step)."""
    per_iter = sorted(row["data_dependent_iteration_kernels"], reverse=True)
    if not per_iter:
        return row["expanded"]
    if len(per_iter) != 2 or "dijkstra_iterations" not in row:
        return None
    return row["expanded"] + per_iter[0] * row["dijkstra_iterations"] + per_iter[1] * row["augment_iterations"]


def scipy_optima(cost, col_mask) -> np.ndarray:
    """(T, B) float64 optimum of each problem among its valid ground-truth columns (scipy, the reference)."""
    from scipy.optimize import linear_sum_assignment
    c, k = np.asarray(cost, np.float64), np.asarray(col_mask).sum(-1)
    out = np.zeros(c.shape[:2])
    for t, b in np.ndindex(*out.shape):
        if k[t, b]:
            r, cc = linear_sum_assignment(c[t, b, :, :k[t, b]])
            out[t, b] = c[t, b][r, cc].sum()
    return out


def bench_matching(cfg, batch: int, poses: int, repeats: int, variants) -> dict:
    n, m = cfg.model.num_object_queries, cfg.data.max_target_objects
    args = matching_inputs(n, m, batch, poses)
    ref = scipy_optima(args[0], args[2])
    rows = []
    for v in variants:
        row, out = _measure(v, matching_program(v), args, repeats)
        method, layout = v.split("/")
        if method == "dijkstra":
            row.update(dijkstra_loop_runs(args, layout))
        row["launched"] = estimated_launches(row)
        gap = np.abs(matched_total(args[0], out) - ref) / np.maximum(np.abs(ref), 1.0)
        row["max_rel_optimum_diff"] = float(gap.max())
        row["wrong_problems"] = int((gap > 1e-5).sum())
        if row["wrong_problems"]:
            print(f"matching {v}: {row['wrong_problems']} of {gap.size} problems off scipy's optimum "
                  f"(up to {row['max_rel_optimum_diff']:.3g} relative)", flush=True)
        rows.append(row)
    return {"shape": [n, m], "batch": batch, "poses": poses, "rows": rows}


# ---------------------------------------------------------------------------------------------- graph
def random_graphs(mcfg, graphs: int, seed: int = 0):
    """A batch of random GraphMemory states: 60% of the slots occupied, two thirds of those visited, edges to
    ~4 random other occupied slots each; a random occupied target per graph."""
    from p3nav_jax import graph_memory as gm
    rng = np.random.default_rng(seed)
    n_nodes = mcfg.graph_max_nodes
    valid = rng.random((graphs, n_nodes)) < 0.6
    valid[:, :2] = True                                           # STOP and a current node
    visited = valid & (rng.random((graphs, n_nodes)) < 0.67)
    visited[:, 0], visited[:, 1] = False, True
    adj = (rng.random((graphs, n_nodes, n_nodes)) < 4.0 / n_nodes) & valid[:, :, None] & valid[:, None, :]
    adj = np.triu(adj, 1)
    adj = adj | adj.transpose(0, 2, 1)
    adj[:, 0, :] = adj[:, :, 0] = False
    g = gm.init_graphs(mcfg, graphs, 1)
    g = g._replace(pos=jnp.asarray(rng.uniform(-10, 10, (graphs, n_nodes, 2)), jnp.float32), valid=jnp.asarray(valid),
                   visited=jnp.asarray(visited), adj=jnp.asarray(adj), cur=jnp.ones((graphs,), jnp.int32))
    target = np.array([rng.choice(np.flatnonzero(v[1:]) + 1) for v in valid], np.int32)
    return g, jnp.asarray(target)


def bench_graph(cfg, graphs: int, repeats: int) -> dict:
    from p3nav_jax import graph_memory as gm
    g, target = random_graphs(cfg.model, graphs)
    w, via = jax.vmap(gm.edge_weights)(g), jax.vmap(gm.visited_nodes)(g)
    rows = []
    old, d_old = _measure("apsp/floyd_warshall", jax.vmap(gm.floyd_warshall), (w, via), repeats)
    new, d_new = _measure("apsp/min_plus", jax.vmap(gm.all_pairs_shortest), (w, via), repeats)
    close = np.isclose(np.asarray(d_old), np.asarray(d_new), rtol=1e-5) | (np.isinf(d_old) & np.isinf(d_new))
    if not close.all():
        raise AssertionError("min-plus distances disagree with Floyd-Warshall")
    rows += [old, new]
    g = g._replace(dist=d_new)
    old, (h_old, _) = _measure("path/serial", jax.vmap(gm.shortest_path_serial), (g, target), repeats)
    new, (h_new, _) = _measure("path/doubling", jax.vmap(gm.shortest_path), (g, target), repeats)
    if not np.array_equal(np.asarray(h_old), np.asarray(h_new)):
        raise AssertionError("doubling hop lists differ from the serial scan's")
    rows += [old, new]
    for r in rows:
        r["launched"] = estimated_launches(r)
    return {"nodes": cfg.model.graph_max_nodes, "graphs": graphs, "rows": rows,
            "mean_hops": float((np.asarray(h_new) >= 0).sum(-1).mean())}


# ----------------------------------------------------------------------------------------------- table
def format_table(results: dict) -> str:
    head = (f"{'part':<9} {'variant':<20} {'compile s':>9} {'call ms':>9} {'kernels':>8} {'launched':>9} "
            f"{'while':>5} {'data-dep':>8} {'host syncs':>10} {'wrong':>5}")
    lines = [head, "-" * len(head)]
    for part, res in results.items():
        for r in res["rows"]:
            lines.append(f"{part:<9} {r['name']:<20} {r['compile_s']:>9.2f} {1e3 * r['call_s']:>9.3f} "
                         f"{r['kernels']:>8} {_fmt(r['launched']):>9} {r['while_loops']:>5} "
                         f"{r['data_dependent_loops']:>8} {r.get('host_syncs', 0):>10} {_fmt(r.get('wrong_problems')):>5}")
    lines.append("kernels: in the program text; launched: per call (loop bodies times trip counts, data-dependent "
                 "loops times the iterations they ran); host syncs: loop conditions read back per call; wrong: "
                 "matching problems off scipy's optimum")
    for part, res in results.items():
        for old, new in _pairs(part, [r["name"] for r in res["rows"]]):
            ro, rn = (next(r for r in res["rows"] if r["name"] == x) for x in (old, new))
            launched = (f"x{ro['launched'] / rn['launched']:.1f}" if ro["launched"] and rn["launched"] else "n/a")
            lines.append(f"{part}: {old} / {new}: call x{ro['call_s'] / rn['call_s']:.2f}, "
                         f"compile x{ro['compile_s'] / rn['compile_s']:.2f}, kernels launched {launched}")
    return "\n".join(lines)


def _fmt(x) -> str:
    return "?" if x is None else str(x)


def _pairs(part: str, names: list[str]) -> list[tuple[str, str]]:
    """(old, new) rows to compare: the first matching variant against each other; graph rows pairwise."""
    if part == "matching":
        return [(names[0], x) for x in names[1:]]
    return [(names[k], names[k + 1]) for k in range(0, len(names) - 1, 2)]


def main(argv=None) -> dict:
    from .configs import get_config
    ap = argparse.ArgumentParser(prog="python -m experiments.bench_kernels", description=__doc__.split("\n")[0])
    add_config_arguments(ap, default="paper")
    ap.add_argument("--batch", type=int, default=None, help="matching: episodes (default train.pretrain_batch)")
    ap.add_argument("--poses", type=int, default=None, help="matching: poses per episode (train.pretrain_max_steps)")
    ap.add_argument("--graphs", type=int, default=None, help="graph: graphs in the batch (train.pretrain_batch)")
    ap.add_argument("--repeats", type=int, default=3, help="timed calls after the first (at least 1)")
    ap.add_argument("--what", default="matching,graph", help="comma-separated parts: matching, graph")
    ap.add_argument("--matching-variants", default=",".join(MATCHING_VARIANTS),
                    help=f"comma-separated, the first is the baseline; from {', '.join(MATCHING_VARIANTS)}")
    ap.add_argument("--out", default=None, help="write the JSON here")
    args = ap.parse_args(argv)
    parts = [p for p in args.what.split(",") if p]
    if not parts or any(p not in ("matching", "graph") for p in parts):
        raise ValueError(f"--what: expected a comma-separated list of matching, graph; got {args.what!r}")
    variants = [v for v in args.matching_variants.split(",") if v]
    if not variants or any(v not in MATCHING_VARIANTS for v in variants):
        raise ValueError(f"--matching-variants: expected a comma-separated list from {list(MATCHING_VARIANTS)}, "
                         f"got {args.matching_variants!r}")
    for name in ("batch", "poses", "graphs", "repeats"):
        v = getattr(args, name)
        if v is not None and v < 1:
            raise ValueError(f"--{name}: expected a positive integer, got {v}")
    cfg = get_config(args.config, args.set)
    batch = args.batch or cfg.train.pretrain_batch
    results = {}
    if "matching" in parts:
        results["matching"] = bench_matching(cfg, batch, args.poses or cfg.train.pretrain_max_steps, args.repeats,
                                             variants)
    if "graph" in parts:
        results["graph"] = bench_graph(cfg, args.graphs or cfg.train.pretrain_batch, args.repeats)
    print(format_table(results))
    out = {"benchmark": "kernels", "config": args.config, "overrides": args.set,
           "device": f"{jax.devices()[0].platform}:{getattr(jax.devices()[0], 'device_kind', '')}", **results}
    if args.out:
        tmp = f"{args.out}.tmp"
        with open(tmp, "w") as f:
            json.dump(out, f, indent=1)
        os.replace(tmp, args.out)
        print(f"wrote {args.out}")
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
