"""Kernel-like instructions and loops of a compiled XLA program, read from `compiled.as_text()`: how many kernels a
call launches, which a GPU pays for one by one (launch overhead) and, for loops whose trip count depends on the data,
with a host round trip per iteration (the loop condition is read back to decide on the next one).

Counted per computation reached from the entry through while loops (body and condition), conditionals and calls;
fused computations, reducers and comparators are part of their instruction, not counted apart. An instruction is
kernel-like unless it only names or regroups buffers (parameters, constants, tuples, bitcasts, ...) or is itself
control flow. `expanded` multiplies each loop body by its trip count where XLA knows it (`known_trip_count`);
a loop without one makes `expanded` a lower bound (`data_dependent_loops` > 0), and its kernels per iteration
(body and condition) are listed in `data_dependent_iteration_kernels`, for a caller that knows the iterations."""
from __future__ import annotations

import re

__all__ = ["hlo_kernel_counts"]

_NOT_KERNELS = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast", "while", "conditional", "call",
                "after-all", "opt-barrier", "partition-id", "replica-id", "domain", "add-dependency"}
_OP = re.compile(r"=\s*(?:\(.*?\)|\S+)\s+([a-z][a-z0-9\-]*)\(")
_TRIP = re.compile(r'"known_trip_count":\{"n":"(\d+)"\}')


def _computations(text: str) -> tuple[dict[str, list[str]], str]:
    """{computation name: instruction lines}, entry name."""
    comps, entry, cur = {}, None, None
    for line in text.splitlines():
        if line and not line[0].isspace() and line.rstrip().endswith("{"):
            head = line.split("(", 1)[0].split()
            cur = head[-1].lstrip("%")
            comps[cur] = []
            if head[0] == "ENTRY":
                entry = cur
        elif line.startswith("}"):
            cur = None
        elif cur is not None and "=" in line:
            comps[cur].append(line)
    if entry is None:
        raise ValueError("no ENTRY computation in the HLO text")
    return comps, entry


def _callees(line: str, op: str) -> list[tuple[str, int | None]]:
    """(computation, trip count: 1 for calls, the known count or None for loop bodies) called by one instruction."""
    if op == "while":
        trip = _TRIP.search(line)
        n = int(trip.group(1)) if trip else None
        body = re.search(r"body=%?([\w.\-]+)", line).group(1)
        cond = re.search(r"condition=%?([\w.\-]+)", line).group(1)
        return [(body, n), (cond, None if n is None else n + 1)]
    if op == "conditional":
        names = re.findall(r"(?:true_computation|false_computation)=%?([\w.\-]+)", line)
        branches = re.search(r"branch_computations=\{([^}]*)\}", line)
        if branches:
            names += [b.strip().lstrip("%") for b in branches.group(1).split(",")]
        return [(b, 1) for b in names]
    if op == "call":
        return [(re.search(r"to_apply=%?([\w.\-]+)", line).group(1), 1)]
    return []


def hlo_kernel_counts(text: str) -> dict:
    """{'kernels': kernel-like instructions in the program text, 'expanded': kernels launched by one call (loop
    bodies times their known trip counts; a lower bound when loops are data-dependent), 'fusions', 'custom_calls',
    'while_loops', 'data_dependent_loops', 'data_dependent_iteration_kernels' (per such loop: kernels of one
    iteration)} of an HLO module's text."""
    comps, entry = _computations(text)
    return _counts_from(comps, entry)


def _counts_from(comps: dict[str, list[str]], entry: str) -> dict:
    """`hlo_kernel_counts` from the computation `entry` of parsed computations."""
    out = {"kernels": 0, "expanded": 0, "fusions": 0, "custom_calls": 0, "while_loops": 0, "data_dependent_loops": 0,
           "data_dependent_iteration_kernels": []}

    def visit(name: str, times: int | None):
        for line in comps.get(name, []):
            m = _OP.search(line)
            if not m:
                continue
            op = m.group(1)
            if op not in _NOT_KERNELS:
                out["kernels"] += 1
                out["expanded"] += times or 0
            out["fusions"] += op == "fusion"
            out["custom_calls"] += op == "custom-call"
            if op == "while":
                out["while_loops"] += 1
                if _TRIP.search(line) is None:
                    out["data_dependent_loops"] += 1
                    out["data_dependent_iteration_kernels"].append(
                        sum(_counts_from(comps, c)["expanded"] for c, _ in _callees(line, op)))
            for callee, n in _callees(line, op):
                visit(callee, None if times is None or n is None else times * n)

    visit(entry, 1)
    return out
