"""Score a VLN-CE predictions file against a `{split}_gt.json.gz` file:
`python -m experiments.score PREDICTIONS GT_FILE [--episodes SPLIT_FILE] [--out DIR] [--allow-missing]`.

PREDICTIONS: {episode_id: [{"position": [x, y, z], "heading": h, "stop": bool}, ...]} (what
`experiments.evaluate` writes, VLN-CE's leaderboard format); GT_FILE: VLN-CE's {episode_id: {"locations",
"forward_steps", "actions"}}; SPLIT_FILE (optional): the `{split}.json.gz` episodes, for the goal position and
the geodesic start-goal distance (without it the goal is the last gt location and the shortest path length is
the gt path's length, which for R2R-CE's shortest-path follower is the geodesic up to its 0.25 m steps).

Metrics per episode, VLN-CE's names and definitions (docs/reference.md), with Euclidean distances in the
habitat frame (no simulator here: VLN-CE's distance_to_goal is geodesic, so on a house where the straight line
to the goal is blocked these are lower bounds of VLN-CE's distance_to_goal):
distance_to_goal (final position), success (stopped and distance_to_goal < 3 m), oracle_success (some pose
within 3 m), spl (success * l / max(l, path_length)), ndtw (exp(-DTW(path, gt locations) / (|gt| * 3))),
sdtw (success * ndtw), path_length. Outputs: {out}/{stem}_per_episode.json ({episode_id: metrics}) and
{out}/{stem}_stats.json (the means under VLN-CE's keys plus "episodes"), stem = the predictions file's name
without .json; printed: the stats.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from envs_mjx import episodes_io as eio
from envs_mjx.dataset import atomic_write_json

from .user_errors import UserError, check_input_path, check_output_dir, cli_main

__all__ = ["SUCCESS_DISTANCE", "STATS_KEYS", "dtw", "dtw_batch", "episode_metrics", "read_predictions", "score",
           "stats", "main"]

SUCCESS_DISTANCE = 3.0
STATS_KEYS = ("distance_to_goal", "success", "spl", "oracle_success", "ndtw", "sdtw", "path_length")


def dtw(a: np.ndarray, b: np.ndarray) -> float:
    """Exact dynamic time warping cost between paths a (N, D) and b (M, D), Euclidean point cost."""
    return float(dtw_batch([a], [b])[0])


def dtw_batch(paths: list, refs: list, chunk: int = 256) -> np.ndarray:
    """DTW costs of pairs (paths[e] (N_e, D), refs[e] (M_e, D)) -> (E,). The recursion runs along
    anti-diagonals, each one vectorised over the cells and over a chunk of episodes padded to its longest
    (padding cells lie beyond (N_e, M_e), which depends only on cells before it)."""
    out = np.empty(len(paths))
    for s in range(0, len(paths), chunk):
        ps, rs = paths[s:s + chunk], refs[s:s + chunk]
        n, m = max(len(p) for p in ps), max(len(r) for r in rs)
        a = np.stack([np.pad(p, ((0, n - len(p)), (0, 0)), mode="edge") for p in ps])
        b = np.stack([np.pad(r, ((0, m - len(r)), (0, 0)), mode="edge") for r in rs])
        cost = np.linalg.norm(a[:, :, None, :] - b[:, None, :, :], axis=-1)          # (E, n, m)
        acc = np.full((len(ps), n + 1, m + 1), np.inf)
        acc[:, 0, 0] = 0.0
        for k in range(2, n + m + 1):                  # cells (i, j), 1-based, with i + j = k
            i = np.arange(max(1, k - m), min(n, k - 1) + 1)
            j = k - i
            best = np.minimum(np.minimum(acc[:, i - 1, j], acc[:, i, j - 1]), acc[:, i - 1, j - 1])
            acc[:, i, j] = cost[:, i - 1, j - 1] + best
        rows = np.arange(len(ps))
        out[s:s + len(ps)] = acc[rows, [len(p) for p in ps], [len(r) for r in rs]]
    return out


def _path_length(p: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0


def episode_metrics(path: np.ndarray, stopped: bool, reference: np.ndarray, goal: np.ndarray,
                    shortest: float, dtw_cost: float | None = None) -> dict:
    """VLN-CE metrics of one episode: path (T, 3) predicted positions, reference (R, 3) gt locations, goal (3,),
    shortest: the start-goal geodesic (m); dtw_cost: DTW(path, reference) when computed already."""
    d_goal = np.linalg.norm(path - goal, axis=1)
    length = _path_length(path)
    success = float(bool(stopped) and d_goal[-1] < SUCCESS_DISTANCE)
    cost = dtw(path, reference) if dtw_cost is None else dtw_cost
    ndtw = math.exp(-cost / (len(reference) * SUCCESS_DISTANCE))
    return {"distance_to_goal": float(d_goal[-1]), "success": success,
            "spl": success * shortest / max(shortest, length) if max(shortest, length) > 0 else success,
            "oracle_success": float((d_goal < SUCCESS_DISTANCE).any()), "ndtw": ndtw, "sdtw": success * ndtw,
            "path_length": length}


def read_predictions(path) -> dict[str, dict]:
    """{episode_id: {'path': (T, 3) habitat positions, 'stop': bool}}; UserError naming the file and episode."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise UserError(f"{path}: not a JSON file ({e})") from None
    if not isinstance(data, dict) or not data:
        raise UserError(f"{path}: expected a non-empty object keyed by episode_id")
    out = {}
    for eid, steps in data.items():
        where = f"{path}: episode {eid!r}"
        if not isinstance(steps, list) or not steps:
            raise UserError(f"{where}: expected a non-empty list of steps")
        if not all(isinstance(x, dict) and "position" in x for x in steps):
            raise UserError(f"{where}: expected steps {{'position', 'heading', 'stop'}}")
        try:
            pts = eio.points(where, "position", [x["position"] for x in steps])
        except eio.EpisodeFormatError as e:
            raise UserError(str(e)) from None
        out[str(eid)] = {"path": pts, "stop": bool(steps[-1].get("stop", False))}
    return out


def _targets(gt: dict, episodes_file) -> dict[str, tuple[np.ndarray, float]]:
    """episode_id -> (goal position, shortest-path length) from the episodes file or else the gt paths."""
    if episodes_file is None:
        return {eid: (rec["locations"][-1], _path_length(rec["locations"])) for eid, rec in gt.items()}
    eps, _ = eio.read_episodes(str(episodes_file))
    return {str(e.episode_id): (np.asarray(e.goals[0]["position"], np.float64), float(e.geodesic_distance))
            for e in eps}


def score(predictions: dict, gt: dict, episodes_file=None, allow_missing: bool = False) -> dict[str, dict]:
    """Per-episode metrics {episode_id: metrics} of every predicted episode (see module docstring)."""
    unknown = sorted(set(predictions) - set(gt))
    if unknown:
        raise UserError(f"predictions of episodes the gt file does not have: {unknown[:5]}"
                        f"{' ...' if len(unknown) > 5 else ''} ({len(unknown)})")
    missing = sorted(set(gt) - set(predictions))
    if missing and not allow_missing:
        raise UserError(f"{len(missing)} gt episode(s) have no prediction (e.g. {missing[:3]}); pass "
                        f"--allow-missing to score the predicted ones alone")
    targets = _targets(gt, episodes_file)
    no_target = [e for e in predictions if e not in targets]
    if no_target:
        raise UserError(f"the episodes file has no episode(s) {no_target[:5]}")
    ids = list(predictions)
    costs = dtw_batch([predictions[e]["path"] for e in ids], [gt[e]["locations"] for e in ids])
    return {eid: episode_metrics(predictions[eid]["path"], predictions[eid]["stop"], gt[eid]["locations"],
                                 *targets[eid], dtw_cost=c) for eid, c in zip(ids, costs)}


def stats(per_episode: dict[str, dict]) -> dict:
    """Means under VLN-CE's keys, plus the episode count."""
    rows = list(per_episode.values())
    return {**{k: float(np.mean([r[k] for r in rows])) for k in STATS_KEYS}, "episodes": len(rows)}


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("predictions", help="predictions JSON ({episode_id: [{position, heading, stop}, ...]})")
    ap.add_argument("gt", help="VLN-CE {split}_gt.json.gz")
    ap.add_argument("--episodes", default=None, help="the split's episodes {split}.json.gz (goals, geodesics)")
    ap.add_argument("--out", default=None, help="output folder (default: the predictions file's)")
    ap.add_argument("--allow-missing", action="store_true", help="score a subset of the gt episodes")
    args = ap.parse_args(argv)
    pred_path = check_input_path(args.predictions, "predictions", "file")
    check_input_path(args.gt, "gt file", "file")
    if args.episodes is not None:
        check_input_path(args.episodes, "--episodes", "file")
    out = check_output_dir(args.out or pred_path.parent)
    predictions = read_predictions(pred_path)
    gt = eio.read_gt(args.gt)
    per_ep = score(predictions, gt, args.episodes, args.allow_missing)
    st = stats(per_ep)
    stem = pred_path.name[:-5] if pred_path.name.endswith(".json") else pred_path.name
    atomic_write_json(out / f"{stem}_per_episode.json", per_ep, indent=1)
    atomic_write_json(out / f"{stem}_stats.json", st, indent=1)
    print(" ".join(f"{k} {v:.4f}" if isinstance(v, float) else f"{k} {v}" for k, v in st.items()))
    return st


if __name__ == "__main__":
    sys.exit(cli_main(main))
