"""Slot refilling of the fine-tuning rollout (`experiments.finetune_rollout`, train.finetune_refills).

1. Exactness: under teacher forcing (the executed node is the expert's label, no sampling; tiny's dropout is 0, so
   the planner's key changes nothing), a refill rollout (B = 2 slots of 1 + R = 3 episodes, a scan long enough for
   every episode to end) gives each pooled episode the CE, label and node sequence, final geodesic, STOP flag and
   action count of the rollouts without refilling (R = 0, one episode per slot, two slots at a time).
2. R = 0 gives the RolloutOut of the function before refilling (its source read from git at BEFORE_REFILL,
   compiled in this process on the same inputs): bit-for-bit.
3. A negative train.finetune_refills stops in `get_config` with one line naming the key.
4. Busy-ness: with R = 2 the fraction of active slot-steps over the same scan length is higher than with R = 0 on
   the same first episodes (sampled rollouts of the untrained policy, under a rollout key where it stops early;
   the R = 2 rollout is test 1's program, read over its first finetune_max_steps steps).
5. `bench_train --refills` parses its values and refuses negative ones naming the flag.
6. train.finetune_modules: with 'text' among the trained modules the rollout's CE carries a gradient into the text
   encoder (finite, not all zero) and the rollout itself is unchanged; an invalid module list is a one-line error.

Cost: env.mode=discrete (the agent teleports along the navigation graph: no MJX walking loop to compile or run),
the kinematic agent (env.physics=kinematic: refilling is bookkeeping over slots, the same for either physics, and
MJX's solver leaves the programs), and finetune_max_steps 2 keep each of the three rollout programs small
(forward only, XLA's cheap code generation: the refill rollout, the R = 0 one and the one before refilling), and
each is traced and compiled once however often it runs (`_program`); the gradient is the fourth program.
"""
from __future__ import annotations

import dataclasses
import functools
import importlib.util
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
BEFORE_REFILL = "1d7c0e1"        # main's last commit before slot refilling
MAX_STEPS, REFILLS = 2, 2
# Test 1 compares the same per-row functions in two programs (the refill rollout and the plain one, two slots
# each): XLA may tile and fuse them differently, so float32 rounding (2^-24 relative per operation, over the planner's few dozen layers) may differ
# by ~1e-6 relative; 1e-4 leaves room and is far below what a wrong row, instruction or stale graph memory does
# to a CE (order 0.1 to 1). Labels, nodes and STOP flags are compared exactly.
RTOL, ATOL = 1e-4, 1e-5


def _cfg(*extra):
    from experiments.configs import get_config
    return get_config("tiny", ["env.mode=discrete", "env.physics=kinematic", f"train.finetune_max_steps={MAX_STEPS}",
                               f"train.data_root={ROOT / 'data'}", *extra])


@pytest.fixture(scope="module")
def setup(tiny_params):
    from experiments import build_dataset as bd
    from experiments.train_data import episode_batch, load_train_data
    from envs_mjx.env import make_env
    cfg = _cfg()
    bd.build(cfg, out_root=cfg.train.data_root, progress=False)
    data = jax.tree_util.tree_map(jnp.asarray, load_train_data(cfg))
    n = 2 * (1 + REFILLS)
    assert data.ep_house.shape[0] >= n
    idx = jax.random.choice(jax.random.key(5), data.ep_house.shape[0], (n,), replace=False).astype(jnp.int32)
    return cfg, data, episode_batch(data, idx), make_env(cfg.env), tiny_params


@functools.lru_cache(maxsize=None)
def _program(fn, cfg):
    """The compiled rollout of `fn` under `cfg`, one per (function, config): rows, teacher mask and key are its
    arguments, so the many calls below of one program trace and compile it once."""
    from envs_mjx.env import make_env
    from p3nav_jax.layers import cheap_jit
    env = make_env(cfg.env)
    return cheap_jit(lambda pp, fr, ep, tok, msk, tch, key, house, adj, tables: fn(
        pp, fr, ep, tok, msk, tch, key, env=env, cfg=cfg, tables=tables, house=house, adjacency=adj))


def _rollout(setup, rows, teacher, fn=None, key=7, **train):
    """RolloutOut (host arrays) of `fn` (default finetune_rollout) over pooled episodes `rows` of the fixture's."""
    from experiments.finetune_rollout import finetune_rollout
    cfg, data, (episode, extras), _, params = setup
    cfg = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **train))
    rows = jnp.asarray(rows)
    take = lambda x: x[rows]
    frozen = {k: v for k, v in params.items() if k != "planner"}
    # today's function takes the trained modules as a dict; the one before refilling took the planner's tree
    trained = params["planner"] if fn is not None else {"planner": params["planner"]}
    out = _program(fn or finetune_rollout, cfg)(
        trained, frozen, jax.tree_util.tree_map(take, episode), take(extras.tokens), take(extras.tok_mask),
        jnp.asarray(teacher), jax.random.key(key), take(extras.house), take(extras.adjacency), data.tables)
    return jax.device_get(out)


def _episode_steps(out, slot, j):
    """Steps where slot `slot` ran its queue position j: (ce, counted, label, node) of those steps."""
    on = out.active[:, slot] & (out.queue[:, slot] == j)
    return tuple(np.asarray(a[on, slot]) for a in (out.ce, out.counted, out.label, out.node))


def test_refill_rollout_equals_each_episode_alone(setup):
    q = 1 + REFILLS
    pool = np.arange(2 * q)                              # slot-major: row i * q + j
    out = _rollout(setup, pool, [True, True], finetune_refills=REFILLS, finetune_scan_steps=MAX_STEPS * q)
    # R = 0: every episode in a slot of its own, two at a time (the program `first_episodes` runs)
    alone = [_rollout(setup, pool[p:p + 2], [True, True]) for p in range(0, 2 * q, 2)]
    assert out.scored.all() and out.finished.all()        # the scan was long enough for every queued episode
    assert (out.queue.max(0) == REFILLS).all()            # both slots were refilled to their last episode
    for i in range(2):
        for j in range(q):
            p = i * q + j
            got, want = _episode_steps(out, i, j), _episode_steps(alone[p // 2], p % 2, 0)
            assert len(got[0]) == len(want[0]) >= 1, (i, j)
            np.testing.assert_allclose(got[0], want[0], rtol=RTOL, atol=ATOL, err_msg=f"ce of episode {p}")
            for name, a, b in zip(("counted", "label", "node"), got[1:], want[1:]):
                np.testing.assert_array_equal(a, b, err_msg=f"{name} of episode {p}")
    per_episode = lambda name: np.concatenate([getattr(a, name) for a in alone])
    np.testing.assert_allclose(out.final_geodesic, per_episode("final_geodesic"), rtol=RTOL, atol=ATOL)
    np.testing.assert_array_equal(out.stopped, per_episode("stopped"))
    np.testing.assert_array_equal(out.low_level_steps, per_episode("low_level_steps"))


def _before_refill():
    """finetune_rollout as of BEFORE_REFILL, loaded as a module of the experiments package."""
    try:
        src = subprocess.run(["git", "-C", str(ROOT), "show", f"{BEFORE_REFILL}:experiments/finetune_rollout.py"],
                             capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError) as e:
        pytest.skip(f"the pre-refill source is not in this checkout's git history: {e}")
    name = "experiments._finetune_rollout_before_refill"
    spec = importlib.util.spec_from_loader(name, loader=None)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = "experiments"
    sys.modules[name] = mod
    exec(compile(src, f"{BEFORE_REFILL}:experiments/finetune_rollout.py", "exec"), mod.__dict__)
    return mod.finetune_rollout


@pytest.fixture(scope="module")
def first_episodes(setup):
    """(key, the R = 0 rollout of slots (teacher, student) over the pool's first episodes of each slot), the
    first rollout key from 7 on under which the untrained student ends its episode early (STOP sampled within
    the scan), so that refilling has idle slot-steps to fill; the compiled rollout is reused for every key."""
    for key in range(7, 39):
        out = _rollout(setup, [0, 1 + REFILLS], [True, False], key=key)
        if out.active.mean() < 1.0:
            return key, out
    pytest.fail("no rollout key in 7..38 lets the student end early: nothing to refill")


def test_no_refills_is_the_rollout_before_refilling(setup, first_episodes):
    key, first_episodes = first_episodes
    old = _rollout(setup, [0, 1 + REFILLS], [True, False], fn=_before_refill(), key=key)
    for name in old._fields:
        np.testing.assert_array_equal(getattr(first_episodes, name), getattr(old, name), err_msg=name)
    assert first_episodes.scored.all() and first_episodes.finished.all()
    assert (first_episodes.queue == 0).all()


def test_negative_refills_is_a_one_line_config_error():
    from experiments.configs import ConfigError
    with pytest.raises(ConfigError) as e:
        _cfg("train.finetune_refills=-1")
    assert "train.finetune_refills" in str(e.value) and "\n" not in str(e.value)


def test_refills_keep_more_slot_steps_busy(setup, first_episodes):
    key, first_episodes = first_episodes
    q = 1 + REFILLS
    # test 1's program (a scan of MAX_STEPS * q steps), read over its first MAX_STEPS steps: a scan is causal and
    # its step keys are a prefix of the longer scan's (jax.random.split with threefry_partitionable), so those
    # steps are the rollout a scan of MAX_STEPS steps runs
    out = _rollout(setup, np.arange(2 * q), [True, False], key=key, finetune_refills=REFILLS,
                   finetune_scan_steps=MAX_STEPS * q)
    head = lambda a: a[:MAX_STEPS]
    base, refill = first_episodes.active.mean(), head(out.active).mean()
    print(f"active slot-steps over {MAX_STEPS} steps: R=0 {base:.3f}, R={REFILLS} {refill:.3f}")
    # the same first episodes, the same keys: the slots run them identically until they end
    first = head(out.queue) == 0
    np.testing.assert_array_equal(head(out.node)[first], first_episodes.node[first])
    np.testing.assert_array_equal(head(out.active)[first], first_episodes.active[first])
    np.testing.assert_array_equal(out.queue[0], 0)
    assert base < 1.0, "no episode ended early: nothing to refill (choose other episodes)"
    assert refill > base


def test_bench_refills_flag():
    from experiments.bench_train import parse_refills
    assert parse_refills("0,2") == [0, 2] and parse_refills("") == []
    for bad in ("-1", "two"):
        with pytest.raises(ValueError, match="--refills"):
            parse_refills(bad)


def test_text_encoder_gets_the_rollout_gradient(setup, first_episodes):
    key, first_episodes = first_episodes
    from experiments.finetune_rollout import finetune_rollout
    from p3nav_jax.layers import cheap_jit
    cfg, data, (episode, extras), env, params = setup
    rows = jnp.asarray([0, 1 + REFILLS])
    take = lambda x: x[rows]
    trained = {k: params[k] for k in ("planner", "text")}
    frozen = {k: v for k, v in params.items() if k not in trained}

    def loss(tr):
        out = finetune_rollout(tr, frozen, jax.tree_util.tree_map(take, episode), take(extras.tokens),
                               take(extras.tok_mask), jnp.asarray([True, False]), jax.random.key(key), env=env,
                               cfg=cfg,
                               tables=data.tables, house=take(extras.house), adjacency=take(extras.adjacency))
        return out.ce.sum(), out
    (_, out), grads = cheap_jit(jax.value_and_grad(loss, has_aux=True))(trained)
    out = jax.device_get(out)
    np.testing.assert_allclose(out.ce, first_episodes.ce, rtol=RTOL, atol=ATOL)
    np.testing.assert_array_equal(out.node, first_episodes.node)
    g = jax.tree_util.tree_leaves(grads["text"])
    assert all(np.isfinite(np.asarray(x)).all() for x in g)
    assert sum(float(jnp.abs(x).sum()) for x in g) > 0, "no gradient reached the text encoder"


@pytest.mark.parametrize("bad", ["text", "planner,perception"])
def test_finetune_modules_must_name_the_planner_and_text_only(bad):
    from experiments.configs import ConfigError
    with pytest.raises(ConfigError) as e:
        _cfg(f"train.finetune_modules={bad}")
    assert "train.finetune_modules" in str(e.value) and "\n" not in str(e.value)
