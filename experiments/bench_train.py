"""Throughput of the compiled training steps: `python -m experiments.bench_train --config NAME [--iters N]
[--phase pretrain,finetune] [--baseline] [--set key=value ...] [--json PATH] [--compile-only]
[--xla-variants 'SPEC;SPEC']`.

For each phase: compile time split into tracing, lowering to StableHLO (with the module's size in lines) and XLA
compilation, then `iters` timed iterations (after one warm-up
call) -> iterations/s, agent planning steps/s (episodes still running at a step's start, summed over the batch)
and, for fine-tuning, low-level environment actions/s. The steps are exactly the trainer's (`make_train` +
`jit_steps`), on every local device, from freshly initialised parameters (fine-tuning agent steps per iteration
depend on when the policy stops, so they differ from a trained run's). `bench_pretrain` / `bench_finetune`
return the figures as dicts (`experiments.bench` style); the table goes to stdout, the JSON to --json.

--xla-variants compiles every phase once per variant, each a comma-separated list of XLA debug options passed to
`Lowered.compile(compiler_options=...)` (e.g. 'default;xla_gpu_autotune_level=0'; 'default' or '' = none), so
the options' effect on compile time is measured in one process on the same program; only the first variant's
executable is timed. --compile-only skips the timed iterations. Data loading and parameter initialisation are
timed too (`setup` in the JSON), since a time-bounded run pays for them out of the same wall-clock budget.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from typing import NamedTuple

import jax
import numpy as np

from .compile_timing import parse_xla_options
from .configs import add_config_arguments

__all__ = ["bench_pretrain", "bench_finetune", "format_table", "main"]


class Setup(NamedTuple):
    fns: object                 # make_train.TrainFns
    steps: tuple                # (pretrain, finetune) jitted steps
    data: object
    state: dict
    times: dict                 # {'load_data_s', 'init_s'}


def _setup(cfg, n_devices: int | None = None) -> Setup:
    """Train functions, jitted steps, data and initial state on the first n_devices local devices (None: all),
    the batch sharded over them when there are several."""
    from . import parallel
    from .make_train import jit_steps, make_train
    from .train_data import load_train_data

    devices = jax.devices()[:n_devices]
    mesh = parallel.make_mesh(devices) if len(devices) > 1 else None
    put = (lambda t: parallel.replicate(t, mesh)) if mesh is not None else (lambda t: jax.device_put(t, devices[0]))
    t0 = time.perf_counter()
    data = jax.block_until_ready(put(load_train_data(cfg)))
    t1 = time.perf_counter()
    fns = make_train(cfg, mesh=mesh)
    state = jax.block_until_ready(parallel.init_on_host(lambda: fns.init(jax.random.key(cfg.seed)), mesh))
    times = {"load_data_s": t1 - t0, "init_s": time.perf_counter() - t1}
    print(f"setup: data {times['load_data_s']:.1f} s, init {times['init_s']:.1f} s", flush=True)
    return Setup(fns, jit_steps(fns, mesh, donate=False), data, state, times)


def parse_variants(spec: str) -> list[dict]:
    """'default;a=0,b=true' -> [{}, {'a': 0, 'b': True}]: XLA debug options per variant (`parse_xla_options`)."""
    return [{} if part.strip() in ("", "default") else parse_xla_options(part, "--xla-variants")
            for part in spec.split(";")]


def _timed(compiled, state, data, args, iters: int) -> tuple[dict, object]:
    state, m = compiled(state, data, *args)              # warm-up
    jax.block_until_ready(m)
    steps = low = 0.0
    t0 = time.perf_counter()
    for _ in range(iters):
        state, m = compiled(state, data, *args)
        m = jax.device_get(m)
        steps += float(m.get("agent_steps", 0.0))
        low += float(m.get("low_level_steps", 0.0))
    dt = time.perf_counter() - t0
    return {"iterations": iters, "seconds": dt, "it_per_s": iters / dt, "agent_steps_per_s": steps / dt,
            "low_level_steps_per_s": low / dt, "last_total": float(m["total"])}, state


def _bench(phase: str, jitted, state, data, args, iters: int, info: dict, variants=({},), setup_times=None) -> dict:
    """Compile once per variant of XLA options (the first is the one timed; iters=0: compile only)."""
    from .compile_timing import compile_timed
    compiles = []
    for k, opts in enumerate(variants):
        c, times = compile_timed(jitted, (state, data, *args), opts, count_lines=True,
                                 log=lambda line: print(f"{phase}: {line}", flush=True))
        print(f"{phase}: compiled with {opts or 'default options'}: {json.dumps(times)}", flush=True)
        compiles.append(times)
        if k == 0:
            compiled = c
    out = _timed(compiled, state, data, args, iters)[0] if iters > 0 else {
        "iterations": 0, "seconds": 0.0, "it_per_s": float("nan"), "agent_steps_per_s": float("nan"),
        "low_level_steps_per_s": float("nan"), "last_total": float("nan")}
    return {"phase": phase, **info, **compiles[0], "compiles": compiles, **out, "setup": dict(setup_times or {}),
            "device": str(jax.devices()[0]), "devices": len(jax.devices())}


_NO_POISON = np.array([-1, -1], np.int32)


def bench_pretrain(cfg, iters: int = 5, setup=None, variants=({},)) -> dict:
    """Pretraining step throughput (stage 2: every module and the sampled task)."""
    su = setup or _setup(cfg)
    return _bench("pretrain", su.steps[0], su.state, su.data, (np.int32(2), np.int32(0), _NO_POISON), iters,
                  {"batch": cfg.train.pretrain_batch, "steps_per_episode": cfg.train.pretrain_max_steps}, variants,
                  su.times)


def bench_finetune(cfg, iters: int = 5, setup=None, variants=({},)) -> dict:
    """Fine-tuning step throughput (teacher + student rollouts of up to train.finetune_max_steps steps)."""
    su = setup or _setup(cfg)
    state = su.fns.finetune_init(su.state["params"], su.state["key"])
    return _bench("finetune", su.steps[1], state, su.data, (np.int32(0), _NO_POISON), iters,
                  {"batch": cfg.train.finetune_batch, "max_steps": cfg.train.finetune_max_steps}, variants, su.times)


def format_table(results: list[dict]) -> str:
    """One row per (phase, batch): compile s, it/s, agent planning steps/s, env actions/s, and the ratio of
    agent steps/s to the batch-1 row of the same phase when one was measured (what batching buys)."""
    base = {r["phase"]: r["agent_steps_per_s"] for r in results if r["batch"] == 1}
    head = (f"{'phase':<9} {'batch':>5} {'compile s':>9} {'it/s':>8} "
            f"{'agent steps/s':>13} {'actions/s':>9} {'vs b=1':>7}")
    rows = [head, "-" * len(head)]
    for r in results:
        ratio = r["agent_steps_per_s"] / base[r["phase"]] if base.get(r["phase"]) else float("nan")
        rows.append(f"{r['phase']:<9} {r['batch']:>5} {r['compile_s']:>9.1f} {r['it_per_s']:>8.3f} "
                    f"{r['agent_steps_per_s']:>13.2f} {r['low_level_steps_per_s']:>9.1f} {ratio:>7.2f}")
    return "\n".join(rows)


def main(argv=None) -> int:
    from .configs import get_config

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_config_arguments(ap)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--phase", default="pretrain,finetune",
                    help="comma-separated phases in the order to measure (pretrain, finetune; 'both' = both)")
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--baseline", action="store_true",
                    help="also measure each phase at batch 1 (the ratio column; compiles each phase twice)")
    ap.add_argument("--compile-only", action="store_true", help="compile (and time compiling) only")
    ap.add_argument("--xla-variants", default="default",
                    help="';'-separated variants of comma-separated XLA debug options KEY=VALUE to compile each "
                         "phase with ('default' = none); the first variant's executable is timed")
    args = ap.parse_args(argv)
    try:
        variants = parse_variants(args.xla_variants)
    except ValueError as e:
        ap.error(str(e))
    phases = ["pretrain", "finetune"] if args.phase == "both" else args.phase.split(",")
    if not phases or any(p not in ("pretrain", "finetune") for p in phases):
        ap.error(f"--phase: expected a comma-separated list of pretrain, finetune (or both), got {args.phase!r}")
    cfg = get_config(args.config, args.set)
    from .build_dataset import build
    build(cfg, out_root=cfg.train.data_root, progress=False)
    runs = [cfg]
    if args.baseline:
        runs.append(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, pretrain_batch=1, finetune_batch=1)))
    results = []
    for c in runs:
        setup = _setup(c)
        for phase in phases:
            fn = {"pretrain": bench_pretrain, "finetune": bench_finetune}[phase]
            results.append(fn(c, 0 if args.compile_only else args.iters, setup, variants))
            print(json.dumps(results[-1]), flush=True)
            if args.json:       # after every phase: a run stopped at a time limit keeps what it measured
                with open(args.json, "w") as f:
                    json.dump(results, f, indent=1)
    print(format_table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
