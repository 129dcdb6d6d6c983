"""Host-side training logs: a tqdm progress bar, a JSONL record per logged step, PNG loss curves (opencv).

Nothing here touches JAX; the trainer hands over plain floats.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
from pathlib import Path
from typing import Iterable

import cv2
import numpy as np
from tqdm import tqdm

__all__ = ["Progress", "JsonlLog", "read_jsonl", "plot_curves", "code_version", "format_losses"]


def format_losses(values: dict, keys: Iterable[str] | None = None, digits: int = 4) -> str:
    """'total=1.234 map=0.5 ...' of the chosen keys (all when None), in order."""
    keys = list(values) if keys is None else [k for k in keys if k in values]
    return " ".join(f"{k}={values[k]:.{digits}g}" for k in keys)


class Progress:
    """tqdm bar over [start, total) iterations showing it/s, ETA and the current losses (postfix)."""

    def __init__(self, total: int, start: int = 0, desc: str = "", show: Iterable[str] = ("total",),
                 disable: bool = False):
        self.show = tuple(show)
        self.bar = tqdm(total=total, initial=start, desc=desc, unit="it", dynamic_ncols=True, disable=disable,
                        mininterval=0.5, smoothing=0.1)

    def update(self, n: int = 1, losses: dict | None = None) -> None:
        if losses:
            self.bar.set_postfix_str(format_losses(losses, self.show, 3), refresh=False)
        self.bar.update(n)

    def write(self, text: str) -> None:
        self.bar.write(text)

    def restart_clock(self) -> None:
        """Measure it/s and the ETA from now on (e.g. after compiling the next phase's program)."""
        b = self.bar
        if b.disable:
            return
        b.initial = b.n
        b.start_t = b.last_print_t = b._time()
        b.last_print_n = b.n
        b.refresh()

    def set_phase(self, desc: str, show: Iterable[str]) -> None:
        self.bar.set_description(desc)
        self.show = tuple(show)

    @property
    def rate(self) -> float:
        """Iterations per second so far (tqdm's smoothed estimate; 0 before the first update)."""
        r = self.bar.format_dict.get("rate")
        return float(r) if r else 0.0

    def close(self) -> None:
        self.bar.close()


class JsonlLog:
    """Appends one JSON object per line and flushes it, so a killed run keeps every record written so far.
    Opening with `truncate_after=step` (resume) drops the records past that step, which the resumed run writes
    again; a torn last line (killed mid-write) is dropped too."""

    def __init__(self, path, truncate_after: int | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if truncate_after is not None and self.path.exists():
            keep = [r for r in read_jsonl(self.path) if r.get("step", -1) < truncate_after]
            tmp = self.path.with_suffix(".jsonl.tmp")
            with open(tmp, "w") as f:
                for r in keep:
                    f.write(json.dumps(r) + "\n")
            os.replace(tmp, self.path)
        elif truncate_after is None and self.path.exists():
            self.path.unlink()
        self.f = open(self.path, "a")

    def write(self, record: dict) -> None:
        self.f.write(json.dumps(record, allow_nan=True) + "\n")
        self.f.flush()

    def close(self) -> None:
        self.f.close()


def read_jsonl(path) -> list[dict]:
    """All complete records of a JSONL file (a torn last line is skipped)."""
    out = []
    with open(path) as f:
        for line in f:
            line = line.strip()
            if not line:
                continue
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return out


_COLOURS = [(180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148), (75, 86, 140),
            (194, 119, 227), (127, 127, 127), (34, 189, 188), (207, 190, 23)]


def _vertical_text(img: np.ndarray, text: str, x: int, y_centre: int) -> None:
    """Write `text` bottom-to-top with its left edge at column x, centred on row y_centre."""
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
    tile = np.full((th + base + 2, tw + 2, 3), 255, np.uint8)
    cv2.putText(tile, text, (1, th + 1), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    tile = np.rot90(tile)
    y0 = max(0, min(img.shape[0] - tile.shape[0], y_centre - tile.shape[0] // 2))
    img[y0:y0 + tile.shape[0], x:x + tile.shape[1]] = tile


def _panel(series: dict[str, tuple[np.ndarray, np.ndarray]], title: str, size=(300, 700),
           x_title: str = "iteration", y_title: str = "value") -> np.ndarray:
    """One white panel with the (steps, values) curves, axis titles and a legend in a column of its own right of
    the plot (never over a line); log-scale y when every value is > 0."""
    h, w = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 72, 150, 28, 44
    pts = {k: (s, v) for k, (s, v) in series.items() if len(s) and np.isfinite(v).any()}
    if not pts:
        cv2.putText(img, title, (left, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        cv2.putText(img, "no data", (w // 2 - 30, h // 2), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
        return img
    allv = np.concatenate([v[np.isfinite(v)] for _, v in pts.values()])
    log = bool((allv > 0).all())
    cv2.putText(img, title, (left, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    tf = (lambda v: np.log10(np.maximum(v, 1e-12))) if log else (lambda v: v)
    lo, hi = float(tf(allv).min()), float(tf(allv).max())
    if hi - lo < 1e-9:
        lo, hi = lo - 0.5, hi + 0.5
    s_lo = min(float(s.min()) for s, _ in pts.values())
    s_hi = max(float(s.max()) for s, _ in pts.values())
    s_hi = s_hi if s_hi > s_lo else s_lo + 1
    X = lambda s: (left + (s - s_lo) / (s_hi - s_lo) * (w - left - right)).astype(np.int32)
    Y = lambda v: (h - bottom - (tf(v) - lo) / (hi - lo) * (h - top - bottom)).astype(np.int32)
    cv2.rectangle(img, (left, top), (w - right, h - bottom), (0, 0, 0), 1)
    for frac in (0.0, 0.5, 1.0):
        val = lo + frac * (hi - lo)
        y = int(h - bottom - frac * (h - top - bottom))
        label = f"{10 ** val:.3g}" if log else f"{val:.3g}"
        cv2.putText(img, label, (18, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    for frac in (0.0, 0.5, 1.0):
        s = s_lo + frac * (s_hi - s_lo)
        x = int(left + frac * (w - left - right))
        label = f"{s:.0f}" if s_hi - s_lo >= 4 else f"{s:.1f}"
        cv2.putText(img, label, (max(x - 15, 0), h - bottom + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1,
                    cv2.LINE_AA)
    (tw, _), _ = cv2.getTextSize(x_title, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
    cv2.putText(img, x_title, ((left + w - right - tw) // 2, h - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1,
                cv2.LINE_AA)
    _vertical_text(img, y_title + (" (log scale)" if log else ""), 2, (top + h - bottom) // 2)
    for i, (k, (s, v)) in enumerate(pts.items()):
        ok = np.isfinite(v)
        c = _COLOURS[i % len(_COLOURS)]
        xy = np.stack([X(s[ok]), Y(v[ok])], -1).reshape(-1, 1, 2)
        if len(xy) > 1:
            cv2.polylines(img, [xy], False, c, 2 if i == 0 else 1, cv2.LINE_AA)
        else:
            cv2.circle(img, tuple(int(t) for t in xy[0, 0]), 2, c, -1)
        ly = top + 10 + 16 * i
        cv2.line(img, (w - right + 8, ly - 4), (w - right + 24, ly - 4), c, 2, cv2.LINE_AA)
        cv2.putText(img, k, (w - right + 28, ly), cv2.FONT_HERSHEY_SIMPLEX, 0.4, c, 1, cv2.LINE_AA)
    return img


def plot_curves(records: list[dict], path, panels: list[tuple[str, str, list[str]]] | None = None,
                x_title: str = "iteration") -> str:
    """Write a PNG of training curves, panels stacked vertically. panels: (title, phase, keys) with keys of the
    records (e.g. 'loss/total'); records carry 'phase' and 'step'. Default: one panel per phase with every
    numeric 'loss/...' key. Returns the path."""
    if panels is None:
        phases = sorted({r.get("phase", "") for r in records},
                        key=lambda p: min(r["step"] for r in records if r.get("phase", "") == p))
        panels = [(f"{ph or 'train'} losses", ph, sorted({k for r in records if r.get("phase", "") == ph
                                                          for k, v in r.items() if k.startswith("loss/")
                                                          and isinstance(v, (int, float))})) for ph in phases]
    imgs = []
    for title, ph, keys in panels:
        rs = [r for r in records if r.get("phase", "") == ph]
        series = {}
        for k in keys:
            rows = [r for r in rs if isinstance(r.get(k), (int, float))]
            if rows:
                series[k.split("/", 1)[-1]] = (np.array([r["step"] for r in rows], np.float64),
                                               np.array([r[k] for r in rows], np.float64))
        units = {k.split("/", 1)[0] for k in keys}
        imgs.append(_panel(series, title, x_title=x_title,
                           y_title={"loss"}.issuperset(units) and "loss" or "value"))
    img = np.concatenate(imgs, 0) if imgs else _panel({}, "no records")
    path = str(path)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(path, img):
        raise OSError(f"could not write {path}")
    return path


def code_version(root=None) -> str:
    """`git describe --always --dirty` of the repository holding this file, else the commit hash, else
    'unknown' (no git, not a checkout)."""
    root = Path(root) if root else Path(__file__).resolve().parent.parent
    for cmd in (["git", "describe", "--always", "--dirty", "--tags"], ["git", "rev-parse", "HEAD"]):
        try:
            out = subprocess.run(cmd, cwd=root, capture_output=True, text=True, timeout=10)
        except (OSError, subprocess.SubprocessError):
            continue
        if out.returncode == 0 and out.stdout.strip():
            return out.stdout.strip()
    return "unknown"
