"""BEVFormer-style detection loss: float64 NumPy + scipy reference, invariances, perfect predictions."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment as scipy_lsa

from experiments.configs import get_config
from p3nav_jax import object_decoder as od
from p3nav_jax.target_encoding import encode_boxes

CFG = dataclasses.replace(get_config("tiny").model, num_object_classes=5)
B, N, C = 2, 6, 5


@pytest.fixture(scope="module")
def loss_fn():
    return jax.jit(lambda *a: od.detection_loss(*a, CFG))


def random_boxes(rng, shape):
    xy = rng.uniform(-3, 3, shape + (2,))
    wl = rng.uniform(0.2, 2.0, shape + (2,))
    yaw = rng.uniform(-np.pi, np.pi, shape)
    h = rng.uniform(0.2, 1.5, shape + (1,))
    return np.concatenate([xy, wl, np.sin(yaw)[..., None], np.cos(yaw)[..., None], h], -1)


def problem(seed, m=4, n_valid=(3, 2)):
    rng = np.random.default_rng(seed)
    logits = rng.normal(size=(B, N, C)) * 2
    boxes = random_boxes(rng, (B, N))
    gt_cls = rng.integers(0, C, (B, m))
    gt_box = random_boxes(rng, (B, m))
    gt_mask = np.zeros((B, m), bool)
    for i, k in enumerate(n_valid):
        gt_mask[i, :k] = True
    return logits, boxes, gt_cls, gt_box, gt_mask


def ref_encode(b):
    return np.concatenate([b[..., :2], np.log(b[..., 2:4]), b[..., 4:6], np.log(b[..., 6:7])], -1)


def ref_sigmoid(x):
    return 1 / (1 + np.exp(-x))


def ref_focal(x, t, alpha=0.25, gamma=2.0):
    p = ref_sigmoid(x)
    ce = -(t * np.log(p) + (1 - t) * np.log(1 - p))
    p_t = p * t + (1 - p) * (1 - t)
    return (alpha * t + (1 - alpha) * (1 - t)) * ce * (1 - p_t) ** gamma


def ref_cost(logits, boxes, gt_cls, gt_box):
    p = ref_sigmoid(logits)
    pos = -np.log(p + 1e-12) * 0.25 * (1 - p) ** 2
    neg = -np.log(1 - p + 1e-12) * 0.75 * p ** 2
    cls = (pos - neg)[:, gt_cls]
    l1 = np.abs(ref_encode(boxes)[:, None] - ref_encode(gt_box)[None]).sum(-1)
    return 2.0 * cls + 0.25 * l1


def ref_loss(logits, boxes, gt_cls, gt_box, gt_mask):
    focal, l1, n_gt = 0.0, 0.0, max(gt_mask.sum(), 1)
    for b in range(B):
        valid = np.flatnonzero(gt_mask[b])
        rows, cols = scipy_lsa(ref_cost(logits[b], boxes[b], gt_cls[b, valid], gt_box[b, valid]))
        t = np.zeros((N, C))
        t[rows, gt_cls[b, valid[cols]]] = 1
        focal += ref_focal(logits[b], t).sum()
        l1 += np.abs(ref_encode(boxes[b, rows]) - ref_encode(gt_box[b, valid[cols]])).sum()
    return 2.0 * focal / n_gt, 0.25 * l1 / n_gt


def run(loss_fn, logits, boxes, gt_cls, gt_box, gt_mask):
    out = loss_fn(jnp.asarray(logits, jnp.float32), jnp.asarray(boxes, jnp.float32), jnp.asarray(gt_cls),
                  jnp.asarray(gt_box, jnp.float32), jnp.asarray(gt_mask))
    return float(out["obj_cls"]), float(out["obj_box"]), np.asarray(out["assign"])


def test_focal_loss_elementwise():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(50,)) * 4
    t = rng.integers(0, 2, 50).astype(float)
    got = od.sigmoid_focal_loss(jnp.asarray(x, jnp.float32), jnp.asarray(t, jnp.float32), 0.25, 2.0)
    np.testing.assert_allclose(np.asarray(got), ref_focal(x, t), rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_detection_loss_matches_reference(loss_fn, seed):
    args = problem(seed)
    cls, box, assign = run(loss_fn, *args)
    rc, rb = ref_loss(*args)
    np.testing.assert_allclose([cls, box], [rc, rb], rtol=1e-4)
    logits, boxes, gt_cls, gt_box, gt_mask = args
    for b in range(B):
        assert set(assign[b][assign[b] >= 0]) == set(np.flatnonzero(gt_mask[b])), "every valid GT matched, no padding"


def test_permuting_gt_leaves_loss_unchanged(loss_fn):
    logits, boxes, gt_cls, gt_box, gt_mask = problem(3, n_valid=(4, 3))
    base = run(loss_fn, logits, boxes, gt_cls, gt_box, gt_mask)
    perm = np.random.default_rng(4).permutation(4)
    perm_out = run(loss_fn, logits, boxes, gt_cls[:, perm], gt_box[:, perm], gt_mask[:, perm])
    np.testing.assert_allclose(perm_out[:2], base[:2], rtol=1e-5)
    # the same query keeps the same (permuted) object
    for b in range(B):
        for q in range(N):
            if base[2][b, q] >= 0:
                assert perm[perm_out[2][b, q]] == base[2][b, q]


def test_padding_gt_changes_nothing(loss_fn):
    logits, boxes, gt_cls, gt_box, gt_mask = problem(5)
    base = run(loss_fn, logits, boxes, gt_cls, gt_box, gt_mask)
    rng = np.random.default_rng(6)
    # extra padded slots carrying plausible (even perfect-match) garbage
    extra_box = boxes[:, :3]
    padded = run(loss_fn, logits, boxes, np.concatenate([gt_cls, rng.integers(0, C, (B, 3))], 1),
                 np.concatenate([gt_box, extra_box], 1), np.concatenate([gt_mask, np.zeros((B, 3), bool)], 1))
    np.testing.assert_allclose(padded[:2], base[:2], rtol=1e-6)
    np.testing.assert_array_equal(padded[2], base[2])


def test_perfect_prediction_zero_box_loss_and_identity_match(loss_fn):
    rng = np.random.default_rng(7)
    gt_cls = rng.integers(0, C, (B, 4))
    gt_box = random_boxes(rng, (B, 4))
    gt_mask = np.array([[True] * 4, [True, True, True, False]])
    q_of_gt = np.array([[5, 0, 3, 1], [2, 4, 0, 1]])
    logits = np.full((B, N, C), -12.0)
    boxes = random_boxes(rng, (B, N))
    for b in range(B):
        for g in range(4):
            if gt_mask[b, g]:
                logits[b, q_of_gt[b, g], gt_cls[b, g]] = 12.0
                boxes[b, q_of_gt[b, g]] = gt_box[b, g]
    cls, box, assign = run(loss_fn, logits, boxes, gt_cls, gt_box, gt_mask)
    assert box < 1e-6
    assert cls < 1e-6
    for b in range(B):
        for g in range(4):
            if gt_mask[b, g]:
                assert assign[b, q_of_gt[b, g]] == g


def test_no_gt_gives_finite_background_loss(loss_fn):
    logits, boxes, gt_cls, gt_box, _ = problem(8)
    cls, box, assign = run(loss_fn, logits, boxes, gt_cls, gt_box, np.zeros((B, 4), bool))
    np.testing.assert_allclose(cls, 2.0 * ref_focal(logits, np.zeros_like(logits)).sum(), rtol=1e-4)
    assert box == 0.0 and (assign == -1).all()


def test_box_decoding_conventions():
    cfg = get_config("tiny").model
    raw = jnp.zeros((2, 7)).at[1].set(jnp.array([0.0, 0.0, np.log(2.0), np.log(3.0), 1.0, 0.0, np.log(0.5)]))
    ref = jnp.array([[0.5, 0.5], [0.5 / 15, 7.5 / 15]])   # grid centre; top-centre cell edge (u small = left)
    boxes = np.asarray(od.decode_boxes(raw, ref, cfg))
    np.testing.assert_allclose(boxes[0, :2], [0.0, 0.0], atol=1e-6)
    # u = 0.5/15 -> column 0.5 -> y = (7.5 - 0.5) * 0.5 = 3.5 (left); v = 0.5 -> x = 0
    np.testing.assert_allclose(boxes[1], [0.0, 3.5, 2.0, 3.0, 1.0, 0.0, 0.5], atol=1e-5)
    np.testing.assert_allclose(np.asarray(od.boxes_to_bev5(jnp.asarray(boxes)))[1], [0, 3.5, 2, 3, np.pi / 2],
                               atol=1e-5)
    np.testing.assert_allclose(np.asarray(encode_boxes(jnp.asarray(boxes))), ref_encode(boxes), atol=1e-5)
