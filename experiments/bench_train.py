"""Throughput of the compiled training steps: `python -m experiments.bench_train --config NAME [--iters N]
[--phase pretrain,finetune] [--baseline] [--set key=value ...] [--json PATH]`.

For each phase: compile time (tracing and XLA compilation), then `iters` timed iterations (after one warm-up
call) -> iterations/s, agent planning steps/s (episodes still running at a step's start, summed over the batch)
and, for fine-tuning, low-level environment actions/s. The steps are exactly the trainer's (`make_train` +
`jit_steps`), on every local device, from freshly initialised parameters (fine-tuning agent steps per iteration
depend on when the policy stops, so they differ from a trained run's). `bench_pretrain` / `bench_finetune`
return the figures as dicts (`experiments.bench` style); the table goes to stdout, the JSON to --json.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time

import jax
import numpy as np

__all__ = ["bench_pretrain", "bench_finetune", "format_table", "main"]


def _setup(cfg, n_devices: int | None = None):
    """(TrainFns, (pretrain, finetune) jitted steps, data, initial state) on the first n_devices local devices
    (None: all), the batch sharded over them when there are several."""
    from . import parallel
    from .make_train import jit_steps, make_train
    from .train_data import load_train_data

    devices = jax.devices()[:n_devices]
    mesh = parallel.make_mesh(devices) if len(devices) > 1 else None
    put = (lambda t: parallel.replicate(t, mesh)) if mesh is not None else (lambda t: jax.device_put(t, devices[0]))
    data = put(load_train_data(cfg))
    fns = make_train(cfg, mesh=mesh)
    state = put(fns.init(jax.random.key(cfg.seed)))
    return fns, jit_steps(fns, mesh, donate=False), data, state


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


def _bench(phase: str, jitted, state, data, args, iters: int, info: dict) -> dict:
    t0 = time.perf_counter()
    compiled = jitted.lower(state, data, *args).compile()
    compile_s = time.perf_counter() - t0
    out, _ = _timed(compiled, state, data, args, iters)
    return {"phase": phase, **info, "compile_s": compile_s, **out, "device": str(jax.devices()[0]),
            "devices": len(jax.devices())}


_NO_POISON = np.array([-1, -1], np.int32)


def bench_pretrain(cfg, iters: int = 5, setup=None) -> dict:
    """Pretraining step throughput (stage 2: every module and the sampled task)."""
    fns, (pre, _), data, state = setup or _setup(cfg)
    return _bench("pretrain", pre, state, data, (np.int32(2), np.int32(0), _NO_POISON), iters,
                  {"batch": cfg.train.pretrain_batch, "steps_per_episode": cfg.train.pretrain_max_steps})


def bench_finetune(cfg, iters: int = 5, setup=None) -> dict:
    """Fine-tuning step throughput (teacher + student rollouts of up to train.finetune_max_steps steps)."""
    fns, (_, fin), data, state = setup or _setup(cfg)
    state = fns.finetune_init(state["params"], state["key"])
    return _bench("finetune", fin, state, data, (np.int32(0), _NO_POISON), iters,
                  {"batch": cfg.train.finetune_batch, "max_steps": cfg.train.finetune_max_steps})


def format_table(results: list[dict]) -> str:
    """One row per (phase, batch): compile s, it/s, agent planning steps/s, env actions/s, and the ratio of
    agent steps/s to the batch-1 row of the same phase when one was measured (what batching buys)."""
    base = {r["phase"]: r["agent_steps_per_s"] for r in results if r["batch"] == 1}
    head = f"{'phase':<9} {'batch':>5} {'compile s':>9} {'it/s':>8} {'agent steps/s':>13} {'actions/s':>9} {'vs b=1':>7}"
    rows = [head, "-" * len(head)]
    for r in results:
        ratio = r["agent_steps_per_s"] / base[r["phase"]] if base.get(r["phase"]) else float("nan")
        rows.append(f"{r['phase']:<9} {r['batch']:>5} {r['compile_s']:>9.1f} {r['it_per_s']:>8.3f} "
                    f"{r['agent_steps_per_s']:>13.2f} {r['low_level_steps_per_s']:>9.1f} {ratio:>7.2f}")
    return "\n".join(rows)


def main(argv=None) -> int:
    from .configs import get_config

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="tiny")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--phase", default="pretrain,finetune",
                    help="comma-separated phases in the order to measure (pretrain, finetune; 'both' = both)")
    ap.add_argument("--json", default=None, help="write the results here")
    ap.add_argument("--baseline", action="store_true",
                    help="also measure each phase at batch 1 (the ratio column; compiles each phase twice)")
    args = ap.parse_args(argv)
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
            results.append({"pretrain": bench_pretrain, "finetune": bench_finetune}[phase](c, args.iters, setup))
            print(json.dumps(results[-1]), flush=True)
            if args.json:       # after every phase: a run stopped at a time limit keeps what it measured
                with open(args.json, "w") as f:
                    json.dump(results, f, indent=1)
    print(format_table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
