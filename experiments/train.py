"""Train P3Nav: `python -m experiments.train --config NAME [--set key=value ...] [--resume] [--out runs/NAME]`.

One run = build (or find) the data, pretrain, fine-tune, evaluate (`make train` runs the `tiny` preset end to
end). The steps are `experiments.make_train`'s compiled programs; this file is the host loop around them:

- run directory (default runs/NAME), locked against a second process while a run trains in it (`.lock`):
  config.json (the full config), run.json (code version from git, command, jax / jaxlib / mujoco / numpy
  versions, XLA_FLAGS, devices), train.jsonl (one record per logged iteration),
  checkpoints/ckpt_<iterations>.safetensors (atomic, the last `train.keep_checkpoints` kept), pretrained/
  (the last pretraining checkpoint), loss_curves.png,
  summary.json (timings: iterations/s and agent planning steps/s per phase; a resumed run's also keeps the
  earlier processes' under 'earlier') and eval.md;
- iterations are counted globally: pretraining 0 .. P-1, fine-tuning P .. P+F-1; a checkpoint named N holds the
  state after N iterations (params, AdamW state, PRNG key, phase), written every `train.ckpt_every` iterations,
  at the end of pretraining and at the end; a phase cut short by its wall-clock budget (`train.pretrain_seconds`,
  `train.finetune_seconds`) ends with a checkpoint under the phase-end name that records `iterations_run` (of
  that phase);
- `--resume` continues from the newest intact checkpoint (a damaged newer one is reported and skipped), its
  config checked before the dataset is built or anything compiles; the state, data and mini-batch draws are pure
  functions of it, so the resumed run computes exactly the losses the uninterrupted run would (a SIGKILL loses
  at most the iterations since that checkpoint). Without `--resume` an existing run directory with checkpoints
  is an error, never silently overwritten;
- a bad config key or value (types and ranges, experiments.configs.checks), an unusable or busy run directory,
  an existing run directory or a resume config mismatch exit with status 2 and a one-line message before any
  compilation; a non-finite loss or gradient stops the run with a message naming the iteration and the loss
  terms (exit status 3); the compiled step has already refused the update and no checkpoint is written after it, so the
  last checkpoint is the last good state; SIGTERM (`timeout`'s, a scheduler's) stops the run after the iteration in
  flight with a checkpoint of that state, which `--resume` continues (exit status 143);
- with several devices the mini-batch is sharded over all of them (`experiments.parallel`), multi-host when
  the coordinator variables are set: process 0 alone builds the dataset, writes the log, checkpoints and
  progress bar and runs the end-of-run evaluation; the other processes wait for it.

`run_training(cfg, out_dir)` is the same as a function (used by experiments.ablate); it returns the path of
the final checkpoint.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import signal
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import numpy as np

from p3nav_jax.checkpoint import (CheckpointError, latest_checkpoint, latest_intact_checkpoint, list_checkpoints,
                                  load_checkpoint, read_config, save_checkpoint)

from . import parallel
from .configs import ConfigError, add_config_arguments, get_config, to_dict, with_later_fields
from .logging_utils import JsonlLog, Progress, code_version, format_losses, plot_curves, read_jsonl

__all__ = ["NonFiniteLoss", "Terminated", "run_training", "with_earlier", "main", "RESUME_COMPARE", "finetune_key",
           "finetune_state", "table_legend"]

# config fields that must match for --resume (the rest, e.g. logging or iteration counts, may change)
RESUME_COMPARE = ("seed", "model", "optim", "env", "data", "train.family", "train.pretrain_batch",
                  "train.finetune_batch", "train.pretrain_max_steps", "train.finetune_max_steps",
                  "train.perception_iters", "train.finetune_lr", "train.finetune_warmup", "train.teacher_weight",
                  "train.student_weight", "train.task_mlm", "train.task_sap", "train.task_og",
                  "train.max_text_len", "train.max_hops", "train.expert_stop_radius")
_SHOW = {"pretrain": ("total", "intermediate", "aux"), "finetune": ("total", "ce_teacher", "ce_student")}
_NOT_LOSSES = {"finite", "task", "lr", "grad_norm", "agent_steps", "low_level_steps"}
# fine-tuning rollout statistics, logged as metric/..., not losses
_METRICS = ("sr_", "ne_", "single_choice", "episodes_done")
_PANELS = [("pretraining: total, intermediate, auxiliary task", "pretrain",
            ["loss/total", "loss/intermediate", "loss/aux"]),
           ("pretraining: intermediate losses", "pretrain",
            [f"loss/{k}" for k in ("depth", "obj_cls", "obj_box", "map", "waypoint", "scene")]),
           ("pretraining: SAP (every step; in the loss when sampled)", "pretrain",
            ["loss/sap", "loss/sap_global", "loss/sap_local", "loss/sap_fused"]),
           ("fine-tuning: cross-entropy to the expert", "finetune",
            ["loss/total", "loss/ce_teacher", "loss/ce_student"]),
           ("fine-tuning: sampled rollouts, navigation error (m)", "finetune", ["metric/ne_student"])]


class NonFiniteLoss(RuntimeError):
    """A training step produced a non-finite loss or gradient; the message names the iteration and terms."""

    def __init__(self, step: int, phase: str, terms: dict, checkpoint: str | None):
        self.step, self.phase, self.terms, self.checkpoint = step, phase, terms, checkpoint
        bad = {k: v for k, v in terms.items() if not math.isfinite(v)}
        names = ", ".join(f"{k}={v}" for k, v in bad.items()) or "grad_norm"
        super().__init__(f"non-finite loss at iteration {step} ({phase}): {names}; stopped, last good checkpoint "
                         f"{checkpoint or '(none)'}")


class Terminated(RuntimeError):
    """SIGTERM reached the trainer: it stopped after the iteration in flight and checkpointed that state."""

    def __init__(self, step: int, phase: str, checkpoint: str | None):
        self.step, self.phase, self.checkpoint = step, phase, checkpoint
        super().__init__(f"terminated (SIGTERM) after {step} iterations ({phase}); checkpoint {checkpoint or '(none)'}"
                         f"; --resume continues from it")


def _catch_sigterm(event: threading.Event):
    """From now on SIGTERM sets `event` instead of ending the process, so that a run cut by `timeout` keeps the
    state it reached (the training loop polls the event between iterations). -> restore(), which puts the earlier
    handler back. Outside the main thread, where Python cannot install handlers, nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    earlier = signal.signal(signal.SIGTERM, lambda *_: event.set())
    return lambda: signal.signal(signal.SIGTERM, earlier)


def finetune_key(pretrain_key):
    """The fine-tuning state's PRNG key, a pure function of the pretraining state's (so a run resumed at the
    phase boundary draws the same fine-tuning batches)."""
    return jax.random.fold_in(pretrain_key, 0xF1)


def finetune_state(fns, pretrained):
    """The fine-tuning state that follows a pretraining state {'params', 'key', ...} (`make_train.TrainFns`):
    the pretrained parameters, a fresh optimiser and the key `finetune_key` derives, so every path into
    fine-tuning (the phase boundary, a resume there, the ahead-of-time compile's shapes) starts alike."""
    return fns.finetune_init(pretrained["params"], finetune_key(pretrained["key"]))


def _spec(shapes, like):
    """ShapeDtypeStructs of `shapes` (a jax.eval_shape result) placed as the matching leaves of `like`."""
    return jax.tree_util.tree_map(lambda s, x: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=x.sharding),
                                  shapes, like)


def _warm_up_eval(cfg):
    """Prepare the end-of-run evaluation's split and compile its program (experiments.evaluate.warm_up)
    -> (seconds, the Prepared split for `_evaluate`)."""
    from .evaluate import prepare, warm_up
    t0, record = time.perf_counter(), cfg.eval.pictures > 0
    prep = prepare(cfg, cfg.eval.split, record=record)
    warm_up(cfg, cfg.eval.split, cfg.train.family, record=record, prepared=prep)
    return time.perf_counter() - t0, prep


def _compile_detail(t: dict) -> str:
    """'trace 12 s, lower 4 s, XLA 87 s, arguments 0.61 GiB, temporaries 3.27 GiB' from compile_timed's times."""
    mem = t.get("memory_gib", {})
    return (f"trace {t['trace_s']:.0f} s, lower {t['lower_s']:.0f} s, XLA {t['xla_compile_s']:.0f} s"
            + (f", arguments {mem['argument']:.2f} GiB, temporaries {mem['temp']:.2f} GiB" if mem else ""))


def _floats(metrics: dict) -> dict:
    return {k: float(np.asarray(v)) for k, v in jax.device_get(metrics).items()}


def _save(ckdir, step, state, cfg, phase, keep, iterations_run=None):
    state = parallel.host_local(state)
    extra = {"key": state["key"], "phase": phase}
    if iterations_run is not None:          # a phase cut by its time budget (train.*_seconds)
        extra["iterations_run"] = int(iterations_run)
    return save_checkpoint(ckdir, step, state["params"], state["opt"], to_dict(cfg), keep=keep, extra=extra)


def _check_resume_config(stored: dict, cfg) -> None:
    from p3nav_jax.checkpoint import config_differences
    diffs = config_differences(with_later_fields(stored), to_dict(cfg), compare=RESUME_COMPARE)
    if diffs:
        raise CheckpointError("cannot resume: the checkpoint was written with a different config:\n  "
                              + "\n  ".join(diffs))


class _NoLog:
    """The JSONL log of processes other than 0 (process 0 writes the run's only one)."""

    def write(self, record: dict) -> None:
        pass

    def close(self) -> None:
        pass


def _write_json(path: Path, obj) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=str))
    os.replace(tmp, path)


_ROW_NAMES = {"model": "P3Nav", "random": "Random waypoints", "forward": "Forward until blocked",
              "expert": "Expert (geodesic oracle)"}


def _eval_policies(cfg) -> tuple[str, ...]:
    """('model', *eval.train_baselines), checked against experiments.eval_policies.POLICIES."""
    from .eval_policies import POLICIES
    bad = [b for b in cfg.eval.train_baselines if b not in POLICIES or b == "model"]
    if bad:
        raise ConfigError(f"eval.train_baselines: {bad} are not baselines; expected a tuple of "
                         f"{[p for p in POLICIES if p != 'model']}")
    return ("model",) + tuple(cfg.eval.train_baselines)


def _eval_instructions(cfg) -> tuple[str, ...]:
    """eval.train_instructions, checked: a non-empty subset of instruction_shuffle.MODES holding 'true' (the
    pictures and the model row read the true instructions)."""
    from .instruction_shuffle import MODES
    modes = tuple(cfg.eval.train_instructions)
    if "true" not in modes or any(m not in MODES for m in modes) or len(set(modes)) != len(modes):
        raise ConfigError(f"eval.train_instructions: {list(modes)}: expected 'true' and optionally 'shuffled' "
                          f"and 'same_start' (distinct), e.g. true,shuffled")
    return modes


def _row_legend(cfg, policy: str, mode: str) -> str:
    """What one row of the end-of-run table is, in words (experiments.eval_policies, instruction_shuffle)."""
    e = cfg.eval
    if mode == "shuffled":
        return ("the same model, each episode's instruction replaced by one of another path of the same house whose "
                "goal lies beyond the success radius of its own (the note above): a model that follows the "
                "instruction loses SR here, a language-blind walking prior keeps it")
    if mode == "same_start":
        return ("the same model, each episode's instruction replaced by one of another path from the same start "
                "viewpoint whose goal lies beyond the success radius (the note above): only the text differs, so "
                "a language-blind policy scores its own row's SR on these episodes and a perfect follower 0")
    return {"model": "the trained model, argmax over its planner's choices, reading the episode's own instruction",
            "random": f"random waypoints (heading uniform, {e.random_min_distance:g} to {e.random_max_distance:g} m "
                      f"away; STOP with probability {e.random_stop_prob:g} per planning step), a lower bound",
            "forward": "FORWARD until blocked, then STOP",
            "expert": "an oracle with privileged geodesics: it walks the shortest viewpoint path to the goal on the "
                      "navigation graph and stops there, an upper bound (about 100 %: a check of the pipeline)"
            }.get(policy, policy)


def eval_mode(cfg) -> str:
    """'discrete' or 'continuous': how the end-of-run evaluation runs the trained family (`eval_data.is_discrete`;
    env.mode is the fine-tuning's mode and does not change it)."""
    from .eval_data import canonical_family, is_discrete
    return "discrete" if is_discrete(cfg, canonical_family(cfg.train.family)) else "continuous"


def eval_family(cfg) -> str:
    """The trained family's name in the end-of-run table (SynR2R for SynR2R-CE run discrete:
    `eval_data.result_family`)."""
    from .eval_data import canonical_family, result_family
    return result_family(cfg, canonical_family(cfg.train.family))


def table_legend(cfg, policies, modes, iterations: dict | None = None, platform: str | None = None) -> str:
    """The lines under the end-of-run table saying what the run was and what its rows are. iterations: the
    iterations each phase ran ({'pretrain': n, 'finetune': n}; default the config's); platform: the device kind
    (default jax's)."""
    from .instruction_shuffle import row_name
    platform = platform or jax.devices()[0].platform
    it = iterations or {}
    P, F = it.get("pretrain", cfg.train.pretrain_iters), it.get("finetune", cfg.train.finetune_iters)
    kind = "A short CPU run" if platform == "cpu" else f"A {platform.upper()} run"
    mode = eval_mode(cfg)
    physics = f" (env.physics={cfg.env.physics})" if mode == "continuous" else ""    # discrete mode never walks
    lines = [f"**What this is.** {kind} of the `{cfg.name}` preset: {P} pretraining iterations at batch "
             f"{cfg.train.pretrain_batch}, {F} fine-tuning iterations at batch {cfg.train.finetune_batch}, "
             f"fine-tuned in {cfg.env.mode} mode, evaluated on {eval_family(cfg)} {cfg.eval.split} in {mode} mode"
             f"{physics}"
             + (", far from the paper's training." if platform == "cpu" else ".") + " Rows:"]
    for p in policies:
        for m in (modes if p == "model" else ("true",)):
            lines.append(f"- *{row_name(_ROW_NAMES.get(p, p), m)}*: {_row_legend(cfg, p, m)}.")
    return "\n".join(lines)


def _evaluate(cfg, params, out: Path, log, prepared=None, iterations: dict | None = None) -> str:
    """The metric table of the trained family (the model with its true and, by default, shuffled instructions
    beside eval.train_baselines, all through one compiled program) and what its rows are, written to out/eval.md
    (`prepared`: the split as `_warm_up_eval` prepared it, so it is not loaded twice; iterations: as
    `table_legend`)."""
    from .evaluate import evaluate, format_tables, prepare
    record = cfg.eval.pictures > 0
    policies, modes = _eval_policies(cfg), _eval_instructions(cfg)
    prep = prepared or prepare(cfg, cfg.eval.split, record=record)      # shared with the pictures
    results, records = evaluate(cfg, params, cfg.eval.split, families=(cfg.train.family,),
                                policies=policies, record=record, progress=False,
                                name_of=lambda p: _ROW_NAMES.get(p, p), prepared=prep, instructions=modes)
    md = format_tables(results) + "\n\n" + table_legend(cfg, policies, modes, iterations)
    (out / "eval.md").write_text(md)
    log(md)
    if record:
        _write_pictures(cfg, prep, records, out / "pictures", log)
    return md


def _write_pictures(cfg, prep, records: dict, out: Path, log) -> None:
    """Strips of the first eval.pictures model episodes of the end-of-run evaluation (experiments.visualize)."""
    from .eval_data import canonical_family, result_family
    from .visualize import write_records
    fam = canonical_family(cfg.train.family)
    # the records are keyed by the family's name in the results (SynR2R for SynR2R-CE run on the graph)
    recs = records[(_ROW_NAMES["model"], result_family(cfg, fam))][:cfg.eval.pictures]
    written = write_records(cfg, prep, fam, recs, out)
    log("pictures: " + ", ".join(str(png) for png, _ in written))


def with_earlier(summary: dict, path: Path, *, resumed: bool, log=print) -> dict:
    """A resumed run's summary keeps those of the processes before it (their compile and phase timings, which
    this process did not see) under 'earlier', oldest first; a fresh run's is left as it is. An unreadable
    earlier summary is reported and dropped rather than stopping a finished run."""
    if not resumed or not path.is_file():
        return summary
    try:
        prev = json.loads(path.read_text())
        if not isinstance(prev, dict):
            raise ValueError(f"expected a JSON object, got {type(prev).__name__}")
    except ValueError as e:
        log(f"warning: the earlier {path} is not readable ({e}); its timings are not kept")
        return summary
    return {**summary, "earlier": list(prev.pop("earlier", [])) + [prev]}


class RunDirectoryLock:
    """An exclusive advisory lock (fcntl.flock) on {run}/.lock for as long as a process trains in the run
    directory: a second `train` on the same directory stops at once instead of interleaving checkpoints. The
    kernel drops the lock when the process dies, so a killed run leaves nothing to clean up."""

    def __init__(self, run_dir: Path):
        self.path = Path(run_dir) / ".lock"
        self.fd = None

    def __enter__(self):
        import fcntl
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = os.read(fd, 64).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise RunDirectoryBusy(f"run directory {self.path.parent} is in use by another process (pid {holder}); "
                                   f"wait for it or pass --out another directory") from None
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        self.fd = fd
        return self

    def __exit__(self, *exc):
        import fcntl
        if self.fd is not None:
            fcntl.flock(self.fd, fcntl.LOCK_UN)
            os.close(self.fd)
            self.fd = None
        return False


class RunDirectoryBusy(FileExistsError):
    """Another process holds the run directory's lock."""


def check_run_inputs(cfg, out: Path, resume: bool, evaluate: bool, log=print) -> str | None:
    """Everything about a run that can be wrong before any work: the baselines, the XLA options, the run
    directory (a writable folder; without --resume, no checkpoints in it), and with --resume the config of the
    checkpoint it continues (the newest intact one; a damaged newer one is reported and skipped) -> that
    checkpoint's path or None. ConfigError / FileExistsError / UserError / CheckpointError."""
    from .compile_timing import parse_xla_options
    from .user_errors import check_output_dir
    _eval_policies(cfg)                 # a bad baseline name fails now, not after training
    _eval_instructions(cfg)
    try:
        parse_xla_options(cfg.train.xla_options)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    check_output_dir(out)
    if cfg.train.waypoint_predictor:    # the frozen predictor is read (and checked) before the dataset is built
        from .train_waypoints import load_predictor
        load_predictor(cfg, cfg.train.waypoint_predictor)
    existing = list_checkpoints(out / "checkpoints")
    if existing and not resume:
        raise FileExistsError(f"{out} already holds checkpoints ({existing[-1][1]}): pass --resume to continue that "
                              f"run, or --out another directory")
    latest = latest_intact_checkpoint(out / "checkpoints", warn=log) if resume and existing else None
    if resume and existing and latest is None:
        raise CheckpointError(f"cannot resume: none of the {len(existing)} checkpoint(s) in {out / 'checkpoints'} "
                              f"reads back intact (move them away to start afresh)")
    if latest is not None:
        _check_resume_config(read_config(latest)[1], cfg)
    return latest


def run_json(resumed_from) -> dict:
    """run.json: code version, command, library versions (jax, jaxlib, mujoco, numpy), XLA_FLAGS, devices."""
    import jaxlib
    import mujoco
    return {"code_version": code_version(), "command": sys.argv, "python": sys.version, "jax": jax.__version__,
            "jaxlib": jaxlib.__version__, "mujoco": mujoco.__version__, "numpy": np.__version__,
            "xla_flags": os.environ.get("XLA_FLAGS", ""), "devices": [str(d) for d in jax.devices()],
            "processes": jax.process_count(), "host": platform.node(),
            "started": time.strftime("%Y-%m-%d %H:%M:%S"), "resumed_from": resumed_from}


def run_training(cfg, out_dir=None, *, resume: bool = False, evaluate: bool | None = None, progress: bool = True,
                 log=print, stop: threading.Event | None = None) -> str | None:
    """Build the data, pretrain, fine-tune (and evaluate); returns the final checkpoint's path. See the module
    docstring. stop: once set, the run ends after the iteration in flight with a checkpoint of that state and
    raises Terminated (SIGTERM sets it; None: an event of the run's own). Raises NonFiniteLoss on a non-finite
    loss, CheckpointError on a resume config mismatch, RunDirectoryBusy when another process trains in the run
    directory."""
    stop = threading.Event() if stop is None else stop
    parallel.maybe_initialize_distributed()
    evaluate = cfg.train.evaluate if evaluate is None else evaluate
    out = Path(out_dir) if out_dir is not None else Path("runs") / cfg.name
    latest = check_run_inputs(cfg, out, resume, evaluate, log)     # a refused run leaves no trace on disk
    if not parallel.is_main_process():
        return _train(cfg, out, latest, resume, evaluate, progress, log, stop)
    with RunDirectoryLock(out):     # a run training here now would have made the checks above stale: refused
        return _train(cfg, out, latest, resume, evaluate, progress, log, stop)


def _train(cfg, out: Path, latest, resume: bool, evaluate: bool, progress: bool, log,
           stop: threading.Event) -> str | None:
    from .build_dataset import build as build_dataset
    from .compile_timing import compile_timed, parse_xla_options
    from .fault_injection import poison_array
    from .make_train import compiled_steps
    from .train_data import load_train_data

    t_start = time.perf_counter()
    tcfg = cfg.train
    xla = parse_xla_options(tcfg.xla_options)
    P, F = int(tcfg.pretrain_iters), int(tcfg.finetune_iters)
    ckdir = out / "checkpoints"
    main_proc = parallel.is_main_process()
    progress = progress and main_proc                     # one progress bar and one log, process 0's
    if not main_proc:
        log = lambda *a, **k: None

    # ---------------------------------------------------------------------------------------- data
    if main_proc:    # a resumed run keeps the data it trained on, even when the generator's sources changed
        build_dataset(cfg, out_root=tcfg.data_root, progress=progress, rebuild_stale=not resume)
        parallel.main_done("dataset")
    else:
        parallel.wait_for_main("dataset")
    t0 = time.perf_counter()
    mesh = parallel.make_mesh() if len(jax.devices()) > 1 else None
    place = (lambda t: parallel.replicate(t, mesh)) if mesh is not None else (
        lambda t: jax.device_put(t, jax.devices()[0]))
    data = place(load_train_data(cfg))
    log(f"data: {data.ep_house.shape[0]} {tcfg.family} train episodes in {data.house_model['geom_pos'].shape[0]} "
        f"houses ({time.perf_counter() - t0:.1f} s); devices: {len(jax.devices())} x {jax.devices()[0].platform}")

    fns, pre_jit, fin_jit = compiled_steps(cfg, mesh)

    # ---------------------------------------------------------------------------------------- state
    if latest is not None:           # the newest intact checkpoint, its config checked (check_run_inputs)
        ck = load_checkpoint(latest)
        step, phase = int(ck["step"]), ck["extra"]["phase"]
        state = {"params": ck["params"], "opt": ck["opt_state"], "key": ck["extra"]["key"]}
        log(f"resuming from {latest} (iteration {step}, {phase})")
    else:
        t0 = time.perf_counter()
        state = parallel.init_on_host(lambda: fns.init(jax.random.key(cfg.seed)), mesh)
        step, phase = 0, "pretrain"
        if main_proc:
            _save(ckdir, 0, state, cfg, phase, tcfg.keep_checkpoints)
        log(f"initialised parameters ({sum(x.size for x in jax.tree_util.tree_leaves(state['params'])):,}) in "
            f"{time.perf_counter() - t0:.1f} s")
    if phase == "pretrain" and step >= P:
        state = finetune_state(fns, state)
        phase = "finetune"
    if main_proc:   # after the resume check: a refused resume leaves the run directory as it was
        _write_json(out / "config.json", to_dict(cfg))
        _write_json(out / "run.json", run_json(latest))
    state = place(state)

    jsonl = JsonlLog(out / "train.jsonl", truncate_after=step if latest is not None else None) if main_proc \
        else _NoLog()
    bar = Progress(P + F, start=step, desc=phase, show=_SHOW[phase], disable=not progress)
    timings = {}
    last_ckpt = latest_checkpoint(ckdir)

    def run_phase(name, start, end, compiled, extra_args, budget_s):
        nonlocal state, last_ckpt
        poison = poison_array(tcfg, name)
        t_run, agent_steps, low_steps, n = 0.0, 0.0, 0.0, 0
        stopped_early, first = False, (0 if name == "pretrain" else P)
        for it in range(start, end):
            t0 = time.perf_counter()
            state, metrics = compiled(state, data, *extra_args(it), np.int32(it), poison)
            m = _floats(metrics)
            dt = time.perf_counter() - t0
            t_run += dt
            n += 1
            agent_steps += m.get("agent_steps", 0.0)
            low_steps += m.get("low_level_steps", 0.0)
            losses = {k: v for k, v in m.items() if k not in _NOT_LOSSES and not k.startswith(_METRICS)}
            stats = {f"metric/{k}": v for k, v in m.items() if k.startswith(_METRICS)}
            if not m["finite"] or not all(math.isfinite(v) for v in losses.values()):
                bad = {f"loss/{k}": v if math.isfinite(v) else str(v) for k, v in losses.items()}
                jsonl.write({"step": it, "phase": name, "event": "non_finite", **bad})
                bar.close()
                raise NonFiniteLoss(it, name, {**losses, "grad_norm": m["grad_norm"]}, last_ckpt)
            bar.update(1, losses)
            over_budget = budget_s > 0 and t_run >= budget_s and it + 1 < end
            terminated = stop.is_set()
            if it == start or (it + 1) % tcfg.log_every == 0 or it + 1 == end or over_budget or terminated:
                rec = {"step": it, "phase": name, "iter": it - first,
                       **{f"loss/{k}": v for k, v in losses.items()}, **stats, "lr": m["lr"],
                       "grad_norm": m["grad_norm"],
                       "agent_steps": m.get("agent_steps", 0.0), "seconds": dt,
                       "it_per_s": n / t_run, "agent_steps_per_s": agent_steps / t_run,
                       "elapsed": time.perf_counter() - t_start}
                if name == "pretrain":
                    rec["stage"], rec["task"] = (1 if it < tcfg.perception_iters else 2), fns.tasks[int(m["task"])]
                else:
                    rec["low_level_steps_per_s"] = low_steps / t_run
                jsonl.write(rec)
            done = it + 1
            if terminated:      # a resumable checkpoint of this state (not the phase-end name), then out
                jsonl.write({"step": it, "phase": name, "event": "terminated", "iterations_run": done - first})
                bar.close()
                raise Terminated(done, name, _save(ckdir, done, state, cfg, name, tcfg.keep_checkpoints)
                                 if main_proc else None)
            if over_budget:
                stopped_early = True
                jsonl.write({"step": it, "phase": name, "event": "time_budget", "iterations_run": done - first,
                             "seconds": t_run, "budget_s": budget_s})
                bar.write(f"{name}: time budget of {budget_s:g} s reached after {done - first} iterations; the "
                          f"phase ends here (checkpoint {end})")
                if main_proc:
                    last_ckpt = _save(ckdir, end, state, cfg, name, tcfg.keep_checkpoints, iterations_run=done - first)
                break
            if main_proc and (done % tcfg.ckpt_every == 0 or done == end):
                last_ckpt = _save(ckdir, done, state, cfg, name, tcfg.keep_checkpoints)
        return {"iterations": n, "seconds": t_run, "it_per_s": n / t_run if t_run else 0.0,
                "agent_steps_per_s": agent_steps / t_run if t_run else 0.0,
                "low_level_steps_per_s": low_steps / t_run if t_run else 0.0, "stopped_early": stopped_early}

    # The fine-tuning step and the evaluation's program compile in worker threads while the pretraining step
    # compiles and runs: XLA compiles outside the GIL, so on a multi-core host the later compiles cost no wall time
    # (on a GPU the compiles are most of a short run's time). Two workers, so the evaluation's compile does
    # not queue behind the fine-tuning's, only with cores to spare (on the 2-core hosts of CI and `make train` a
    # third concurrent compile has no core to run on). The fine-tuning input is spelled as shapes (its state does
    # not exist yet).
    pool = ThreadPoolExecutor(max_workers=2 if (os.cpu_count() or 1) > 2 else 1)
    fin_future = eval_future = None
    fin_args = lambda st: (fin_jit, (st, data, np.int32(P), poison_array(tcfg, "finetune")), xla)
    if tcfg.compile_ahead and step < P + F and F > 0:
        fin_spec = _spec(jax.eval_shape(lambda s: finetune_state(fns, s), state), state)
        fin_future = pool.submit(compile_timed, *fin_args(fin_spec))
    if tcfg.compile_ahead and evaluate and main_proc:
        eval_future = pool.submit(_warm_up_eval, cfg)
    stopped = True
    restore_sigterm = _catch_sigterm(stop)
    try:
        if phase == "pretrain" and step < P:
            t0 = time.perf_counter()
            bar.write("compiling the pretraining step (one program for both stages) ...")
            pre_c, pre_times = compile_timed(pre_jit, (state, data, np.int32(1), np.int32(0),
                                                       poison_array(tcfg, "pretrain")), xla, log=bar.write)
            timings["pretrain_compile_s"] = time.perf_counter() - t0
            timings["pretrain_compile"] = pre_times
            bar.write(f"compiled in {timings['pretrain_compile_s']:.0f} s ({_compile_detail(pre_times)})")
            bar.restart_clock()
            timings["pretrain"] = run_phase("pretrain", step, P, pre_c,
                                            lambda it: (np.int32(1 if it < tcfg.perception_iters else 2),),
                                            tcfg.pretrain_seconds)
            step = P
            if main_proc:
                _save(out / "pretrained", P, state, cfg, "pretrain", 1)
            state = place(finetune_state(fns, state))
            phase = "finetune"
        if phase == "finetune" and step < P + F:
            t0 = time.perf_counter()
            bar.set_phase("finetune", _SHOW["finetune"])
            bar.write("compiling the fine-tuning step (teacher + student rollouts in the MJX environment) ...")
            fin_c, fin_times = fin_future.result() if fin_future is not None else compile_timed(*fin_args(state))
            timings["finetune_compile_s"] = fin_times["compile_s"]
            timings["finetune_compile"] = fin_times
            timings["finetune_compile_wait_s"] = time.perf_counter() - t0
            bar.write(f"compiled in {timings['finetune_compile_s']:.0f} s ({_compile_detail(fin_times)}; waited "
                      f"{timings['finetune_compile_wait_s']:.0f} s)")
            bar.restart_clock()
            timings["finetune"] = run_phase("finetune", step, P + F, fin_c, lambda it: (), tcfg.finetune_seconds)
            step = P + F
        stopped = False
    finally:
        restore_sigterm()
        # a stopped run (non-finite loss, interrupt) does not wait for a background compile it will never use
        pool.shutdown(wait=not stopped, cancel_futures=True)
        bar.close()
        jsonl.close()
    final_path = latest_checkpoint(ckdir)

    records = read_jsonl(out / "train.jsonl") if main_proc else []
    if records:
        plot_curves([r for r in records if "event" not in r], out / "loss_curves.png", _PANELS)
    timings["total_s"] = time.perf_counter() - t_start
    summary = {"final_checkpoint": final_path, "iterations": step, "timings": timings,
               "last": {ph: next((r for r in reversed(records) if r.get("phase") == ph and "event" not in r), None)
                        for ph in ("pretrain", "finetune")}}
    if main_proc:
        summary = with_earlier(summary, out / "summary.json", resumed=latest is not None, log=log)
        _write_json(out / "summary.json", summary)
    for ph in ("pretrain", "finetune"):
        if ph in timings:
            t = timings[ph]
            last = summary["last"][ph] or {}
            shown = {k[5:]: v for k, v in last.items() if k.startswith("loss/")}
            log(f"{ph}: {t['iterations']} iterations, {t['it_per_s']:.3f} it/s, {t['agent_steps_per_s']:.2f} agent "
                f"steps/s (compile {timings.get(ph + '_compile_s', 0):.0f} s); last losses: "
                f"{format_losses(shown, _SHOW[ph])}")
    if evaluate and main_proc:
        warmed = None
        if eval_future is not None and not eval_future.cancelled():
            warmed = eval_future.result()                        # prepared and compiled during training
        if warmed is not None:
            timings["eval_warm_up_s"] = warmed[0]
        t0 = time.perf_counter()
        # said before it starts: on a GPU a continuous-mode evaluation takes minutes, and a run cut in it
        # should show that it got there (eval.log_steps adds a line per planning step)
        rows = [p if p != "model" else "model (" + ", ".join(_eval_instructions(cfg)) + " instructions)"
                for p in _eval_policies(cfg)]
        log(f"evaluating {cfg.train.family} {cfg.eval.split} ({', '.join(rows)}; program "
            + (f"prepared and compiled during training in {warmed[0]:.0f} s)" if warmed else "compiles now)"))
        params = jax.device_get(parallel.host_local(state["params"]))
        ran = {ph: timings[ph]["iterations"] for ph in ("pretrain", "finetune") if ph in timings}
        ran = ran if latest is None else None     # a resumed run did not see every iteration: the config's counts
        _evaluate(cfg, params, out, log, prepared=None if warmed is None else warmed[1], iterations=ran)
        timings["eval_s"] = time.perf_counter() - t0
        log(f"evaluation took {timings['eval_s']:.0f} s")
        _write_json(out / "summary.json", {**summary, "timings": timings})
    if evaluate:     # the evaluation runs on process 0 alone; the others wait for it (no deadline)
        parallel.main_done("evaluation") if main_proc else parallel.wait_for_main("evaluation")
    log(f"run directory {out} ({time.perf_counter() - t_start:.0f} s in all)")
    return final_path


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_config_arguments(ap, default=None)
    ap.add_argument("--resume", action="store_true", help="continue from the last checkpoint in the run directory "
                    "(a fresh start if there is none)")
    ap.add_argument("--out", default=None, help="run directory (default runs/NAME)")
    ap.add_argument("--no-eval", action="store_true", help="skip the evaluation at the end")
    ap.add_argument("--quiet", action="store_true", help="no progress bars")
    return ap


def _exit_now(code: int) -> int:
    """Exit with `code` at once when a background compile is still running: the interpreter would otherwise join
    its worker thread at exit (minutes of XLA work for a program that will never run). Everything the run writes
    is closed or atomically written by then; only stdio needs flushing."""
    if threading.active_count() > 1:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code


def main(argv=None) -> int:
    """The CLI: 0 done, 2 a user error (one line on stderr, before any compilation), 3 a non-finite loss, 143 stopped
    by SIGTERM (its state checkpointed)."""
    from .user_errors import USER_ERRORS, one_line
    args = _parser().parse_args(argv)
    try:
        cfg = get_config(args.config, args.set)
        run_training(cfg, args.out, resume=args.resume, evaluate=False if args.no_eval else None,
                     progress=not args.quiet)
    except NonFiniteLoss as e:
        print(f"error: {e}", file=sys.stderr)
        return _exit_now(3)
    except Terminated as e:
        print(f"stopped: {e}", file=sys.stderr)
        return _exit_now(128 + signal.SIGTERM)
    except USER_ERRORS as e:     # raised before any background compile starts: a plain return
        print(f"error: {one_line(e)}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
