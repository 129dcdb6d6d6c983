"""NaN fault injection for the trainer's non-finite guard (train.debug_nan_iter / debug_nan_term).

The steps take `poison` as a runtime argument rather than a compiled-in constant, so a fault-injection run
executes the very program of a normal run; `inject_nan` applies it after the gradient, to the named term of the
step's metrics and to the loss that guards the update (a NaN loss makes `optim.adamw_update(guard=loss)` keep the
old state), which is what a genuinely non-finite term would do."""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

__all__ = ["PRETRAIN_TERMS", "FINETUNE_TERMS", "poison_array", "inject_nan"]

INTERMEDIATE_TERMS = ("depth", "obj_cls", "obj_box", "map", "waypoint", "scene")
PRETRAIN_TERMS = ("total", "intermediate") + INTERMEDIATE_TERMS + ("aux", "sap")
FINETUNE_TERMS = ("total", "ce_teacher", "ce_student", "goal_dist")


def poison_array(tcfg, phase: str) -> np.ndarray:
    """The steps' `poison` argument from train.debug_nan_iter / debug_nan_term: int32 (iteration, term index
    into PRETRAIN_TERMS or FINETUNE_TERMS), (-1, -1) for none (also for a term of the other phase)."""
    terms = PRETRAIN_TERMS if phase == "pretrain" else FINETUNE_TERMS
    if tcfg.debug_nan_iter < 0:
        return np.array([-1, -1], np.int32)
    if tcfg.debug_nan_term not in terms:
        if tcfg.debug_nan_term in PRETRAIN_TERMS + FINETUNE_TERMS:
            return np.array([-1, -1], np.int32)
        raise ValueError(f"train.debug_nan_term = {tcfg.debug_nan_term!r}: expected one of "
                         f"{sorted(set(PRETRAIN_TERMS + FINETUNE_TERMS))}")
    return np.array([tcfg.debug_nan_iter, terms.index(tcfg.debug_nan_term)], np.int32)


def inject_nan(loss, metrics: dict, names: tuple, it, poison) -> tuple:
    """(loss, metrics) with metrics[names[poison[1]]] and the loss NaN at iteration poison[0] (unchanged
    otherwise, and for poison (-1, -1))."""
    hit = it == poison[0]
    out = dict(metrics)
    for k, name in enumerate(names):
        if name in out:
            out[name] = jnp.where(hit & (poison[1] == k), jnp.nan, out[name])
    return jnp.where(hit & (poison[1] >= 0), jnp.nan, loss), out
