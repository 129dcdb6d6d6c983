"""Overfit the perception/prediction trunk on a handful of synthetic poses: every intermediate loss must drop.

    python -m experiments.overfit_intermediate --config tiny --steps 1500

The poses are rendered here, self-contained, from small random box worlds by a NumPy ray caster (a square room
of wall boxes, floor and ceiling planes, and a few yawed furniture boxes with object classes), so observation
and targets agree: depth is the rendered z-depth, objects are the boxes whose centre lies inside the BEV square,
GT waypoints are free floor points 1.2-3 m away along unobstructed bearings, and the "map semantics" latent of a
point is a fixed random projection of the class histogram of a coarse 5 x 5 grid of 1.5 m cells around it (a
stand-in for the MiniLM embedding of the map description, which the real data pipeline provides). The future
latent of a waypoint is that latent computed at the waypoint. The agent sits at the origin looking along +x.

Training: plain AdamW from `p3nav_jax.optim` (warm-up + cosine) on the weighted sum of the intermediate losses,
the whole batch of poses every step. Prints every loss periodically and, at the end, the ratio initial / final
of each loss; exits with status 1 unless every one dropped by at least `--min-drop` (10x by default).
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from experiments.configs import add_config_arguments, get_config
from p3nav_jax import optim
from p3nav_jax.detection_metrics import bev_map_mar
from p3nav_jax.object_decoder import boxes_to_bev5
from p3nav_jax.lss import focal_length
from p3nav_jax.observation import Observation
from p3nav_jax.perception import Targets, intermediate_losses, perceive_and_predict, perception_init
from p3nav_jax.waypoint_decoder import heatmap_target

LOSSES = ("depth", "obj_cls", "obj_box", "map", "waypoint", "scene")
WALL_H, CAM_H, N_CLASSES_MAP = 2.6, 1.25, 8


# ---------------------------------------------------------------------------------------------- worlds
@dataclasses.dataclass
class World:
    boxes: np.ndarray       # (n, 7) cx, cy, cz, sx, sy, sz (full extents), yaw
    cls: np.ndarray         # (n,) object class, -1 for walls
    colour: np.ndarray      # (n, 3)


def random_world(rng, num_classes: int) -> World:
    half = rng.uniform(3.0, 4.5)
    t = 0.1
    walls = [(half, 0, 2 * half), (-half, 0, 2 * half), (0, half, 2 * half), (0, -half, 2 * half)]
    boxes, cls = [], []
    for i, (x, y, length) in enumerate(walls):
        sx, sy = (t, length) if i < 2 else (length, t)
        boxes.append([x, y, WALL_H / 2, sx, sy, WALL_H, 0.0])
        cls.append(-1)
    n_obj = rng.integers(3, 7)
    while len(boxes) < 4 + n_obj:
        sx, sy, sz = rng.uniform(0.4, 1.4), rng.uniform(0.3, 1.0), rng.uniform(0.4, 1.6)
        x, y = rng.uniform(-half + 0.8, half - 0.8, 2)
        if math.hypot(x, y) < 1.0:
            continue
        boxes.append([x, y, sz / 2, sx, sy, sz, rng.uniform(-np.pi, np.pi)])
        cls.append(int(rng.integers(0, num_classes)))
    palette = np.random.default_rng(123).uniform(0.1, 0.9, (num_classes, 3))
    colour = np.array([[0.85, 0.85, 0.8] if c < 0 else palette[c] for c in cls])
    return World(np.array(boxes, float), np.array(cls), colour)


def ray_boxes(o: np.ndarray, d: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Ray parameter of the first hit of rays o + t d (R, 3) with yawed boxes (n, 7) -> (R, n), inf on a miss."""
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    rel = o[:, None, :] - boxes[None, :, :3]
    # into each box frame (rotate by -yaw about z)
    ol = np.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1], rel[..., 2]], -1)
    dl = np.stack([c * d[:, None, 0] + s * d[:, None, 1], -s * d[:, None, 0] + c * d[:, None, 1],
                   np.broadcast_to(d[:, None, 2], ol.shape[:2])], -1)
    half = boxes[None, :, 3:6] / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-half - ol) / dl, (half - ol) / dl
    t1 = np.where(np.isnan(t1), -np.inf, t1)
    t2 = np.where(np.isnan(t2), np.inf, t2)
    near, far = np.minimum(t1, t2).max(-1), np.maximum(t1, t2).min(-1)
    return np.where((near <= far) & (near > 1e-6), near, np.inf)


def render(world: World, k: int, h: int, w: int, hfov: float) -> tuple[np.ndarray, np.ndarray]:
    """Panorama of the agent at the origin: rgb (K, H, W, 3) in [0, 1], z-depth (K, H, W) metres."""
    f = focal_length(w, hfov)
    u, v = np.meshgrid((np.arange(w) + 0.5 - w / 2) / f, (np.arange(h) + 0.5 - h / 2) / f)
    rgb, depth = np.zeros((k, h, w, 3)), np.zeros((k, h, w))
    for view in range(k):
        yaw = 2 * np.pi * view / k
        fwd, right = np.array([np.cos(yaw), np.sin(yaw), 0.0]), np.array([np.sin(yaw), -np.cos(yaw), 0.0])
        d = fwd[None] + u.reshape(-1, 1) * right[None] - v.reshape(-1, 1) * np.array([[0, 0, 1.0]])
        o = np.broadcast_to([0.0, 0.0, CAM_H], d.shape)
        t_box = ray_boxes(o, d, world.boxes)
        hit = t_box.argmin(1)
        t = t_box.min(1)
        with np.errstate(divide="ignore"):
            t_floor = np.where(d[:, 2] < 0, -CAM_H / d[:, 2], np.inf)
            t_ceil = np.where(d[:, 2] > 0, (WALL_H - CAM_H) / d[:, 2], np.inf)
        col = world.colour[hit]
        col = np.where((t_floor < t)[:, None], [0.45, 0.3, 0.2], col)
        t = np.minimum(t, t_floor)
        col = np.where((t_ceil < t)[:, None], [0.95, 0.95, 0.95], col)
        t = np.minimum(t, t_ceil)
        shade = 1.0 / (1.0 + 0.05 * t)                    # a little depth cue in the colours
        rgb[view] = (col * shade[:, None]).reshape(h, w, 3)
        depth[view] = t.reshape(h, w)                     # d has forward component 1: t is z-depth
    return np.clip(rgb, 0, 1), depth


def map_latent(world: World, centre: np.ndarray, proj: np.ndarray) -> np.ndarray:
    """Fixed random projection of the class histogram of 5 x 5 cells of 1.5 m around `centre` (heading +x)."""
    offs = (np.arange(5) - 2) * 1.5
    sub = (np.arange(4) + 0.5) / 4 * 1.5 - 0.75
    feats = np.zeros((5, 5, N_CLASSES_MAP + 1))
    c, s = np.cos(world.boxes[:, 6]), np.sin(world.boxes[:, 6])
    for i, ox in enumerate(offs):
        for j, oy in enumerate(offs):
            px, py = np.meshgrid(centre[0] + ox + sub, centre[1] + oy + sub)
            rx, ry = px.reshape(-1, 1) - world.boxes[:, 0], py.reshape(-1, 1) - world.boxes[:, 1]
            lx, ly = c * rx + s * ry, -s * rx + c * ry
            inside = (np.abs(lx) <= world.boxes[:, 3] / 2) & (np.abs(ly) <= world.boxes[:, 4] / 2)
            for n in np.flatnonzero(inside.any(0)):
                feats[i, j, (world.cls[n] % N_CLASSES_MAP) + 1 if world.cls[n] >= 0 else 0] += inside[:, n].mean()
    return np.tanh(proj @ feats.reshape(-1))


def waypoints(world: World, rng, max_wp: int) -> tuple[np.ndarray, np.ndarray]:
    """Up to max_wp free floor points 1.2-3 m away along bearings with no obstacle within 0.5 m past them."""
    pos, mask = np.zeros((max_wp, 2)), np.zeros(max_wp, bool)
    n = 0
    for b in rng.permutation(12):
        if n == max_wp - 1:                                # keep one padded slot
            break
        ang, dist = 2 * np.pi * b / 12 + rng.uniform(-0.2, 0.2), rng.uniform(1.2, 3.0)
        d = np.array([[np.cos(ang), np.sin(ang), 0.0]])
        free = ray_boxes(np.array([[0.0, 0.0, 0.3]]), d, world.boxes).min()
        if free > dist + 0.5:
            pos[n], mask[n] = [dist * np.cos(ang), dist * np.sin(ang)], True
            n += 1
    return pos, mask


def make_dataset(cfg, n: int, k: int, h: int, w: int, seed: int, max_obj: int = 8, max_wp: int = 4):
    rng = np.random.default_rng(seed)
    proj = np.random.default_rng(seed + 1).normal(size=(cfg.map_latent_dim, 25 * (N_CLASSES_MAP + 1))) * 0.5
    extent = cfg.bev_size * cfg.bev_cell / 2
    rgbs, depths, obj_cls, obj_box, obj_mask, maps, wps, wmasks, futures = ([] for _ in range(9))
    for _ in range(n):
        world = random_world(rng, cfg.num_object_classes)
        rgb, depth = render(world, k, h, w, cfg.hfov_deg)
        rgbs.append(rgb)
        depths.append(depth)
        keep = [i for i in range(len(world.cls)) if world.cls[i] >= 0
                and abs(world.boxes[i, 0]) < extent and abs(world.boxes[i, 1]) < extent][:max_obj]
        cls_i, box_i, m_i = np.zeros(max_obj, int), np.ones((max_obj, 7)), np.zeros(max_obj, bool)
        for j, i in enumerate(keep):
            bx = world.boxes[i]
            cls_i[j], m_i[j] = world.cls[i], True
            # (cx, cy, w, l, sin, cos, h): l along the box's own x (its heading), w along its y
            box_i[j] = [bx[0], bx[1], bx[4], bx[3], np.sin(bx[6]), np.cos(bx[6]), bx[5]]
        obj_cls.append(cls_i)
        obj_box.append(box_i)
        obj_mask.append(m_i)
        maps.append(map_latent(world, np.zeros(2), proj))
        wp, wm = waypoints(world, rng, max_wp)
        wps.append(wp)
        wmasks.append(wm)
        futures.append(np.stack([map_latent(world, p, proj) if m else np.zeros(cfg.map_latent_dim)
                                 for p, m in zip(wp, wm)]))
    f32 = lambda x: jnp.asarray(np.stack(x), jnp.float32)
    obs = Observation(rgb=f32(rgbs), depth=f32(depths))
    wp_pos, wp_mask = f32(wps), jnp.asarray(np.stack(wmasks))
    tg = Targets(obj_cls=jnp.asarray(np.stack(obj_cls)), obj_box=f32(obj_box), obj_mask=jnp.asarray(np.stack(obj_mask)),
                 map_latent=f32(maps), wp_heatmap=heatmap_target(wp_pos, wp_mask, cfg), wp_pos=wp_pos, wp_mask=wp_mask,
                 future_latent=f32(futures))
    return obs, tg


# ------------------------------------------------------------------------------------------ evaluation
# one compiled forward per model config, shared by every report on the same poses
predict = jax.jit(perceive_and_predict, static_argnums=2)


def waypoint_hits(f, tg, radius: float = 0.25) -> dict:
    """How the decoded waypoint candidates of features f (`predict`) cover the ground truth tg: hits (GT waypoints
    with a kept candidate within `radius` m), gt (GT waypoints), median_distance (m, GT to its nearest kept
    candidate), kept ((B,) candidates each pose keeps after the depth filter: what the planner could choose)."""
    cand, cmask = np.asarray(f.cand_pos), np.asarray(f.cand_mask)
    gt, gmask = np.asarray(tg.wp_pos), np.asarray(tg.wp_mask)
    d = np.linalg.norm(gt[:, :, None] - cand[:, None], axis=-1)
    d = np.where(cmask[:, None], d, np.inf).min(-1)[gmask]
    return dict(hits=int((d <= radius).sum()), gt=int(d.size), median_distance=float(np.median(d)),
                kept=cmask.sum(-1))


def report_outputs(params, obs, tg, cfg) -> None:
    """Human-readable outputs on the training poses: BEV mAP / mAR at IoU 0.5 and waypoint hits."""
    f = predict(params, obs, cfg)
    probs = jax.nn.sigmoid(f.obj_logits)
    det = bev_map_mar(boxes_to_bev5(f.obj_boxes), probs.max(-1), probs.argmax(-1), jnp.ones(probs.shape[:2], bool),
                      boxes_to_bev5(tg.obj_box), tg.obj_cls, tg.obj_mask, cfg.num_object_classes, 0.5,
                      max_dets=cfg.num_object_queries)
    print(f"objects: mAP@0.5 {det['map']:.3f}  mAR@0.5 {det['mar']:.3f}")
    w = waypoint_hits(f, tg)
    print(f"waypoints: {w['hits']} of {w['gt']} GT waypoints have a decoded candidate within 0.25 m "
          f"(median distance {w['median_distance']:.3f} m); candidates kept per pose {w['kept'].tolist()}")


# -------------------------------------------------------------------------------------------- training
def fit(full, steps: int, samples: int = 4, lr: float = 2e-3, seed: int = 0, log_every: int = 0, log=print):
    """Train a fresh perception trunk (full.model) on `samples` synthetic poses for `steps` AdamW steps (warm-up,
    cosine). Returns (first, last, params, (obs, tg)): every intermediate loss before and after (dicts of floats,
    LOSSES and 'total'), the trained parameters and the poses."""
    cfg, r = full.model, full.env.render
    ocfg = dataclasses.replace(full.optim, lr=lr, warmup_steps=min(50, steps // 10 + 1), total_steps=steps,
                               schedule="cosine", end_lr_ratio=0.02, weight_decay=0.0)
    t0 = time.time()
    obs, tg = make_dataset(cfg, samples, r.num_views, r.height, r.width, seed)
    log(f"config {full.name}: {samples} poses of {r.num_views} x {r.height} x {r.width} RGB-D, "
        f"{int(tg.obj_mask.sum())} objects, {int(tg.wp_mask.sum())} waypoints; rendered in {time.time() - t0:.1f}s")
    params = perception_init(jax.random.PRNGKey(seed), cfg)
    opt = optim.adamw_init(params)
    log(f"{sum(x.size for x in jax.tree.leaves(params)):,} parameters; AdamW lr {lr} cosine, {steps} steps")

    def losses_of(p):
        out = intermediate_losses(perceive_and_predict(p, obs, cfg), tg, cfg)
        return out["total"], out

    @jax.jit
    def step(p, o):
        grads, out = jax.grad(losses_of, has_aux=True)(p)
        p, o, stats = optim.adamw_update(grads, o, p, ocfg)
        return p, o, out, stats

    evaluate = jax.jit(lambda p: losses_of(p)[1])
    fmt = lambda out: "  ".join(f"{k} {float(out[k]):.4g}" for k in LOSSES + ("total",))
    first = {k: float(v) for k, v in evaluate(params).items()}
    log(f"step     0  {fmt(first)}")
    every = log_every or max(steps // 15, 1)
    t0 = time.time()
    for i in range(1, steps + 1):
        params, opt, out, stats = step(params, opt)
        if i % every == 0 or i == steps:
            log(f"step {i:5d}  {fmt(out)}  |g| {float(stats['grad_norm']):.3g}  ({time.time() - t0:.0f}s)")
    last = {k: float(v) for k, v in evaluate(params).items()}
    log(f"final       {fmt(last)}")
    return first, last, params, (obs, tg)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_config_arguments(ap)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--samples", type=int, default=4)
    ap.add_argument("--lr", type=float, default=2e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--log-every", type=int, default=0, help="default: steps // 15")
    ap.add_argument("--min-drop", type=float, default=10.0)
    args = ap.parse_args(argv)
    full = get_config(args.config, args.set)
    first, last, params, (obs, tg) = fit(full, args.steps, args.samples, args.lr, args.seed, args.log_every,
                                         log=lambda s: print(s, flush=True))
    ok = True
    print(f"{'loss':10s} {'initial':>10s} {'final':>10s} {'drop':>8s}")
    for k in LOSSES:
        drop = first[k] / max(last[k], 1e-12)
        ok &= drop >= args.min_drop
        print(f"{k:10s} {first[k]:10.4g} {last[k]:10.4g} {drop:7.1f}x {'ok' if drop >= args.min_drop else 'FAIL'}")
    report_outputs(params, obs, tg, full.model)
    print("every intermediate loss dropped by >= %gx: %s" % (args.min_drop, "yes" if ok else "NO"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
