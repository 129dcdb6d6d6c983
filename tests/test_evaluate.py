"""Evaluation end to end on `tiny`: baselines and the model through ONE compiled rollout program (expert SR about
100 %: a check of the whole pipeline; random and forward give sane metric ranges and obey their own rules), the
in-jit metrics against float64 NumPy recomputations from the recorded trajectories, the paper's table layouts,
the VLN-CE prediction file round trip, the evaluation CLI, the ablation runner's variants and orchestration,
and the pictures (PNG strip + MP4)."""
import dataclasses
import json
import math

import cv2
import jax
import numpy as np
import pytest

from envs_mjx import dataset as ds
from envs_mjx.navgraph import geodesic_lookup
from experiments import ablate as AB
from experiments import build_dataset as bd
from experiments.user_errors import UserError, cli_main
from experiments import evaluate as EV
from experiments import instruction_shuffle as IS
from experiments import eval_data as D
from experiments import eval_policies as EP
from experiments import rollout as R
from experiments import tables as TB
from experiments import visualize as VZ
from experiments.configs import apply_overrides, get_config, to_dict
from p3nav_jax.checkpoint import save_checkpoint

# tiny with one train house: the evaluation splits (one val_unseen house) are those of tiny, the build is faster.
# The kinematic agent (env.physics = kinematic): evaluation runs the same schedule and metrics for either physics,
# and the rollout program compiles in far less time without MJX's solver (MJX walking in a compiled program is
# covered by the fine-tuning step in test_train and by test_env).
OVERRIDES = ["data.train_houses=1", "env.physics=kinematic"]
CFG = apply_overrides(get_config("tiny"), OVERRIDES)
SETS = [a for o in OVERRIDES for a in ("--set", o)]
SPLIT = "val_unseen"
FAMS = D.FAMILIES


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return bd.build(CFG, tmp_path_factory.mktemp("data"), workers=1, progress=False)


@pytest.fixture(scope="module")
def prep(root):
    return EV.prepare(CFG, SPLIT, root, record=True)


@pytest.fixture(scope="module")
def params(tiny_params):
    """Some finite model (pictures and the model policy need one, not a trained one); CFG's model is tiny's."""
    assert CFG.model == get_config("tiny").model
    return tiny_params


@pytest.fixture(scope="module")
def runs(prep, params):
    """{(policy, family): (metrics, records)} for every policy and family: one compiled program."""
    out = {}
    for pol in EP.POLICIES:
        for fam in FAMS:
            out[(pol, fam)] = EV.evaluate_split(CFG, params, SPLIT, fam, policy=pol, record=True, prepared=prep)
    return out


# ----------------------------------------------------------------------------------------- references
def np_dtw(a, b):
    """Exact DTW (float64, Euclidean), row by row: with a[j] = c[i, j] + min(D[i-1, j], D[i-1, j-1]) the row
    D[i, j] = min(a[j], c[i, j] + D[i, j-1]) unrolls to C[j] + min_{k <= j} (a[k] - C[k]), C = cumsum of row i."""
    c = np.linalg.norm(np.asarray(a, np.float64)[:, None] - np.asarray(b, np.float64)[None], axis=-1)
    prev = np.concatenate([[0.0], np.full(len(b), np.inf)])          # D[-1, -1 .. m-1] with D[-1, -1] = 0
    for i in range(len(a)):
        best = np.minimum(prev[1:], prev[:-1])
        pre = c[i] + best
        cum = np.cumsum(c[i])
        row = cum + np.minimum.accumulate(pre - cum)
        prev = np.concatenate([[np.inf], row])
    return prev[-1]


_lookup = jax.jit(geodesic_lookup)


def np_metrics(rec, ep, family):
    """SR / SPL / NE / OSR / nDTW / SDTW (CE) or SR / SPL / RGS / RGSPL (REVERIE) from the recorded trajectory."""
    xy = np.asarray(rec["path"], np.float64)[:, :2]
    p = float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())
    l = ep.shortest
    if family == "SynREVERIE":
        d = np.linalg.norm(ep.viewpoints - xy[-1], axis=1)
        d[~ep.vp_mask] = np.inf
        v = int(np.argmin(d))
        s = float(ep.success_vps[v] and d[v] <= 0.25)
        rgs = float(rec["pred_object"] == ep.target_object and rec["pred_object"] >= 0)
        den = max(p, l, 0.01)
        return {"sr": s, "spl": s * l / den, "rgs": rgs, "rgspl": rgs * l / den, "path_length": p}
    a = ep.arrays
    pad = np.concatenate([xy, np.repeat(xy[-1:], CFG.env.max_episode_steps + 1 - len(xy), 0)])  # one jit shape
    geo = np.asarray(_lookup(a.field, a.field_origin, a.field_resolution, pad.astype(np.float32)),
                     np.float64)[:len(xy)]
    ne = geo[-1]
    s = float(rec["stopped"] and ne <= 3.0)     # VLN-CE: success only where the episode ended by STOP
    keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 0])
    nd = math.exp(-np_dtw(xy[keep], np.asarray(ep.ref_path)) / (len(ep.ref_path) * 3.0))
    return {"ne": ne, "osr": float((geo <= 3.0).any()), "sr": s, "spl": s * l / max(p, l), "ndtw": nd,
            "sdtw": s * nd, "path_length": p}


# ----------------------------------------------------------------------------------------------- tests
def test_every_episode_once(runs, root):
    for fam in FAMS:
        eps, _, _ = ds.load_split(root, fam, SPLIT)
        _, recs = runs[("expert", fam)]
        assert [r["episode_id"] for r in recs] == [str(e.episode_id) for e in eps]
        assert len(eps) >= 2


def test_expert_succeeds(runs):
    """The shortest-path expert through the whole pipeline (data, physics, executor, metrics) succeeds."""
    for fam in FAMS:
        m, recs = runs[("expert", fam)]
        assert m["sr"] >= 0.95, (fam, m)
        assert 0.6 < m["spl"] <= 1.0, (fam, m)
        assert all(r["stopped"] for r in recs)
        if fam == "SynREVERIE":
            assert m["rgs"] == 1.0 and m["rgspl"] == pytest.approx(m["spl"])
        else:
            assert m["ne"] < 1.0 and m["osr"] == 1.0
            assert m["sr_ci"][0] <= m["sr"] <= m["sr_ci"][1] and m["spl_ci"][0] <= m["spl"] <= m["spl_ci"][1]


def test_metrics_match_float64_recomputation(runs, prep):
    """In-jit metrics equal float64 NumPy recomputations from each recorded trajectory (wiring of the paths,
    fields, references and success sets into navigation_metrics / reverie_metrics)."""
    for pol in ("expert", "random", "forward", "model"):
        for fam in FAMS:
            eps = {e.episode_id: e for e in EV._family_episodes(CFG, prep, fam)}
            for rec in runs[(pol, fam)][1]:
                ref = np_metrics(rec, eps[rec["episode_id"]], fam)
                for k, v in ref.items():
                    assert rec["metrics"][k] == pytest.approx(v, rel=2e-3, abs=2e-3), (pol, fam, rec["episode_id"], k)


def test_baselines_sane_and_follow_their_rules(runs, prep):
    for pol in ("random", "forward", "model"):
        for fam in FAMS:
            m, recs = runs[(pol, fam)]
            limit = D.step_limit(CFG, fam)
            for r in recs:
                x = r["metrics"]
                assert 0 <= x["spl"] <= x["sr"] <= 1
                if fam != "SynREVERIE":
                    assert x["ne"] >= 0 and x["osr"] >= x["sr"] and 0 <= x["sdtw"] <= x["ndtw"] <= 1
                    assert x["sdtw"] <= x["sr"]
                assert 1 <= r["planning_steps"] <= limit
                assert r["actions"] <= CFG.env.max_episode_steps
            assert m["sr"] < runs[("expert", fam)][0]["sr"] or m["n"] < 3
    # forward-until-blocked never turns in continuous mode
    for fam in ("SynR2R-CE", "SynRxR-CE"):
        for r in runs[("forward", fam)][1]:
            yaw = np.asarray(r["path"])[:, 2]
            assert np.allclose(np.cos(yaw), np.cos(yaw[0]), atol=1e-4) and np.allclose(np.sin(yaw), np.sin(yaw[0]),
                                                                                       atol=1e-4)
    # discrete baselines move only along navigation-graph edges, between viewpoints
    ep0 = EV._family_episodes(CFG, prep, "SynREVERIE")[0]
    for pol in ("random", "forward", "expert", "model"):
        for r in runs[(pol, "SynREVERIE")][1]:
            xy = np.asarray(r["path"])[:, :2]
            d = np.linalg.norm(xy[:, None] - ep0.viewpoints[None], axis=-1)
            d[:, ~ep0.vp_mask] = np.inf
            assert d.min(1).max() < 1e-4, pol
            v = d.argmin(1)
            for a, b in zip(v[:-1], v[1:]):
                assert a == b or ep0.adjacency[a, b], (pol, a, b)


def test_padding_and_batching_do_not_change_results(runs, prep, params):
    """One episode alone (its batch padded with copies, masked) gives the numbers it got in the full run."""
    for fam in ("SynRxR-CE", "SynREVERIE"):
        full = runs[("expert", fam)][1][-1]
        _, one = EV.evaluate_split(CFG, params, SPLIT, fam, policy="expert", record=True, prepared=prep,
                                   episode_ids=[full["episode_id"]])
        assert one[0]["metrics"] == full["metrics"]
        np.testing.assert_array_equal(one[0]["path"], full["path"])


def test_prediction_file_round_trip(runs, prep, tmp_path):
    for fam in FAMS:
        recs = runs[("random", fam)][1]
        path = tmp_path / f"pred_{fam}.json"
        EV.write_predictions(path, recs)
        raw = json.loads(path.read_text())
        assert set(raw) == {r["episode_id"] for r in recs}
        step = raw[recs[0]["episode_id"]][0]
        assert set(step) == {"position", "heading", "stop"} and len(step["position"]) == 3
        back = EV.read_predictions(path)
        eps = {e.episode_id: e for e in EV._family_episodes(CFG, prep, fam)}
        for r in recs:
            b = back[r["episode_id"]]
            np.testing.assert_allclose(b["path"][:, :2], r["path"][:, :2], atol=1e-6)
            np.testing.assert_allclose(np.cos(b["path"][:, 2] - r["path"][:, 2]), 1.0, atol=1e-9)
            assert b["stop"] == r["stopped"]
            again = np_metrics({**r, "path": b["path"]}, eps[r["episode_id"]], fam)
            for k in ("sr", "spl"):
                assert again[k] == pytest.approx(r["metrics"][k], abs=2e-3)


def test_model_grounding_and_records(runs):
    m, recs = runs[("model", "SynREVERIE")]
    for r in recs:
        assert r["pred_object"] >= -1
        t = r["planning_steps"]
        assert r["records"]["rgb"].shape[0] == t and r["records"]["rgb"].dtype == np.uint8
        assert r["records"]["s_final"].shape == (t, CFG.model.graph_max_nodes)
        nodes = r["records"]["node"]
        allowed = r["records"]["allowed"]
        assert all(allowed[i, n] for i, n in enumerate(nodes))        # the argmax is always a choosable node


def test_figure3_matches_numpy_over_the_recorded_steps(runs, prep):
    """Figure 3 (module metrics computed in the rollout, pooled on the host) against a float64 NumPy computation
    over the recorded per-step arrays; the ground truth is the targets at the recorded decision poses."""
    from envs_mjx import targets as T
    from experiments import module_metrics as MM
    from p3nav_jax.detection_metrics import bev_map_mar
    spec = T.target_spec(CFG.model, CFG.data, CFG.env.scene)
    lookup = jax.jit(lambda h, p: T.batch_targets(prep.tables, h, p, spec))
    results = {"P3Nav": {}}
    with_wp = 0
    for fam in FAMS:
        m, recs = runs[("model", fam)]
        results["P3Nav"][fam] = {SPLIT: m}
        st = {k: np.concatenate([r["modules"][k] for r in recs]) for k in recs[0]["modules"]}
        poses = np.concatenate([r["trace"]["pose"] for r in recs])
        rows = np.concatenate([np.full(r["planning_steps"], prep.house_rows[r["scene_id"]]) for r in recs])
        assert st["valid"].all() and len(poses) == m["module_steps"] == sum(r["planning_steps"] for r in recs) > 0
        tg = jax.tree_util.tree_map(np.asarray, lookup(rows.astype(np.int32), poses.astype(np.float32)))
        np.testing.assert_array_equal(st["wp_gt_mask"], tg["wp_mask"])
        np.testing.assert_allclose(st["wp_gt"], tg["wp_pos"], atol=1e-5)
        np.testing.assert_array_equal(st["gt_cls"][st["gt_mask"]], tg["obj_cls"][tg["obj_mask"]])
        np.testing.assert_allclose(st["map_gt"], tg["map_latent"], atol=1e-6)
        # map semantics: mean cosine similarity
        a, b = st["map_pred"].astype(np.float64), st["map_gt"].astype(np.float64)
        cos = (a * b).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
        assert m["map_cos"] == pytest.approx(cos.mean(), abs=1e-5) and -1 <= m["map_cos"] <= 1
        # waypoints: pooled %Open, Chamfer and Hausdorff over the steps where both sets are non-empty
        # (NaN where the untrained head predicted no waypoint at any step: a family of this tiny split may have
        # none; at least one family must have some, checked after the loop)
        pm, gm = st["wp_pred_mask"], st["wp_gt_mask"]
        assert m["wp_open"] == pytest.approx((st["wp_open"] & pm).sum() / pm.sum() if pm.any() else math.nan,
                                             abs=1e-9, nan_ok=True)
        ch, ha = [], []
        for k in range(len(pm)):
            if pm[k].any() and gm[k].any():
                d = np.linalg.norm(st["wp_pred"][k][pm[k]].astype(np.float64)[:, None]
                                   - st["wp_gt"][k][gm[k]].astype(np.float64)[None], axis=-1)
                ch.append(0.5 * (d.min(1).mean() + d.min(0).mean()))
                ha.append(max(d.min(1).max(), d.min(0).max()))
        with_wp += bool(ch)
        if ch:
            assert m["wp_chamfer"] == pytest.approx(np.mean(ch), abs=1e-5) and m["wp_chamfer"] >= 0
            assert m["wp_hausdorff"] == pytest.approx(np.mean(ha), abs=1e-5) and m["wp_hausdorff"] >= m["wp_chamfer"]
        else:
            assert math.isnan(m["wp_chamfer"]) and math.isnan(m["wp_hausdorff"]), fam
        # detection: each step an image, every query a detection
        det = bev_map_mar(st["det_box"], st["det_score"], st["det_cls"], np.ones(st["det_score"].shape, bool),
                          st["gt_box"], st["gt_cls"], st["gt_mask"], CFG.model.num_object_classes)
        assert (m["det_map"], m["det_mar"]) == (det["map"], det["mar"])
        assert 0 <= m["det_map"] <= 1 and 0 <= m["det_mar"] <= 1
        assert all(math.isfinite(m[k]) for k in MM.SUMMARY_KEYS if not (k.startswith("wp_") and not ch)), fam
        for pol in ("random", "expert"):                               # no modules: no Figure 3 numbers
            assert "module_steps" not in runs[(pol, fam)][0]
    assert with_wp >= 1, "no family had a step with predicted and ground-truth waypoints"
    md = TB.format_tables(results)
    t3 = _md_table(md, "**Figure 3.**")
    assert t3[0][:3] == ["Methods", "Family", "BEV mAP@0.5↑"] and len(t3) == 1 + len(FAMS)
    r2r = results["P3Nav"]["SynR2R-CE"][SPLIT]
    assert t3[1][:3] == ["P3Nav", "R2R-CE", f"{100 * r2r['det_map']:.2f}"]
    assert t3[1][6:] == [f"{r2r['wp_hausdorff']:.3f}", f"{r2r['map_cos']:.3f}", str(r2r["module_steps"])]
    js = json.loads(json.dumps(TB.results_to_json(results)))
    assert [(r["family"], r["det_map"]) for r in js["figure3"]] == [
        (f, pytest.approx(results["P3Nav"][f][SPLIT]["det_map"])) for f in FAMS]


def test_discrete_r2r_rxr_on_the_graph(prep, params):
    """eval.discrete=all (the appendix's discrete benchmarks) runs SynR2R / SynRxR on the navigation graph through
    the same compiled program: the expert succeeds on every episode, every pose is a viewpoint and every move an
    edge of the graph, and the results print as the appendix table."""
    cfg = apply_overrides(CFG, ["eval.discrete=all"])
    assert R.rollout_fn(cfg, prep.spec) is R.rollout_fn(CFG, prep.spec)           # no second program
    results, records = EV.evaluate(cfg, params, SPLIT, ("r2r", "rxr"), ("expert",), record=True, prepared=prep)
    assert set(results["expert"]) == {"SynR2R", "SynRxR"}
    for fam, label in (("SynR2R-CE", "SynR2R"), ("SynRxR-CE", "SynRxR")):
        assert results["expert"][label][SPLIT]["sr"] == 1.0
        eps = {e.episode_id: e for e in EV._family_episodes(cfg, prep, fam)}
        for r in records[("expert", label)]:
            e = eps[r["episode_id"]]
            d = np.linalg.norm(r["path"][:, None, :2] - e.viewpoints[None], axis=-1)
            d[:, ~e.vp_mask] = np.inf
            at = d.argmin(1)
            assert (d.min(1) < 1e-3).all()                                          # always on a viewpoint
            moves = [(a, b) for a, b in zip(at[:-1], at[1:]) if a != b]
            assert moves and all(e.adjacency[a, b] for a, b in moves)               # along graph edges
    rows = _md_table(TB.format_tables(results), "**Appendix table.**")
    assert rows[0][1:5] == ["R2R NE↓", "R2R OSR↑", "R2R SR↑", "R2R SPL↑"] and rows[1][3].startswith("100.00")


def _md_table(md, title):
    """Rows of the Markdown table after the paragraph starting with `title`: list of cell lists."""
    block = md[md.index(title):].split("\n\n")[1]
    lines = [ln for ln in block.splitlines() if ln.startswith("|")]
    return [[c.strip() for c in ln.strip("|").split("|")] for ln in lines[:1] + lines[2:]]


def test_tables_layout():
    m = {"sr": 0.5, "spl": 0.25, "sr_ci": [0.4, 0.6], "spl_ci": [0.2, 0.3], "ne": 4.391, "osr": 0.69,
         "ndtw": 0.6429, "sdtw": 0.4804, "rgs": 0.3994, "rgspl": 0.2603, "n": 10}
    results = {"P3Nav": {"SynR2R-CE": {"val_unseen": m}, "SynRxR-CE": {"val_unseen": dict(m, ne=5.42)},
                         "SynREVERIE": {"val_unseen": m, "test_unseen": dict(m, sr=0.6006)}},
               "expert": {"SynR2R-CE": {"val_unseen": dict(m, sr=1.0, sr_ci=None)}}}
    md = TB.format_tables(results)
    t1 = _md_table(md, "**Table 1.**")
    assert t1[0] == ["Methods", "Validation Unseen SR↑", "Validation Unseen SPL↑", "Validation Unseen RGS↑",
                     "Validation Unseen RGSPL↑", "Test Unseen SR↑", "Test Unseen SPL↑", "Test Unseen RGS↑",
                     "Test Unseen RGSPL↑"]
    assert t1[1] == ["P3Nav", "50.00 [40.00, 60.00]", "25.00 [20.00, 30.00]", "39.94", "26.03",
                     "60.06 [40.00, 60.00]", "25.00 [20.00, 30.00]", "39.94", "26.03"]
    assert len(t1) == 2                                               # expert has no SynREVERIE row
    t2 = _md_table(md, "**Table 2.**")
    assert t2[0] == ["Methods", "R2R-CE NE↓", "R2R-CE OSR↑", "R2R-CE SR↑", "R2R-CE SPL↑", "RxR-CE NE↓",
                     "RxR-CE SR↑", "RxR-CE SPL↑", "RxR-CE nDTW↑", "RxR-CE SDTW↑"]
    assert t2[1][1:3] == ["4.39", "69.00"] and t2[1][5] == "5.42" and t2[1][8:] == ["64.29", "48.04"]
    assert t2[2] == ["expert", "4.39", "69.00", "100.00", "25.00 [20.00, 30.00]", "–", "–", "–", "–", "–"]
    ab = TB.format_ablation("Table 5", "Scale", {"11 × 11": {"SynR2R-CE": m}})
    rows = _md_table(ab, "**Table 5**")
    assert rows[0][0] == "Scale" and rows[0][1:3] == ["REVERIE SR↑", "REVERIE SPL↑"] and len(rows[0]) == 9
    assert rows[1][:5] == ["11 × 11", "–", "–", "50.00 [40.00, 60.00]", "25.00 [20.00, 30.00]"]
    js = json.loads(json.dumps(TB.results_to_json({"a": {"x": np.float32(np.nan), "y": np.int64(3)}})))
    assert js["results"]["a"] == {"x": None, "y": 3}
    assert TB.format_tables({}) == "(no results)"


def test_warm_up_compiles_the_program_evaluate_uses(runs, root, prep):
    """The trainer's eval warm-up (run while training) must hit the very jit cache entry of the evaluation:
    after every policy and family ran above, one more warm-up adds no compiled program."""
    fn = R.rollout_fn(CFG, prep.spec)
    before = fn._cache_size()
    assert before == 1
    assert EV.warm_up(CFG, SPLIT, "r2r", root=root, record=True) > 0
    assert fn._cache_size() == before
    # its single planning step: a traced limit, so the same program, every episode ending after one step
    eps = EV._family_episodes(CFG, prep, "SynR2R-CE")[:3]
    (_, out), = R.run_batches(CFG, EV.baseline_params(CFG), eps, "random", prep.spec, prep.sizes,
                              EV.make_tokenizer(CFG), prep.tables, limit=1)
    assert fn._cache_size() == before
    assert (out.planning_steps[:len(eps)] == 1).all() and not out.trace["active"][1:].any()


def test_step_log_reports_planning_rounds_and_changes_nothing(prep, params, capsys, monkeypatch):
    """eval.log_steps prints, from inside the compiled rollout, a line per planning round in which some episode was
    running (at most one every StepLog.EVERY_S seconds: 0 here, so every round), with the episodes planned and running
    and the busiest episode's actions; the results are those of the plain program."""
    cfg = apply_overrides(CFG, ["eval.log_steps=true"])
    spec = R.rollout_spec(cfg, record=True)
    assert spec == prep.spec._replace(log_steps=True)
    eps = EV._family_episodes(CFG, prep, "SynR2R-CE")[:3]
    tokenize = EV.make_tokenizer(CFG)
    run = lambda c, sp: R.run_batches(c, params, eps, "expert", sp, prep.sizes, tokenize, prep.tables,
                                      limit=2, quorum=1.0)[0][1]
    plain = run(CFG, prep.spec)
    monkeypatch.setattr(R.StepLog, "EVERY_S", 0.0)
    capsys.readouterr()
    logged = run(cfg, spec)
    jax.effects_barrier()
    lines = [ln for ln in capsys.readouterr().out.splitlines() if "eval planning round" in ln]
    # lock-step (quorum 1): a round per planning step in which some episode ran
    assert len(lines) == int(plain.rounds) == plain.trace["active"][:, :len(eps)].any(1).sum() == 2
    assert lines[0].startswith("  eval planning round 1: 3 of 3 running episodes planned (their step 1 at most)")
    assert lines[-1].startswith("  eval planning round 2: ") and "(their step 2 at most)" in lines[-1]
    assert lines[-1].endswith(" s into the batch")
    for a, b in zip(jax.tree_util.tree_leaves(plain), jax.tree_util.tree_leaves(logged)):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("policy,family", [("model", "SynR2R-CE"), ("random", "SynR2R-CE"),
                                           ("expert", "SynRxR-CE"), ("random", "SynREVERIE")])
def test_planning_schedule_changes_no_episode(prep, params, policy, family):
    """Every plan_quorum gives each episode the same trajectory, decisions and metrics (episodes depend only on
    their own state, key and step); lock-step (1) takes the fewest planning rounds, planning whenever a walk ends
    (0) the fewest loop iterations; padding rows never plan."""
    eps = EV._family_episodes(CFG, prep, family)[:CFG.eval.batch_size - 1]
    tokenize = EV.make_tokenizer(CFG)
    outs = {q: R.run_batches(CFG, params, eps, policy, prep.spec, prep.sizes, tokenize, prep.tables, quorum=q)[0][1]
            for q in (1.0, 0.5, 0.0)}
    ref = outs[1.0]
    for q, out in outs.items():
        for name in ("path", "path_len", "actions", "planning_steps", "stopped", "pred_object", "final_vp"):
            np.testing.assert_array_equal(getattr(out, name), getattr(ref, name), err_msg=f"{name}, quorum {q}")
        for k, v in ref.metrics.items():
            np.testing.assert_array_equal(out.metrics[k], v, err_msg=f"{k}, quorum {q}")
        for k, v in ref.trace.items():
            np.testing.assert_array_equal(out.trace[k], v, err_msg=f"trace {k}, quorum {q}")
        for k, v in ref.records.items():
            np.testing.assert_array_equal(out.records[k], v, err_msg=f"records {k}, quorum {q}")
        assert not out.trace["active"][:, len(eps):].any() and (out.planning_steps[len(eps):] == 0).all()
    # an episode never waits at quorum 0, so no schedule takes fewer iterations (an intermediate quorum may take
    # more than lock-step: an episode that waited for a quorum may walk on alone after the rest ended)
    assert all(outs[0.0].iterations <= o.iterations for o in outs.values())
    assert all(outs[1.0].rounds <= o.rounds for o in outs.values())
    # lock-step rounds are the planning steps of the batch's longest-running episode
    assert outs[1.0].rounds == ref.planning_steps.max()
    if family != "SynREVERIE":        # continuous: some episode walked, so iterations exceed rounds
        assert outs[1.0].iterations > outs[1.0].rounds


def test_evaluate_cli_writes_outputs(monkeypatch, tmp_path, runs, root):
    """The CLI wiring (arguments, tables.md, results.json, one prediction file per row and family), with the
    evaluation itself replaced by the results computed above."""
    seen = {}

    def fake_evaluate(cfg, params, split, families, policies, **kw):
        seen.update(split=split, families=families, policies=policies)
        res = {p: {f: {split: runs[(p, f)][0]} for f in families} for p in policies}
        return res, {(p, f): runs[(p, f)][1] for p in policies for f in families}

    monkeypatch.setattr(EV, "evaluate", fake_evaluate)
    out = tmp_path / "ev"
    EV.main(["--config", "tiny", *SETS, "--data", str(root), "--policy", "baselines",
             "--family", "r2r,reverie", "--out", str(out)])
    assert seen["policies"] == ["random", "forward", "expert"] and seen["families"] == ["SynR2R-CE", "SynREVERIE"]
    assert "**Table 1.**" in (out / "tables.md").read_text() and "**Table 2.**" in (out / "tables.md").read_text()
    js = json.loads((out / "results.json").read_text())
    assert js["results"]["expert"]["SynR2R-CE"]["val_unseen"]["sr"] >= 0.95
    assert len(list(out.glob("predictions_*.json"))) == 6
    stats = json.loads((out / "stats_val_unseen_SynR2R-CE_expert.json").read_text())
    per = json.loads((out / "per_episode_val_unseen_SynR2R-CE_expert.json").read_text())
    recs = runs[("expert", "SynR2R-CE")][1]
    assert set(stats) == {"distance_to_goal", "success", "spl", "oracle_success", "ndtw", "sdtw", "path_length",
                          "episodes"} and stats["episodes"] == len(recs) == len(per)
    assert stats["success"] == pytest.approx(np.mean([r["metrics"]["sr"] for r in recs]))
    assert per[recs[0]["episode_id"]]["distance_to_goal"] == pytest.approx(recs[0]["metrics"]["ne"])
    assert set(json.loads((out / "stats_val_unseen_SynREVERIE_random.json").read_text())) == {
        "success", "spl", "rgs", "rgspl", "path_length", "episodes"}
    with pytest.raises(UserError, match="--checkpoint is required"):
        EV.main(["--config", "tiny", "--data", str(root), "--policy", "model"])


def test_ablation_variants():
    base = get_config("tiny")
    flat = lambda c: {k: v for k, v in _flatten(to_dict(c)).items() if k != "name"}
    expected = {
        "intermediate": [{"model.use_object_decoder", "model.use_map_decoder", "model.use_waypoint_decoder",
                          "model.use_scene_decoder", "model.external_waypoints", "train.waypoint_predictor"},
                         {"model.use_object_decoder"}, {"model.use_map_decoder"},
                         {"model.use_waypoint_decoder", "model.external_waypoints", "train.waypoint_predictor"},
                         {"model.use_scene_decoder"}, set(),
                         {"model.use_object_decoder", "model.use_map_decoder", "model.use_waypoint_decoder",
                          "model.use_scene_decoder", "model.external_waypoints"},
                         {"model.use_waypoint_decoder", "model.external_waypoints"}],
        "bev_scale": [{"model.bev_size"}, set(), {"model.bev_size"}],
        "design": [{"model.modular"}, set()],
        "map_target": [{"data.map_target"}, set()],
    }
    for table, diffs in expected.items():
        vs = AB.variants(table, base)
        assert len(vs) == len(diffs)
        for (name, cfg), want in zip(vs, diffs):
            got = {k for k, v in flat(cfg).items() if flat(base)[k] != v}
            assert got == want, (table, name, got)
    assert [c.model.bev_size for _, c in AB.variants("bev_scale", base)] == [11, 15, 21]
    inter = dict(AB.variants("intermediate", base))
    assert [n for n in inter if "oracle" in n] == ["Base Model (oracle waypoints)",
                                                   "w/o Waypoint Decoder (oracle waypoints)"]
    assert all((c.train.waypoint_predictor == AB.PREDICTOR) == (c.model.external_waypoints and "oracle" not in n)
               for n, c in inter.items())          # ground-truth waypoints only in the rows that say so
    rev = AB.family_config(base, "reverie")
    assert rev.env.mode == "discrete" and rev.train.family == "SynREVERIE"
    assert AB.family_config(base, "rxr").env.mode == "continuous"
    # network-only variants share the base's dataset folder; data-shaping ones get their own
    names = {n: AB.data_name(c, base).name
             for n, c in AB.variants("intermediate", base) + AB.variants("bev_scale", base)}
    assert names["w/o Map Decoder"] == base.name and names["15 × 15"] == base.name
    assert names["11 × 11"] != base.name and names["21 × 21"] not in (base.name, names["11 × 11"])
    assert AB.data_name(AB.seed_config(base, base.seed + 3), base).name == base.name      # seeds share the data
    with pytest.raises(ValueError, match="table"):
        AB.variants("nope", base)


def _flatten(d, prefix=""):
    out = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def test_ablation_runner_orchestration(tmp_path):
    """run_ablation with stand-in training and evaluation: every variant x family x seed is trained once with its
    own config and run folder, and the table holds the means over seeds with two-level bootstrap intervals."""
    base = get_config("tiny")
    calls = []

    def train_fn(cfg, out_dir):
        calls.append((cfg.model.bev_size, cfg.train.family, cfg.env.mode, cfg.seed, out_dir))
        return f"{out_dir}/ckpt"

    def eval_fn(cfg, ckpt, split, family):
        rng = np.random.default_rng(cfg.seed)
        n = 20
        sr = (rng.random(n) < (0.2 + 0.02 * cfg.model.bev_size)).astype(float)
        out = {k: sr * 0.8 for k in D.TABLE_METRICS[family]}
        out["sr"], out["ne"] = sr, 5.0 - sr
        return out

    rows, md = AB.run_ablation("bev_scale", base, seeds=2, families=("r2r", "reverie"), out_dir=tmp_path,
                               train_fn=train_fn, eval_fn=eval_fn, n_boot=200, log=lambda s: None)
    assert len(calls) == 3 * 2 * 2 and len({c[-1] for c in calls}) == 12
    assert {(c[0], c[1], c[2]) for c in calls} >= {(11, "SynREVERIE", "discrete"), (21, "SynR2R-CE", "continuous")}
    assert list(rows) == ["11 × 11", "15 × 15", "21 × 21"]
    r = rows["21 × 21"]["SynR2R-CE"]
    per_seed = [eval_fn(dataclasses.replace(base, seed=s, model=dataclasses.replace(base.model, bev_size=21)),
                        None, SPLIT, "SynR2R-CE")["sr"] for s in (0, 1)]
    assert r["sr"] == pytest.approx(np.mean([v.mean() for v in per_seed]))
    assert r["sr_ci"][0] <= r["sr"] <= r["sr_ci"][1] and r["seeds"] == 2 and r["n"] == 40
    assert (tmp_path / "bev_scale" / "table.md").read_text().startswith("**Table 5.")
    assert "21 × 21" in md
    # two-level bootstrap: constant data -> a point; spread between seeds widens the interval
    assert AB.two_level_bootstrap([np.ones(5), np.ones(7)], 100) == (1.0, 1.0)
    same = AB.two_level_bootstrap([np.r_[0.0, 1.0] .repeat(10)] * 4, 400, seed=1)
    apart = AB.two_level_bootstrap([np.zeros(20), np.ones(20), np.zeros(20), np.ones(20)], 400, seed=1)
    assert apart[1] - apart[0] > same[1] - same[0]


def test_ablation_trains_one_waypoint_predictor_per_family(tmp_path):
    """Table 4 with stand-ins: the predictor is trained once per family (on the base config) before the rows that
    use it, those rows train with its path, and only the rows labelled "oracle waypoints" keep the ground truth."""
    base = get_config("tiny")
    preds, runs = [], {}

    def predictor_fn(cfg, out_dir):
        preds.append((cfg.train.family, cfg.model.use_waypoint_decoder, out_dir))
        return f"{out_dir}/ckpt_1.safetensors"

    def train_fn(cfg, out_dir):
        runs[out_dir] = cfg
        return f"{out_dir}/ckpt"

    def eval_fn(cfg, ckpt, split, family):
        return {k: np.ones(3) for k in D.TABLE_METRICS[family]}

    rows, md = AB.run_ablation("intermediate", base, families=("r2r", "reverie"), out_dir=tmp_path, train_fn=train_fn,
                               eval_fn=eval_fn, n_boot=20, log=lambda s: None, predictor_fn=predictor_fn)
    assert [p[:2] for p in preds] == [("SynR2R-CE", True), ("SynREVERIE", True)]       # the base's config
    for out_dir, cfg in runs.items():
        fam = cfg.train.family
        want = next(p[2] for p in preds if p[0] == fam) + "/ckpt_1.safetensors"
        oracle = "oracle" in out_dir
        assert cfg.train.waypoint_predictor == (want if cfg.model.external_waypoints and not oracle else "")
    assert "Base Model (oracle waypoints)" in md and len(runs) == 8 * 2


def test_waypoint_predictor_trains_and_is_frozen_in_the_base_rows(root, tmp_path):
    """train_waypoints on the tiny train split writes a checkpoint that load_predictor reads back (and refuses for
    another predictor config); a Base-row config built on it carries it in its parameters, never trainable, and
    observations take their external candidates from it."""
    from envs_mjx import agent_env
    from experiments import make_train as MK
    from experiments import train_waypoints as TW
    from p3nav_jax.checkpoint import load_checkpoint
    from p3nav_jax.observation import Observation
    cfg = apply_overrides(CFG, [f"train.data_root={root.parent}", "predictor.iters=4"])
    path = TW.train_predictor(cfg, tmp_path / "wp", progress=False, log=lambda s: None)
    ck = load_checkpoint(path)
    assert ck["step"] == 4 and ck["extra"]["kind"] == TW.KIND and math.isfinite(ck["extra"]["last_loss"])
    pp = TW.load_predictor(cfg, tmp_path / "wp")
    with pytest.raises(ValueError, match="predictor.dim"):
        TW.load_predictor(apply_overrides(cfg, ["predictor.dim=48"]), path)
    base = apply_overrides(cfg, ["model.use_waypoint_decoder=false", "model.external_waypoints=true",
                                 f"train.waypoint_predictor={path}"])
    fns = MK.make_train(base)
    shapes = jax.eval_shape(fns.init, jax.random.key(0))["params"]
    assert "waypoint_predictor" in shapes
    for mask in fns.masks(shapes):
        flat = jax.tree_util.tree_flatten_with_path(mask)[0]
        assert not any(v for p, v in flat if p[0].key == "waypoint_predictor")
        assert any(v for p, v in flat if p[0].key != "waypoint_predictor")
    src = TW.external_source({"waypoint_predictor": pp}, base)
    r = base.env.render
    rng = np.random.default_rng(1)
    obs = Observation(rgb=rng.random((2, r.num_views, r.height, r.width, 3)).astype(np.float32),
                      depth=rng.uniform(1, 5, (2, r.num_views, r.height, r.width)).astype(np.float32),
                      pose=np.zeros((2, 3), np.float32))
    env = type("Env", (), {"cfg": base.env, "observe": staticmethod(lambda s: Observation(*s))})   # no renderer
    got = agent_env.observation(env, (obs.rgb, obs.depth, obs.pose), base, external=src)
    from p3nav_jax import waypoint_predictor as WP
    want = WP.candidates(pp, obs.rgb, obs.depth, base.predictor, base.model)
    np.testing.assert_array_equal(np.asarray(got.ext_waypoints), np.asarray(want[0]))
    np.testing.assert_array_equal(np.asarray(got.ext_waypoint_mask), np.asarray(want[2]))
    assert TW.external_source({"waypoint_predictor": pp}, cfg) is None       # the decoder's own candidates


def test_visualize_writes_png_and_mp4(root, prep, params, tmp_path):
    ckpt = save_checkpoint(tmp_path / "ckpt", 7, params, {}, to_dict(CFG))
    out = tmp_path / "pictures"
    ep = EV._family_episodes(CFG, prep, "SynR2R-CE")[0]
    png, mp4 = VZ.main(["--checkpoint", str(tmp_path / "ckpt"), "--episode", ep.episode_id, "--config", "tiny",
                        *SETS, "--data", str(root), "--out", str(out)])
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 300 and img.shape[1] > 600
    cap = cv2.VideoCapture(str(mp4))
    n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    ok, frame = cap.read()
    cap.release()
    assert ok and frame.shape[1] >= img.shape[1] - 1
    _, recs = EV.evaluate_split(CFG, params, SPLIT, "r2r", policy="model", record=True, prepared=prep,
                                episode_ids=[ep.episode_id])
    assert n == recs[0]["planning_steps"]
    assert ckpt.endswith("ckpt_00000007.safetensors")


def test_trainer_evaluation_draws_pictures_through_the_same_program(runs, root, prep, params, tmp_path,
                                                                    monkeypatch):
    """eval.pictures = N: the trainer's end-of-run evaluation records (the record=True program compiled above, no
    second one) and writes the strip and video of its first N model episodes; it uses the split its warm-up
    prepared instead of loading it again."""
    from experiments import train as T
    cfg = apply_overrides(CFG, ["eval.pictures=2", "eval.train_baselines=expert", f"train.data_root={root.parent}"])
    fn = R.rollout_fn(CFG, prep.spec)
    before = fn._cache_size()
    seconds, warmed = T._warm_up_eval(cfg)
    assert seconds > 0 and warmed.split == cfg.eval.split and warmed.spec.record
    monkeypatch.setattr(EV, "prepare", lambda *a, **k: pytest.fail("the warmed-up split was prepared again"))
    md = T._evaluate(cfg, params, tmp_path, log=lambda s: None, prepared=warmed)
    assert "**Table 2.**" in md and "Expert" in md
    assert fn._cache_size() == before
    first = [e.episode_id for e in EV._family_episodes(CFG, prep, "SynR2R-CE")[:2]]
    assert sorted(p.name for p in (tmp_path / "pictures").iterdir()) == sorted(
        f"episode_SynR2R-CE_{i}.{ext}" for i in first for ext in ("png", "mp4"))


@pytest.mark.parametrize("discrete, label", [("reverie", "SynR2R-CE"), ("all", "SynR2R")])
def test_trainer_pictures_take_the_model_row_under_its_result_name(monkeypatch, tmp_path, discrete, label):
    """The strips read the model's records under the family's name in the results: SynR2R-CE run on the graph
    (eval.discrete=all) is filed as SynR2R; the episodes are still loaded as SynR2R-CE's."""
    from experiments import train as T
    cfg = apply_overrides(CFG, ["eval.pictures=1", f"eval.discrete={discrete}"])
    calls = []
    monkeypatch.setattr(VZ, "write_records", lambda c, prep, fam, recs, out: calls.append((fam, recs)) or [])
    T._write_pictures(cfg, None, {("P3Nav", label): [{"id": 0}, {"id": 1}]}, tmp_path, log=lambda s: None)
    assert calls == [("SynR2R-CE", [{"id": 0}])]


def test_learning_curve_evaluates_every_checkpoint(runs, prep, params, tmp_path, capsys):
    """experiments.learning_curve: one point per checkpoint, its SR the evaluation's of those parameters, its x the
    logged wall clock at the checkpoint's step; a run without checkpoints is a one-line error."""
    from experiments import learning_curve as LC
    run = tmp_path / "run"
    P = CFG.train.pretrain_iters
    save_checkpoint(run / "checkpoints", P, params, {}, to_dict(CFG))
    save_checkpoint(run / "checkpoints", P + 5, params, {}, to_dict(CFG))
    # the phase end's name after 3 iterations, as a time-budgeted phase writes it
    save_checkpoint(run / "checkpoints", P + 40, params, {}, to_dict(CFG), extra={"iterations_run": 3})
    log = [{"step": P + s, "phase": "finetune", "elapsed": 100.0 + s} for s in (0, 2, 4, 6)]
    (run / "train.jsonl").write_text("".join(json.dumps(r) + "\n" for r in log))
    out = LC.run_curve(CFG, run, SPLIT, prepared=prep)
    want = runs[("model", "SynR2R-CE")][0]["sr"]
    assert [p["step"] for p in out["points"]] == [P, P + 5, P + 40]
    assert [p["phase_iterations"] for p in out["points"]] == [0, 5, 3]
    assert [p["elapsed_s"] for p in out["points"]] == [100.0, 104.0, 106.0]
    assert [p["checkpoint"] for p in out["points"]] == [f"checkpoints/ckpt_{s:08d}.safetensors" for s in
                                                        (P, P + 5, P + 40)]
    assert all(p["sr"] == pytest.approx(want) and 0 <= p["sr_shuffled"] <= 1 for p in out["points"])
    # same-start: the donors of the episodes that have one; the own-instruction SR of exactly those episodes
    kept, _ = EV._shuffled_episodes(CFG, prep, "SynR2R-CE", "same_start")
    ids = {e.episode_id for e in kept}
    own = np.mean([r["metrics"]["sr"] for r in runs[("model", "SynR2R-CE")][1] if r["episode_id"] in ids])
    assert ids and all(p["n_same_start"] == len(ids) and 0 <= p["sr_same_start"] <= 1
                       and p["sr_true_same_start"] == pytest.approx(own) for p in out["points"])
    # the true row's successes split into reaching a goal of the start and choosing the instructed one
    choice = IS.start_goal_choice(EV._family_episodes(CFG, prep, "SynR2R-CE"), runs[("model", "SynR2R-CE")][1],
                                  CFG.env.success_distance)
    assert choice["reached"] >= want and choice["goals_per_start"] >= 1
    assert all(p["reached_start_goal"] == pytest.approx(choice["reached"]) and p["goals_per_start"]
               == choice["goals_per_start"] and (p["chose_instructed"] is None) == (choice["chose"] is None)
               for p in out["points"])
    assert json.loads((run / "learning_curve.json").read_text()) == json.loads(json.dumps(out))
    assert cv2.imread(str(run / "learning_curve.png")) is not None
    empty = tmp_path / "empty"
    empty.mkdir()
    assert cli_main(LC.main, ["--config", "tiny", "--run", str(empty)]) == 2
    err = capsys.readouterr().err.strip()
    assert "--run" in err and "\n" not in err


def test_reference_dtw_is_textbook_dtw():
    """The row-wise prefix-min DTW used as the reference above equals the plain cell-by-cell recurrence."""
    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b = rng.normal(size=(rng.integers(1, 9), 2)), rng.normal(size=(rng.integers(1, 9), 2))
        d = np.full((len(a) + 1, len(b) + 1), np.inf)
        d[0, 0] = 0.0
        for i in range(1, len(a) + 1):
            for j in range(1, len(b) + 1):
                d[i, j] = np.linalg.norm(a[i - 1] - b[j - 1]) + min(d[i - 1, j], d[i, j - 1], d[i - 1, j - 1])
        assert np_dtw(a, b) == pytest.approx(d[-1, -1], rel=1e-12)
