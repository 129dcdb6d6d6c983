"""Throughput of the compiled training steps: `python -m experiments.bench_train --config NAME [--iters N]
[--phase pretrain,finetune] [--baseline] [--set key=value ...] [--json PATH] [--compile-only]
[--xla-variants 'SPEC;SPEC'] [--programs LAYOUT:DTYPE,...] [--peak-tflops DTYPE=T,...] [--refills R,...]`.

For each phase: compile time split into tracing, lowering to StableHLO (with the module's size in lines) and XLA
compilation, then `iters` timed iterations (after one warm-up
call) -> iterations/s, agent planning steps/s (episodes still running at a step's start, summed over the batch)
and, for fine-tuning, low-level environment actions/s. The steps are exactly the trainer's (`make_train` +
`jit_steps`), on every local device, from freshly initialised parameters (fine-tuning agent steps per iteration
depend on when the policy stops, so they differ from a trained run's). `bench_pretrain` / `bench_finetune`
return the figures as dicts (`experiments.bench` style); the table goes to stdout, the JSON to --json.

--programs measures each phase once per program variant in the same process, on the same data and initial
parameters: train.pretrain_layout (`scan`: render, perceive and plan inside the scan over all steps; `packed`:
perception over the packed valid poses, only the planner in the scan) and model.compute_dtype; the default
'scan:float32,packed:bfloat16' puts the earlier program beside the new one. Every row also reads the compiled
program (`hlo_stats`): matmul + convolution FLOPs per iteration with loop bodies weighted by their trip counts,
achieved TFLOP/s at the measured rate and MFU against the card's dense peak for the program's compute dtype
(`PEAK_TFLOPS`; --peak-tflops for other cards), kernels launched per iteration, and XLA's memory figures.

--refills measures the fine-tuning phase once per train.finetune_refills value in the same process, on the same
data and initial parameters (rows `DTYPE/R<R>`; `--set train.finetune_refills=R` alone measures one value): agent
steps/s counts active slot-steps, and the fine-tuning rows also give `active_fraction` (active slot-steps over
all slot-steps of the scan) and `episodes_done_per_s`.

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


# Dense peak TFLOP/s by compute dtype (NVIDIA's H100 SXM figures without sparsity; the H200 has the same compute):
# float32 is the CUDA cores' (no TF32), the figure the earlier MFU estimate used
PEAK_TFLOPS = {"H100": {"float32": 66.9, "bfloat16": 989.4}, "H200": {"float32": 66.9, "bfloat16": 989.4}}
PROGRAMS = "scan:float32,packed:bfloat16"
OLD_PROGRAMS = ("scan/float32", "float32")     # the earlier programs, the table's 'vs old' reference


class Setup(NamedTuple):
    fns: object                 # make_train.TrainFns
    steps: tuple                # (pretrain, finetune) jitted steps
    data: object
    state: dict
    times: dict                 # {'load_data_s', 'init_s'}
    mesh: object = None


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
    return Setup(fns, jit_steps(fns, mesh, donate=False), data, state, times, mesh)


def with_program(su: Setup, cfg) -> Setup:
    """su's data and initial state with the training functions of `cfg` (a program variant of su's config: the
    parameter tree does not depend on the layout or the compute dtype)."""
    from .make_train import jit_steps, make_train
    fns = make_train(cfg, mesh=su.mesh)
    return su._replace(fns=fns, steps=jit_steps(fns, su.mesh, donate=False))


def parse_programs(spec: str) -> list[tuple[str, str]]:
    """'scan:float32,packed:bfloat16' -> [('scan', 'float32'), ('packed', 'bfloat16')]."""
    from p3nav_jax.layers import COMPUTE_DTYPES

    from .make_train import PRETRAIN_LAYOUTS
    out = []
    for part in (p.strip() for p in spec.split(",")):
        layout, _, dtype = part.partition(":")
        if layout not in PRETRAIN_LAYOUTS or dtype not in COMPUTE_DTYPES:
            raise ValueError(f"--programs: expected comma-separated LAYOUT:DTYPE with LAYOUT in {PRETRAIN_LAYOUTS} "
                             f"and DTYPE in {COMPUTE_DTYPES}, got {part!r}")
        out.append((layout, dtype))
    return out


def parse_peaks(spec: str) -> dict:
    """'float32=67,bfloat16=989' -> {'float32': 67.0, 'bfloat16': 989.0} ('' -> {})."""
    out = {}
    for part in (p.strip() for p in spec.split(",") if p.strip()):
        k, _, v = part.partition("=")
        try:
            out[k.strip()] = float(v)
        except ValueError:
            raise ValueError(f"--peak-tflops: expected comma-separated DTYPE=TFLOPS, got {part!r}") from None
    return out


def parse_refills(spec: str) -> list[int]:
    """'0,2' -> [0, 2] (train.finetune_refills values; '' -> [], the config's)."""
    try:
        out = [int(p) for p in spec.split(",") if p.strip()]
    except ValueError:
        out = [-1]
    if any(r < 0 for r in out):
        raise ValueError(f"--refills: expected comma-separated integers >= 0 (train.finetune_refills), got {spec!r}")
    return out


def peak_tflops(device_kind: str, dtype: str, override: dict | None = None) -> float:
    """The dense peak of `device_kind` (jax Device.device_kind) for dtype; NaN for cards not in PEAK_TFLOPS."""
    if override and dtype in override:
        return override[dtype]
    for name, peaks in PEAK_TFLOPS.items():
        if name in device_kind:
            return peaks[dtype]
    return float("nan")


def program_rates(stats: dict, timing: dict, dtype: str, override: dict | None = None) -> dict:
    """Achieved TFLOP/s and MFU of a timed program from its `hlo_stats.compiled_stats`."""
    tflops = stats["hlo_flops"] * timing["it_per_s"] / 1e12
    peak = peak_tflops(jax.devices()[0].device_kind, dtype, override)
    return {"tflops": tflops, "peak_tflops": peak, "mfu": tflops / peak}


def parse_variants(spec: str) -> list[dict]:
    """'default;a=0,b=true' -> [{}, {'a': 0, 'b': True}]: XLA debug options per variant (`parse_xla_options`)."""
    return [{} if part.strip() in ("", "default") else parse_xla_options(part, "--xla-variants")
            for part in spec.split(";")]


def _timed(compiled, state, data, args, iters: int) -> tuple[dict, object]:
    state, m = compiled(state, data, *args)              # warm-up
    jax.block_until_ready(m)
    steps = low = episodes = 0.0
    t0 = time.perf_counter()
    for _ in range(iters):
        state, m = compiled(state, data, *args)
        m = jax.device_get(m)
        steps += float(m.get("agent_steps", 0.0))
        low += float(m.get("low_level_steps", 0.0))
        episodes += float(m.get("episodes_done", 0.0))
    dt = time.perf_counter() - t0
    return {"iterations": iters, "seconds": dt, "it_per_s": iters / dt, "agent_steps_per_s": steps / dt,
            "low_level_steps_per_s": low / dt, "episodes_done_per_s": episodes / dt,
            "agent_steps_per_it": steps / max(iters, 1), "last_total": float(m["total"])}, state


def _bench(phase: str, jitted, state, data, args, iters: int, info: dict, variants=({},), setup_times=None,
           dtype: str = "float32", peaks: dict | None = None) -> dict:
    """Compile once per variant of XLA options (the first is the one timed and read by `hlo_stats`; iters=0:
    compile only)."""
    from .compile_timing import compile_timed
    from .hlo_stats import compiled_stats
    compiles = []
    for k, opts in enumerate(variants):
        c, times = compile_timed(jitted, (state, data, *args), opts, count_lines=True,
                                 log=lambda line: print(f"{phase}: {line}", flush=True))
        print(f"{phase}: compiled with {opts or 'default options'}: {json.dumps(times)}", flush=True)
        compiles.append(times)
        if k == 0:
            compiled = c
    stats = compiled_stats(compiled)
    out = _timed(compiled, state, data, args, iters)[0] if iters > 0 else {
        "iterations": 0, "seconds": 0.0, "it_per_s": float("nan"), "agent_steps_per_s": float("nan"),
        "low_level_steps_per_s": float("nan"), "episodes_done_per_s": float("nan"),
        "agent_steps_per_it": float("nan"), "last_total": float("nan")}
    return {"phase": phase, **info, **compiles[0], "compiles": compiles, **out, **stats,
            **program_rates(stats, out, dtype, peaks), "setup": dict(setup_times or {}),
            "device": str(jax.devices()[0]), "device_kind": jax.devices()[0].device_kind,
            "devices": len(jax.devices())}


_NO_POISON = np.array([-1, -1], np.int32)


def _program(cfg) -> dict:
    return {"program": f"{cfg.train.pretrain_layout}/{cfg.model.compute_dtype}"}


def bench_pretrain(cfg, iters: int = 5, setup=None, variants=({},), peaks=None) -> dict:
    """Pretraining step throughput (stage 2: every module and the sampled task)."""
    su = setup or _setup(cfg)
    return _bench("pretrain", su.steps[0], su.state, su.data, (np.int32(2), np.int32(0), _NO_POISON), iters,
                  {"batch": cfg.train.pretrain_batch, "steps_per_episode": cfg.train.pretrain_max_steps,
                   **_program(cfg)}, variants, su.times, cfg.model.compute_dtype, peaks)


def bench_finetune(cfg, iters: int = 5, setup=None, variants=({},), peaks=None) -> dict:
    """Fine-tuning step throughput (teacher + student rollouts of up to train.finetune_max_steps steps per episode,
    1 + train.finetune_refills episodes per slot over the scan's steps)."""
    from .finetune_rollout import scan_steps
    su = setup or _setup(cfg)
    state = su.fns.finetune_init(su.state["params"], su.state["key"])
    t, r = cfg.train, cfg.train.finetune_refills
    slots = t.finetune_batch * ((t.teacher_weight > 0) + (t.student_weight > 0))
    out = _bench("finetune", su.steps[1], state, su.data, (np.int32(0), _NO_POISON), iters,
                 {"batch": t.finetune_batch, "max_steps": t.finetune_max_steps, "refills": r,
                  "scan_steps": scan_steps(t), "slots": slots,
                  "program": cfg.model.compute_dtype + (f"/R{r}" if r else "")}, variants, su.times,
                 cfg.model.compute_dtype, peaks)
    out["active_fraction"] = out["agent_steps_per_it"] / (slots * scan_steps(t)) if iters > 0 else float("nan")
    return out


def format_table(results: list[dict]) -> str:
    """One row per (phase, program, batch): compile s, it/s, agent planning steps/s and their ratio to the earlier
    program's row of the phase (scan layout, float32), env actions/s, the ratio of agent steps/s to the batch-1 row
    of the same phase when one was measured (what batching buys), achieved TFLOP/s, MFU, kernels per iteration and
    XLA's memory (arguments + outputs + temporaries)."""
    base = {r["phase"]: r["agent_steps_per_s"] for r in results if r["batch"] == 1}
    old = {r["phase"]: r["agent_steps_per_s"] for r in results if r.get("program") in OLD_PROGRAMS}
    head = (f"{'phase':<9} {'program':<16} {'batch':>5} {'compile s':>9} {'it/s':>8} {'agent steps/s':>13} "
            f"{'vs old':>6} {'actions/s':>9} {'vs b=1':>7} {'TFLOP/s':>8} {'MFU %':>6} {'kernels/it':>10} "
            f"{'mem GiB':>7}")
    rows = [head, "-" * len(head)]
    for r in results:
        ratio = r["agent_steps_per_s"] / base[r["phase"]] if base.get(r["phase"]) else float("nan")
        vs = r["agent_steps_per_s"] / old[r["phase"]] if old.get(r["phase"]) else float("nan")
        mem = sum(r.get("memory_gib", {}).values()) if r.get("memory_gib") else float("nan")
        rows.append(f"{r['phase']:<9} {r.get('program', ''):<16} {r['batch']:>5} {r['compile_s']:>9.1f} "
                    f"{r['it_per_s']:>8.3f} {r['agent_steps_per_s']:>13.2f} {vs:>6.2f} "
                    f"{r['low_level_steps_per_s']:>9.1f} {ratio:>7.2f} {r.get('tflops', float('nan')):>8.3f} "
                    f"{100 * r.get('mfu', float('nan')):>6.2f} {r.get('kernels', float('nan')):>10.0f} {mem:>7.2f}")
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
    ap.add_argument("--programs", default=PROGRAMS,
                    help=f"comma-separated LAYOUT:DTYPE program variants to measure side by side (train."
                         f"pretrain_layout : model.compute_dtype; default {PROGRAMS})")
    ap.add_argument("--peak-tflops", default="", help="DTYPE=TFLOPS,... dense peaks for the MFU column (default: "
                                                      "the card's entry in PEAK_TFLOPS, else no MFU)")
    ap.add_argument("--refills", default="",
                    help="comma-separated train.finetune_refills values to measure fine-tuning with, side by side "
                         "(default: the config's)")
    args = ap.parse_args(argv)
    try:
        variants = parse_variants(args.xla_variants)
        programs = parse_programs(args.programs)
        peaks = parse_peaks(args.peak_tflops)
        refills = parse_refills(args.refills)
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
            seen = set()
            for layout, dtype in programs:
                if phase == "finetune" and dtype in seen:       # fine-tuning has no layout: once per dtype
                    continue
                seen.add(dtype)
                for r in (refills or [c.train.finetune_refills]) if phase == "finetune" else [None]:
                    train = dict(pretrain_layout=layout, **({} if r is None else {"finetune_refills": r}))
                    pc = dataclasses.replace(c, model=dataclasses.replace(c.model, compute_dtype=dtype),
                                             train=dataclasses.replace(c.train, **train))
                    results.append(fn(pc, 0 if args.compile_only else args.iters, with_program(setup, pc),
                                      variants, peaks))
                    print(json.dumps(results[-1]), flush=True)
                    if args.json:   # after every row: a run stopped at a time limit keeps what it measured
                        with open(args.json, "w") as f:
                            json.dump(results, f, indent=1)
    print(format_table(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
