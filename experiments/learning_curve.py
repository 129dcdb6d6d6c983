"""Validation SR against training wall time: every checkpoint of a run directory evaluated on one split, with its
true, shuffled and same-start instructions, through one compiled rollout program (the parameters are its argument),
and how the true row's successes split into reaching one of the start's goals and choosing the instructed one
(`instruction_shuffle.start_goal_choice`).

    python -m experiments.learning_curve --config NAME --run runs/NAME [--split val_unseen] [--set KEY=VALUE ...]

Writes {run}/learning_curve.json ({"points": [{step, phase, phase_iterations, elapsed_s, sr, sr_ci, spl, ne,
sr_shuffled, sr_same_start, sr_true_same_start, reached_start_goal, chose_instructed, goals_per_start, ...}],
"split", "episodes", ...}) after each checkpoint
(atomically, so a cut run keeps the points it has) and {run}/learning_curve.png (SR, shuffled and same-start SR, in
%, against elapsed seconds). Same-start: donors from the episode's own start (`instruction_shuffle`), with the true
SR of those same episodes beside it in the JSON (None where the split has none). elapsed_s is the run's wall clock
at the checkpoint's iteration as train.jsonl logged it (seconds since the run started: data loading and compiles
included), the last logged record at or before the checkpoint's step. A checkpoint that ends a phase cut by its
time budget is named by the phase's planned end; `phase_iterations` says the iterations its phase really ran up to
the checkpoint; `checkpoint` is its path relative to the run directory (the JSON stays true when the folder is
copied off the machine that trained). Keep the checkpoints with train.keep_checkpoints (and write them with
train.ckpt_every) when the curve is wanted.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

from envs_mjx.dataset import atomic_write_json
from p3nav_jax.checkpoint import list_checkpoints

from . import evaluate as E
from . import instruction_shuffle as IS
from .configs import add_config_arguments
from .logging_utils import plot_curves, read_jsonl
from .user_errors import UserError, check_input_path, cli_main


def _logged_at(records: list[dict], step: int) -> dict:
    """The last training record at or before `step` (the first record when none is)."""
    before = [r for r in records if "step" in r and r["step"] <= step and "elapsed" in r]
    return before[-1] if before else records[0]


def curve_point(cfg, params, prep, split: str) -> dict:
    """SR, its interval, SPL and NE of the model with its true instructions; SR with shuffled ones; and SR with
    same-start ones beside the true SR of the same episodes (`sr_same_start`, `sr_true_same_start`; None where no
    episode of the split has a same-start donor)."""
    modes = ("true", "shuffled", "same_start")
    res, recs = E.evaluate(cfg, params, split, ("r2r",), ("model",), prepared=prep, record=prep.spec.record,
                           instructions=modes)
    rows = {m: IS.row_name("P3Nav", m) for m in modes}
    (label, by_split), = res[rows["true"]].items()
    true, shuf = by_split[split], res[rows["shuffled"]][label][split]
    point = {"sr": true["sr"], "sr_ci": true["sr_ci"], "spl": true["spl"], "ne": true["ne"], "n": true["n"],
             "sr_shuffled": shuf["sr"], "sr_shuffled_ci": shuf["sr_ci"], "n_shuffled": shuf["n"],
             "dropped_shuffled": shuf["dropped"], "sr_same_start": None, "sr_true_same_start": None,
             "n_same_start": 0, "eval_seconds": sum(res[r][label][split]["seconds"] for r in rows.values() if r in res)}
    if rows["same_start"] in res:
        same = res[rows["same_start"]][label][split]
        ids = {r["episode_id"] for r in recs[(rows["same_start"], label)]}
        own = [r["metrics"]["sr"] for r in recs[(rows["true"], label)] if r["episode_id"] in ids]
        point.update(sr_same_start=same["sr"], sr_true_same_start=float(np.mean(own)), n_same_start=same["n"])
    choice = IS.start_goal_choice(E._family_episodes(cfg, prep, E.D.canonical_family("r2r")),
                                  recs[(rows["true"], label)], cfg.env.success_distance)
    point.update(reached_start_goal=choice["reached"], chose_instructed=choice["chose"],
                 goals_per_start=choice["goals_per_start"])
    return point


def _choice_text(point: dict) -> str:
    q = point["chose_instructed"]
    return (f"  reached a goal of the start {100 * point['reached_start_goal']:.1f}, the instructed one of those "
            + ("-" if q is None else f"{100 * q:.1f}") + f" ({point['goals_per_start']:.1f} goals per start)")


def _same_start_text(point: dict) -> str:
    if point["sr_same_start"] is None:
        return ""
    return (f"  same-start {100 * point['sr_same_start']:.1f} (own {100 * point['sr_true_same_start']:.1f} "
            f"on those {point['n_same_start']})")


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
                 "elapsed_s": rec["elapsed"], "checkpoint": os.path.relpath(path, run)}
        point.update(curve_point(cfg, params, prep, split))
        out["points"].append(point)
        out["episodes"] = point["n"]
        atomic_write_json(run / "learning_curve.json", out, indent=1)
        print(f"step {step:>7} ({point['phase']} iteration {point['phase_iterations']}, "
              f"{point['elapsed_s']:.0f} s): SR {100 * point['sr']:.1f} "
              f"[{100 * point['sr_ci'][0]:.1f}, {100 * point['sr_ci'][1]:.1f}]  shuffled "
              f"{100 * point['sr_shuffled']:.1f}" + _same_start_text(point) + _choice_text(point)
              + f"  ({point['eval_seconds']:.1f} s)",
              flush=True)
    curve = [{"phase": "val", "step": p["elapsed_s"], "sr/true": 100 * p["sr"],
              "sr/shuffled": 100 * p["sr_shuffled"],
              **({} if p["sr_same_start"] is None else {"sr/same_start": 100 * p["sr_same_start"]})}
             for p in out["points"]]
    keys = ["sr/true", "sr/shuffled"] + (["sr/same_start"] if any("sr/same_start" in c for c in curve) else [])
    plot_curves(curve, run / "learning_curve.png",
                [(f"{split} SR (%): true, shuffled and same-start instructions", "val", keys)],
                x_title="seconds since the run started")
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
