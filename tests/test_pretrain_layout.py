"""The packed pretraining layout (`train.pretrain_layout = "packed"`, `experiments.pose_packing`) against the scan
layout it replaces: the packing indices against a NumPy reference, and on `tiny` the same path sums (everything
the pretraining loss reads of the replayed paths) and the same directional derivatives of them.

Precision: the comparison runs in float32. The model is not float64-clean (the graph memory keeps float32 state,
so a float64 run fails its scan's carry types), and both layouts compute the same per-pose functions over
differently shaped batches, so they differ by float32 rounding (XLA sums and tiles differently), which the
piecewise parts of the losses (BEV cells, depth bins) can turn into a few flipped points: see PIECEWISE_RTOL.
The derivatives are compared as directional derivatives (forward mode) along two random directions, one over all
parameters and one over the planner's alone: reverse-mode gradients of both layouts made this the dearest file of
the suite (two rematerialised backward passes to compile). Both programs compile with XLA's default options: with
the cheap code generation (`cheap_jit`) the planner heads' gradients of the two layouts differed by as much as
their own size, while the values agreed.

Cost: three programs of the whole replay (two with forward-mode derivatives, one values only).
"""
from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, strategies as st

from experiments.pose_packing import pack_indices, pack_size

ROOT = Path(__file__).resolve().parent.parent
BF16_RTOL = 5e-2
# The two programs compute the same functions, but the losses are piecewise in their inputs: LSS assigns each lifted
# point to a BEV cell by flooring its coordinates, the depth loss bins each pixel's rendered depth, and rendered
# poses and depths sit on those edges often (poses on the navigation grid). Differently fused programs round
# differently by a step, so a few points can change cell or bin. Measured on tiny (dense caster): these tolerances
# pass; with the tiled caster, whose images in the packed batch differ, the depth and map sums were 5.7e-5 and
# 1.2e-4 apart and one episode's BEV picks by up to 0.16, the directional derivatives 1.2e-3 apart. A layout bug
# (a wrong pose, step or mask) moves them by far more.
PIECEWISE_RTOL = 1e-3                  # the depth and map sums, and the readout of all sums
SLOPE_RTOL = 1e-2                      # the directional derivatives of the readout


# ---------------------------------------------------------------------------------------------- packing
@given(st.lists(st.integers(1, 6), min_size=1, max_size=4), st.integers(1, 6), st.integers(0, 3))
def test_pack_indices_against_numpy(lengths, steps, extra):
    n = np.minimum(np.array(lengths), steps)
    b = len(lengths)
    valid = np.arange(steps)[:, None] < n[None]                                 # (T, B) prefixes
    size = int(valid.sum()) + extra
    pk = jax.tree_util.tree_map(np.asarray, pack_indices(jnp.asarray(valid), size))
    want = [(t, e) for t in range(steps) for e in range(b) if valid[t, e]]     # row-major (t, b)
    k = len(want)
    assert pk.ok.tolist() == [True] * k + [False] * extra
    assert list(zip(pk.step[:k].tolist(), pk.episode[:k].tolist())) == want
    assert (pk.src[:k] == pk.step[:k] * b + pk.episode[:k]).all()
    for t in range(steps):
        for e in range(b):
            s = pk.slot[t, e]
            assert pk.ok[s] and (pk.step[s], pk.episode[s]) == (min(t, n[e] - 1), e)
    assert pack_size(b, steps, int(max(lengths))) >= valid.sum()


def test_pack_size_is_the_path_bound():
    assert pack_size(12, 15, 7) == 84 and pack_size(12, 5, 7) == 60


# ------------------------------------------------------------------------------------ layouts on tiny
def _readout(sums, w):
    """A scalar touching every field of PathSums (fixed random weights w), so its gradient checks them all."""
    total = sum(c * sums.inter_sum[k] for c, k in zip(w["inter"], sorted(sums.inter_sum)))
    total += sum(c * sums.sap_sum[k] for c, k in zip(w["sap"], sorted(sums.sap_sum))) + 0.1 * sums.sap_n
    for name in ("bev_pick", "og_last", "objw_last", "objl_last"):
        total += (w[name] * getattr(sums, name)).sum()
    return total


class _Setup(NamedTuple):
    cfg: object
    data: object
    episode: object
    extras: object
    keys: tuple
    weights: dict


@pytest.fixture(scope="module")
def inputs(tiny_params):
    from experiments import build_dataset as bd
    from experiments.configs import get_config
    from experiments.make_train import make_train
    from experiments.train_data import episode_batch, load_train_data
    # 9 steps > the paths' 7 points: the packed layout also drops the steps no episode reaches
    cfg = get_config("tiny", ["train.pretrain_max_steps=9", f"train.data_root={ROOT / 'data'}"])
    bd.build(cfg, out_root=cfg.train.data_root, progress=False)
    data = jax.tree_util.tree_map(jnp.asarray, load_train_data(cfg))
    lengths = np.asarray(data.ref_mask).sum(1)
    idx = jnp.asarray([int(np.argmin(lengths)), int(np.argmax(lengths))], jnp.int32)   # padding in one episode
    assert lengths.min() < lengths.max() == data.ref_mask.shape[1] < cfg.train.pretrain_max_steps
    episode, extras = episode_batch(data, idx)
    keys = tuple(jax.random.split(jax.random.key(3), 4))
    fns = make_train(cfg, text_params=tiny_params["text"])
    shapes = jax.eval_shape(fns.path_sums, tiny_params, episode, extras, data.tables, keys)
    rng = np.random.default_rng(0)
    w = {"inter": rng.normal(size=len(shapes.inter_sum)), "sap": rng.normal(size=len(shapes.sap_sum)),
         **{k: jnp.asarray(rng.normal(size=getattr(shapes, k).shape), jnp.float32)
            for k in ("bev_pick", "og_last", "objw_last", "objl_last")}}
    return _Setup(cfg, data, episode, extras, keys, w)


def _path_sums(su: _Setup, params, layout: str, dtype: str):
    """p -> PathSums of one program (train.pretrain_layout, model.compute_dtype)."""
    from experiments.make_train import make_train
    c = dataclasses.replace(su.cfg, train=dataclasses.replace(su.cfg.train, pretrain_layout=layout),
                            model=dataclasses.replace(su.cfg.model, compute_dtype=dtype))
    fns = make_train(c, text_params=params["text"])
    return lambda p: fns.path_sums(p, su.episode, su.extras, su.data.tables, su.keys)


def _tangents(params, seed: int = 1):
    """Two tangent directions of the parameters, stacked on a leading axis: random normal over every leaf, and
    random normal over the planner's leaves only (zero elsewhere), so that the planner's part of the derivative is
    checked on its own and is not drowned by the perception trunk's."""
    leaves, tree = jax.tree_util.tree_flatten_with_path(params)
    rng = np.random.default_rng(seed)
    out = []
    for path, leaf in leaves:
        a = rng.normal(size=leaf.shape).astype(np.float32)
        planner = jax.tree_util.keystr(path).startswith("['planner']")
        out.append(jnp.asarray(np.stack([a, a if planner else np.zeros_like(a)])))
    return jax.tree_util.tree_unflatten(tree, out)


def _run(su: _Setup, params, layout: str, tangents):
    """(readout, PathSums, directional derivatives (2,) of the readout along `tangents`) of one program on the host,
    by forward-mode differentiation (one jvp program, called once per direction: cheaper to compile than the
    reverse-mode gradient of the scanned, rematerialised replay, and exact in the same sense). XLA's default
    options: with the cheap code generation the planner heads' derivatives of the two layouts spread further."""
    sums = _path_sums(su, params, layout, "float32")

    def f(p):
        s = sums(p)
        return _readout(s, su.weights), s

    along = jax.jit(lambda t: jax.jvp(f, (params,), (t,), has_aux=True))     # one program, called per direction
    runs = [along(jax.tree_util.tree_map(lambda x: x[i], tangents)) for i in range(2)]
    value, _, aux = runs[0]
    return jax.device_get(((value, aux), np.stack([np.asarray(r[1]) for r in runs])))


def _sums(su: _Setup, params, layout: str, dtype: str):
    """PathSums alone (no gradient) of one program on the host."""
    from p3nav_jax.layers import cheap_jit
    return jax.device_get(cheap_jit(_path_sums(su, params, layout, dtype))(params))


@pytest.fixture(scope="module")
def layouts(inputs, tiny_params):
    tangents = _tangents(tiny_params)
    return {layout: _run(inputs, tiny_params, layout, tangents) for layout in ("scan", "packed")}


def test_packed_layout_gives_the_scan_layouts_path_sums(layouts):
    (v0, s0), _ = layouts["scan"]
    (v1, s1), _ = layouts["packed"]
    assert float(s0.n_valid) == float(s1.n_valid) < 2 * 7
    for name in ("inter_sum", "sap_sum"):
        for k in getattr(s0, name):
            rtol = PIECEWISE_RTOL if k in ("depth", "map") else 2e-5
            np.testing.assert_allclose(getattr(s1, name)[k], getattr(s0, name)[k], rtol=rtol, err_msg=k)
    np.testing.assert_allclose(s1.sap_n, s0.sap_n, rtol=0)
    for name in ("bev_pick", "og_last", "objw_last", "objl_last"):
        a, b = getattr(s0, name), getattr(s1, name)
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6 * np.abs(a).max(), err_msg=name)
    np.testing.assert_allclose(v1, v0, rtol=PIECEWISE_RTOL)


def test_packed_layout_gives_the_scan_layouts_derivatives(layouts):
    """The readout's directional derivatives along a random direction of all parameters and one of the planner's
    alone agree between the layouts (within SLOPE_RTOL: float32 sums over ~1e5 terms per parameter, accumulated per
    step in the scan and all at once in the packed batch), and neither is zero (the check is not vacuous)."""
    _, d0 = layouts["scan"]
    _, d1 = layouts["packed"]
    assert np.all(np.abs(d0) > 0), d0
    np.testing.assert_allclose(d1, d0, rtol=SLOPE_RTOL)


def test_bfloat16_path_sums_are_close_to_float32(inputs, tiny_params, layouts):
    """model.compute_dtype = bfloat16 (matmul operands with 8 significant bits, float32 accumulation, norms,
    softmax and losses) against float32, the same packed program otherwise: every intermediate loss and SAP sum
    within BF16_RTOL (a few bfloat16 roundings, 2^-8 each, through the trunk's ~20 matmul layers)."""
    (_, s32), _ = layouts["packed"]
    s16 = _sums(inputs, tiny_params, "packed", "bfloat16")     # the values only: a smaller program to compile
    for name in ("inter_sum", "sap_sum"):
        for k, v in getattr(s32, name).items():
            np.testing.assert_allclose(getattr(s16, name)[k], v, rtol=BF16_RTOL, err_msg=k)
    assert any(float(s16.inter_sum[k]) != float(v) for k, v in s32.inter_sum.items())   # it did run in bfloat16
