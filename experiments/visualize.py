"""Pictures of what the agent sees and does: `python -m experiments.visualize --checkpoint PATH --episode ID
[--config NAME] [--family r2r|rxr|reverie] [--split val_unseen] [--out DIR]`.

The episode runs through the evaluation program (`experiments.rollout`, argmax policy, `record=True`), and every
planning step becomes one tile:
  top row     the panorama (12 views, forward in the middle, left on the left) with the instruction;
  bottom row  (a) the waypoint heatmap in the BEV frame (forward up) with the NMS picks (numbered, white: kept as
              candidates, grey: dropped by the depth filter), (b) detected boxes (score >= --min-score) and the
              candidates over the top-down map around the agent (BEV square outlined; the best 3 boxes, thin, when
              none reaches the score), (c) the fused scores s_final over STOP
              and the choosable graph nodes (the chosen one filled), (d) the top-down trajectory so far (red)
              against the reference path (green), graph nodes (visited blue, ghosts orange) and this step's hops;
  under them     the planner's attention over the instruction at this step: the top tokens of the GMC text
              cross-attention row of the chosen node (`planner.PlannerScores.text_attn`, its last graph layer,
              heads averaged) with their weights as bars (`attention_panel`).
Outputs: `episode_{family}_{id}.png` (the tiles stacked top to bottom) and `episode_{family}_{id}.mp4` (one tile
per frame, opencv VideoWriter: H.264 where the OpenCV build has the encoder, else mp4v).
"""
from __future__ import annotations

import argparse
import math
import textwrap
from pathlib import Path

import cv2
import numpy as np

from envs_mjx.scene_types import OBJECT_CLASSES
from envs_mjx.topdown import draw_topdown, save_png

from . import evaluate as EV
from . import eval_data as D
from .configs import add_config_arguments

__all__ = ["episode_tiles", "attention_panel", "top_tokens", "render_episode", "write_records", "write_strip",
           "write_video", "main"]

_FONT = cv2.FONT_HERSHEY_SIMPLEX
PANEL = 240                    # px, height of the bottom panels
_TOPDOWN_SCALE = 40            # px per metre of envs_mjx.topdown.draw_topdown (its default)
_TOPDOWN_MARGIN = 24           # px, draw_topdown's canvas margin


def _text(img, s, org, scale=0.4, rgb=(20, 20, 20), thick=1):
    cv2.putText(img, s, (int(org[0]), int(org[1])), _FONT, scale, (255, 255, 255), thick + 2, cv2.LINE_AA)
    cv2.putText(img, s, (int(org[0]), int(org[1])), _FONT, scale, rgb, thick, cv2.LINE_AA)


def panorama_order(num_views: int) -> np.ndarray:
    """View indices left to right for a panorama strip with the forward view in the middle (view k looks at
    yaw 2 pi k / K counter-clockwise, so larger k is further left)."""
    k = num_views
    return np.array([(k // 2 - i) % k for i in range(k)])


def _fit(img: np.ndarray, h: int, w: int | None = None) -> np.ndarray:
    """Resize to height h (and width w, else keeping the aspect), nearest for small images."""
    w = w or max(1, int(round(img.shape[1] * h / img.shape[0])))
    interp = cv2.INTER_NEAREST if img.shape[0] < h / 2 else cv2.INTER_AREA
    return cv2.resize(img, (w, h), interpolation=interp)


def _titled(img: np.ndarray, title: str) -> np.ndarray:
    """The panel with a title line above it (widened with white when the title is longer)."""
    (tw, _), _ = cv2.getTextSize(title, _FONT, 0.42, 1)
    w = max(img.shape[1], tw + 8)
    out = np.full((img.shape[0] + 18, w, 3), 255, np.uint8)
    out[18:, :img.shape[1]] = img
    _text(out, title, (4, 13), 0.42, (0, 0, 90))
    return out


# ------------------------------------------------------------------------------------------------ panels
def panorama_panel(rgb: np.ndarray, height: int = 96) -> np.ndarray:
    """rgb (K, h, w, 3) uint8 -> one strip, forward view in the middle, view borders marked."""
    k = rgb.shape[0]
    views = [_fit(rgb[i], height) for i in panorama_order(k)]
    for v in views:
        v[:, -1] = 255
    strip = np.concatenate(views, 1)
    mid = strip.shape[1] // 2
    cv2.line(strip, (mid, 0), (mid, 6), (255, 0, 0), 2)
    return strip


def heatmap_panel(rec: dict, cfg, size: int = PANEL) -> np.ndarray:
    """The waypoint heatmap (forward up, left left) with the NMS peaks."""
    heat = np.asarray(rec["heatmap"], np.float64)
    n = heat.shape[0]
    lo, hi = float(heat.min()), float(heat.max())
    norm = np.zeros_like(heat) if hi - lo < 1e-9 else (heat - lo) / (hi - lo)
    img = cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)[..., ::-1]
    img = cv2.resize(img, (size, size), interpolation=cv2.INTER_NEAREST).copy()
    px = size / n
    hcell = cfg.model.bev_cell / cfg.model.waypoint_upsample

    def to_px(xy):                     # agent frame (x forward, y left) -> (u, v) pixels (lss convention)
        row = n / 2.0 - xy[..., 0] / hcell
        col = n / 2.0 - xy[..., 1] / hcell
        return np.stack([col * px, row * px], -1)

    c = to_px(np.zeros(2))
    cv2.arrowedLine(img, (int(c[0]), int(c[1]) + 8), (int(c[0]), int(c[1]) - 8), (255, 60, 60), 2, tipLength=0.5)
    pos, mask, score = np.asarray(rec["cand_pos"]), np.asarray(rec["cand_mask"]), np.asarray(rec["cand_score"])
    for i, (p, ok, sc) in enumerate(zip(to_px(pos), mask, score)):
        col = (255, 255, 255) if ok else (150, 150, 150)
        cv2.circle(img, (int(p[0]), int(p[1])), 7, col, 2, cv2.LINE_AA)
        _text(img, f"{i}", (p[0] + 8, p[1] + 4), 0.4, (0, 0, 0))
    return img


def _px(scene, xy, scale=_TOPDOWN_SCALE, margin=_TOPDOWN_MARGIN) -> np.ndarray:
    """World xy -> draw_topdown pixel (u, v) (its canvas convention: rows grow downwards, world y upwards)."""
    xy = np.asarray(xy, np.float64)
    x0, _, _, y1 = scene.bounds
    return np.stack([margin + (xy[..., 0] - x0) * scale, margin + (y1 - xy[..., 1]) * scale], -1)


def _box_corners(cx, cy, w, l, yaw) -> np.ndarray:
    """Corners of a box with length l along yaw and width w across it (detection_metrics convention)."""
    c, s = math.cos(yaw), math.sin(yaw)
    u = np.array([1, 1, -1, -1]) * l / 2
    v = np.array([-1, 1, 1, -1]) * w / 2
    return np.stack([cx + c * u - s * v, cy + s * u + c * v], -1)


def detection_panel(base: np.ndarray, scene, rec: dict, pose, cfg, min_score: float, size: int = PANEL,
                    fallback: int = 3):
    """Detected boxes (world frame) and candidates over the top-down map, cropped around the agent to 1.3x the
    BEV extent; the BEV square is outlined and the agent drawn as an arrow. Boxes scoring >= min_score are drawn
    thick; when there is none, the `fallback` best are drawn thin so that a weak detector still shows something."""
    img = base.copy()
    x, y, yaw = (float(v) for v in pose)
    c, s = math.cos(yaw), math.sin(yaw)
    half_bev = cfg.model.bev_size * cfg.model.bev_cell / 2
    square = _px(scene, _box_corners(x, y, 2 * half_bev, 2 * half_bev, yaw)).round().astype(np.int32)
    cv2.polylines(img, [square], True, (120, 120, 120), 1, cv2.LINE_AA)
    boxes, scores, cls = np.asarray(rec["obj_boxes"]), np.asarray(rec["obj_score"]), np.asarray(rec["obj_cls"])
    order = np.argsort(-scores)
    keep = [i for i in order if scores[i] >= min_score]
    thick = 2 if keep else 1
    keep = keep or list(order[:fallback])
    for i in keep[::-1]:
        b, sc, k = boxes[i], float(scores[i]), int(cls[i])
        ax, ay = float(b[0]), float(b[1])
        wx, wy = x + c * ax - s * ay, y + s * ax + c * ay
        oyaw = yaw + math.atan2(float(b[4]), float(b[5]))
        poly = _px(scene, _box_corners(wx, wy, max(float(b[2]), 0.05), max(float(b[3]), 0.05), oyaw))
        col = (int(255 * sc), 40, int(255 * (1 - sc)))
        cv2.polylines(img, [poly.round().astype(np.int32)], True, col, thick, cv2.LINE_AA)
        p = _px(scene, np.array([wx, wy]))
        name = OBJECT_CLASSES[int(k)] if 0 <= int(k) < len(OBJECT_CLASSES) else str(int(k))
        _text(img, f"{name} {sc:.2f}", (p[0] + 3, p[1] - 3), 0.33, col)
    for p, ok in zip(np.asarray(rec["cand_world"]), np.asarray(rec["cand_mask"])):
        if ok:
            q = _px(scene, p)
            cv2.circle(img, (int(q[0]), int(q[1])), 5, (255, 140, 0), -1, cv2.LINE_AA)
    a = _px(scene, np.array([x, y]))
    b = _px(scene, np.array([x + 0.6 * c, y + 0.6 * s]))
    cv2.arrowedLine(img, (int(a[0]), int(a[1])), (int(b[0]), int(b[1])), (200, 0, 160), 2, cv2.LINE_AA, tipLength=0.4)
    half = 1.3 * half_bev * _TOPDOWN_SCALE
    cu, cv_ = a
    pad = int(half) + 2
    big = cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=(255, 255, 255))
    u0, v0 = int(cu - half) + pad, int(cv_ - half) + pad
    crop = big[v0:v0 + int(2 * half), u0:u0 + int(2 * half)]
    return cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA)


def scores_panel(rec: dict, width: int = 300, height: int = PANEL) -> np.ndarray:
    """Bars of s_final over STOP and the choosable nodes (top 8 by score), the chosen node filled."""
    img = np.full((height, width, 3), 255, np.uint8)
    s = np.asarray(rec["s_final"], np.float64)
    allowed = np.asarray(rec["allowed"], bool) & np.isfinite(s)
    node = int(rec["node"])
    idx = [i for i in np.argsort(-np.where(allowed, s, -np.inf)) if allowed[i]][:8]
    if not idx:
        _text(img, "no choosable node", (8, 20))
        return img
    vals = s[idx]
    lo, hi = min(0.0, float(vals.min())), max(0.0, float(vals.max()))
    span = max(hi - lo, 1e-6)
    x0 = 70
    zero = x0 + (0 - lo) / span * (width - x0 - 40)
    bar_h = (height - 20) / len(idx)
    for r, i in enumerate(idx):
        yb = int(10 + r * bar_h)
        xe = x0 + (s[i] - lo) / span * (width - x0 - 40)
        col = (200, 40, 40) if i == node else (90, 120, 200)
        thick = -1 if i == node else 2
        cv2.rectangle(img, (int(min(zero, xe)), yb + 3), (int(max(zero, xe)) + 1, int(yb + bar_h - 3)), col, thick)
        label = "STOP" if i == 0 else f"node {i}"
        _text(img, label, (4, yb + bar_h / 2 + 4), 0.38, (0, 0, 0))
        _text(img, f"{s[i]:.2f}", (max(zero, xe) + 4, yb + bar_h / 2 + 4), 0.35, (60, 60, 60))
    cv2.line(img, (int(zero), 5), (int(zero), height - 5), (0, 0, 0), 1)
    return img


def trajectory_panel(scene, navgraph, episode: D.HostEpisode, path_xy, pose, rec: dict, hops, hop_mask,
                     height: int = PANEL) -> np.ndarray:
    """Top-down trajectory so far (red) against the reference path (green), graph nodes and this step's hops."""
    img = draw_topdown(scene, navgraph, agent_pose=pose, path=path_xy, ref_path=episode.ref_viewpoints,
                       show_occupancy=False, labels=False)
    valid, visited, pos = (np.asarray(rec[k]) for k in ("node_valid", "node_visited", "node_pos"))
    for i in range(1, len(valid)):
        if valid[i]:
            q = _px(scene, pos[i])
            cv2.circle(img, (int(q[0]), int(q[1])), 5, (40, 80, 220) if visited[i] else (250, 150, 30), -1,
                       cv2.LINE_AA)
    pts = [np.asarray(pose[:2])] + [h for h, m in zip(hops, hop_mask) if m]
    if len(pts) > 1:
        q = _px(scene, np.array(pts)).round().astype(np.int32)
        cv2.polylines(img, [q], False, (200, 0, 160), 1, cv2.LINE_AA)
    g = _px(scene, episode.arrays.goal_xy)
    cv2.circle(img, (int(g[0]), int(g[1])), int(3.0 * _TOPDOWN_SCALE), (20, 160, 60), 1, cv2.LINE_AA)
    return _fit(img, height)


def top_tokens(weights, mask, tokens, k: int = 8) -> list[tuple[str, float]]:
    """The k heaviest unmasked tokens of one attention row, heaviest first: weights (L,), mask (L,) bool, tokens:
    their strings (L,) -> [(token, weight)]."""
    w = np.where(np.asarray(mask, bool), np.asarray(weights, np.float64), -np.inf)
    order = [int(i) for i in np.argsort(-w, kind="stable") if np.isfinite(w[i])][:k]
    return [(str(tokens[i]), float(w[i])) for i in order]


def attention_panel(pairs: list[tuple[str, float]], width: int, title: str = "attention to the instruction",
                    height: int = 60) -> np.ndarray:
    """One strip: the title line, then each (token, weight) in a slot of its own: the token, a bar of length
    weight (the heaviest one the slot's width) and the weight."""
    img = np.full((height, width, 3), 255, np.uint8)
    _text(img, title, (6, 13), 0.4, (0, 0, 90))
    if not pairs:
        _text(img, "(no instruction tokens)", (6, 32), 0.38, (90, 90, 90))
        return img
    slot = max(48, (width - 12) // len(pairs))
    top = max(w for _, w in pairs) or 1.0
    for i, (tok, w) in enumerate(pairs):
        x = 6 + i * slot
        if x + slot > width:
            break
        _text(img, tok[:14], (x, 30), 0.4, (0, 60, 0))
        cv2.rectangle(img, (x, 35), (x + max(1, int((slot - 10) * w / top)), 44), (60, 120, 200), -1)
        _text(img, f"{w:.3f}", (x, 56), 0.35, (60, 60, 60))
    return img


def _token_strings(ids) -> list[str]:
    tok = EV._tokenizer()
    return [tok.id_to_token(int(i)) or "?" for i in np.asarray(ids)]


# ------------------------------------------------------------------------------------------------ tiles
def episode_tiles(cfg, episode: D.HostEpisode, record: dict, scene, navgraph, min_score: float = 0.3,
                  attention_top: int = 8) -> list:
    """One RGB tile per planning step of an evaluated episode (a record from evaluate_split(record=True));
    attention_top: how many instruction tokens the attention strip under each frame shows."""
    tr, rc = record["trace"], record["records"]
    if not rc:
        raise ValueError("record: no per-step model outputs (run evaluate_split with record=True, policy='model')")
    base = draw_topdown(scene, navgraph, show_occupancy=False, labels=True)
    path = np.asarray(record["path"])
    tiles = []
    n = int(record["planning_steps"])
    m = record["metrics"]
    summary = "  ".join(f"{k.upper()} {v * (1 if k == 'ne' else 100):.1f}" for k, v in m.items()
                        if k in ("sr", "spl", "ne", "ndtw", "rgs"))
    for t in range(n):
        rec = {k: v[t] for k, v in rc.items()}
        pose = np.asarray(tr["pose"][t])
        upto = np.nonzero(np.linalg.norm(path[:, :2] - pose[:2], axis=1) < 1e-4)[0]
        k = int(upto[-1]) + 1 if len(upto) else 1
        pano = panorama_panel(np.asarray(rec["rgb"]))
        heat = np.asarray(rec["heatmap"])
        panels = [_titled(heatmap_panel(rec, cfg), f"waypoint heatmap {heat.min():.1f}..{heat.max():.1f}, NMS picks"),
                  _titled(detection_panel(base, scene, rec, pose, cfg, min_score),
                          f"detections (>= {min_score:g}, else top 3)"),
                  _titled(scores_panel(rec), "s_final (STOP + nodes)"),
                  _titled(trajectory_panel(scene, navgraph, episode, path[:k, :2], pose, rec, tr["hops"][t],
                                           tr["hop_mask"][t]), "path (red) vs reference (green)")]
        row = np.concatenate([np.pad(p, ((0, max(q.shape[0] for q in panels) - p.shape[0]), (0, 4), (0, 0)),
                                     constant_values=255) for p in panels], 1)
        pano = _fit(pano, pano.shape[0], row.shape[1]) if pano.shape[1] > row.shape[1] else np.pad(
            pano, ((0, 0), (0, row.shape[1] - pano.shape[1]), (0, 0)), constant_values=255)
        node = int(rec["node"])
        head = np.full((34, row.shape[1], 3), 255, np.uint8)
        act = "STOP" if node == 0 else f"go to node {node} ({int(np.asarray(tr['hop_mask'][t]).sum())} hops)"
        _text(head, f"{episode.family} episode {episode.episode_id}  step {t + 1}/{n}: {act}", (6, 14), 0.45,
              (0, 0, 0))
        _text(head, (summary if t == n - 1 else "") or f"pose ({pose[0]:.2f}, {pose[1]:.2f}, "
              f"{math.degrees(pose[2]):.0f} deg)", (6, 29), 0.4, (90, 0, 0))
        parts = [head, pano, np.full((4, row.shape[1], 3), 255, np.uint8), row]
        if "text_attn" in rec:       # records of an older program may not have it
            pairs = top_tokens(rec["text_attn"], rec["token_mask"], _token_strings(rec["tokens"]), attention_top)
            parts.append(attention_panel(pairs, row.shape[1], f"planner attention to the instruction (GMC text "
                                         f"cross-attention of the chosen {'STOP' if node == 0 else f'node {node}'}, "
                                         f"heads averaged): top {len(pairs)} tokens"))
        tile = np.concatenate(parts, 0)
        if t == 0:
            lines = textwrap.wrap(episode.instruction, width=max(40, row.shape[1] // 7))[:4]
            txt = np.full((16 * len(lines) + 6, row.shape[1], 3), 255, np.uint8)
            for i, line in enumerate(lines):
                _text(txt, line, (6, 14 + 16 * i), 0.42, (0, 60, 0))
            tile = np.concatenate([txt, tile], 0)
        tiles.append(tile)
    return tiles


def write_strip(path, tiles: list) -> Path:
    """Tiles stacked top to bottom (padded to a common width, separated by a grey rule) as one PNG."""
    w = max(t.shape[1] for t in tiles)
    rows = []
    for t in tiles:
        rows.append(np.pad(t, ((0, 0), (0, w - t.shape[1]), (0, 0)), constant_values=255))
        rows.append(np.full((6, w, 3), 180, np.uint8))
    save_png(path, np.concatenate(rows[:-1], 0))
    return Path(path)


# H.264 first (plays in browsers and slides); OpenCV builds without an H.264 encoder fall back to MPEG-4 part 2
VIDEO_CODECS = ("avc1", "mp4v")


_WORKING_CODECS: list = []      # the codec found to work, probed once per process (a failed probe prints)


def _video_writer(path, fps: float, size: tuple[int, int]):
    """(opened cv2.VideoWriter, fourcc) with the first codec of VIDEO_CODECS this OpenCV build can encode."""
    log = cv2.utils.logging
    level = log.getLogLevel()
    log.setLogLevel(log.LOG_LEVEL_SILENT)          # a missing encoder is expected here, not an error to print
    try:
        for code in _WORKING_CODECS or VIDEO_CODECS:
            vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*code), float(fps), size)
            if vw.isOpened():
                _WORKING_CODECS[:] = [code]
                return vw, code
            vw.release()
    finally:
        log.setLogLevel(level)
    raise OSError(f"could not open a video writer for {path} (tried {', '.join(VIDEO_CODECS)})")


def write_video(path, tiles: list, fps: float = 1.0) -> Path:
    """One tile per frame (padded to the largest, even sizes) as an MP4 (opencv VideoWriter, H.264 where the
    build has the encoder, else mp4v)."""
    h = max(t.shape[0] for t in tiles)
    w = max(t.shape[1] for t in tiles)
    h, w = h + h % 2, w + w % 2
    vw, _ = _video_writer(path, fps, (w, h))
    try:
        for t in tiles:
            frame = np.pad(t, ((0, h - t.shape[0]), (0, w - t.shape[1]), (0, 0)), constant_values=255)
            vw.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    finally:
        vw.release()
    return Path(path)


def render_episode(cfg, params, episode_id: str, family: str = "r2r", split: str = "val_unseen", root=None,
                   out_dir="runs/visualize", min_score: float = 0.3, fps: float = 1.0,
                   prepared=None) -> tuple[Path, Path, dict]:
    """Evaluate one episode with the model (record=True) and write its PNG strip and MP4.
    -> (png path, mp4 path, the episode's evaluation record)."""
    fam = D.canonical_family(family)
    prep = prepared or EV.prepare(cfg, split, root, record=True)
    _, recs = EV.evaluate_split(cfg, params, split, fam, policy="model", record=True, prepared=prep,
                                episode_ids=[str(episode_id)])
    png, mp4 = write_records(cfg, prep, fam, recs, out_dir, min_score, fps)[0]
    return png, mp4, recs[0]


def write_records(cfg, prep, family: str, records: list[dict], out_dir, min_score: float = 0.3,
                  fps: float = 1.0) -> list[tuple[Path, Path]]:
    """PNG strip and MP4 of each model record (evaluate_split(record=True, policy='model')) of `prep`'s split
    -> [(png, mp4)], named episode_{family}_{id}."""
    fam = D.canonical_family(family)
    by_id = {e.episode_id: e for e in EV._family_episodes(cfg, prep, fam)}
    houses = EV._houses(prep.root, cfg.env.scene)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for rec in records:
        ep = by_id[str(rec["episode_id"])]
        scene, navgraph = houses.get(EV.ds.seed_of(ep.scene_id))
        tiles = episode_tiles(cfg, ep, rec, scene, navgraph, min_score)
        stem = f"episode_{fam}_{ep.episode_id}"
        written.append((write_strip(out / f"{stem}.png", tiles), write_video(out / f"{stem}.mp4", tiles, fps)))
    return written


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", required=True, help="checkpoint file or directory (latest)")
    ap.add_argument("--episode", required=True, help="episode_id in the family's split file")
    add_config_arguments(ap)
    ap.add_argument("--family", default="r2r", help="r2r | rxr | reverie")
    ap.add_argument("--split", default=None, help="split (default eval.split)")
    ap.add_argument("--data", default=None, help="dataset folder or its parent (default train.data_root)")
    ap.add_argument("--out", default=None, help="output folder (default {eval.out_dir}/NAME/pictures)")
    ap.add_argument("--min-score", type=float, default=0.3, help="detections shown from this score")
    ap.add_argument("--fps", type=float, default=1.0)
    args = ap.parse_args(argv)
    from .configs import ConfigError, get_config
    from .user_errors import check_output_dir
    cfg = get_config(args.config, args.set)
    if not (math.isfinite(args.fps) and args.fps > 0):
        raise ConfigError(f"--fps must be a positive number, got {args.fps}")
    if not 0.0 <= args.min_score <= 1.0:
        raise ConfigError(f"--min-score must be in [0, 1], got {args.min_score}")
    EV._families(args.family)
    EV._splits(args.split or cfg.eval.split)
    out = args.out or str(Path(cfg.eval.out_dir) / cfg.name / "pictures")
    check_output_dir(out)
    root = EV.data_root(cfg, args.data, build=False)
    params, info = EV.load_params(cfg, args.checkpoint)
    EV.check_dataset(root, info["config"])
    png, mp4, rec = render_episode(cfg, params, args.episode, args.family, args.split or cfg.eval.split, args.data,
                                   out, args.min_score, args.fps)
    print(f"checkpoint {info['path']}: episode {args.episode}: " +
          ", ".join(f"{k} {v:.3f}" for k, v in rec["metrics"].items()))
    print(f"wrote {png} and {mp4}")
    return png, mp4


if __name__ == "__main__":
    import sys
    from .user_errors import cli_main
    sys.exit(cli_main(main))
