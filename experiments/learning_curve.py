"""Validation SR against training wall time: every checkpoint of a run directory evaluated on one split, with its
true and its shuffled instructions, through one compiled rollout program (the parameters are its argument).

    python -m experiments.learning_curve --config NAME --run runs/NAME [--split val_unseen] [--set KEY=VALUE ...]

Writes {run}/learning_curve.json ({"points": [{step, phase, elapsed_s, sr, sr_ci, spl, ne, sr_shuffled, ...}],
"split", "episodes", "houses", ...}) after each checkpoint (atomically, so a cut run keeps the points it has) and
{run}/learning_curve.png (SR and shuffled SR, in %, against elapsed seconds). elapsed_s is the run's wall clock at
the checkpoint's iteration as train.jsonl logged it (seconds since the run started: data loading and compiles
included), the last logged record at or before the checkpoint's step. A checkpoint that ends a phase cut by its
time budget is named by the phase's planned end; its point says the iterations the phase really ran
(`phase_iterations`, for every point: iterations of its phase up to the checkpoint). Keep the checkpoints with
train.keep_checkpoints (and write them with train.ckpt_every) when the curve is wanted.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from envs_mjx.dataset import atomic_write_json
from p3nav_jax.checkpoint import list_checkpoints

from . import evaluate as E
from .configs import add_config_arguments
from .logging_utils import plot_curves, read_jsonl
from .user_errors import UserError, check_input_path, cli_main


def _logged_at(records: list[dict], step: int) -> dict:
    """The last training record at or before `step` (the first record when none is)."""
    before = [r for r in records if "step" in r and r["step"] <= step and "elapsed" in r]
    return before[-1] if before else records[0]


def curve_point(cfg, params, prep, split: str) -> dict:
    """SR, its interval, SPL and NE of the model with its true instructions, and SR with shuffled ones."""
    rec = prep.spec.record
    true, _ = E.evaluate_split(cfg, params, split, "r2r", prepared=prep, record=rec, instructions="true")
    shuf, _ = E.evaluate_split(cfg, params, split, "r2r", prepared=prep, record=rec, instructions="shuffled")
    return {"sr": true["sr"], "sr_ci": true["sr_ci"], "spl": true["spl"], "ne": true["ne"], "n": true["n"],
            "sr_shuffled": shuf["sr"], "sr_shuffled_ci": shuf["sr_ci"], "n_shuffled": shuf["n"],
            "dropped_shuffled": shuf["dropped"], "eval_seconds": true["seconds"] + shuf["seconds"]}


def run_curve(cfg, run: Path, split: str = "val_unseen", prepared=None) -> dict:
    """Evaluate every checkpoint of run/checkpoints (ascending) and write the JSON and the PNG; -> the JSON.
    prepared: `evaluate.prepare(cfg, split)` to use (default: made here)."""
    ckpts = list_checkpoints(run / "checkpoints")
    if not ckpts:
        raise UserError(f"--run {run}: no checkpoints under {run / 'checkpoints'}")
    log = run / "train.jsonl"
    records = [r for r in read_jsonl(log) if "event" not in r] if log.exists() else []
    if not records:
        raise UserError(f"--run {run}: no training records in {log} (the curve's x axis)")
    prep = prepared or E.prepare(cfg, split)
    out = {"config": cfg.name, "split": split, "family": "r2r", "points": []}
    for step, path in ckpts:
        params, info = E.load_params(cfg, path)
        rec = _logged_at(records, step)
        phase = rec.get("phase", "")
        ran = info["iterations_run"]
        start = cfg.train.pretrain_iters if phase == "finetune" else 0     # global numbering: fine-tuning from P
        point = {"step": step, "phase": phase, "phase_iterations": max(step - start, 0) if ran is None else ran,
                 "elapsed_s": rec["elapsed"], "checkpoint": path}
        point.update(curve_point(cfg, params, prep, split))
        out["points"].append(point)
        out["episodes"] = point["n"]
        atomic_write_json(run / "learning_curve.json", out, indent=1)
        print(f"step {step:>7} ({point['phase']} iteration {point['phase_iterations']}, "
              f"{point['elapsed_s']:.0f} s): SR {100 * point['sr']:.1f} "
              f"[{100 * point['sr_ci'][0]:.1f}, {100 * point['sr_ci'][1]:.1f}]  shuffled "
              f"{100 * point['sr_shuffled']:.1f}  ({point['eval_seconds']:.1f} s)", flush=True)
    curve = [{"phase": "val", "step": p["elapsed_s"], "sr/true": 100 * p["sr"],
              "sr/shuffled": 100 * p["sr_shuffled"]} for p in out["points"]]
    plot_curves(curve, run / "learning_curve.png",
                [(f"{split} SR (%): true and shuffled instructions", "val",
                  ["sr/true", "sr/shuffled"])], x_title="seconds since the run started")
    return out


def main(argv=None) -> int:
    """The CLI; bad input (config, --run, --split, a checkpoint of another model) is one line and status 2,
    before anything compiles (`user_errors.cli_main`)."""
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_config_arguments(ap, default=None)
    ap.add_argument("--run", required=True, help="run directory (its checkpoints/ and train.jsonl)")
    ap.add_argument("--split", default="val_unseen", help="split to evaluate (default val_unseen)")
    args = ap.parse_args(argv)
    from envs_mjx.episodes import SPLITS
    from .configs import get_config
    cfg = get_config(args.config, args.set)
    if args.split not in SPLITS:
        raise UserError(f"--split {args.split!r}: expected one of {', '.join(SPLITS)}")
    run_curve(cfg, check_input_path(args.run, "--run", "dir"), args.split)
    return 0


if __name__ == "__main__":
    sys.exit(cli_main(main))
