"""Shuffled instructions: does the model follow the instruction, or only walk a prior of the house?

`python -m experiments.evaluate --instructions shuffled` (or `true,shuffled`, both rows in one table) evaluates
the model with each episode's instruction replaced by the instruction of ANOTHER path in the SAME house: the
start pose, the house and the goal the metrics score against stay those of the episode, only the text changes.
A model that reads the instruction should lose much of its SR; a language-blind walking prior keeps it.

- Same house: a donor from another house would describe rooms and objects that are not there, which tests
  something else (robustness to nonsense), not whether the text steers the agent.
- Another path: R2R keeps several instructions per path, and a donor of the same path would describe the same
  route. The path key of an episode (`path_key`) is its reference viewpoints and, for SynREVERIE, its target
  object (REVERIE's text names the target only, so two starts of one target share their instruction's meaning).
- A permutation where one exists (`derangement_within_houses`): every instruction of the house is used exactly
  once, so the shuffled row sees the same distribution of instructions as the true one. It exists when no path
  holds more than half of the house's episodes; otherwise each episode draws a donor of another path at random
  (with replacement).
- Another goal: a donor path whose goal lies within the success radius of the episode's goal (env.success_distance,
  geodesic) is no donor: its instruction leads where the episode's does, so following it succeeds. In the tiny
  houses 43 % of the other paths of a house ended within 3 m of an episode's goal, which put a perfect
  instruction follower's shuffled SR near 43 % (issue 40).
- Dropped: an episode whose house has no other path ending farther than that has no donor. It is left out of the
  shuffled row (rather than kept with its own instruction, which would inflate the row towards the true one), and
  the count is reported (metrics 'dropped', the table's note).
- Same start (`--instructions same_start`, a diagnostic beside the issue's row): donors restricted further to paths
  that start at the episode's start viewpoint (`start_key`; the data give several goals per start). The donor's
  text is then a valid instruction from the very pose the agent stands at, to a goal beyond the success radius, so
  the instruction is the only input that differs: a deterministic language-blind policy walks exactly as with its
  own instruction (the row equals the true row on its episodes), a perfect follower fails every episode. With
  donors of any start (the shuffled row) the text mostly describes a route from elsewhere (4 of 88 donors shared
  the start on make train's val_unseen), which a model may answer with its prior. Episodes whose start has no
  such path are dropped and counted, as above.
- Deterministic: the donors are a function of the episodes' order, their house and path keys and `eval.seed`
  (per house `np.random.default_rng([seed, crc32(house)])`, no Python `hash`, which is salted per process).
"""
from __future__ import annotations

import dataclasses
import zlib
from typing import Hashable, Sequence

import numpy as np

from .user_errors import UserError

__all__ = ["MODES", "SHUFFLED_SUFFIX", "SUFFIXES", "parse_instructions", "derangement_within_houses", "path_key",
           "start_key", "goals_far", "shared_start", "shuffle_episodes", "start_goal_choice", "row_name", "file_tag"]

MODES = ("true", "shuffled", "same_start")
PERMUTATION_TRIES = 16      # permutations drawn per house before per-episode draws (derangement_within_houses)
SHUFFLED_SUFFIX = ", shuffled instructions"
SUFFIXES = {"shuffled": SHUFFLED_SUFFIX, "same_start": ", same-start instructions"}   # row name per mode


def parse_instructions(text: str) -> list[str]:
    """`--instructions` value -> the modes in order, duplicates removed: 'true', 'shuffled', 'true,shuffled',
    'true,shuffled,same_start', ... UserError (one line, naming the option and the expected form) otherwise."""
    modes = [m.strip() for m in str(text).split(",")]
    if not modes or any(m not in MODES for m in modes):
        raise UserError(f"--instructions {text!r}: expected comma-separated modes out of {', '.join(MODES)} "
                        f"(e.g. true,shuffled)")
    return list(dict.fromkeys(modes))


def derangement_within_houses(houses: Sequence[Hashable], paths: Sequence[Hashable], seed: int,
                              far: np.ndarray | None = None) -> np.ndarray:
    """(n,) int64 donor index of each of n episodes: an episode of the same house with another path key, or -1
    where the house has a single path. houses, paths: (n,) hashable keys (a path key only compares within its
    house); seed: eval.seed; far: None, or (n, n) bool, far[i, j] whether j may give i its instruction (j's goal
    far enough from i's): donors are then also far, and an episode with no far donor gets -1.

    Per house, with n_h episodes in groups of equal path key, m the largest group: when 2 m <= n_h the donors are a
    permutation of the house's episodes (the groups laid out contiguously in a random order, each shuffled, then
    a cyclic shift by d, d uniform in [m, n_h - m]: a group of size s <= m is left by any shift with
    s <= d <= n_h - s, so no episode receives an instruction of its own path); otherwise uniform draws from the
    other paths' episodes, with replacement (no permutation exists). With `far`, a permutation is kept only if
    every donor is far (the first draw is the one without `far`; up to PERMUTATION_TRIES draws); otherwise each
    episode draws uniformly from its far donors of other paths, with replacement."""
    n = len(houses)
    if len(paths) != n:
        raise ValueError(f"houses, paths: expected equal lengths, got {n} and {len(paths)}")
    donor = np.full(n, -1, np.int64)
    by_house: dict = {}
    for i, h in enumerate(houses):
        by_house.setdefault(h, []).append(i)
    if far is not None and np.shape(far) != (n, n):
        raise ValueError(f"far: expected shape ({n}, {n}), got {np.shape(far)}")
    ok = np.ones((n, n), bool) if far is None else np.asarray(far, bool)
    for h, idx in by_house.items():
        groups: dict = {}
        for i in idx:
            groups.setdefault(paths[i], []).append(i)
        if len(groups) < 2:
            continue
        rng = np.random.default_rng([int(seed), zlib.crc32(repr(h).encode())])
        glist = [groups[k] for k in groups]
        m = max(len(g) for g in glist)
        placed = False
        for _ in range(PERMUTATION_TRIES if 2 * m <= len(idx) else 0):
            order = []
            for g in rng.permutation(len(glist)):
                order += [glist[g][k] for k in rng.permutation(len(glist[g]))]
            d = int(rng.integers(m, len(order) - m + 1))
            pairs = [(i, order[(k + d) % len(order)]) for k, i in enumerate(order)]
            if all(ok[i, j] for i, j in pairs):
                for i, j in pairs:
                    donor[i] = j
                placed = True
                break
        if not placed:
            for i in idx:
                others = [j for j in idx if paths[j] != paths[i] and ok[i, j]]
                if others:
                    donor[i] = others[int(rng.integers(len(others)))]
    return donor


def path_key(ep) -> tuple:
    """What makes two episodes of a house the same path (an `eval_data.HostEpisode`): the reference viewpoints
    (rounded to the millimetre) and the target object (SynREVERIE; -1 elsewhere). For SynREVERIE the target
    alone: its instruction names the target, whatever the start."""
    if ep.target_object >= 0:
        return ("target", int(ep.target_object))
    return ("path", tuple(_viewpoints_mm(ep).ravel().tolist()))


def start_key(ep) -> tuple:
    """The start viewpoint of an episode (its first reference viewpoint, rounded to the millimetre)."""
    return tuple(_viewpoints_mm(ep)[0].tolist())


def _viewpoints_mm(ep) -> np.ndarray:
    """(V, 2 or 3) float64: the episode's reference viewpoints rounded to the millimetre (so keys compare exactly)."""
    return np.round(np.asarray(ep.ref_viewpoints, np.float64), 3)


def shared_start(episodes: list) -> np.ndarray:
    """(n, n) bool: same[i, j] when episodes i and j are of one house and start at one viewpoint."""
    keys = [(e.scene_id, start_key(e)) for e in episodes]
    return np.array([[a == b for b in keys] for a in keys], bool).reshape(len(keys), len(keys))


def goals_far(episodes: list, min_distance: float) -> np.ndarray | None:
    """(n, n) bool: far[i, j] when episode j's goal lies more than min_distance geodesic metres from episode i's
    (read from i's geodesic field; other houses False); None where min_distance <= 0 (no constraint)."""
    if min_distance <= 0:
        return None
    n = len(episodes)
    far = np.zeros((n, n), bool)
    by_house: dict = {}
    for i, e in enumerate(episodes):
        by_house.setdefault(e.scene_id, []).append(i)
    # one batched lookup per house: every episode's field (a house's fields share its grid) at every goal
    for idx in by_house.values():
        arr = [episodes[i].arrays for i in idx]
        far[np.ix_(idx, idx)] = _geodesic_at(arr, np.stack([np.asarray(a.goal_xy, np.float32) for a in arr])) \
            > min_distance
    return far


def _geodesic_at(arrays: list, xy: np.ndarray) -> np.ndarray:
    """(len(arrays), M) geodesic metres to each episode's goal (its EpisodeArrays' field) at positions xy (M, 2)
    of its house, in one batched lookup."""
    import jax
    from envs_mjx.navgraph import geodesic_lookup
    lookup = jax.vmap(geodesic_lookup, in_axes=(0, 0, 0, None))
    return np.asarray(lookup(*(np.stack([np.asarray(getattr(a, k), np.float32) for a in arrays])
                               for k in ("field", "field_origin", "field_resolution")), np.asarray(xy, np.float32)))


def start_goal_choice(episodes: list, records: list[dict], radius: float) -> dict:
    """How a row's successes split into walking to one of the start's goals and choosing the instructed one.

    episodes: the HostEpisodes of the row; records: its per-episode records (`evaluate`'s, keyed by 'episode_id',
    with 'path' (T, >= 2) world positions, 'stopped' and 'metrics'['sr']); radius: env.success_distance.
    An episode REACHES when it stopped within `radius` geodesic metres of the goal of some episode of its house
    and start viewpoint (its own included; read from that episode's geodesic field at the end position). With
    several goals per start (data.r2r_goals_per_start) SR = reached x chose:
    -> {'reached': share of episodes that reach, 'chose': SR / reached (the instructed goal among the reached
    ones; None when none reached), 'goals_per_start': mean count of distinct goals of an episode's start (a
    language-blind walker that reaches picks the instructed one with about 1 / that), 'n': episodes}."""
    by_id = {str(r["episode_id"]): r for r in records}
    groups: dict = {}
    for i, e in enumerate(episodes):
        groups.setdefault((e.scene_id, start_key(e)), []).append(i)
    reached, goals = np.zeros(len(episodes), bool), np.zeros(len(episodes))
    for idx in groups.values():
        arr = [episodes[i].arrays for i in idx]
        goals[idx] = len({tuple(np.round(np.asarray(a.goal_xy, np.float64), 3)) for a in arr})
        recs = [by_id[str(episodes[i].episode_id)] for i in idx]
        ends = [(i, np.asarray(r["path"])[-1, :2]) for i, r in zip(idx, recs) if r["stopped"] and len(r["path"])]
        if ends:
            # one lookup per start: every goal's field of the start at every end position that STOPped there
            d = _geodesic_at(arr, np.stack([xy for _, xy in ends]))
            reached[[i for i, _ in ends]] = (d <= radius).any(0)      # metrics.within_success's inclusive rule
    sr = np.array([float(by_id[str(e.episode_id)]["metrics"]["sr"]) for e in episodes])
    r = float(reached.mean()) if episodes else 0.0
    return {"reached": r, "chose": float(sr.mean()) / r if r > 0 else None,
            "goals_per_start": float(goals.mean()) if episodes else 0.0, "n": len(episodes)}


def shuffle_episodes(episodes: list, seed: int, min_goal_distance: float = 0.0,
                     from_same_start: bool = False) -> tuple[list, list[str]]:
    """HostEpisodes with their instructions replaced by their donors' (`derangement_within_houses` over the
    scene ids and `path_key`s; with min_goal_distance > 0, only donors whose goal lies farther than that from the
    episode's, geodesically: the evaluation passes env.success_distance, so following the donor's instruction to
    its end never succeeds; with from_same_start, only donors starting at the episode's start viewpoint) ->
    (the shuffled episodes, each a copy whose `instruction` is the donor's, in the input order; the ids of the
    dropped episodes, which have no such donor). Nothing else changes: start, goal and every metric's reference
    are the episode's own."""
    ok = goals_far(episodes, min_goal_distance)
    if from_same_start:
        ok = shared_start(episodes) & (True if ok is None else ok)
    donor = derangement_within_houses([e.scene_id for e in episodes], [path_key(e) for e in episodes], seed, ok)
    out, dropped = [], []
    for e, j in zip(episodes, donor):
        if j < 0:
            dropped.append(e.episode_id)
            continue
        out.append(dataclasses.replace(e, instruction=episodes[j].instruction))
    return out, dropped


def row_name(base: str, mode: str) -> str:
    """Table row of a model row under an instruction mode: 'P3Nav' / 'P3Nav, shuffled instructions' /
    'P3Nav, same-start instructions'."""
    return base if mode == "true" else base + SUFFIXES[mode]


def file_tag(row: str) -> str:
    """The row's name in output file names (no spaces or commas): 'P3Nav, shuffled instructions' ->
    'P3Nav-shuffled', 'P3Nav, same-start instructions' -> 'P3Nav-same-start'; other rows unchanged."""
    for mode, suffix in SUFFIXES.items():
        if row.endswith(suffix):
            return row[:-len(suffix)] + "-" + mode.replace("_", "-")
    return row
