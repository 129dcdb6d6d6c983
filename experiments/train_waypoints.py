"""Train the BridgeGap-style waypoint predictor: `python -m experiments.train_waypoints --config NAME --out DIR
[--set key=value ...]` -> DIR/ckpt_N.safetensors, which `--set train.waypoint_predictor=DIR` then hands, frozen,
to the rows without the waypoint decoder (`experiments.ablate`: Base Model, w/o Waypoint Decoder).

Data: the train split of train.family. Each iteration draws predictor.batch episodes and one pose of each, a point
of its reference path (a navigation-graph viewpoint, or the start) with a uniformly random heading (BridgeGap
trains on the viewpoints of its graphs in every direction), renders the panorama inside jit and takes the waypoint
heatmap target at that pose (`envs_mjx.targets.pose_targets`: the navigable viewpoints within reach in a straight
line, Gaussian, masked to open space), the one the waypoint decoder trains on. Loss: MSE (BridgeGap). AdamW
(`p3nav_jax.optim`) at predictor.lr, linear warm-up over the first tenth, cosine decay. Parameters, optimiser
state and the config are written as a checkpoint (`p3nav_jax.checkpoint`; extra.kind = 'waypoint_predictor').
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from envs_mjx.env import make_env
from envs_mjx.targets import batch_targets, target_spec
from p3nav_jax import waypoint_predictor as WP
from p3nav_jax.checkpoint import intact_checkpoint_path, load_checkpoint, save_checkpoint
from p3nav_jax.config import OptimConfig
from p3nav_jax.optim import adamw_init, adamw_update

from .configs import add_config_arguments, get_config, to_dict
from .pose_packing import packed_states
from .train_data import env_config, episode_batch, load_train_data, num_episodes
from .user_errors import check_output_dir, cli_main

__all__ = ["KIND", "ARCHITECTURE", "optim_config", "make_step", "train_predictor", "load_predictor", "predictor_shapes",
           "external_source", "main"]

KIND = "waypoint_predictor"
# the predictor settings its parameters depend on (not its training schedule), compared when it is loaded
ARCHITECTURE = tuple(f"predictor.{k}" for k in ("widths", "dim", "layers", "heads", "ffn_dim", "head_hidden"))


def optim_config(cfg) -> OptimConfig:
    p = cfg.predictor
    return OptimConfig(lr=p.lr, warmup_steps=max(1, p.iters // 10), total_steps=max(p.iters, 1), schedule="cosine")


def predictor_shapes(cfg):
    """The predictor's parameter shapes for cfg (jax.ShapeDtypeStruct tree; nothing is computed)."""
    return jax.eval_shape(lambda k: WP.init(k, cfg.predictor, cfg.model, cfg.env.render.num_views), jax.random.key(0))


def external_source(params, cfg):
    """The candidate source agent_env.observation takes for model.external_waypoints: the frozen predictor of
    params['waypoint_predictor'] (obs -> (B, P, 2) agent frame, (B, P) bool), None without one (ground truth)."""
    if not cfg.model.external_waypoints or not isinstance(params, dict) or "waypoint_predictor" not in params:
        return None
    pp = params["waypoint_predictor"]
    return lambda obs: WP.candidates(pp, obs.rgb, obs.depth, cfg.predictor, cfg.model)[::2]


def sample_poses(key, ref_path, ref_mask, start):
    """(B, 3) one pose per episode: a uniformly drawn point of its reference path (index 0: the start), heading
    uniform in [-pi, pi)."""
    kp, ky = jax.random.split(key)
    n = jnp.maximum(ref_mask.sum(-1), 1)
    i = jnp.floor(jax.random.uniform(kp, n.shape) * n).astype(jnp.int32)
    xy = jnp.take_along_axis(ref_path, i[:, None, None], 1)[:, 0]
    xy = jnp.where((i == 0)[:, None], start[:, :2], xy)
    yaw = jax.random.uniform(ky, n.shape, minval=-math.pi, maxval=math.pi)
    return jnp.concatenate([xy, yaw[:, None]], -1)


def make_step(cfg):
    """step(state {'params', 'opt', 'key'}, data: TrainData) -> (state, {'loss', 'grad_norm', 'lr'}), jittable."""
    env = make_env(env_config(cfg))
    spec = target_spec(cfg.model, cfg.data, cfg.env.scene)
    ocfg, pcfg, mcfg = optim_config(cfg), cfg.predictor, cfg.model

    def step(state, data):
        key, k_idx, k_pose, k_reset = jax.random.split(state["key"], 4)
        b = pcfg.batch
        idx = jax.random.randint(k_idx, (b,), 0, num_episodes(data))
        episode, extras = episode_batch(data, idx)
        poses = sample_poses(k_pose, extras.ref_path, extras.ref_mask, episode.start_pose)
        st = packed_states(env, episode, jnp.arange(b), poses, k_reset)
        obs = jax.vmap(env.observe)(st)
        target = batch_targets(data.tables, extras.house, obs.pose, spec)["wp_heatmap"]
        loss, grads = jax.value_and_grad(WP.loss)(state["params"], obs.rgb, obs.depth, target, pcfg, mcfg)
        params, opt, stats = adamw_update(grads, state["opt"], state["params"], ocfg, guard=loss)
        return {"params": params, "opt": opt, "key": key}, {"loss": loss, **stats}

    return step


def train_predictor(cfg, out_dir, *, progress: bool = True, log=print) -> str:
    """Train for predictor.iters iterations (or predictor.seconds of wall time, compilation excluded) and write
    out_dir/ckpt_N.safetensors; -> its path. The dataset must exist (experiments.build_dataset)."""
    data = jax.device_put(load_train_data(cfg))
    k_init, k_state = jax.random.split(jax.random.key(cfg.seed + 0x57A7))
    params = WP.init(k_init, cfg.predictor, cfg.model, cfg.env.render.num_views)
    state = {"params": params, "opt": adamw_init(params), "key": k_state}
    t0 = time.perf_counter()
    step = jax.jit(make_step(cfg), donate_argnums=0).lower(state, data).compile()
    log(f"waypoint predictor: {sum(x.size for x in jax.tree_util.tree_leaves(params)):,} parameters, step compiled "
        f"in {time.perf_counter() - t0:.1f} s")
    losses, t_run, it = [], 0.0, 0
    for it in range(cfg.predictor.iters):
        t1 = time.perf_counter()
        state, m = step(state, data)
        loss = float(m["loss"])
        t_run += time.perf_counter() - t1
        if not math.isfinite(loss):
            raise FloatingPointError(f"waypoint predictor: loss {loss} at iteration {it}")
        losses.append(loss)
        if progress and (it == 0 or (it + 1) % 50 == 0):
            log(f"  iteration {it + 1}: loss {loss:.4f} ({(it + 1) / t_run:.2f} it/s)")
        if cfg.predictor.seconds > 0 and t_run >= cfg.predictor.seconds:
            log(f"  time budget of {cfg.predictor.seconds:g} s reached after {it + 1} iterations")
            break
    path = save_checkpoint(out_dir, len(losses), state["params"], state["opt"], to_dict(cfg), keep=1,
                           extra={"kind": KIND, "first_loss": losses[0], "last_loss": losses[-1]})
    log(f"waypoint predictor: loss {losses[0]:.4f} -> {losses[-1]:.4f} over {len(losses)} iterations; wrote {path}")
    return path


def load_predictor(cfg, path):
    """The predictor's parameters from a checkpoint file or folder (its newest intact one), checked against
    cfg.predictor, the model's heatmap grid and the panorama's view count (one line naming the field otherwise)."""
    if not Path(path).exists():
        raise FileNotFoundError(f"train.waypoint_predictor = {path}: no such file or folder")
    p = Path(intact_checkpoint_path(path, f"train.waypoint_predictor = {path}"))
    ck = load_checkpoint(p, expected_config=to_dict(cfg), compare=ARCHITECTURE)
    if ck["extra"].get("kind") != KIND:
        raise ValueError(f"train.waypoint_predictor = {path}: {p} is not a waypoint predictor checkpoint")
    want, got = predictor_shapes(cfg), ck["params"]
    if jax.tree_util.tree_structure(got) != jax.tree_util.tree_structure(want) or any(
            np.shape(g) != tuple(w.shape) for g, w in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want))):
        raise ValueError(f"train.waypoint_predictor = {path}: its parameters do not fit this config's heatmap "
                         f"(model.bev_size, model.waypoint_upsample) or env.render.num_views")
    return jax.tree_util.tree_map(lambda a: np.asarray(a, np.float32), ck["params"])


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_config_arguments(ap, default=None)
    ap.add_argument("--out", required=True, help="folder of the predictor's checkpoint")
    args = ap.parse_args(argv)
    cfg = get_config(args.config, args.set)
    check_output_dir(args.out)
    from .build_dataset import build
    build(cfg, out_root=cfg.train.data_root, progress=True, rebuild_stale=False)
    train_predictor(cfg, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(cli_main(main))
