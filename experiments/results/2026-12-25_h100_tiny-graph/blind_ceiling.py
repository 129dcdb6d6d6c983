"""The best SR a language-blind policy can reach on a SynR2R-CE split, from the episode files alone.

A policy that does not read the instruction takes the same route from the same start pose whatever the goal, so
of the episodes sharing a start pose it can succeed at most on those whose goals lie within the success radius of
its one stopping point. With the goals of a start at least twice the radius apart along the floor
(data.goal_separation >= 2 x env.success_distance) no point lies within the radius of two of them, so the bound
is, per start, the largest number of episodes sharing one goal. With closer goals (or a single goal per start)
the bound counts every episode of a start whose goals are not that far apart as reachable, i.e. it stays an upper
bound.

    python experiments/results/2026-12-25_h100_tiny-graph/blind_ceiling.py DATA_ROOT/<dataset>/episodes/SynR2R-CE \
        [--separation 6.0] [--splits train,val_unseen]
"""
import argparse
import collections
import gzip
import json
from pathlib import Path


def ceiling(episodes: list[dict], separation: float, radius: float = 3.0) -> tuple[float, int, int]:
    """(upper bound on a blind policy's SR, starts, episodes)."""
    by_start = collections.defaultdict(collections.Counter)
    for e in episodes:
        start = (e["scene_id"], tuple(round(x, 3) for x in e["start_position"]),
                 tuple(round(x, 4) for x in e["start_rotation"]))
        by_start[start][tuple(round(x, 3) for x in e["goals"][0]["position"])] += 1
    reachable = 0
    for goals in by_start.values():
        reachable += max(goals.values()) if separation >= 2 * radius else sum(goals.values())
    return reachable / len(episodes), len(by_start), len(episodes)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("folder", type=Path)
    ap.add_argument("--separation", type=float, default=6.0)
    ap.add_argument("--splits", default="train,val_unseen")
    a = ap.parse_args()
    for split in a.splits.split(","):
        eps = json.load(gzip.open(a.folder / f"{split}.json.gz"))["episodes"]
        c, starts, n = ceiling(eps, a.separation)
        print(f"{split:12s} episodes {n:5d}  start poses {starts:5d}  blind SR <= {100 * c:.1f} %")


if __name__ == "__main__":
    main()
