"""GMC's auxiliary goal-distance head (`PlannerScores.goal_dist`) and fine-tuning's loss on it
(`finetune_rollout.goal_dist_loss`, train.goal_dist_weight): the loss against a float64 NumPy transcription on
hand-made graphs in an open room (geodesic = Euclidean, clipped, in units, Huber, STOP and invalid slots left out);
the head reads the instruction, changes no score the decision is made from, and its loss trains the head and the
graph layers but not the action head."""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx.env import EpisodeArrays
from experiments.finetune_rollout import goal_dist_loss
from p3nav_jax.graph_memory import graph_init
from p3nav_jax.layers import cheap_jit
from p3nav_jax.planner_gmc import GOAL_DIST_CLIP, GOAL_DIST_UNIT
from test_planner import CFG, B, _plan, make_features, setup  # noqa: F401  (the fixture)


def _np_goal_dist_loss(pred, pos, valid, goal):
    """float64 transcription: per row, mean over valid non-STOP slots of Huber_1(pred - min(|pos - goal|, clip) /
    unit); 0 for a row without such a slot."""
    out = np.zeros(len(pred))
    for b in range(len(pred)):
        on = [i for i in range(1, pred.shape[1]) if valid[b, i]]
        if not on:
            continue
        t = np.minimum(np.linalg.norm(pos[b, on] - goal[b], axis=-1), GOAL_DIST_CLIP) / GOAL_DIST_UNIT
        e = np.abs(pred[b, on].astype(np.float64) - t)
        out[b] = np.mean(np.where(e < 1.0, 0.5 * e ** 2, e - 0.5))
    return out


def test_goal_dist_loss_matches_numpy():
    rng = np.random.default_rng(0)
    res, side, n, rows = 0.25, 121, 9, 6                   # a 30 m open room: some nodes beyond the 20 m clip
    xs = np.arange(side) * res
    goal = np.round(rng.uniform(2, 28, (rows, 2)) / res) * res
    pos = np.round(rng.uniform(0, 30, (rows, n, 2)) / res) * res     # cell centres: the field's lookup is exact
    pos[0, 1] = [30.0, 30.0]
    goal[0] = [0.0, 0.0]                                    # row 0's node 1 is 42 m away: clipped
    valid = rng.uniform(size=(rows, n)) < 0.7
    valid[:, 0] = True
    valid[-1, 1:] = False                                   # the last row: STOP only -> 0
    pred = rng.normal(1.5, 2.0, (rows, n)).astype(np.float32)
    fields = np.hypot(xs[None, None, :] - goal[:, None, None, 0], xs[None, :, None] - goal[:, None, None, 1])
    g0 = graph_init(n, 4)
    graph = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (rows,) + a.shape), g0)
    graph = graph._replace(pos=jnp.asarray(pos, jnp.float32), valid=jnp.asarray(valid))
    ep = EpisodeArrays(model={}, geom_class=None, geom_object=None, geom_bounds=None, start_pose=None, goal_xy=None,
                       field=jnp.asarray(fields, jnp.float32), field_origin=jnp.zeros((rows, 2)),
                       field_resolution=jnp.full((rows,), res, jnp.float32))
    got = np.asarray(jax.jit(goal_dist_loss)(jnp.asarray(pred), graph, ep))
    want = _np_goal_dist_loss(pred, pos, valid, goal)
    assert want[-1] == 0.0 and got[-1] == 0.0
    assert np.linalg.norm(pos[0, 1] - goal[0]) > GOAL_DIST_CLIP and valid[0, 1]
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_goal_head_reads_the_instruction_and_changes_no_score(setup):
    s = setup
    feats = make_features(jax.random.key(3), CFG, B)
    run = s["fns"][False]
    ref = run(s["params"], s["graph"], feats, s["pose"], s["text"])[-1]
    valid = np.asarray(s["graph"].valid) & (np.arange(s["graph"].valid.shape[-1]) > 0)
    assert ref.goal_dist.shape == s["graph"].valid.shape and valid.sum(-1).min() >= 2
    # another goal head: the same scores and decisions, other distances
    other = jax.tree_util.tree_map(lambda a: -a, s["params"]["gmc"]["goal_head"])
    params = {**s["params"], "gmc": {**s["params"]["gmc"], "goal_head": other}}
    alt = run(params, s["graph"], feats, s["pose"], s["text"])[-1]
    for f in (f for f in ref._fields if f not in ("goal_dist", "text_attn")):
        np.testing.assert_array_equal(np.asarray(getattr(alt, f)), np.asarray(getattr(ref, f)), err_msg=f)
    assert not np.allclose(np.asarray(alt.goal_dist)[valid], np.asarray(ref.goal_dist)[valid])
    # another instruction (the batch's two swapped): other distances at the graph's nodes
    swapped = jax.tree_util.tree_map(lambda a: a[::-1], s["text"])
    moved = run(s["params"], s["graph"], feats, s["pose"], swapped)[-1]
    assert np.abs(np.asarray(moved.goal_dist) - np.asarray(ref.goal_dist))[valid].min() > 1e-6


def test_goal_dist_loss_trains_the_head_and_graph_layers_not_the_action_head(setup):
    s = setup
    feats = make_features(jax.random.key(3), CFG, B)
    n = s["graph"].valid.shape[-1]
    rows = B
    ep = EpisodeArrays(model={}, geom_class=None, geom_object=None, geom_bounds=None, start_pose=None, goal_xy=None,
                       field=jnp.broadcast_to(jnp.linspace(0.0, 30.0, 64)[None, :], (rows, 64, 64)),
                       field_origin=jnp.full((rows, 2), -8.0), field_resolution=jnp.full((rows,), 0.25))

    def loss(gmc_params):
        params = {**s["params"], "gmc": gmc_params}
        scores = _plan(params, s["graph"], feats, s["pose"], s["text"], CFG)[-1]
        return goal_dist_loss(scores.goal_dist, s["graph"], ep).sum()

    grads = cheap_jit(jax.grad(loss))(s["params"]["gmc"])
    norm = lambda t: float(sum(jnp.abs(x).sum() for x in jax.tree_util.tree_leaves(t)))
    assert n > 2 and norm(grads["goal_head"]) > 0 and norm(grads["layers"]) > 0
    assert norm(grads["head"]) == 0.0
