"""Learning checks that can fail: the perception trunk fits a handful of poses (`experiments.overfit_intermediate`).

A fresh `tiny` trunk trained for STEPS AdamW steps on SAMPLES synthetic poses (small random box worlds rendered by
a NumPy ray caster, so observations and targets agree). Measured on the 2-core CPU (2026-12-22, seed 0, 300 steps,
4 poses): every intermediate loss fell by 8.5x (depth) to 1e6x (map); all 12 GT waypoints had a kept candidate
within 0.25 m (median 0.074 m); 5 candidates kept on every pose. The bounds below leave room for other XLA
versions' rounding and fail for a trunk that does not learn (a broken gradient, a loss that ignores its target, a
waypoint decoder whose peaks the depth filter rejects). About a minute, compile included.
"""
from __future__ import annotations

import numpy as np
import pytest

STEPS, SAMPLES, SEED = 300, 4, 0
MIN_DROP = 5.0             # every intermediate loss falls at least this much within STEPS
MIN_HIT_RATE = 0.9         # GT waypoints with a kept candidate within 0.25 m after training
MIN_CANDIDATES = 3.0       # mean candidates per pose that survive the depth filter (the planner's choices)


@pytest.fixture(scope="module")
def fitted():
    from experiments.configs import get_config
    from experiments.overfit_intermediate import fit
    logs = []
    first, last, params, (obs, tg) = fit(get_config("tiny"), STEPS, SAMPLES, seed=SEED, log=logs.append)
    return first, last, params, obs, tg


def test_every_intermediate_loss_falls(fitted):
    from experiments.overfit_intermediate import LOSSES
    first, last = fitted[:2]
    drops = {k: first[k] / max(last[k], 1e-12) for k in LOSSES}
    print("loss drops:", {k: round(v, 1) for k, v in drops.items()})
    assert all(np.isfinite(list(last.values())))
    slow = {k: v for k, v in drops.items() if v < MIN_DROP}
    assert not slow, f"losses that fell by less than {MIN_DROP}x in {STEPS} steps: {slow}"


def test_trained_waypoint_head_gives_usable_candidates(fitted):
    from experiments.configs import get_config
    from experiments.overfit_intermediate import predict, waypoint_hits
    from p3nav_jax.perception import perception_init
    import jax
    _, _, params, obs, tg = fitted
    cfg = get_config("tiny").model
    after = waypoint_hits(predict(params, obs, cfg), tg)
    before = waypoint_hits(predict(perception_init(jax.random.PRNGKey(SEED), cfg), obs, cfg), tg)
    print(f"GT waypoints hit within 0.25 m: {before['hits']} of {before['gt']} at initialisation, "
          f"{after['hits']} after training; candidates kept per pose {after['kept'].tolist()}")
    assert after["hits"] >= MIN_HIT_RATE * after["gt"] > 0
    assert after["kept"].mean() >= MIN_CANDIDATES
    assert after["hits"] > before["hits"], "training did not move the candidates onto the waypoints"
