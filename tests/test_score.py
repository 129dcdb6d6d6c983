"""experiments.score: VLN-CE metrics of a predictions file against a gt file (numpy), checked against a plain
double-loop DTW, hand-computed episodes and the genuine R2R-CE val_unseen gt file."""
from __future__ import annotations

import gzip
import json
import math
import os

import numpy as np
import pytest
from hypothesis import given, strategies as st

from experiments import score as SC

DATA = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "vlnce_r2r_v1-2")
needs_data = pytest.mark.skipif(not os.path.isdir(DATA), reason="genuine R2R-CE files not beside the repo")


def _dtw_loops(a, b):
    """Textbook O(N M) DTW in float64 Python loops (the reference)."""
    n, m = len(a), len(b)
    acc = [[math.inf] * (m + 1) for _ in range(n + 1)]
    acc[0][0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            c = math.dist(a[i - 1], b[j - 1])
            acc[i][j] = c + min(acc[i - 1][j], acc[i][j - 1], acc[i - 1][j - 1])
    return acc[n][m]


@given(st.integers(1, 9), st.integers(1, 9), st.integers(0, 2 ** 16))
def test_dtw_equals_double_loop(n, m, seed):
    r = np.random.default_rng(seed)
    a, b = r.normal(size=(n, 3)), r.normal(size=(m, 3))
    assert SC.dtw(a, b) == pytest.approx(_dtw_loops(a.tolist(), b.tolist()), rel=1e-12, abs=1e-12)
    assert SC.dtw(a, a) == 0.0 and SC.dtw(a, b) == pytest.approx(SC.dtw(b, a), rel=1e-12)


def test_dtw_batch_of_unequal_lengths_equals_one_by_one():
    r = np.random.default_rng(3)
    paths = [r.normal(size=(n, 3)) for n in (1, 7, 3, 12, 5)]
    refs = [r.normal(size=(m, 3)) for m in (4, 2, 9, 1, 6)]
    batch = SC.dtw_batch(paths, refs, chunk=2)
    assert batch == pytest.approx([_dtw_loops(p.tolist(), q.tolist()) for p, q in zip(paths, refs)], rel=1e-12)


def test_hand_computed_episode():
    ref = np.array([[0.0, 0, 0], [0, 0, -1], [0, 0, -2]])          # habitat frame: 2 m along -z
    path = np.array([[0.0, 0, 0], [0, 0, -1], [0, 0, -2], [4, 0, -2]])   # overshoots 4 m sideways
    m = SC.episode_metrics(path, True, ref, ref[-1], 2.0)
    assert m["distance_to_goal"] == pytest.approx(4.0) and m["success"] == 0.0 and m["oracle_success"] == 1.0
    assert m["path_length"] == pytest.approx(6.0) and m["spl"] == 0.0 and m["sdtw"] == 0.0
    assert m["ndtw"] == pytest.approx(math.exp(-4.0 / (3 * 3.0)))
    m = SC.episode_metrics(path[:3], True, ref, ref[-1], 2.0)
    assert (m["success"], m["spl"], m["ndtw"], m["sdtw"]) == (1.0, pytest.approx(1.0), 1.0, 1.0)
    assert SC.episode_metrics(path[:3], False, ref, ref[-1], 2.0)["success"] == 0.0    # no STOP, no success


@needs_data
def test_genuine_gt_scored_by_its_own_reference_paths(tmp_path, capsys):
    gt_file = os.path.join(DATA, "val_unseen_gt.json.gz")
    with gzip.open(gt_file, "rt") as f:
        gt = json.load(f)
    # every 6th episode (307 of 1,839) keeps the test cheap; the rest are left out openly (--allow-missing)
    preds = {eid: [{"position": p, "heading": 0.0, "stop": k == len(rec["locations"]) - 1}
                   for k, p in enumerate(rec["locations"])] for eid, rec in list(gt.items())[::6]}
    pred_file = tmp_path / "predictions_val_unseen.json"
    pred_file.write_text(json.dumps(preds))
    with pytest.raises(SC.UserError, match="have no prediction"):
        SC.main([str(pred_file), gt_file])
    st_ = SC.main([str(pred_file), gt_file, "--episodes", os.path.join(DATA, "val_unseen.json.gz"),
                   "--allow-missing"])
    assert st_["episodes"] == 307 and st_["success"] == 1.0 and st_["oracle_success"] == 1.0
    # the shortest-path follower stops short of the episode's goal position by a fraction of a metre
    assert st_["distance_to_goal"] < 0.5 and st_["ndtw"] == 1.0 and st_["sdtw"] == 1.0
    assert 0.8 < st_["spl"] <= 1.0                 # the follower's 0.25 m steps are longer than the geodesic
    assert set(SC.STATS_KEYS) <= set(json.loads((tmp_path / "predictions_val_unseen_stats.json").read_text()))
    per = json.loads((tmp_path / "predictions_val_unseen_per_episode.json").read_text())
    assert len(per) == 307 and set(per["991"]) == set(SC.STATS_KEYS)
    assert "success 1.0000" in capsys.readouterr().out
