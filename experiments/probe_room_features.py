"""Linear probes of what the planner reads: is the room type of a candidate viewpoint in its embedding (the BEV
cell at the candidate and the scene decoder's row, `planner.node_embeddings`), and is the goal's room type in the
instruction encoder's mean-pooled states? Issue 40's question: the planner ignores the instruction; is the
information missing, or is it not learnt?

    python -m experiments.probe_room_features --config tiny-graph [--checkpoint PATH] [--out FILE] [--set ...]

Samples: every training (probe fit) and val_unseen (probe test, other houses) episode of the config's SynR2R-CE
data in discrete mode with graph candidates, at each of the first POSES poses of its reference path (the
pretraining replay's poses, `make_train.ground_truth_poses`); a sample is one valid candidate whose position lies
inside a room (label: the room's type). Text: one sample per episode, label the type of the room holding the goal.
Probe: multinomial logistic regression on standardised features (float64 NumPy, full-batch gradient descent,
L2 1e-2), reported as accuracy beside the majority class's share. Without --checkpoint the parameters are
`model.init` from cfg.seed (what `make train` fine-tunes: perception and text encoder stay at their
initialisation). Prints and writes (--out) one JSON object.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

POSES = 7                 # poses per reference path (tiny's pretrain_max_steps)
BATCH = 32                # episodes per compiled call (the last call is padded with its last episode)


def fit_softmax(x: np.ndarray, y: np.ndarray, classes: int, l2: float = 1e-2, iters: int = 3000,
                lr: float = 0.5) -> np.ndarray:
    """Weights (D + 1, K) of a multinomial logistic regression of y (N,) int on x (N, D) (bias last), by gradient
    descent on the mean cross-entropy plus l2 * |W|^2 / 2."""
    xb = np.c_[x, np.ones(len(x))]
    onehot = np.eye(classes)[y]
    w = np.zeros((xb.shape[1], classes))
    for _ in range(iters):
        z = xb @ w
        p = np.exp(z - z.max(1, keepdims=True))
        p /= p.sum(1, keepdims=True)
        w -= lr * (xb.T @ (p - onehot) / len(x) + l2 * w)
    return w


def accuracy(w: np.ndarray, x: np.ndarray, y: np.ndarray) -> float:
    return float(((np.c_[x, np.ones(len(x))] @ w).argmax(1) == y).mean())


def probe(train: tuple[np.ndarray, np.ndarray], test: tuple[np.ndarray, np.ndarray], classes: int) -> dict:
    """Fit on train (x, y), standardised by train's statistics; accuracy on both and the majority baseline."""
    (xa, ya), (xb, yb) = train, test
    mu, sd = xa.mean(0), xa.std(0) + 1e-6
    w = fit_softmax((xa - mu) / sd, ya, classes)
    major = int(np.bincount(ya, minlength=classes).argmax())
    return {"train_acc": accuracy(w, (xa - mu) / sd, ya), "test_acc": accuracy(w, (xb - mu) / sd, yb),
            "majority_test": float((yb == major).mean()), "n_train": int(len(ya)), "n_test": int(len(yb)),
            "counts_train": np.bincount(ya, minlength=classes).tolist(),
            "counts_test": np.bincount(yb, minlength=classes).tolist()}


def _split(cfg, params, split: str):
    """(candidate embeddings (N, E), their room types (N,), pooled text states (M, H), goal room types (M,))."""
    import jax
    import jax.numpy as jnp
    from envs_mjx import agent_env, dataset as ds
    from envs_mjx import instructions as ins
    from envs_mjx.env import NavEnv
    from envs_mjx.scene_types import ROOM_TYPES
    from p3nav_jax import model as M, planner as PL
    from p3nav_jax.geometry import to_world_frame
    from p3nav_jax.layers import cheap_jit
    from .make_train import ground_truth_poses
    from .train_data import data_dir, env_config, episode_batch, load_train_data

    root = data_dir(cfg)
    data = load_train_data(cfg, split=split)
    eps, _, _ = ds.load_split(root, cfg.train.family, split)
    scenes = [ds.house_scene(ds.load_house(root, s), cfg.env.scene)        # rows in load_train_data's order
              for s in sorted({ds.seed_of(e.scene_id) for e in eps})]
    env, dj = NavEnv(env_config(cfg, root)), jax.tree_util.tree_map(jnp.asarray, data)

    @cheap_jit
    def candidates(idx, key):
        episode, ex = episode_batch(dj, idx)
        state = jax.vmap(env.reset)(jax.random.split(key, idx.shape[0]), episode)
        poses, valid = ground_truth_poses(ex.ref_path, ex.ref_mask, episode.start_pose, POSES)
        nav = agent_env.NavGraph(viewpoints=dj.tables.vp_xy[ex.house], vp_mask=dj.tables.vp_mask[ex.house],
                                 adjacency=ex.adjacency)

        def at(pose):
            st = jax.vmap(env.teleport)(state, pose[:, :2], pose[:, 2])
            obs = agent_env.observation(env, st, cfg, dj.tables, ex.house, nav=nav, discrete=True)
            f = M.perceive(params, obs, cfg.model)
            _, emb = PL.node_embeddings(PL.planner_inputs(params["planner"], f, cfg.model), cfg.model)
            return emb, f.cand_mask, to_world_frame(f.cand_pos, pose)
        return jax.lax.map(at, poses), valid

    def room(scene, xy) -> int:
        """Index in ROOM_TYPES of the room holding xy, -1 outside every room (a wall line, a doorway)."""
        r = ins.room_at(scene, xy)
        return -1 if r < 0 else ROOM_TYPES.index(scene.rooms[r].kind)

    cx, cy = [], []
    n = data.start.shape[0]
    for i in range(0, n, BATCH):
        real = np.arange(i, min(i + BATCH, n))
        idx = np.concatenate([real, np.full(BATCH - len(real), real[-1])])
        (emb, mask, world), valid = jax.device_get(candidates(jnp.asarray(idx, jnp.int32), jax.random.key(i)))
        for b in range(len(real)):
            scene = scenes[int(data.ep_house[real[b]])]
            for t, p in zip(*np.nonzero(valid[:, b, None] & mask[:, b])):
                r = room(scene, world[t, b, p])
                if r >= 0:
                    cx.append(emb[t, b, p])
                    cy.append(r)
    enc = cheap_jit(lambda tok, m: M.encode_instruction(params, tok, m, cfg.model).hidden)
    hidden = np.asarray(enc(jnp.asarray(data.tokens), jnp.asarray(data.tok_mask)), np.float64)
    m = np.asarray(data.tok_mask, np.float64)[..., None]
    pooled = (hidden * m).sum(1) / m.sum(1)
    goal = np.array([room(scenes[int(h)], g) for h, g in zip(data.ep_house, data.goal)])
    keep = goal >= 0
    return (np.asarray(cx, np.float64), np.asarray(cy, np.int64), pooled[keep], goal[keep])


def run(cfg, checkpoint: str | None = None) -> dict:
    import jax
    from envs_mjx.scene_types import ROOM_TYPES
    from p3nav_jax import model as M
    t0 = time.time()
    if checkpoint:
        from .evaluate import load_params
        params, _ = load_params(cfg, checkpoint)
    else:
        params = M.init(jax.random.key(cfg.seed), cfg.model)
    tr, te = _split(cfg, params, "train"), _split(cfg, params, "val_unseen")
    k = len(ROOM_TYPES)
    return {"config": cfg.name, "checkpoint": checkpoint or f"model.init(seed {cfg.seed})", "rooms": list(ROOM_TYPES),
            "candidate_room": probe(tr[:2], te[:2], k), "instruction_goal_room": probe(tr[2:], te[2:], k),
            "seconds": time.time() - t0}


def main(argv=None) -> int:
    """The CLI; a bad config value, checkpoint or --out is one line and status 2 (`user_errors.cli_main`)."""
    from .configs import add_config_arguments, get_config
    from .user_errors import check_input_path, check_output_dir
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_config_arguments(ap, default="tiny-graph")
    ap.add_argument("--checkpoint", default=None, help="parameters to probe (default: the initialisation)")
    ap.add_argument("--out", default=None, help="JSON file to write")
    args = ap.parse_args(argv)
    cfg = get_config(args.config, args.set)
    if args.checkpoint:
        check_input_path(args.checkpoint, "--checkpoint")
    if args.out:
        check_output_dir(Path(args.out).parent, "--out")
    out = run(cfg, args.checkpoint)
    print(json.dumps(out))
    if args.out:
        from envs_mjx.dataset import atomic_write_json
        atomic_write_json(args.out, out, indent=1)
    return 0


if __name__ == "__main__":
    from .user_errors import cli_main
    sys.exit(cli_main(main))
