"""Compile a jitted program in its three stages (trace, lower, XLA compile), timing each, and read XLA's memory
figures: how the trainer and the benchmarks report compile time apart from run time."""
from __future__ import annotations

import time

__all__ = ["compile_timed", "parse_xla_options"]


def compile_timed(jitted, args, options: dict | None = None, count_lines: bool = False,
                  log=None) -> tuple[object, dict]:
    """Trace, lower and compile `jitted` at `args` (arrays or ShapeDtypeStructs), timing each -> (compiled,
    {'trace_s', 'lower_s', 'xla_compile_s', 'compile_s' (their sum: what a first call waits), 'xla_options',
    'memory_gib' (XLA's buffer assignment: arguments, outputs, temporaries; where the backend reports it)} and,
    with count_lines, 'hlo_lines' (the StableHLO module's size; printing it takes seconds for `paper`, not
    counted in the times)). options: XLA debug options for `Lowered.compile(compiler_options=...)`. log: called
    with a line once lowering is done (a run killed during XLA's compile still shows how far it got)."""
    t0 = time.perf_counter()
    traced = jitted.trace(*args)
    t1 = time.perf_counter()
    lowered = traced.lower()
    t2 = time.perf_counter()
    if log is not None:
        log(f"traced in {t1 - t0:.1f} s, lowered in {t2 - t1:.1f} s; XLA compiling ...")
    compiled = lowered.compile(compiler_options=options or None)
    t3 = time.perf_counter()
    times = {"trace_s": t1 - t0, "lower_s": t2 - t1, "xla_compile_s": t3 - t2, "compile_s": t3 - t0,
             "xla_options": dict(options or {}), "memory_gib": _memory_gib(compiled)}
    if count_lines:
        times["hlo_lines"] = lowered.as_text().count("\n")
    return compiled, times


def _memory_gib(compiled) -> dict:
    """{'argument', 'output', 'temp'} GiB of a compiled program ({} where the backend does not say): whether a
    config fits a card is known before its first step runs."""
    try:
        m = compiled.memory_analysis()
    except Exception:                     # noqa: BLE001 - optional per backend
        return {}
    if m is None:
        return {}
    return {k: round(getattr(m, f"{k}_size_in_bytes") / 2**30, 3) for k in ("argument", "output", "temp")}


def parse_xla_options(spec: str, what: str = "train.xla_options") -> dict:
    """'a=0,b=true,c=x' -> {'a': 0, 'b': True, 'c': 'x'}: XLA debug options for `Lowered.compile` (ints, bools,
    strings); '' -> {}. what: the field named in the error."""
    def value(v: str):
        if v.lower() in ("true", "false"):
            return v.lower() == "true"
        try:
            return int(v)
        except ValueError:
            return v
    opts = {}
    for kv in (x.strip() for x in spec.split(",")):
        if not kv:
            continue
        if "=" not in kv:
            raise ValueError(f"{what}: expected comma-separated KEY=VALUE XLA options, got {kv!r} in {spec!r}")
        k, v = kv.split("=", 1)
        opts[k.strip()] = value(v.strip())
    return opts

