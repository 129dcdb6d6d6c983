"""Shuffled instructions (`experiments.instruction_shuffle`, `evaluate --instructions`): the donors are a derangement
within houses (same house, another path; a permutation wherever one exists), deterministic per seed; the rollout
reads the donor's text; the table gets the extra row and its note; the output files say which row is which.
No program is compiled: the rollout is replaced by a host function of the instruction it is handed."""
from __future__ import annotations

import dataclasses
import json
from collections import Counter
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, strategies as st

from experiments import evaluate as EV
from experiments import instruction_shuffle as IS
from experiments import tables as TB
from experiments.configs import get_config
from experiments.user_errors import UserError

CFG = get_config("tiny")


# -------------------------------------------------------------------------------------------- the donors
episodes_st = st.lists(st.tuples(st.integers(0, 3), st.integers(0, 3)), min_size=0, max_size=24)


def _check(houses, paths, donor, far=None):
    n = len(houses)
    assert donor.shape == (n,)
    ok = np.ones((n, n), bool) if far is None else far
    for h in set(houses):
        idx = [i for i in range(n) if houses[i] == h]
        n_paths = len({paths[i] for i in idx})
        if n_paths < 2:
            assert all(donor[i] == -1 for i in idx)           # no other path: dropped
            continue
        for i in idx:
            j = donor[i]
            allowed = [k for k in idx if paths[k] != paths[i] and ok[i, k]]
            if not allowed:
                assert j == -1                                 # no other path ending far enough: dropped
                continue
            assert 0 <= j < n and houses[j] == h and paths[j] != paths[i] and ok[i, j]
        largest = max(Counter(paths[i] for i in idx).values())
        if far is None and 2 * largest <= len(idx):            # a permutation exists: each instruction used once
            assert sorted(donor[i] for i in idx) == idx


@given(episodes_st, st.integers(0, 2 ** 31 - 1))
def test_donors_are_a_derangement_within_houses(eps, seed):
    houses = [f"houses/{h:06d}.glb" for h, _ in eps]
    paths = [("path", h, p) for h, p in eps]
    donor = IS.derangement_within_houses(houses, paths, seed)
    _check(houses, paths, donor)
    assert np.array_equal(donor, IS.derangement_within_houses(houses, paths, seed))       # same seed, same shuffle


@given(episodes_st, st.integers(0, 2 ** 31 - 1), st.data())
def test_donors_respect_the_goal_distance(eps, seed, data):
    houses = [f"houses/{h:06d}.glb" for h, _ in eps]
    paths = [("path", h, p) for h, p in eps]
    n = len(eps)
    far = np.array(data.draw(st.lists(st.booleans(), min_size=n * n, max_size=n * n)), bool).reshape(n, n)
    donor = IS.derangement_within_houses(houses, paths, seed, far)
    _check(houses, paths, donor, far)
    # every pair far: the draw without the constraint, donor for donor
    assert np.array_equal(IS.derangement_within_houses(houses, paths, seed, np.ones((n, n), bool)),
                          IS.derangement_within_houses(houses, paths, seed))


def test_seed_changes_the_shuffle_and_bad_lengths_fail():
    houses = ["a"] * 12
    paths = [k // 2 for k in range(12)]                        # 6 paths, 2 instructions each
    shuffles = {tuple(IS.derangement_within_houses(houses, paths, s)) for s in range(8)}
    assert len(shuffles) > 1
    for d in shuffles:
        _check(houses, paths, np.array(d))
    with pytest.raises(ValueError, match="equal lengths"):
        IS.derangement_within_houses(["a", "b"], [0], 0)
    with pytest.raises(ValueError, match="far: expected shape"):
        IS.derangement_within_houses(["a", "b"], [0, 1], 0, np.ones((3, 3), bool))


@dataclasses.dataclass
class _Ep:
    """The HostEpisode fields the shuffle reads."""
    episode_id: str
    scene_id: str
    instruction: str
    ref_viewpoints: np.ndarray
    target_object: int = -1


def _episodes():
    """House A: 3 paths x 2 instructions; house B: one path (2 instructions, dropped); house C: REVERIE, two starts
    of target 4 (one instruction meaning) and one of target 5."""
    out = []
    for p in range(3):
        for k in range(2):
            out.append(_Ep(f"a{p}{k}", "A", f"A path {p} text {k}", np.array([[p, 0.0], [p, 1.0 + p]])))
    out += [_Ep(f"b{k}", "B", f"B text {k}", np.array([[0.0, 0.0], [2.0, 0.0]])) for k in range(2)]
    out += [_Ep("c0", "C", "find the mug", np.array([[0.0, 0.0]]), 4),
            _Ep("c1", "C", "find the mug on the table", np.array([[3.0, 0.0]]), 4),
            _Ep("c2", "C", "find the lamp", np.array([[5.0, 0.0]]), 5)]
    return out


def _goal_arrays(goal):
    """The EpisodeArrays fields the goal-distance rule reads: a free 16 m square, geodesic = straight-line metres
    to `goal` (xy)."""
    res, origin = 0.25, np.array([-4.0, -4.0], np.float32)
    ys, xs = np.mgrid[0:64, 0:64]
    cells = origin + res * np.stack([xs, ys], -1)
    field = np.linalg.norm(cells - np.asarray(goal, np.float32), axis=-1).astype(np.float32)
    return SimpleNamespace(goal_xy=np.asarray(goal, np.float32), field=field, field_origin=origin,
                           field_resolution=np.float32(res))


def _host(e, goal):
    from experiments import eval_data as D
    return D.HostEpisode(e.episode_id, "SynR2R-CE", e.scene_id, e.instruction, _goal_arrays(goal), e.ref_viewpoints,
                         e.ref_viewpoints, e.ref_viewpoints, 1.0, None, None, None, None, -1, None, None)


def test_donors_end_beyond_the_success_radius():
    """Paths 0 and 1 of house A end 1 m apart, path 2 8 m away: with a 3 m radius, 0 and 1 take 2's instruction
    only, and 2 takes 0's or 1's; with radius 0 (no rule) 0 and 1 may trade."""
    goals = {0: (0.0, 0.0), 1: (1.0, 0.0), 2: (8.0, 0.0)}
    eps = [_host(e, goals[int(e.episode_id[1])]) for e in _episodes()[:6]]
    text_path = {e.instruction: int(e.episode_id[1]) for e in eps}
    far = IS.goals_far(eps, 3.0)
    assert far.shape == (6, 6) and not far[0, 2] and far[0, 4] and IS.goals_far(eps, 0.0) is None
    for seed in range(6):
        out, dropped = IS.shuffle_episodes(eps, seed, min_goal_distance=3.0)
        assert dropped == []
        for e in out:
            own, got = int(e.episode_id[1]), text_path[e.instruction]
            assert (got == 2) if own in (0, 1) else (got in (0, 1))
    traded = {(int(e.episode_id[1]), text_path[e.instruction]) for s in range(8)
              for e in IS.shuffle_episodes(eps, s)[0]}
    assert (0, 1) in traded or (1, 0) in traded


def test_start_goal_choice_splits_success_into_reaching_and_choosing():
    """Three paths from start (4, 4) of house A to goals 8 m apart, one path from (8, 8): an episode that stopped
    at its own goal reaches and chose; one that stopped at another goal of its start reaches only; one that ended
    at a goal without STOP, or stopped at the goal of another start, does not reach. SR 1 / 4, reached 2 / 4."""
    goals = [(0.0, 0.0), (8.0, 0.0), (0.0, 8.0), (8.0, 10.5)]
    starts = [(4.0, 4.0)] * 3 + [(8.0, 8.0)]
    eps = [_host(_Ep(f"e{i}", "A", f"text {i}", np.array([starts[i], goals[i]])), goals[i]) for i in range(4)]
    ends = [(0.5, 0.0), (0.0, 0.5), (0.0, 8.5), (0.0, 8.0)]
    stopped, sr = [True, True, False, True], [1.0, 0.0, 0.0, 0.0]
    recs = [{"episode_id": f"e{i}", "path": np.array([[*starts[i], 0.0], [*ends[i], 0.3]]), "stopped": stopped[i],
             "metrics": {"sr": sr[i]}} for i in range(4)]
    got = IS.start_goal_choice(eps, recs[::-1], radius=3.0)          # records are matched by episode id
    assert got == {"reached": 0.5, "chose": 0.5, "goals_per_start": 2.5, "n": 4}
    recs[1]["stopped"] = False                                       # nothing reached but the success
    assert IS.start_goal_choice(eps, recs, radius=3.0)["chose"] == 1.0
    recs[0]["stopped"], recs[0]["metrics"]["sr"] = False, 0.0
    assert IS.start_goal_choice(eps, recs, radius=3.0)["chose"] is None


def _shared_start_episodes():
    """House S: paths 0 and 1 from start (0, 0) to goals 4 m apart, path 2 from (9, 0), two instructions each;
    house T: paths 0 and 1 from one start, goals 1 m apart (within the success radius)."""
    starts, ends = {0: (0.0, 0.0), 1: (0.0, 0.0), 2: (9.0, 0.0)}, {0: (4.0, 0.0), 1: (0.0, 4.0), 2: (9.0, 5.0)}
    eps = [_host(_Ep(f"s{p}{k}", "S", f"S path {p} text {k}", np.array([starts[p], ends[p]])), ends[p])
           for p in range(3) for k in range(2)]
    t_ends = {0: (2.0, 0.0), 1: (3.0, 0.0)}
    eps += [_host(_Ep(f"t{p}", "T", f"T path {p}", np.array([(0.0, 0.0), t_ends[p]])), t_ends[p]) for p in range(2)]
    return eps


def test_same_start_donors_start_where_the_episode_does():
    """With from_same_start, the donor of every kept episode starts at its start viewpoint, ends beyond the success
    radius and is another path; an episode whose start has no such path (S's path 2, T's goals 1 m apart) is
    dropped; the plain shuffle of the same episodes keeps them and gives path 2 a donor from the other start."""
    eps = _shared_start_episodes()
    same = IS.shared_start(eps)
    assert same[0, 2] and not same[0, 4] and not same[6, 0] and same[6, 7] and same.diagonal().all()
    text = {e.instruction: e for e in eps}
    for seed in range(6):
        out, dropped = IS.shuffle_episodes(eps, seed, min_goal_distance=3.0, from_same_start=True)
        assert sorted(dropped) == ["s20", "s21", "t0", "t1"]
        by_id = {e.episode_id: e for e in eps}
        for e in out:
            own, donor = by_id[e.episode_id], text[e.instruction]
            assert IS.start_key(donor) == IS.start_key(own) and IS.path_key(donor) != IS.path_key(own)
        plain, plain_dropped = IS.shuffle_episodes(eps, seed, min_goal_distance=3.0)
        assert plain_dropped == ["t0", "t1"]
        assert {text[e.instruction].episode_id[1] for e in plain if e.episode_id[:2] == "s2"} <= {"0", "1"}


def test_shuffle_episodes_swaps_only_the_text():
    eps = _episodes()
    out, dropped = IS.shuffle_episodes(eps, seed=0)
    assert dropped == ["b0", "b1"]
    by_id = {e.episode_id: e for e in eps}
    texts = {e.instruction: e for e in eps}
    for e in out:
        own = by_id[e.episode_id]
        donor = texts[e.instruction]
        assert donor.scene_id == own.scene_id and IS.path_key(donor) != IS.path_key(own)
        assert np.array_equal(e.ref_viewpoints, own.ref_viewpoints) and e.target_object == own.target_object
    assert sorted(e.instruction for e in out if e.scene_id == "A") == sorted(
        e.instruction for e in eps if e.scene_id == "A")                                   # a permutation in A
    # REVERIE: the two starts of target 4 never trade instructions (they name the same object)
    c = {e.episode_id: e.instruction for e in out if e.scene_id == "C"}
    assert c["c0"] == c["c1"] == "find the lamp" and c["c2"] in ("find the mug", "find the mug on the table")


def test_parse_instructions():
    assert IS.parse_instructions("true") == ["true"]
    assert IS.parse_instructions("true,shuffled") == ["true", "shuffled"]
    assert IS.parse_instructions(" shuffled , shuffled") == ["shuffled"]
    assert IS.parse_instructions("true,same_start,shuffled") == ["true", "same_start", "shuffled"]
    for bad in ("", "false", "true,,shuffled", "Shuffled", "same-start"):
        with pytest.raises(UserError, match=r"--instructions .*expected comma-separated modes out of true, "
                                            r"shuffled, same_start"):
            IS.parse_instructions(bad)
    assert IS.file_tag(IS.row_name("P3Nav", "shuffled")) == "P3Nav-shuffled"
    assert IS.row_name("P3Nav", "same_start") == "P3Nav, same-start instructions"
    assert IS.file_tag(IS.row_name("P3Nav", "same_start")) == "P3Nav-same-start"
    assert IS.file_tag(IS.row_name("P3Nav", "true")) == "P3Nav" and IS.file_tag("random") == "random"


# ------------------------------------------------------------------------------------ through evaluate()
def _fake_rollout(truth: dict):
    """run_batches stand-in: SR 1 exactly where the rollout was handed the episode's own instruction."""
    def run(cfg, params, episodes, policy, spec, sizes, tokenize, tables, key, progress=None, **kw):
        n = len(episodes)
        sr = np.array([float(e.instruction == truth[e.episode_id]) for e in episodes])
        z = np.zeros(n)
        out = SimpleNamespace(metrics={"ne": 1.0 - sr, "osr": sr, "sr": sr, "spl": sr, "ndtw": sr, "sdtw": sr,
                                       "path_length": z + 2.0},
                              path_len=np.ones(n, int), path=np.zeros((n, 1, 3)), stopped=np.ones(n, bool),
                              planning_steps=np.ones(n, int), actions=np.ones(n, int), pred_object=-np.ones(n, int),
                              final_vp=np.zeros(n, int))
        return [(episodes, out)]
    return run


def test_evaluate_gives_both_rows_and_the_note(monkeypatch):
    eps = [_host(e, (4.0 * int(e.episode_id[1]), 0.0)) for e in _episodes()[:8]]      # goals 4 m apart
    truth = {e.episode_id: e.instruction for e in eps}
    monkeypatch.setattr(EV.R, "run_batches", _fake_rollout(truth))
    draws = []
    shuffle = IS.shuffle_episodes
    monkeypatch.setattr(IS, "shuffle_episodes", lambda *a, **k: draws.append(1) or shuffle(*a, **k))
    prep = EV.Prepared(None, "val_unseen", 0, {"SynR2R-CE": eps}, None,
                       SimpleNamespace(record=False, modules=False), None, None)
    res, recs = EV.evaluate(CFG, None, "val_unseen", ("r2r",), ("model", "random"), prepared=prep,
                            instructions=("true", "shuffled"))
    assert len(draws) == 1, "the emptiness check and the evaluation must share one shuffle"
    assert list(res) == ["P3Nav", "P3Nav, shuffled instructions", "random"]
    true_m = res["P3Nav"]["SynR2R-CE"]["val_unseen"]
    shuf_m = res["P3Nav, shuffled instructions"]["SynR2R-CE"]["val_unseen"]
    assert true_m["sr"] == 1.0 and true_m["n"] == 8 and true_m["dropped"] == 0
    assert shuf_m["sr"] == 0.0 and shuf_m["n"] == 6 and shuf_m["dropped"] == 2 and shuf_m["instructions"] == "shuffled"
    assert res["random"]["SynR2R-CE"]["val_unseen"]["instructions"] == "true"              # baselines: one row
    assert {r["instruction"] for r in recs[("P3Nav, shuffled instructions", "SynR2R-CE")]} <= set(truth.values())
    md = TB.format_tables(res)
    assert "| P3Nav, shuffled instructions | 1.00 | 0.00 | 0.00 [0.00, 0.00] |" in md
    assert ("*P3Nav, shuffled instructions*: the same model with each episode's instruction replaced by the "
            "instruction of another path in the same house") in md
    assert "R2R-CE Validation Unseen 2 of 8." in md
    assert "*P3Nav*" not in md and TB.shuffled_note({"P3Nav": res["P3Nav"]}) == ""


def test_evaluate_gives_the_same_start_row_and_its_note(monkeypatch):
    eps = _shared_start_episodes()
    truth = {e.episode_id: e.instruction for e in eps}
    monkeypatch.setattr(EV.R, "run_batches", _fake_rollout(truth))
    prep = EV.Prepared(None, "val_unseen", 0, {"SynR2R-CE": eps}, None,
                       SimpleNamespace(record=False, modules=False), None, None)
    res, recs = EV.evaluate(CFG, None, "val_unseen", ("r2r",), ("model",), prepared=prep,
                            instructions=("true", "shuffled", "same_start"))
    assert list(res) == ["P3Nav", "P3Nav, shuffled instructions", "P3Nav, same-start instructions"]
    same_m = res["P3Nav, same-start instructions"]["SynR2R-CE"]["val_unseen"]
    assert same_m["n"] == 4 and same_m["dropped"] == 4 and same_m["sr"] == 0.0 and same_m["instructions"] == "same_start"
    assert res["P3Nav, shuffled instructions"]["SynR2R-CE"]["val_unseen"]["n"] == 6      # the two draws differ
    assert {r["episode_id"] for r in recs[("P3Nav, same-start instructions", "SynR2R-CE")]} == {"s00", "s01", "s10",
                                                                                                "s11"}
    md = TB.format_tables(res)
    assert ("*P3Nav, same-start instructions*: the same model with each episode's instruction replaced by the "
            "instruction of another path from the same start viewpoint whose goal") in md
    assert "because their start has no such path: R2R-CE Validation Unseen 4 of 8." in md


def test_shuffled_stats_file_says_so(tmp_path):
    recs = [{"episode_id": "1", "metrics": {"sr": 1.0, "ne": 0.5}}]
    EV.write_vlnce_metrics(tmp_path, "val_unseen_SynR2R-CE_P3Nav-shuffled", recs,
                           extra={"instructions": "shuffled", "dropped_episodes": 3})
    stats = json.loads((tmp_path / "stats_val_unseen_SynR2R-CE_P3Nav-shuffled.json").read_text())
    assert stats == {"success": 1.0, "distance_to_goal": 0.5, "episodes": 1, "instructions": "shuffled",
                     "dropped_episodes": 3}


def test_trainer_table_has_the_shuffled_row_and_says_what_the_rows_are(monkeypatch, tmp_path):
    """`make train`'s end-of-run table (experiments.train._evaluate): the model with its true and its shuffled
    instructions beside the baselines (eval.train_instructions, default true,shuffled), and lines saying what the
    run and each row are; a bad eval.train_instructions is a config error."""
    from experiments import train as T
    from experiments.configs import ConfigError, apply_overrides
    eps = [_host(e, (4.0 * int(e.episode_id[1]), 0.0)) for e in _episodes()[:8]]
    monkeypatch.setattr(EV.R, "run_batches", _fake_rollout({e.episode_id: e.instruction for e in eps}))
    prep = EV.Prepared(None, "val_unseen", 0, {"SynR2R-CE": eps}, None, SimpleNamespace(record=False, modules=False), None, None)
    assert CFG.eval.train_instructions == ("true", "shuffled") and CFG.eval.pictures == 0
    md = T._evaluate(CFG, None, tmp_path, log=lambda s: None, prepared=prep,
                     iterations={"pretrain": 24, "finetune": 12})
    assert (tmp_path / "eval.md").read_text() == md
    rows = [ln.split(" | ")[0][2:] for ln in md.splitlines() if ln.startswith("| ") and "Methods" not in ln]
    assert rows == ["P3Nav", "P3Nav, shuffled instructions", "Random waypoints", "Expert (geodesic oracle)"]
    legend = md[md.index("**What this is.**"):]
    assert legend.startswith("**What this is.** A short CPU run of the `tiny` preset: 24 pretraining iterations at "
                             f"batch {CFG.train.pretrain_batch}, 12 fine-tuning iterations")
    assert "- *P3Nav, shuffled instructions*: the same model, each episode's instruction replaced by one of " \
           "another path of the same house" in legend
    assert "- *Random waypoints*: random waypoints" in legend
    assert "- *Expert (geodesic oracle)*: an oracle with privileged geodesics" in legend
    one = T._evaluate(apply_overrides(CFG, ["eval.train_instructions=true", "eval.train_baselines=random"]), None,
                      tmp_path, log=lambda s: None, prepared=prep)
    assert "shuffled" not in one and "Expert" not in one and "- *P3Nav*: the trained model" in one
    assert "A GPU run" in T.table_legend(CFG, ("model",), ("true",), platform="gpu")
    # the evaluation's mode is its own (CE families: continuous), not the fine-tuning's env.mode
    legend = T.table_legend(apply_overrides(CFG, ["env.mode=discrete"]), ("model",), ("true",))
    assert "fine-tuned in discrete mode" in legend and "in continuous mode" in legend
    assert "only the text differs" in T._row_legend(CFG, "model", "same_start")
    assert T._eval_instructions(apply_overrides(CFG, ["eval.train_instructions=true,same_start"])) == (
        "true", "same_start")
    for bad in ("shuffled", "true,true", "true,mixed"):
        with pytest.raises(ConfigError, match="eval.train_instructions"):
            T._eval_instructions(apply_overrides(CFG, [f"eval.train_instructions={bad}"]))
