"""What a compiled XLA program executes, read from its optimised HLO text (`Compiled.as_text()`), loops counted by
their trip counts: matmul / convolution FLOPs and launched kernels per call.

XLA's own `cost_analysis()` visits a while loop's body once, so for a training step whose work sits in a
`lax.scan` over planning steps it under-counts by about the trip count. Here every computation that runs as
control flow (the entry, while bodies and conditions, conditional branches, calls) is weighted by how often it
runs: a while body by its `known_trip_count` (XLA records it for loops with a static bound, as `lax.scan` and
`fori_loop` with static bounds lower to; a loop without one, a data-dependent loop, runs `unknown_trips` times
(default 1), is reported in `unknown_trip_counts`, and its kernels per iteration (body and condition, nested
loops expanded) in `loop_iteration_kernels`, for a caller that knows the iterations), its condition by trip
count + 1, a conditional by its most expensive branch (only one
runs; `lax.switch` over the auxiliary tasks is an upper bound then).

FLOPs: 2 * (output elements) * (contracted elements) for `dot` and `convolution` ops, wherever they sit (fused
or not), and for the GPU's library calls (cuBLAS GEMMs from their dot dimension numbers, cuDNN convolutions from
their dim labels). Element-wise work is not counted, so this is the matmul FLOPs an MFU figure compares with the
tensor cores' peak. Kernels: every instruction of a control-flow computation except the ones that launch nothing
(parameters, constants, tuples and their elements, bitcasts, control flow itself); a fusion or a library call is
one kernel.
"""
from __future__ import annotations

import json
import math
import re
from typing import NamedTuple

__all__ = ["HloStats", "hlo_stats", "compiled_stats"]

_NO_KERNEL = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "while", "conditional", "call",
              "after-all", "partition-id", "replica-id", "opt-barrier", "add-dependency", "domain", "copy-done",
              "all-reduce-done", "all-gather-done", "collective-permute-done", "async-done", "send-done", "recv-done"}
_HEADER = re.compile(r"^(ENTRY\s+)?%?([\w.\-]+)\s*\((.*)\)\s*->.*\{\s*$")
_INSTR = re.compile(r"^\s*(?:ROOT\s+)?%([\w.\-]+)\s*=\s*(.*)$")
_OP = re.compile(r"(?:^|[\s)\]}])([a-z][a-z0-9\-_]*)\(")
_SHAPE = re.compile(r"^[a-z0-9]+\[([0-9,]*)\]")


class HloStats(NamedTuple):
    flops: float                 # matmul + convolution FLOPs per call, loops weighted by trip counts
    kernels: float               # launched kernels per call, the same weighting
    while_loops: int             # while instructions in the program
    unknown_trip_counts: int     # of them, without a known trip count (counted `unknown_trips` times)
    instructions: int            # kernel-launching instructions in the program text, each counted once
    loop_iteration_kernels: tuple  # per loop without a known trip count: kernels of one iteration


class _Instr(NamedTuple):
    name: str
    shape: str                   # the result type text
    op: str
    operands: list
    attrs: str


def _split_top(s: str) -> list[str]:
    """Comma-split at bracket depth 0."""
    out, depth, cur = [], 0, []
    for ch in s:
        if ch in "([{":
            depth += 1
        elif ch in ")]}":
            depth -= 1
        if ch == "," and depth == 0:
            out.append("".join(cur).strip())
            cur = []
        else:
            cur.append(ch)
    if cur:
        out.append("".join(cur).strip())
    return out


def _parse_instr(rest: str, name: str) -> _Instr | None:
    m = _OP.search(rest)
    if m is None:
        return None
    shape, op = rest[:m.start(1)].strip(), m.group(1)
    depth, i = 0, m.end(1)
    for j in range(i, len(rest)):              # the operand list's closing parenthesis
        depth += {"(": 1, ")": -1}.get(rest[j], 0)
        if depth == 0:
            break
    operands = [o.split()[-1].lstrip("%") for o in _split_top(rest[i + 1:j]) if o]
    return _Instr(name, shape, op, operands, rest[j + 1:])


def _parse(text: str) -> tuple[dict, str]:
    """-> ({computation: [instructions]}, entry name), with each computation's parameter shapes as instructions."""
    comps, entry, cur = {}, None, None
    for line in text.splitlines():
        h = _HEADER.match(line)
        if h and cur is None:
            cur = h.group(2)
            comps[cur] = []
            if h.group(1):
                entry = cur
            continue
        if cur is None:
            continue
        if line.strip() == "}":
            cur = None
            continue
        m = _INSTR.match(line)
        if m:
            ins = _parse_instr(m.group(2), m.group(1))
            if ins is not None:
                comps[cur].append(ins)
    if entry is None:
        raise ValueError("HLO text without an ENTRY computation")
    return comps, entry


def _dims(shape: str) -> list[int]:
    m = _SHAPE.match(shape.strip().lstrip("("))
    return [int(d) for d in m.group(1).split(",") if d] if m else []


def _attr(attrs: str, key: str) -> str | None:
    m = re.search(rf"{key}=(\{{[^}}]*\}}|[^,\s]+)", attrs)
    return m.group(1) if m else None


def _called(attrs: str, key: str) -> list[str]:
    v = _attr(attrs, key)
    return [] if v is None else [c.strip().lstrip("%") for c in v.strip("{}").split(",") if c.strip()]


def _int_list(v: str | None) -> list[int]:
    return [] if not v else [int(x) for x in re.findall(r"\d+", v)]


def _dot_flops(out: list[int], lhs: list[int], contracting: list[int]) -> float:
    return 2.0 * math.prod(out) * math.prod(lhs[d] for d in contracting)


def _conv_flops(fwd_out: list[int], kernel: list[int], labels: str) -> float:
    """2 * forward output elements * kernel elements per output feature (dim_labels 'b01f_01io->b01f'; a grouped
    kernel's i dimension holds the in-features of one group already)."""
    kernel_labels = labels.split("_")[1].split("->")[0]
    return 2.0 * math.prod(fwd_out) * (math.prod(kernel) // max(kernel[kernel_labels.index("o")], 1))


def _backend(attrs: str) -> dict:
    m = re.search(r"backend_config=(\{.*\})", attrs)
    if not m:
        return {}
    text, depth = m.group(1), 0
    for j, ch in enumerate(text):     # the JSON object alone (attributes may follow)
        depth += {"{": 1, "}": -1}.get(ch, 0)
        if depth == 0:
            try:
                return json.loads(text[:j + 1])
            except ValueError:
                return {}
    return {}


def _instr_flops(ins: _Instr, shapes: dict) -> float:
    if ins.op == "dot":
        return _dot_flops(_dims(ins.shape), shapes.get(ins.operands[0], []),
                          _int_list(_attr(ins.attrs, "lhs_contracting_dims")))
    if ins.op == "convolution":
        return _conv_flops(_dims(ins.shape), shapes.get(ins.operands[1], []),
                           _attr(ins.attrs, "dim_labels") or "b01f_01io->b01f")
    if ins.op != "custom-call":
        return 0.0
    target = _attr(ins.attrs, "custom_call_target") or ""
    if "gemm" in target or "matmul" in target:
        dn = _backend(ins.attrs).get("gemm_backend_config", {}).get("dot_dimension_numbers", {})
        lhs = shapes.get(ins.operands[0], [])
        return _dot_flops(_dims(ins.shape), lhs, [int(d) for d in dn.get("lhs_contracting_dimensions", [])])
    if "conv" in target:
        labels = _attr(ins.attrs, "dim_labels") or "b01f_01io->b01f"
        a, b, out = shapes.get(ins.operands[0], []), shapes.get(ins.operands[1], []), _dims(ins.shape)
        if "BackwardFilter" in target:
            return _conv_flops(b, out, labels)
        if "BackwardInput" in target:
            return _conv_flops(a, b, labels)
        return _conv_flops(out, b, labels)
    return 0.0


def hlo_stats(text: str, unknown_trips: int = 1) -> HloStats:
    """HloStats of an optimised HLO module's text (module docstring); unknown_trips: the iterations assumed for
    loops without a known trip count (0 gives the part of the program whose launches the text fixes)."""
    comps, entry = _parse(text)
    shapes = {c: {i.name: _dims(i.shape) for i in ins} for c, ins in comps.items()}
    tally = {"loops": 0, "unknown": 0, "instructions": 0, "per_iteration": []}
    memo: dict = {}

    def fused_flops(comp: str) -> float:
        """FLOPs of a computation run as one kernel (a fusion's body), nested calls included."""
        total = 0.0
        for ins in comps.get(comp, []):
            total += _instr_flops(ins, shapes[comp])
            for c in _called(ins.attrs, "calls"):
                total += fused_flops(c)
        return total

    def run(comp: str) -> tuple[float, float]:
        """(flops, kernels) of one execution of a control-flow computation."""
        if comp in memo:
            return memo[comp]
        flops = kernels = 0.0
        for ins in comps.get(comp, []):
            if ins.op == "while":
                tally["loops"] += 1
                trip = _backend(ins.attrs).get("known_trip_count", {}).get("n")
                n = int(trip) if trip is not None else unknown_trips
                bf, bk = run(_called(ins.attrs, "body")[0])
                cf, ck = run(_called(ins.attrs, "condition")[0])
                if trip is None:
                    tally["unknown"] += 1
                    tally["per_iteration"].append(bk + ck)
                flops += n * bf + (n + 1) * cf
                kernels += n * bk + (n + 1) * ck
            elif ins.op == "conditional":
                branches = (_called(ins.attrs, "branch_computations")
                            or _called(ins.attrs, "true_computation") + _called(ins.attrs, "false_computation"))
                costs = [run(b) for b in branches] or [(0.0, 0.0)]
                flops += max(c[0] for c in costs)
                kernels += max(c[1] for c in costs)
            elif ins.op == "call":
                for c in _called(ins.attrs, "to_apply"):
                    cf, ck = run(c)
                    flops, kernels = flops + cf, kernels + ck
            else:
                flops += _instr_flops(ins, shapes[comp])
                for c in _called(ins.attrs, "calls"):
                    flops += fused_flops(c)
                kernels += ins.op not in _NO_KERNEL
                tally["instructions"] += ins.op not in _NO_KERNEL
        memo[comp] = (flops, kernels)
        return memo[comp]

    flops, kernels = run(entry)
    return HloStats(flops=flops, kernels=kernels, while_loops=tally["loops"], unknown_trip_counts=tally["unknown"],
                    instructions=tally["instructions"], loop_iteration_kernels=tuple(tally["per_iteration"]))


def compiled_stats(compiled) -> dict:
    """hlo_stats of a `jax.stages.Compiled` plus XLA's own cost analysis FLOPs (loop bodies once) and its
    memory analysis (bytes), as a dict for the benchmarks' JSON."""
    s = hlo_stats(compiled.as_text())
    out = {"hlo_flops": s.flops, "kernels": s.kernels, "while_loops": s.while_loops,
           "unknown_trip_counts": s.unknown_trip_counts}
    try:
        cost = compiled.cost_analysis()
        cost = cost[0] if isinstance(cost, (list, tuple)) else cost
        out["xla_flops_bodies_once"] = float(cost.get("flops", float("nan")))
    except Exception:          # a backend without cost analysis: the HLO count stands alone
        out["xla_flops_bodies_once"] = float("nan")
    try:
        mem = compiled.memory_analysis()
        out.update({f"mem_{k}": int(getattr(mem, f"{k}_size_in_bytes")) for k in ("argument", "output", "temp",
                                                                              "alias", "generated_code")})
    except Exception:
        pass
    return out
