"""Packing the valid (step, episode) pairs of a pretraining mini-batch into one static-size batch.

Pretraining replays every episode along its ground-truth path for T poses; episode b has n_b <= T valid poses
(a prefix: t < n_b) and the rest are padding. Rendering and the perception trunk do not depend on the graph
memory, so they run once over the valid poses packed together (`pack_indices`) instead of T times over the whole
batch inside the planning scan; only the planner stays sequential, reading each step's features back through
`slot` (`make_train`, `train.pretrain_layout = "packed"`).

Size of the packed batch: B * min(T, Lp), Lp the reference paths' static length (the data's padded path axis).
No episode can have more valid poses than points on its path, so this bound can never overflow; a size nearer
the expected count would need an overflow rule (dropping the extra poses biases the losses, a second
perception pass for them costs a second program or a loop), for a small gain where paths fill most of Lp
(`paper` R2R: paths of 5 to 7 points, Lp = 7, so 84 packed slots for ~70 valid poses against 180 scan slots).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from envs_mjx.env import EpisodeArrays, NavEnv

__all__ = ["Packing", "pack_size", "pack_indices", "packed_states"]


class Packing(NamedTuple):
    """P packed entries of a (T, B) grid of planning steps.

    src (P,) int32 flat index t * B + b of each entry (0 for the unused tail); ok (P,) bool: the entry is a valid
    pose (the first `count` entries); step, episode (P,) int32 its t and b; slot (T, B) int32 the entry holding
    step (min(t, n_b - 1), b), so a padding step of an episode reads its last valid pose, as the scan layout
    re-renders it there."""
    src: jax.Array
    ok: jax.Array
    step: jax.Array
    episode: jax.Array
    slot: jax.Array


def pack_size(batch: int, steps: int, path_len: int) -> int:
    """The guaranteed bound on valid poses of a mini-batch: batch * min(steps, path_len) (module docstring)."""
    return batch * min(steps, path_len)


def pack_indices(valid: jax.Array, size: int) -> Packing:
    """valid (T, B) bool, each column a prefix of Trues with at least one (`make_train.ground_truth_poses`) ->
    Packing of `size` entries in (t, b) row-major order. size must be >= valid.sum() (`pack_size`); jittable."""
    t, b = valid.shape
    flat = valid.reshape(-1)
    src = jnp.nonzero(flat, size=size, fill_value=0)[0].astype(jnp.int32)
    ok = jnp.arange(size) < flat.sum()
    pos = (jnp.cumsum(flat) - 1).reshape(t, b).astype(jnp.int32)          # packed position of each valid slot
    last = jnp.maximum(valid.sum(0) - 1, 0)                                 # (B,)
    row = jnp.minimum(jnp.arange(t)[:, None], last[None])                   # (T, B)
    slot = jnp.take_along_axis(pos, row, 0)
    return Packing(src=src, ok=ok, step=src // b, episode=src % b, slot=slot)


def packed_states(env: NavEnv, episode: EpisodeArrays, rows: jax.Array, poses: jax.Array, key):
    """Environment states of P episodes at given poses: episode (batched, B), rows (P,) which episode, poses
    (P, 3) world (x, y, yaw) -> a batched env State (P) reset to the episode and teleported to the pose, the pose
    and body kinematics the scan layout's teleport along the path gives (a teleport's kinematics depend on the
    new pose alone)."""
    ep = jax.tree_util.tree_map(lambda x: x[rows], episode)
    state = jax.vmap(env.reset)(jax.random.split(key, rows.shape[0]), ep)
    return jax.vmap(env.teleport)(state, poses[:, :2], poses[:, 2])
