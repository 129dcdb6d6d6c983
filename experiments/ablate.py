"""Ablations of the paper's Tables 4-7: `python -m experiments.ablate --table intermediate|bev_scale|design|map_target
[--seeds N] [--budget tiny|paper] [--families r2r,rxr,reverie] [--split val_unseen] [--out runs/ablate]`.

Every variant is a preset derived from the budget's base config (`experiments.configs.derive`) by changing
fields, and trains under the same budget (the base config's `train` section, unchanged) once per seed and per
family (`train.family`; SynREVERIE with the discrete environment), through the training helper's entry point
`experiments.train.run_training(cfg, out_dir) -> checkpoint path`. Each checkpoint is then evaluated on its
family (`experiments.evaluate.evaluate_split`, argmax, the evaluation split) and the table is written in the
paper's layout (`experiments.tables.format_ablation`).

A seed is the top-level training `seed` (initialisation, mini-batch draws, dropout) only: every seed of a variant
trains and is evaluated on the same data (data.episode_seed; one dataset folder, see data_name), as seeds are in
the paper's setting of one fixed benchmark. Values are means over seeds of the per-seed means over episodes;
intervals are 95 % two-level percentile bootstraps (resample seeds, then episodes within each drawn seed), so
they reflect both training-seed and episode variation; with one seed this is the plain bootstrap over episodes.

Variants (paper Tables 4-7):
- intermediate: Base Model (no object, map, waypoint or scene decoder), w/o Object Decoder, w/o Map Decoder,
  w/o Waypoint Decoder, w/o Scene Decoder, Full Model. The two rows without the waypoint decoder take their
  candidates from a separately trained, frozen BridgeGap-style predictor (`experiments.train_waypoints`, trained
  once per family before the variants, train.waypoint_predictor), as the paper's Base model does; the same two
  rows with the dataset's ground-truth waypoints follow, labelled "(oracle waypoints)" (an upper bound, not the
  paper's setting).
- bev_scale: BEV 11 x 11, 15 x 15, 21 x 21 cells of 0.5 m.
- design: Modular (decoded symbols re-encoded, stop_gradient) vs End-to-End.
- map_target: map-semantics ground truth from the semantic map (V_m) or template text (T); the paper's VLM
  variants (V_e, V_i) need a VLM: plug one in as `--set data.map_target=package.module:NAME`
  (`experiments.map_semantics`).
Outputs in --out/{table}: table.md, results.json (per variant, family and seed: the metrics and the checkpoint).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import re
import time
from pathlib import Path
from typing import Callable

import numpy as np

from .configs import Config, derive, get_config, to_dict
from .eval_data import FAMILIES, TABLE_METRICS, canonical_family
from .tables import format_ablation, results_to_json

__all__ = ["TABLES", "PREDICTOR", "variants", "family_config", "seed_config", "data_name", "two_level_bootstrap", "summarise",
           "run_ablation", "resolve_train_fn", "main"]

TABLES = {
    "intermediate": ("Table 4. Ablation study of intermediate modules", "Model Configs"),
    "bev_scale": ("Table 5. Comparison of different BEV scales", "Scale"),
    "design": ("Table 6. Modular vs end-to-end integration of the intermediate modules", "Design"),
    "map_target": ("Table 7. Ground-truth generation for map semantics", "Methods"),
}


# train.waypoint_predictor of the variants that use the trained predictor; run_ablation puts the path there
PREDICTOR = "@waypoint-predictor"


def variants(table: str, base: Config) -> list[tuple[str, Config]]:
    """[(row name, config)] of one ablation table, each derived from `base` by changing fields."""
    if table == "intermediate":
        off = dict(use_object_decoder=False, use_map_decoder=False, use_waypoint_decoder=False,
                   use_scene_decoder=False, external_waypoints=True)
        no_wp = dict(use_waypoint_decoder=False, external_waypoints=True)
        pred = dict(waypoint_predictor=PREDICTOR)
        return [("Base Model", derive(base, f"{base.name}-base", model=off, train=pred)),
                ("w/o Object Decoder", derive(base, f"{base.name}-no-object", model=dict(use_object_decoder=False))),
                ("w/o Map Decoder", derive(base, f"{base.name}-no-map", model=dict(use_map_decoder=False))),
                ("w/o Waypoint Decoder", derive(base, f"{base.name}-no-waypoint", model=no_wp, train=pred)),
                ("w/o Scene Decoder", derive(base, f"{base.name}-no-scene", model=dict(use_scene_decoder=False))),
                ("Full Model", derive(base, f"{base.name}-full")),
                ("Base Model (oracle waypoints)", derive(base, f"{base.name}-base-oracle", model=off)),
                ("w/o Waypoint Decoder (oracle waypoints)", derive(base, f"{base.name}-no-waypoint-oracle",
                                                                   model=no_wp))]
    if table == "bev_scale":
        return [(f"{s} × {s}", derive(base, f"{base.name}-bev{s}", model=dict(bev_size=s))) for s in (11, 15, 21)]
    if table == "design":
        return [("Modular", derive(base, f"{base.name}-modular", model=dict(modular=True))),
                ("End-to-End", derive(base, f"{base.name}-e2e", model=dict(modular=False)))]
    if table == "map_target":
        return [("V_m (semantic map)", derive(base, f"{base.name}-map-semantic", data=dict(map_target="semantic_map"))),
                ("T (template text)", derive(base, f"{base.name}-map-text", data=dict(map_target="template_text")))]
    raise ValueError(f"table = {table!r}: expected one of {sorted(TABLES)}")


def family_config(cfg: Config, family: str) -> Config:
    """The variant trained and evaluated on one family: train.family set, SynREVERIE in the discrete env."""
    fam = canonical_family(family)
    mode = "discrete" if fam == "SynREVERIE" else "continuous"
    out = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, mode=mode))
    if hasattr(out, "train") and hasattr(out.train, "family"):
        out = dataclasses.replace(out, train=dataclasses.replace(out.train, family=fam))
    return out


def seed_config(cfg: Config, seed: int) -> Config:
    return dataclasses.replace(cfg, seed=int(seed))


def data_name(cfg: Config, base: Config) -> Config:
    """cfg renamed so that its dataset folder ({train.data_root}/{name}) is the base's when the data-shaping
    sections agree (experiments.build_dataset.config_hash) and a folder of its own otherwise: variants that only
    change the network share one dataset, and no variant ever rebuilds another's."""
    from .build_dataset import config_hash
    h = config_hash(cfg)
    return dataclasses.replace(cfg, name=base.name if h == config_hash(base) else f"{base.name}-data-{h[:10]}")


# ---------------------------------------------------------------------------------------------- statistics
def two_level_bootstrap(per_seed: list, n_boot: int = 1000, seed: int = 0, alpha: float = 0.05):
    """(lo, hi) percentile interval of the mean over seeds of per-seed episode means: resample seeds with
    replacement, then episodes within each drawn seed. per_seed: list of (n_s,) arrays (NaN dropped)."""
    vals = [np.asarray(v, np.float64)[~np.isnan(np.asarray(v, np.float64))] for v in per_seed]
    vals = [v for v in vals if v.size]
    if not vals:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    means = np.empty(n_boot)
    for b in range(n_boot):
        picks = rng.integers(0, len(vals), len(vals))
        means[b] = np.mean([vals[k][rng.integers(0, vals[k].size, vals[k].size)].mean() for k in picks])
    lo, hi = np.quantile(means, [alpha / 2, 1 - alpha / 2])
    return float(lo), float(hi)


def summarise(per_seed_records: list[dict], family: str, n_boot: int = 1000, seed: int = 0) -> dict:
    """Metrics of one variant and family over seeds: per_seed_records = [{metric: (n,) per-episode values}];
    -> {metric: mean over seeds of episode means, metric_ci: [lo, hi], 'seeds', 'n'}."""
    fam = canonical_family(family)
    out = {"seeds": len(per_seed_records), "n": int(sum(len(next(iter(r.values()))) for r in per_seed_records))}
    for k in TABLE_METRICS[fam]:
        vals = [np.asarray(r[k], np.float64) for r in per_seed_records]
        out[k] = float(np.mean([np.nanmean(v) for v in vals]))
        out[f"{k}_ci"] = list(two_level_bootstrap(vals, n_boot, seed))
    return out


# ---------------------------------------------------------------------------------------------- runner
def resolve_train_fn() -> Callable:
    """train_fn(cfg, out_dir) -> checkpoint path over `experiments.train.run_training`: without its own end-of-run
    evaluation (the runner evaluates), resuming a run folder that already holds checkpoints (an interrupted or finished
    ablation continues instead of starting over)."""
    from p3nav_jax.checkpoint import list_checkpoints

    from .train import run_training

    def train_fn(cfg, out_dir):
        resume = bool(list_checkpoints(Path(out_dir) / "checkpoints"))
        return run_training(cfg, out_dir, resume=resume, evaluate=False)
    return train_fn


def _slug(name: str) -> str:
    return re.sub(r"[^a-z0-9]+", "-", name.lower()).strip("-")


def _default_eval(cfg, checkpoint, split, family):
    from .evaluate import evaluate_split, load_params
    params, _ = load_params(cfg, checkpoint)
    metrics, records = evaluate_split(cfg, params, split, family)
    return {k: np.array([r["metrics"][k] for r in records]) for k in TABLE_METRICS[canonical_family(family)]}


def _default_predictor(cfg, out_dir):
    """The waypoint predictor of cfg's family (experiments.train_waypoints), trained once: an existing checkpoint
    in out_dir is reused."""
    from p3nav_jax.checkpoint import latest_intact_checkpoint

    from .build_dataset import build
    from .train_waypoints import train_predictor
    found = latest_intact_checkpoint(out_dir) if Path(out_dir).is_dir() else None
    if found is not None:
        return found
    build(cfg, out_root=cfg.train.data_root, progress=False, rebuild_stale=False)
    return train_predictor(cfg, out_dir)


def run_ablation(table: str, base: Config, seeds: int = 1, families=FAMILIES, out_dir="runs/ablate",
                 split: str = "val_unseen", train_fn: Callable | None = None, eval_fn: Callable | None = None,
                 n_boot: int = 1000, log=print, predictor_fn: Callable | None = None) -> tuple[dict, str]:
    """Train and evaluate every variant of `table` for `seeds` seeds and the given families.

    train_fn(cfg, out_dir) -> checkpoint path (default: experiments.train.run_training);
    eval_fn(cfg, checkpoint, split, family) -> {metric: (n,) per-episode values} (default: evaluate_split);
    predictor_fn(cfg, out_dir) -> waypoint predictor checkpoint path, called once per family for the variants
    with train.waypoint_predictor = PREDICTOR (default: experiments.train_waypoints, on the base config).
    -> (rows {variant: {family: summary}}, Markdown table); writes table.md and results.json under out_dir/table."""
    if seeds < 1:
        raise ValueError(f"seeds = {seeds}: expected >= 1")
    title, first = TABLES[table] if table in TABLES else (None, None)
    vs = variants(table, base)
    fams = [canonical_family(f) for f in families]
    train_fn = train_fn or resolve_train_fn()
    eval_fn = eval_fn or _default_eval
    predictor_fn = predictor_fn or _default_predictor
    root = Path(out_dir) / table
    rows, raw, predictors = {}, {}, {}
    for name, vcfg in vs:
        for fam in fams:
            per_seed = []
            fcfg = vcfg
            if vcfg.train.waypoint_predictor == PREDICTOR:
                if fam not in predictors:     # one predictor per family, on the base's data and seed
                    predictors[fam] = str(predictor_fn(data_name(family_config(base, fam), base),
                                                       str(root / "waypoint-predictor" / _slug(fam))))
                    log(f"[{table}] waypoint predictor / {fam}: {predictors[fam]}")
                fcfg = dataclasses.replace(vcfg, train=dataclasses.replace(vcfg.train,
                                                                           waypoint_predictor=predictors[fam]))
            for s in range(seeds):
                cfg = data_name(seed_config(family_config(fcfg, fam), base.seed + s), base)
                run_dir = root / _slug(name) / _slug(fam) / f"seed{s}"
                t0 = time.time()
                ckpt = train_fn(cfg, str(run_dir))
                per_ep = eval_fn(cfg, ckpt, split, fam)
                per_seed.append(per_ep)
                raw.setdefault(name, {}).setdefault(fam, []).append(
                    {"seed": cfg.seed, "checkpoint": str(ckpt), "seconds": time.time() - t0,
                     "metrics": {k: float(np.nanmean(v)) for k, v in per_ep.items()}})
                log(f"[{table}] {name} / {fam} / seed {cfg.seed}: " +
                    ", ".join(f"{k} {np.nanmean(v):.3f}" for k, v in per_ep.items()))
            rows.setdefault(name, {})[fam] = summarise(per_seed, fam, n_boot, base.seed)
    md = format_ablation(f"{title} ({seeds} seed{'s' if seeds > 1 else ''}, budget {base.name})", first, rows,
                         split)
    root.mkdir(parents=True, exist_ok=True)
    (root / "table.md").write_text(md + "\n")
    (root / "results.json").write_text(json.dumps(results_to_json(rows, meta={
        "table": table, "base": base.name, "seeds": seeds, "split": split, "runs": raw,
        "variants": {n: to_dict(c)["model"] for n, c in vs}}), indent=1))
    return rows, md


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--table", required=True, choices=sorted(TABLES))
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--budget", default="tiny", choices=("tiny", "paper"), help="base preset (and its train budget)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override on the base config")
    ap.add_argument("--families", default="r2r,rxr,reverie")
    ap.add_argument("--split", default=None, help="evaluation split (default eval.split)")
    ap.add_argument("--out", default="runs/ablate")
    args = ap.parse_args(argv)
    base = get_config(args.budget, args.set)
    fams = [canonical_family(f) for f in args.families.split(",") if f]
    rows, md = run_ablation(args.table, base, args.seeds, fams, args.out, args.split or base.eval.split)
    print(md)
    return rows


if __name__ == "__main__":
    main()
