"""Data-parallel scaling of the compiled training steps over 1, 2, 4, 8 ... local devices:
`python -m experiments.bench_scaling --config NAME [--devices 1,2,4,8] [--phase pretrain,finetune]
[--mode per_device,global] [--iters N] [--set key=value ...] [--json PATH]`.

For every device count n (the first n of `jax.devices()`, counts above what is there are skipped):
- per_device: the config's batches on each device (global batches = n x batch) -> samples/s, agent planning
  steps/s and the scaling efficiency, throughput(n) / (n x throughput(1));
- global: the config's batches split over the n devices (points where a batch does not divide are listed as
  skipped) -> the speedup over one device, and the check that one update on n devices equals the one-device
  update from the same state on the same global batch (largest absolute parameter difference; float reductions
  are reordered, so it is small, not zero).
Compile time is reported apart from run time. NVLink multicast stays off (experiments.parallel sets
NCCL_NVLS_ENABLE=0 unless it is set). On CPU, `XLA_FLAGS=--xla_force_host_platform_device_count=2` gives two
devices to try it.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys

import jax
import numpy as np

from .bench_train import _NO_POISON, _setup, _timed
from .configs import add_config_arguments
from .compile_timing import compile_timed

__all__ = ["measure", "format_scaling", "main"]

_BATCH_FIELD = {"pretrain": "pretrain_batch", "finetune": "finetune_batch"}


def _scaled_batches(cfg, n: int):
    """Both phases' batches times n (make_train shards both, so the per-device batch stays the config's)."""
    t = cfg.train
    return dataclasses.replace(cfg, train=dataclasses.replace(t, pretrain_batch=t.pretrain_batch * n,
                                                              finetune_batch=t.finetune_batch * n))


def measure(cfg, phase: str, n: int, iters: int) -> tuple[dict, dict]:
    """One (phase, n devices) point at the config's batch (as the global batch). -> (figures, params after one
    update from the config's initial state, as host arrays)."""
    batch = getattr(cfg.train, _BATCH_FIELD[phase])
    fns, (pre, fin), data, state, _ = _setup(cfg, n)      # make_train checks that the batch divides over n
    if phase == "pretrain":
        jitted, args = pre, (np.int32(2), np.int32(0), _NO_POISON)
    else:
        jitted, args = fin, (np.int32(0), _NO_POISON)
        state = fns.finetune_init(state["params"], state["key"])
    compiled, times = compile_timed(jitted, (state, data, *args))
    compile_s = times["compile_s"]
    one, _ = compiled(state, data, *args)
    params = jax.device_get(one["params"])
    out, _ = _timed(compiled, state, data, args, iters)
    return {"phase": phase, "devices": n, "global_batch": batch, "compile_s": compile_s, **out,
            "samples_per_s": batch * out["it_per_s"], "device": str(jax.devices()[0])}, params


def _max_diff(a, b) -> float:
    return max(float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64)))) if np.size(x) else 0.0
               for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def run(cfg, counts, phases, modes, iters: int, on_result=None) -> list[dict]:
    results, measured = [], {}
    for phase in phases:
        for mode in modes:
            base, base_params = None, None
            for n in counts:
                c = _scaled_batches(cfg, n) if mode == "per_device" else cfg
                global_batch = getattr(c.train, _BATCH_FIELD[phase])
                bad = {f: getattr(c.train, f) for f in _BATCH_FIELD.values() if getattr(c.train, f) % n}
                if bad:         # make_train shards both phases' batches: each must divide over the devices
                    results.append({"phase": phase, "mode": mode, "devices": n, "global_batch": global_batch,
                                    "skipped": f"train batch sizes {bad} are not multiples of {n} devices"})
                    print(f"skipping {phase} {mode} on {n} devices: {results[-1]['skipped']}", flush=True)
                    continue
                point = (phase, n, c.train.pretrain_batch, c.train.finetune_batch)
                if point not in measured:       # the 1-device point is the same in both modes
                    measured[point] = measure(c, phase, n, iters)
                r, params = measured[point]
                r = {**r, "mode": mode}
                if n == 1:
                    base, base_params = r, params
                if base is not None:
                    r["ratio_vs_1"] = r["samples_per_s"] / base["samples_per_s"]
                    if mode == "per_device":
                        r["efficiency"] = r["ratio_vs_1"] / n
                    else:
                        r["max_param_diff_vs_1"] = _max_diff(params, base_params)
                results.append(r)
                if on_result is not None:
                    on_result(results)
    return results


def format_scaling(results: list[dict]) -> str:
    head = (f"{'phase':<9} {'mode':<10} {'dev':>3} {'batch':>5} {'compile s':>9} {'it/s':>8} {'samples/s':>9} "
            f"{'agent st/s':>10} {'vs 1 dev':>8} {'effic.':>6} {'max |dp|':>9}")
    rows = [head, "-" * len(head)]
    f = lambda r, k, spec: format(r[k], spec) if k in r else "-"
    for r in results:
        if "skipped" in r:
            rows.append(f"{r['phase']:<9} {r['mode']:<10} {r['devices']:>3} {r['global_batch']:>5}  skipped: "
                        f"{r['skipped']}")
            continue
        rows.append(f"{r['phase']:<9} {r['mode']:<10} {r['devices']:>3} {r['global_batch']:>5} {r['compile_s']:>9.1f} "
                    f"{r['it_per_s']:>8.3f} {r['samples_per_s']:>9.2f} {r['agent_steps_per_s']:>10.2f} "
                    f"{f(r, 'ratio_vs_1', '8.2f'):>8} {f(r, 'efficiency', '6.2f'):>6} "
                    f"{f(r, 'max_param_diff_vs_1', '9.2e'):>9}")
    return "\n".join(rows)


def main(argv=None) -> int:
    from .build_dataset import build
    from .configs import get_config

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_config_arguments(ap)
    ap.add_argument("--devices", default="1,2,4,8", help="device counts; those above the local count are skipped")
    ap.add_argument("--phase", default="pretrain,finetune")
    ap.add_argument("--mode", default="per_device,global")
    ap.add_argument("--iters", type=int, default=3)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    phases, modes = args.phase.split(","), args.mode.split(",")
    if any(p not in _BATCH_FIELD for p in phases):
        ap.error(f"--phase: expected a comma-separated list of pretrain, finetune, got {args.phase!r}")
    if any(m not in ("per_device", "global") for m in modes):
        ap.error(f"--mode: expected a comma-separated list of per_device, global, got {args.mode!r}")
    counts = sorted({int(x) for x in args.devices.split(",")})
    if not counts or counts[0] < 1:
        ap.error(f"--devices: expected positive counts, got {args.devices!r}")
    have = len(jax.devices())
    skipped = [n for n in counts if n > have]
    counts = [n for n in counts if n <= have]
    if skipped:
        print(f"skipping device counts {skipped}: {have} local device(s)", flush=True)
    cfg = get_config(args.config, args.set)
    build(cfg, out_root=cfg.train.data_root, progress=False)

    def save(results):
        print(json.dumps(results[-1]), flush=True)
        if args.json:           # after every point: a run stopped at a time limit keeps what it measured
            with open(args.json, "w") as fh:
                json.dump({"config": args.config, "overrides": args.set, "skipped_counts": skipped,
                           "results": results}, fh, indent=1)

    results = run(cfg, counts, phases, modes, args.iters, on_result=save)
    print(format_scaling(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
