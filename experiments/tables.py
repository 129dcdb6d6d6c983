"""Metric tables in the paper's layouts (Markdown) and their JSON form.

results = {row name: {family: {split: metrics}}} with metrics as `experiments.evaluate.aggregate_family` returns
them: rates in [0, 1] (printed x 100 as the paper does), NE in metres, optional intervals '<metric>_ci' = [lo, hi]
(printed after the value in brackets) and the episode count 'n'.

- Table 1 (SynREVERIE, paper Table 1): per split (Validation Unseen, Test Unseen, ...) SR, SPL, RGS, RGSPL.
- Table 2 (paper Table 2): per split, SynR2R-CE NE, OSR, SR, SPL | SynRxR-CE NE, SR, SPL, nDTW, SDTW.
- Appendix (`format_discrete`): SynR2R and SynRxR in discrete mode (eval.discrete = 'all'), Table 2's columns.
- Figure 3 (`format_figure3`, the paper's intermediate-module metrics as a table): per split, one row per model row
  and family: BEV detection mAP / mAR at IoU 0.5, waypoint %Open, Chamfer and Hausdorff (metres), cosine
  similarity of the map semantics, and the number of planning steps they pool (`experiments.module_metrics`).
- Ablation tables (paper Tables 4-7, `format_ablation`): validation unseen, SynREVERIE SR, SPL | SynR2R-CE SR, SPL |
  SynRxR-CE SR, SPL, nDTW, SDTW, one row per variant.
Markdown has no multi-column headers, so the group goes into each column title ("R2R-CE SR↑").
- A row evaluated with shuffled or same-start instructions (metrics 'instructions' == 'shuffled' / 'same_start',
  `experiments.instruction_shuffle`) gets a note under the tables saying what it is and how many episodes it left
  out ('dropped').
"""
from __future__ import annotations

import json
import math
from typing import Any, Iterable

import numpy as np

__all__ = ["format_tables", "format_table1", "format_table2", "format_discrete", "format_figure3", "shuffled_note",
           "format_ablation", "results_to_json", "cell", "SPLIT_TITLES", "ABLATION_COLUMNS", "FIGURE3"]

SPLIT_TITLES = {"val_unseen": "Validation Unseen", "test_unseen": "Test Unseen", "val_seen": "Validation Seen",
                "train": "Train"}
_SPLIT_ORDER = ("val_seen", "val_unseen", "test_unseen", "train")
_NAMES = {"sr": "SR", "spl": "SPL", "rgs": "RGS", "rgspl": "RGSPL", "ne": "NE", "osr": "OSR", "ndtw": "nDTW",
          "sdtw": "SDTW"}
_LOWER_BETTER = {"ne"}
_SHORT = {"SynREVERIE": "REVERIE", "SynR2R-CE": "R2R-CE", "SynRxR-CE": "RxR-CE", "SynR2R": "R2R", "SynRxR": "RxR"}
TABLE1 = ("sr", "spl", "rgs", "rgspl")
TABLE2 = (("SynR2R-CE", ("ne", "osr", "sr", "spl")), ("SynRxR-CE", ("ne", "sr", "spl", "ndtw", "sdtw")))
TABLE_DISCRETE = (("SynR2R", ("ne", "osr", "sr", "spl")), ("SynRxR", ("ne", "sr", "spl", "ndtw", "sdtw")))
# Figure 3: (metric key, title, scale, digits)
FIGURE3 = (("det_map", "BEV mAP@0.5↑", 100.0, 2), ("det_mar", "BEV mAR@0.5↑", 100.0, 2),
           ("wp_open", "Waypoint %Open↑", 100.0, 2), ("wp_chamfer", "Chamfer↓ (m)", 1.0, 3),
           ("wp_hausdorff", "Hausdorff↓ (m)", 1.0, 3), ("map_cos", "Map cos sim↑", 1.0, 3))
ABLATION_COLUMNS = (("SynREVERIE", ("sr", "spl")), ("SynR2R-CE", ("sr", "spl")),
                    ("SynRxR-CE", ("sr", "spl", "ndtw", "sdtw")))


def _title(metric: str) -> str:
    return _NAMES[metric] + ("↓" if metric in _LOWER_BETTER else "↑")


def cell(metrics: dict | None, metric: str, digits: int = 2) -> str:
    """One table cell: the value (x 100 for rates, metres for NE) and its interval when present; '–' if missing."""
    if not metrics or metric not in metrics or metrics[metric] is None:
        return "–"
    v = float(metrics[metric])
    if math.isnan(v):
        return "–"
    scale = 1.0 if metric in _LOWER_BETTER else 100.0
    s = f"{v * scale:.{digits}f}"
    ci = metrics.get(f"{metric}_ci")
    if ci is not None and len(ci) == 2 and all(np.isfinite(ci)):
        s += f" [{ci[0] * scale:.{digits}f}, {ci[1] * scale:.{digits}f}]"
    return s


def _splits(results: dict, family: str) -> list[str]:
    found = {s for row in results.values() for s in row.get(family, {})}
    return [s for s in _SPLIT_ORDER if s in found] + sorted(found - set(_SPLIT_ORDER))


def _md(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join([":---"] + [":---:"] * (len(header) - 1)) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _count(results: dict, family: str, split: str) -> str:
    ns = {row.get(family, {}).get(split, {}).get("n") for row in results.values()} - {None}
    return "/".join(str(n) for n in sorted(ns)) if ns else "?"


def format_table1(results: dict) -> str:
    """SynREVERIE in the layout of the paper's Table 1 ('' when there are no SynREVERIE results)."""
    splits = _splits(results, "SynREVERIE")
    if not splits:
        return ""
    header = ["Methods"] + [f"{SPLIT_TITLES.get(s, s)} {_title(m)}" for s in splits for m in TABLE1]
    rows = [[name] + [cell(res.get("SynREVERIE", {}).get(s), m) for s in splits for m in TABLE1]
            for name, res in results.items() if "SynREVERIE" in res]
    eps = ", ".join(f"{SPLIT_TITLES.get(s, s)} {_count(results, 'SynREVERIE', s)}" for s in splits)
    return (f"**Table 1.** SynREVERIE (discrete). Rates in %, 95 % bootstrap intervals over episodes in brackets; "
            f"episodes: {eps}.\n\n" + _md(header, rows))


def format_table2(results: dict, layout=TABLE2, title: str | None = None) -> str:
    """SynR2R-CE and SynRxR-CE in the layout of the paper's Table 2, one table per split present (layout / title:
    the same for the appendix's discrete SynR2R / SynRxR, `format_discrete`)."""
    TABLE2 = layout
    fams = [f for f, _ in TABLE2]
    splits = [s for s in _SPLIT_ORDER if any(s in res.get(f, {}) for res in results.values() for f in fams)]
    out = []
    for s in splits:
        header = ["Methods"] + [f"{_SHORT[f]} {_title(m)}" for f, ms in TABLE2 for m in ms]
        rows = [[name] + [cell(res.get(f, {}).get(s), m) for f, ms in TABLE2 for m in ms]
                for name, res in results.items() if any(s in res.get(f, {}) for f in fams)]
        eps = ", ".join(f"{_SHORT[f]} {_count(results, f, s)}" for f in fams
                        if any(s in res.get(f, {}) for res in results.values()))
        head = title or "**Table 2.** SynR2R-CE and SynRxR-CE"
        out.append(f"{head}, {SPLIT_TITLES.get(s, s)}. NE in metres, rates in %, "
                   f"95 % bootstrap intervals over episodes in brackets; episodes: {eps}.\n\n" + _md(header, rows))
    return "\n\n".join(out)


def format_discrete(results: dict) -> str:
    """The appendix's discrete benchmarks: SynR2R and SynRxR run on the navigation graph (eval.discrete = 'all';
    the candidates are the graph's neighbours with env.candidates = graph), in Table 2's layout."""
    return format_table2(results, TABLE_DISCRETE, "**Appendix table.** SynR2R and SynRxR (discrete)")


def _scaled(metrics: dict, key: str, scale: float, digits: int) -> str:
    v = metrics.get(key)
    if v is None or not math.isfinite(float(v)):
        return "–"
    return f"{float(v) * scale:.{digits}f}"


def format_figure3(results: dict) -> str:
    """The intermediate-module metrics (paper Figure 3) of every row and family that has them (metrics with
    'module_steps' > 0), one table per split; '' when none has."""
    out = []
    for s in _SPLIT_ORDER + tuple(sorted({sp for r in results.values() for f in r.values() for sp in f}
                                          - set(_SPLIT_ORDER))):
        rows = []
        for name, res in results.items():
            for fam, by_split in res.items():
                m = by_split.get(s) if isinstance(by_split, dict) else None
                if isinstance(m, dict) and (m.get("module_steps") or 0) > 0:
                    rows.append([name, _SHORT.get(fam, fam)] + [_scaled(m, k, sc, d) for k, _, sc, d in FIGURE3]
                                + [str(int(m["module_steps"]))])
        if rows:
            header = ["Methods", "Family"] + [t for _, t, _, _ in FIGURE3] + ["Steps"]
            out.append(f"**Figure 3.** Intermediate modules, {SPLIT_TITLES.get(s, s)}: per planning step against the "
                       f"targets at the decision pose, pooled over the steps; rates in %.\n\n" + _md(header, rows))
    return "\n\n".join(out)


def format_tables(results: dict) -> str:
    """Markdown of Table 1 (if SynREVERIE results exist), Table 2 (if SynR2R-CE / SynRxR-CE results exist) and
    Figure 3 (if intermediate-module metrics exist). results: {row name: {family: {split: metrics}}} (see the
    module docstring)."""
    if not isinstance(results, dict):
        raise ValueError("results must be a dict {row name: {family: {split: metrics}}}")
    parts = [p for p in (format_table1(results), format_table2(results), shuffled_note(results),
                         format_discrete(results), format_figure3(results)) if p]
    return "\n\n".join(parts) if parts else "(no results)"


def shuffled_note(results: dict) -> str:
    """One line per row evaluated with shuffled instructions: what the row is, and the episodes it left out per
    family and split (their house has no other path, ending beyond the success radius, to take an instruction
    from); '' when there is none."""
    lines = []
    for name, res in results.items():
        runs = [(f, s, m) for f, by_split in res.items() for s, m in by_split.items()
                if isinstance(m, dict) and m.get("instructions", "true") in _DONORS]
        if not runs:
            continue
        left = ", ".join(f"{_SHORT.get(f, f)} {SPLIT_TITLES.get(s, s)} {int(m.get('dropped', 0))} of "
                         f"{int(m.get('dropped', 0)) + int(m.get('n', 0))}" for f, s, m in runs)
        donors, none = _DONORS[runs[0][2]["instructions"]]
        lines.append(f"*{name}*: the same model with each episode's instruction replaced by the instruction of "
                     f"{donors} whose goal lies beyond the success radius of the episode's (start, house and goal "
                     f"unchanged); episodes left out because {none}: {left}.")
    return "\n".join(lines)


# the shuffled rows' donors and what an episode without one lacks, per instruction mode (instruction_shuffle)
_DONORS = {"shuffled": ("another path in the same house", "their house has no such path"),
           "same_start": ("another path from the same start viewpoint", "their start has no such path")}


def format_ablation(title: str, first_column: str, rows: dict, split: str = "val_unseen") -> str:
    """An ablation table in the layout of the paper's Tables 4-7: rows {variant: {family: metrics}} (metrics of
    `split`), columns SynREVERIE SR, SPL | SynR2R-CE SR, SPL | SynRxR-CE SR, SPL, nDTW, SDTW."""
    header = [first_column] + [f"{_SHORT[f]} {_title(m)}" for f, ms in ABLATION_COLUMNS for m in ms]
    body = [[name] + [cell(res.get(f), m) for f, ms in ABLATION_COLUMNS for m in ms] for name, res in rows.items()]
    return f"**{title}** ({SPLIT_TITLES.get(split, split)})\n\n" + _md(header, body)


def _plain(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if isinstance(x, (np.floating, float)):
        return None if not math.isfinite(float(x)) else float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def figure3_rows(results: dict) -> list[dict]:
    """Figure 3 as JSON rows: {method, family, split, metric: value (rates as fractions), module_steps}."""
    keys = [k for k, *_ in FIGURE3] + ["module_steps"]
    return [{"method": name, "family": fam, "split": s, **{k: m.get(k) for k in keys}}
            for name, res in results.items() if isinstance(res, dict) for fam, by_split in res.items()
            if isinstance(by_split, dict) for s, m in by_split.items()
            if isinstance(m, dict) and (m.get("module_steps") or 0) > 0]


def results_to_json(results: dict, meta: dict | None = None) -> dict:
    """JSON-ready {'results': ..., 'figure3': rows of `figure3_rows`, 'meta': ...} (numpy scalars to Python, NaN to
    null)."""
    return {"results": _plain(results), "figure3": _plain(figure3_rows(results)), "meta": _plain(meta or {})}
