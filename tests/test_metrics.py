"""Navigation / waypoint metrics against independent float64 numpy (and scipy) references."""
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.distance import cdist, directed_hausdorff

from p3nav_jax import metrics as M

LP, LR, D = 9, 7, 3          # padded sizes shared by the jitted functions (one compile each)


# ---------------------------------------------------------------- numpy references
def np_dtw(p, r):
    """Textbook O(nm) DTW with a (n+1, m+1) table and an infinite border, float64."""
    n, m = len(p), len(r)
    if n == 0 or m == 0:
        return np.inf
    t = np.full((n + 1, m + 1), np.inf)
    t[0, 0] = 0.0
    for i in range(1, n + 1):
        for j in range(1, m + 1):
            c = np.linalg.norm(np.asarray(p[i - 1], np.float64) - np.asarray(r[j - 1], np.float64))
            t[i, j] = c + min(t[i - 1, j], t[i, j - 1], t[i - 1, j - 1])
    return t[n, m]


def np_nav(traj, n, final_geo, geo, l, ref, m, stopped):
    p = float(np.sum(np.linalg.norm(np.diff(traj[:n].astype(np.float64), axis=0), axis=1))) if n > 1 else 0.0
    s = float(stopped and final_geo <= 3.0)     # VLN-CE: success needs STOP
    # VLN-CE: keep a location only when it differs from the last kept one
    kept = []
    for q in traj[:n]:
        if not kept or not np.array_equal(q, kept[-1]):
            kept.append(q)
    nd = np.exp(-np_dtw(kept, ref[:m]) / (m * 3.0))
    return {"sr": s, "spl": s * l / max(p, l), "ne": final_geo, "osr": float(np.any(geo[:n] <= 3.0)),
            "ndtw": nd, "sdtw": s * nd, "path_length": p}


def pad(rng, pts, length):
    """Pad a point set with random garbage (values must not matter)."""
    out = rng.normal(size=(length, pts.shape[1])) * 50.0
    out[: len(pts)] = pts
    mask = np.arange(length) < len(pts)
    return out.astype(np.float32), mask


# ---------------------------------------------------------------- shared jitted functions
@pytest.fixture(scope="module")
def jdtw():
    return jax.jit(M.dtw)


@pytest.fixture(scope="module")
def jndtw():
    return jax.jit(M.ndtw, static_argnames=("threshold",))


@pytest.fixture(scope="module")
def jnav():
    return jax.jit(M.navigation_metrics, static_argnames=("dedup",))


# ---------------------------------------------------------------- DTW / nDTW
@settings(max_examples=30)
@given(n=st.integers(1, LP), m=st.integers(1, LR), seed=st.integers(0, 2**31 - 1))
def test_dtw_matches_numpy_and_ignores_padding(jdtw, jndtw, n, m, seed):
    rng = np.random.default_rng(seed)
    p = np.cumsum(rng.normal(size=(n, D)), axis=0).astype(np.float32)
    r = np.cumsum(rng.normal(size=(m, D)), axis=0).astype(np.float32)
    pp, pm = pad(rng, p, LP)
    rp, rm = pad(rng, r, LR)
    want = np_dtw(p, r)
    got = float(jdtw(pp, pm, rp, rm))
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=1e-5)
    np.testing.assert_allclose(float(jndtw(pp, pm, rp, rm)), np.exp(-want / (m * 3.0)), rtol=2e-5)
    # other garbage in the padding (including NaN) must give exactly the same value
    pp2, _ = pad(rng, p, LP)
    rp2, _ = pad(rng, r, LR)
    pp2[n:] = np.nan
    rp2[m:] = np.inf
    assert float(jdtw(pp2, pm, rp2, rm)) == got


def test_dtw_hand_cases(jdtw, jndtw):
    p = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 0.0], [4.0, 6.0, 0.0]], np.float32)
    pp, pm = pad(np.random.default_rng(0), p, LP)
    assert float(jdtw(pp, pm, pp[:LR], pm[:LR])) == 0.0
    assert float(jndtw(pp, pm, pp[:LR], pm[:LR])) == 1.0
    # 1-point prediction at the origin vs a 2-point reference [(0,0,0), (3,4,0)]: 0 + 5 = 5
    one, om = pad(np.random.default_rng(1), p[:1], LP)
    ref, rm = pad(np.random.default_rng(2), np.array([[0, 0, 0], [3, 4, 0]], np.float32), LR)
    assert float(jdtw(one, om, ref, rm)) == pytest.approx(5.0, abs=1e-6)
    assert float(jndtw(one, om, ref, rm)) == pytest.approx(np.exp(-5.0 / 6.0), rel=1e-6)
    # threshold enters the normalisation: exp(-5 / (2 * 1))
    assert float(jndtw(one, om, ref, rm, threshold=1.0)) == pytest.approx(np.exp(-2.5), rel=1e-6)
    # empty prediction: DTW = inf, nDTW = 0
    assert np.isinf(float(jdtw(one, np.zeros(LP, bool), ref, rm)))
    assert float(jndtw(one, np.zeros(LP, bool), ref, rm)) == 0.0


def test_dtw_vmap_equals_per_item(jdtw):
    rng = np.random.default_rng(3)
    bs = 5
    ps, pms, rs, rms = [], [], [], []
    for _ in range(bs):
        p, pm = pad(rng, rng.normal(size=(rng.integers(1, LP + 1), D)), LP)
        r, rm = pad(rng, rng.normal(size=(rng.integers(1, LR + 1), D)), LR)
        ps.append(p); pms.append(pm); rs.append(r); rms.append(rm)
    batch = np.asarray(jax.jit(M.dtw_batch)(np.stack(ps), np.stack(pms), np.stack(rs), np.stack(rms)))
    single = np.array([float(jdtw(ps[i], pms[i], rs[i], rms[i])) for i in range(bs)])
    np.testing.assert_allclose(batch, single, rtol=1e-6)
    want = np.array([np_dtw(ps[i][pms[i]], rs[i][rms[i]]) for i in range(bs)])
    np.testing.assert_allclose(batch, want, rtol=2e-5)


def test_dtw_gradient_finite():
    p = jnp.array([[0.0, 0.0], [0.0, 0.0], [1.0, 1.0]])
    g = jax.jit(jax.grad(lambda x: M.dtw(x, jnp.ones(3, bool), p, jnp.ones(3, bool))))(p)
    assert np.all(np.isfinite(np.asarray(g)))


def test_dedup_consecutive():
    traj = np.array([[0, 0], [0, 0], [1, 0], [1, 0], [1, 0], [0, 0], [9, 9], [9, 9]], np.float32)
    mask = np.arange(8) < 6
    t, m = jax.jit(M.dedup_consecutive)(traj, mask)
    np.testing.assert_array_equal(np.asarray(m), np.arange(8) < 3)
    np.testing.assert_array_equal(np.asarray(t)[:3], [[0, 0], [1, 0], [0, 0]])


# ---------------------------------------------------------------- episode metrics
def test_within_success_boundary():
    # inclusive (ETPNav): exactly 3.0 m is a success, the next float above is not
    assert bool(M.within_success(jnp.float32(3.0)))
    assert not bool(M.within_success(jnp.nextafter(jnp.float32(3.0), jnp.float32(4.0))))
    assert bool(M.within_success(2.0, radius=2.0)) and not bool(M.within_success(2.1, radius=2.0))


@settings(max_examples=20)
@given(n=st.integers(1, LP), m=st.integers(1, LR), seed=st.integers(0, 2**31 - 1), stopped=st.booleans())
def test_navigation_metrics_match_numpy(jnav, n, m, seed, stopped):
    rng = np.random.default_rng(seed)
    steps = rng.normal(size=(n, D)) * (rng.random((n, 1)) < 0.6)   # some zero steps (in-place turns)
    traj = np.cumsum(steps, axis=0).astype(np.float32)
    ref = np.cumsum(rng.normal(size=(m, D)), axis=0).astype(np.float32)
    geo = (rng.random(LP) * 8.0).astype(np.float32)
    geo[n:] = 0.0                                 # padding must not count as an oracle success
    final_geo = np.float32(rng.choice([rng.random() * 6.0, 3.0]))
    l = np.float32(rng.random() * 10.0 + 0.1)
    tp, tm = pad(rng, traj, LP)
    rp, rm = pad(rng, ref, LR)
    got = jnav(tp, tm, final_geo, geo, l, rp, rm, stopped)
    want = np_nav(traj, n, float(final_geo), geo, float(l), ref, m, stopped)
    assert set(got) == set(want)
    for k in want:
        np.testing.assert_allclose(float(got[k]), want[k], rtol=3e-5, atol=1e-5, err_msg=k)


def test_navigation_hand_case(jnav):
    # straight 4 m walk with one in-place turn; stops exactly 3.0 m from the goal
    traj = np.array([[0, 0, 0], [2, 0, 0], [2, 0, 0], [4, 0, 0]], np.float32)
    tp, tm = pad(np.random.default_rng(4), traj, LP)
    geo = np.zeros(LP, np.float32)
    geo[:4] = [7.0, 5.0, 5.0, 3.0]
    rp, rm = pad(np.random.default_rng(5), traj[[0, 3]], LR)
    out = jnav(tp, tm, np.float32(3.0), geo, np.float32(2.0), rp, rm, True)
    assert float(out["sr"]) == 1.0 and float(out["osr"]) == 1.0
    assert float(out["path_length"]) == pytest.approx(4.0)
    assert float(out["spl"]) == pytest.approx(2.0 / 4.0)
    assert float(out["ne"]) == 3.0
    # deduplicated [0, 2, 4] vs reference [0, 4]: DTW = 0 + 2 + 0; nDTW = exp(-2 / (2 * 3))
    assert float(out["ndtw"]) == pytest.approx(np.exp(-1.0 / 3.0), rel=1e-6)
    assert float(out["sdtw"]) == pytest.approx(np.exp(-1.0 / 3.0), rel=1e-6)
    # without dedup the turn in place at x = 2 is matched a second time: DTW = 4
    no_dedup = jnav(tp, tm, np.float32(3.0), geo, np.float32(2.0), rp, rm, True, dedup=False)
    assert float(no_dedup["ndtw"]) == pytest.approx(np.exp(-2.0 / 3.0), rel=1e-6)
    # failure: final 3.5 m, but an earlier point was within 3 m -> OSR 1, SR/SPL/SDTW 0
    # the same walk cut at the action limit 3.0 m from the goal without STOP: a failure (VLN-CE), OSR unchanged
    cut = jnav(tp, tm, np.float32(3.0), geo, np.float32(2.0), rp, rm, False)
    assert (float(cut["sr"]), float(cut["spl"]), float(cut["sdtw"]), float(cut["osr"])) == (0.0, 0.0, 0.0, 1.0)
    assert float(cut["ndtw"]) == float(out["ndtw"]) and float(cut["ne"]) == 3.0
    geo[1] = 2.5
    out = jnav(tp, tm, np.float32(3.5), geo, np.float32(2.0), rp, rm, True)
    assert (float(out["sr"]), float(out["spl"]), float(out["sdtw"]), float(out["osr"])) == (0.0, 0.0, 0.0, 1.0)


def test_navigation_batch_and_bad_input(jnav):
    rng = np.random.default_rng(6)
    items = []
    for _ in range(3):
        tp, tm = pad(rng, rng.normal(size=(rng.integers(1, LP + 1), D)), LP)
        rp, rm = pad(rng, rng.normal(size=(rng.integers(1, LR + 1), D)), LR)
        items.append((tp, tm, np.float32(rng.random() * 6), (rng.random(LP) * 6).astype(np.float32),
                      np.float32(rng.random() * 5 + 0.5), rp, rm, bool(rng.random() < 0.7)))
    batched = jax.jit(M.navigation_metrics_batch)(*[np.stack(z) for z in zip(*items)])
    for i, it in enumerate(items):
        single = jnav(*it)
        for k in single:
            np.testing.assert_allclose(float(batched[k][i]), float(single[k]), rtol=1e-6, err_msg=k)
    with pytest.raises(ValueError, match="geodesic_per_step"):
        M.navigation_metrics(*items[0][:3], np.zeros(LP + 1), *items[0][4:])   # stopped is the last item
    with pytest.raises(ValueError, match="pred_mask"):
        M.dtw(np.zeros((3, 2)), np.ones(4, bool), np.zeros((3, 2)), np.ones(3, bool))
    with pytest.raises(ValueError, match="dimension"):
        M.dtw(np.zeros((3, 2)), np.ones(3, bool), np.zeros((3, 3)), np.ones(3, bool))


def test_spl_edge_cases():
    spl = jax.jit(M.spl)
    assert float(spl(True, 0.0, 0.0)) == 1.0          # started at the goal and stayed
    assert float(spl(False, 0.0, 0.0)) == 0.0
    assert float(spl(True, 5.0, 2.0)) == 1.0          # p < l (rounding) is capped at 1
    assert float(spl(True, 2.0, 5.0)) == pytest.approx(0.4)


def test_reverie_hand_cases():
    rev = jax.jit(M.reverie_metrics)
    # nav success, right object, path twice the shortest
    r = rev(True, 7, 7, 10.0, 5.0)
    assert {k: float(v) for k, v in r.items()} == pytest.approx({"sr": 1, "spl": 0.5, "rgs": 1, "rgspl": 0.5})
    # nav failure but right object: RGSPL is not gated on navigation success
    r = rev(False, 3, 3, 4.0, 8.0)
    assert {k: float(v) for k, v in r.items()} == pytest.approx({"sr": 0, "spl": 0, "rgs": 1, "rgspl": 1.0})
    # wrong object; "no object" (-1) never matches, even a -1 target
    r = rev(True, 2, 3, 6.0, 6.0)
    assert float(r["rgs"]) == 0.0 and float(r["rgspl"]) == 0.0 and float(r["spl"]) == 1.0
    assert float(rev(True, -1, -1, 1.0, 1.0)["rgs"]) == 0.0
    # 0.01 floor: l = p = 0 gives 0 / 0.01 = 0
    assert float(rev(True, 1, 1, 0.0, 0.0)["rgspl"]) == 0.0
    # batched
    rb = jax.jit(M.reverie_metrics_batch)(jnp.array([True, False]), jnp.array([1, 2]), jnp.array([1, 3]),
                                          jnp.array([2.0, 1.0]), jnp.array([1.0, 1.0]))
    np.testing.assert_allclose(np.asarray(rb["rgspl"]), [0.5, 0.0])


# ---------------------------------------------------------------- waypoint metrics
@settings(max_examples=20)
@given(npred=st.integers(1, 6), ngt=st.integers(1, 5), seed=st.integers(0, 2**31 - 1))
def test_waypoint_metrics_match_scipy(npred, ngt, seed):
    rng = np.random.default_rng(seed)
    pred = rng.normal(size=(npred, 2)) * 2.0
    gt = rng.normal(size=(ngt, 2)) * 2.0
    open_flags = rng.random(6) < 0.5
    pp, pm = pad(rng, pred, 6)
    gp, gm = pad(rng, gt, 5)
    got = _jwaypoint()(pp, pm, gp, gm, open_flags)
    d = cdist(pred, gt)
    chamfer = 0.5 * (d.min(1).mean() + d.min(0).mean())
    haus = max(directed_hausdorff(pred, gt)[0], directed_hausdorff(gt, pred)[0])
    np.testing.assert_allclose(float(got["chamfer"]), chamfer, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(float(got["hausdorff"]), haus, rtol=1e-5, atol=1e-6)
    assert float(got["num_open"]) == open_flags[:npred].sum()
    assert float(got["num_pred"]) == npred
    np.testing.assert_allclose(float(got["pct_open"]), open_flags[:npred].mean(), rtol=1e-6)


@functools.lru_cache(maxsize=None)
def _jwaypoint():
    return jax.jit(M.waypoint_metrics)


def test_waypoint_hand_and_empty():
    pred = np.array([[0.0, 0.0], [4.0, 0.0]])
    gt = np.array([[0.0, 1.0]])
    pred, pm = pad(np.random.default_rng(8), pred, 6)
    gt, gm = pad(np.random.default_rng(9), gt, 5)
    pm[2:] = False
    gm[1:] = False
    out = _jwaypoint()(pred, pm, gt, gm, np.array([True, False, True, True, True, True]))
    # p->g mins: 1, sqrt(17); g->p min: 1
    assert float(out["chamfer"]) == pytest.approx(0.5 * ((1 + np.sqrt(17)) / 2 + 1), rel=1e-6)
    assert float(out["hausdorff"]) == pytest.approx(np.sqrt(17), rel=1e-6)
    assert float(out["pct_open"]) == 0.5
    empty = _jwaypoint()(pred, np.zeros(6, bool), gt, gm, np.ones(6, bool))
    assert np.isnan(float(empty["chamfer"])) and np.isnan(float(empty["pct_open"]))
    assert float(empty["num_pred"]) == 0.0 and float(empty["num_open"]) == 0.0


# ---------------------------------------------------------------- host aggregation
def test_aggregate_weights_nan_and_pooled_open():
    dicts = [{"sr": 1.0, "chamfer": 2.0, "num_open": 1.0, "num_pred": 1.0, "pct_open": 1.0},
             {"sr": 0.0, "chamfer": float("nan"), "num_open": 0.0, "num_pred": 3.0, "pct_open": 0.0},
             {"sr": 1.0, "chamfer": 4.0, "num_open": 2.0, "num_pred": 2.0, "pct_open": 1.0}]
    out = M.aggregate(dicts)
    assert out["sr"] == pytest.approx(2 / 3)
    assert out["chamfer"] == pytest.approx(3.0)                 # NaN episode left out
    assert out["pct_open"] == pytest.approx(3 / 6)              # pooled, not mean of ratios (2/3)
    masked = M.aggregate({k: np.array([d[k] for d in dicts]) for k in dicts[0]}, weights=[True, True, False])
    assert masked["sr"] == pytest.approx(0.5) and masked["chamfer"] == pytest.approx(2.0)
    assert masked["pct_open"] == pytest.approx(1 / 4)
    with pytest.raises(ValueError, match="weights"):
        M.aggregate(dicts, weights=[1.0, 1.0])


def test_bootstrap_ci():
    rng = np.random.default_rng(7)
    vals = rng.random(200) < 0.6
    lo, hi = M.bootstrap_ci(vals, n_boot=1000, seed=3)
    assert lo < vals.mean() < hi
    # the normal-approximation 95% interval of a proportion, as an independent sanity bound
    se = np.sqrt(vals.mean() * (1 - vals.mean()) / vals.size)
    assert abs((hi - lo) - 2 * 1.96 * se) < 0.3 * 2 * 1.96 * se
    assert M.bootstrap_ci(vals, seed=3) == (lo, hi)
    assert M.bootstrap_ci(vals, seed=4) != (lo, hi)
    assert M.bootstrap_ci(np.full(10, 2.5)) == (2.5, 2.5)
