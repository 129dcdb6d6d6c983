"""AdamW, schedules, clipping and masks (p3nav_jax.optim) against a float64 NumPy reference."""
from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from p3nav_jax.config import OptimConfig
from p3nav_jax.optim import (adamw_init, adamw_update, clip_by_global_norm, constant, decay_mask, global_norm,
                             make_schedule, trainable_mask, warmup_cosine, warmup_linear)

N_STEPS = 6


def _params(seed=0):
    r = np.random.default_rng(seed)
    f = lambda *s: jnp.asarray(r.normal(size=s), jnp.float32)
    return {
        "encoder": {"l0": {"w": f(4, 3), "b": f(3)}, "ln": {"scale": f(3), "bias": f(3)}},
        "planner": {"emb": {"table": f(5, 3)}, "gate": f(), "conv": {"w": f(2, 2, 3, 2), "b": f(2)}},
    }


def _grad_seq(params, seed=1):
    """N_STEPS gradient pytrees; step 3 is tiny so clipping is inactive there and active elsewhere."""
    r = np.random.default_rng(seed)
    seq = []
    for t in range(N_STEPS):
        scale = 1e-3 if t == 3 else 2.0
        seq.append(jax.tree.map(lambda p: jnp.asarray(scale * r.normal(size=p.shape), jnp.float32), params))
    return seq


def _flat(tree):
    return {tuple(k.key for k in path): np.asarray(x) for path, x in jax.tree_util.tree_flatten_with_path(tree)[0]}


# ---------------------------------------------------------------------------------------- NumPy reference
def _ref_lr(kind, s, base, warm, total, end_ratio):
    end = base * end_ratio
    if s < warm:
        return base * (s + 1) / warm
    if kind == "constant":
        return base
    frac = min(max((s - warm) / max(total - warm, 1), 0.0), 1.0)
    if kind == "cosine":
        return end + (base - end) * 0.5 * (1 + math.cos(math.pi * frac))
    return base + (end - base) * frac


def _ref_adamw(params, grads_seq, cfg, decay, train):
    """torch.optim.AdamW semantics in float64 over flat {path: array} dicts."""
    p = {k: v.astype(np.float64) for k, v in _flat(params).items()}
    m = {k: np.zeros_like(v) for k, v in p.items()}
    v = {k: np.zeros_like(x) for k, x in p.items()}
    norms, lrs = [], []
    for t, grads in enumerate(grads_seq):
        g = {k: x.astype(np.float64) for k, x in _flat(grads).items()}
        lr = _ref_lr(cfg.schedule, t, cfg.lr, cfg.warmup_steps, cfg.total_steps, cfg.end_lr_ratio)
        norm = math.sqrt(sum(float(np.sum(g[k] ** 2)) for k in p if train[k]))
        scale = min(1.0, cfg.clip_norm / norm)
        for k in p:
            if not train[k]:
                continue
            gk = g[k] * scale
            m[k] = cfg.b1 * m[k] + (1 - cfg.b1) * gk
            v[k] = cfg.b2 * v[k] + (1 - cfg.b2) * gk ** 2
            if decay[k]:
                p[k] = p[k] - lr * cfg.weight_decay * p[k]
            mhat = m[k] / (1 - cfg.b1 ** (t + 1))
            vhat = v[k] / (1 - cfg.b2 ** (t + 1))
            p[k] = p[k] - lr * mhat / (np.sqrt(vhat) + cfg.eps)
        norms.append(norm)
        lrs.append(lr)
    return p, m, v, norms, lrs


CFG_COS = OptimConfig(lr=0.05, b1=0.9, b2=0.98, eps=1e-8, weight_decay=0.3, clip_norm=1.0, warmup_steps=2,
                      total_steps=N_STEPS, schedule="cosine", end_lr_ratio=0.1)
CFG_LIN = OptimConfig(lr=0.05, b1=0.8, b2=0.95, eps=1e-6, weight_decay=0.1, clip_norm=1.5, warmup_steps=3,
                      total_steps=N_STEPS, schedule="linear", end_lr_ratio=0.0)


@pytest.fixture(scope="module")
def jit_update():
    return jax.jit(adamw_update, static_argnames="cfg")


def _run(update, params, grads_seq, cfg, **masks):
    state = adamw_init(params)
    stats = []
    for g in grads_seq:
        params, state, s = update(g, state, params, cfg, **masks)
        stats.append(s)
    return params, state, stats


def _check_against_ref(params, state, stats, ref):
    p_ref, m_ref, v_ref, norms, lrs = ref
    got_p, got_m, got_v = _flat(params), _flat(state["mu"]), _flat(state["nu"])
    for k in p_ref:
        np.testing.assert_allclose(got_p[k], p_ref[k], rtol=2e-5, atol=2e-6, err_msg=str(k))
        np.testing.assert_allclose(got_m[k], m_ref[k], rtol=2e-5, atol=1e-7, err_msg=str(k))
        np.testing.assert_allclose(got_v[k], v_ref[k], rtol=2e-5, atol=1e-9, err_msg=str(k))
    np.testing.assert_allclose([float(s["grad_norm"]) for s in stats], norms, rtol=1e-5)
    np.testing.assert_allclose([float(s["lr"]) for s in stats], lrs, rtol=1e-6)
    assert int(state["step"]) == len(norms)


@pytest.mark.parametrize("cfg", [CFG_COS, CFG_LIN], ids=["cosine", "linear"])
def test_adamw_matches_numpy_reference(cfg, jit_update):
    params, grads = _params(), _grad_seq(_params())
    decay = _flat(decay_mask(params))
    ref = _ref_adamw(params, grads, cfg, decay, {k: True for k in decay})
    assert sum(n > cfg.clip_norm for n in ref[3]) >= 4 and min(ref[3]) < cfg.clip_norm  # clipping on and off
    # default decay mask (static Python bools inside the trace)
    _check_against_ref(*_run(jit_update, params, grads, cfg), ref)
    # the same mask passed as a traced argument (jnp.where path)
    _check_against_ref(*_run(jit_update, params, grads, cfg, decay_mask=decay_mask(params)), ref)


def test_reference_is_sensitive_to_decay_mask_and_clipping(jit_update):
    """The reference distinguishes the variants the implementation must get right (so the test can fail)."""
    params, grads = _params(), _grad_seq(_params())
    decay = _flat(decay_mask(params))
    train = {k: True for k in decay}
    base = _ref_adamw(params, grads, CFG_COS, decay, train)[0]
    all_decay = _ref_adamw(params, grads, CFG_COS, {k: True for k in decay}, train)[0]
    no_clip = _ref_adamw(params, grads, OptimConfig(**{**CFG_COS.__dict__, "clip_norm": 1e9}), decay, train)[0]
    bias = ("encoder", "l0", "b")
    assert not np.allclose(base[bias], all_decay[bias], rtol=1e-4)
    assert any(not np.allclose(base[k], no_clip[k], rtol=1e-4) for k in base)
    # and the implementation with an explicit all-True decay mask follows the all-decay reference
    all_true = jax.tree.map(lambda _: True, params)
    got = _flat(_run(jit_update, params, grads, CFG_COS, decay_mask=all_true)[0])
    np.testing.assert_allclose(got[bias], all_decay[bias], rtol=2e-5, atol=2e-6)


def test_frozen_subtrees_bit_identical(jit_update):
    params, grads = _params(), _grad_seq(_params())
    train = trainable_mask(params, include=("planner",))
    flat_train = _flat(train)
    assert flat_train[("planner", "gate")] and not flat_train[("encoder", "l0", "w")]
    ref = _ref_adamw(params, grads, CFG_COS, _flat(decay_mask(params)), flat_train)
    init = _flat(params)
    # the mask closed over (static Python bools) and passed as a traced argument (jnp.where path)
    static = jax.jit(lambda g, s, p, cfg: adamw_update(g, s, p, CFG_COS, trainable=train), static_argnames="cfg")
    traced = functools.partial(jit_update, trainable=train)
    for update in (static, traced):
        new_params, state, stats = _run(update, params, grads, CFG_COS)
        _check_against_ref(new_params, state, stats, ref)   # grad norm over planner leaves only
        got, mu, nu = _flat(new_params), _flat(state["mu"]), _flat(state["nu"])
        for k, is_train in flat_train.items():
            if is_train:
                assert not np.allclose(got[k], init[k]), k
            else:
                assert np.array_equal(got[k], init[k]) and got[k].dtype == init[k].dtype, k
                assert not mu[k].any() and not nu[k].any(), k


def test_frozen_leaves_ignore_nan_gradients(jit_update):
    params = _params()
    grads = jax.tree.map(lambda p: jnp.full_like(p, 0.1), params)
    grads["encoder"]["l0"]["w"] = jnp.full((4, 3), jnp.nan)
    train = trainable_mask(params, exclude=("encoder.l0",))
    new, state, stats = jit_update(grads, adamw_init(params), params, CFG_COS, trainable=train)
    assert np.array_equal(np.asarray(new["encoder"]["l0"]["w"]), np.asarray(params["encoder"]["l0"]["w"]))
    assert np.isfinite(float(stats["grad_norm"])) and np.isfinite(np.asarray(new["planner"]["gate"]))


@pytest.mark.parametrize("static_mask", [True, False])
def test_guard_keeps_state_on_non_finite_loss_or_norm(jit_update, static_mask):
    """guard=loss: a finite step equals the unguarded one; a NaN loss or a NaN gradient on a trainable leaf
    returns params and state unchanged (step count included), bit for bit, with stats['finite'] False."""
    params = _params()
    train = trainable_mask(params, exclude=("encoder.ln",))
    if not static_mask:        # traced booleans, as the pretraining step's stage-dependent mask
        train = jax.tree.map(jnp.asarray, train)
    grads = _grad_seq(params)[0]
    state = adamw_update(grads, adamw_init(params), params, CFG_COS, trainable=train)[1]   # a step in
    ref = jit_update(grads, state, params, CFG_COS, trainable=train)
    got = jit_update(grads, state, params, CFG_COS, trainable=train, guard=jnp.float32(1.5))
    assert bool(got[2]["finite"])
    for a, b in zip(jax.tree.leaves(ref[:2]), jax.tree.leaves(got[:2])):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    nan_grads = jax.tree.map(lambda g: g, grads)
    nan_grads["planner"]["gate"] = jnp.float32(jnp.nan)
    for g, loss in [(grads, jnp.float32(jnp.nan)), (nan_grads, jnp.float32(1.5))]:
        new, st, stats = jit_update(g, state, params, CFG_COS, trainable=train, guard=loss)
        assert not bool(stats["finite"])
        for a, b in zip(jax.tree.leaves((params, state)), jax.tree.leaves((new, st))):
            assert np.array_equal(np.asarray(a), np.asarray(b))


def test_schedule_values_by_hand():
    # warm-up 4, total 12, end ratio 0.1, base 1: warm-up (s+1)/4, then decay over steps 4..12
    cos_fn = jax.jit(lambda s: warmup_cosine(s, 1.0, 4, 12, 0.1))
    lin_fn = jax.jit(lambda s: warmup_linear(s, 1.0, 4, 12, 0.1))
    cos, lin = (lambda s: float(cos_fn(s))), (lambda s: float(lin_fn(s)))
    for s, want in [(0, 0.25), (1, 0.5), (3, 1.0), (4, 1.0), (8, 0.55), (12, 0.1), (40, 0.1)]:
        assert cos(s) == pytest.approx(want, rel=1e-6), s
    assert cos(6) == pytest.approx(0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi / 4)), rel=1e-6)
    for s, want in [(0, 0.25), (3, 1.0), (4, 1.0), (8, 0.55), (10, 0.325), (12, 0.1), (99, 0.1)]:
        assert lin(s) == pytest.approx(want, rel=1e-6), s
    for s, want in [(0, 0.25), (2, 0.75), (3, 1.0), (1000, 1.0)]:
        assert float(constant(s, 1.0, 4)) == pytest.approx(want, rel=1e-6)
    assert float(warmup_cosine(0, 2e-4, 0, 10)) == pytest.approx(2e-4)  # no warm-up: starts at base
    # make_schedule dispatches on cfg.schedule and works on traced steps
    for kind in ("cosine", "linear", "constant"):
        cfg = OptimConfig(lr=3e-4, warmup_steps=5, total_steps=50, schedule=kind, end_lr_ratio=0.2)
        fn = jax.jit(make_schedule(cfg))
        for s in (0, 4, 5, 17, 50, 77):
            assert float(fn(s)) == pytest.approx(_ref_lr(kind, s, 3e-4, 5, 50, 0.2), rel=1e-5), (kind, s)
    with pytest.raises(ValueError, match="schedule"):
        make_schedule(OptimConfig(schedule="exp"))


def test_clip_by_global_norm():
    params = _params()
    grads = _grad_seq(params)[0]
    flat = _flat(grads)
    norm_ref = math.sqrt(sum(float(np.sum(x.astype(np.float64) ** 2)) for x in flat.values()))
    assert float(jax.jit(global_norm)(grads)) == pytest.approx(norm_ref, rel=1e-6)
    clip = jax.jit(clip_by_global_norm, static_argnums=1)
    clipped, norm = clip(grads, 1.0)
    assert float(norm) == pytest.approx(norm_ref, rel=1e-6)
    assert float(global_norm(clipped)) == pytest.approx(1.0, rel=1e-5)
    for k, x in _flat(clipped).items():
        np.testing.assert_allclose(x, flat[k] / norm_ref, rtol=1e-5)
    same, _ = clip(grads, 10 * norm_ref)  # below the threshold: untouched
    assert all(np.array_equal(_flat(same)[k], flat[k]) for k in flat)


def test_masks():
    params = _params()
    d = _flat(decay_mask(params))
    assert d[("encoder", "l0", "w")] and d[("planner", "emb", "table")] and d[("planner", "conv", "w")]
    assert not d[("encoder", "l0", "b")] and not d[("encoder", "ln", "scale")] and not d[("planner", "gate")]
    assert all(_flat(trainable_mask(params)).values())
    m = _flat(trainable_mask(params, include=["planner.emb", ("encoder", "ln")]))
    assert {k for k, v in m.items() if v} == {("planner", "emb", "table"), ("encoder", "ln", "scale"),
                                              ("encoder", "ln", "bias")}
    m = _flat(trainable_mask(params, include=lambda path: path[-1] == "b"))
    assert {k for k, v in m.items() if v} == {("encoder", "l0", "b"), ("planner", "conv", "b")}
    m = _flat(trainable_mask(params, include="planner", exclude=["planner.conv"]))
    assert {k for k, v in m.items() if v} == {("planner", "emb", "table"), ("planner", "gate")}
    with pytest.raises(ValueError, match="plannr"):
        trainable_mask(params, include=("plannr",))
    with pytest.raises(ValueError, match="decay_mask"):
        adamw_update(params, adamw_init(params), params, CFG_COS, decay_mask={"encoder": True})


def test_state_is_a_pytree_and_bf16_params(jit_update):
    params = _params()
    state = adamw_init(params)
    assert set(state) == {"step", "mu", "nu"}
    leaves = jax.tree.leaves(state)
    assert len(leaves) == 1 + 2 * len(jax.tree.leaves(params))
    zeroed = jax.tree.map(lambda x: np.asarray(x) * 0, state)
    assert jax.tree.structure(zeroed) == jax.tree.structure(state)
    bf = jax.tree.map(lambda p: p.astype(jnp.bfloat16), params)
    new, st, _ = jit_update(jax.tree.map(jnp.ones_like, bf), adamw_init(bf), bf, CFG_COS)
    assert all(x.dtype == jnp.bfloat16 for x in jax.tree.leaves(new))
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(st["mu"]))


def test_benchmark_flat_baseline_matches_numpy_reference():
    """`bench optim` compares adamw_update with one raveled-vector AdamW; that baseline must be the same update."""
    from experiments.bench import _flat_adamw

    params, grads = _params(), _grad_seq(_params())
    decay = _flat(decay_mask(params))
    p_ref = _ref_adamw(params, grads, CFG_COS, decay, {k: True for k in decay})[0]
    n = sum(x.size for x in jax.tree.leaves(params))
    mu = nu = jnp.zeros((n,), jnp.float32)
    step, p = jnp.int32(0), params
    flat_step = jax.jit(functools.partial(_flat_adamw, CFG_COS))
    for g in grads:
        p, mu, nu, step = flat_step(p, mu, nu, g, step, jnp.float32(1.0))
    got = _flat(p)
    for k in p_ref:
        np.testing.assert_allclose(got[k], p_ref[k], rtol=2e-5, atol=2e-6, err_msg=str(k))
    assert int(step) == N_STEPS
    p_nan, *_, step_nan = flat_step(params, mu, nu, grads[0], step, jnp.float32(np.nan))
    assert int(step_nan) == N_STEPS and all(np.array_equal(a, b) for a, b in
                                            zip(jax.tree.leaves(p_nan), jax.tree.leaves(params)))
