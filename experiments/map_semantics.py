"""The map-semantics hook: one function from (semantic map crop, template description) to a C_m vector.

P3Nav's map decoder regresses a latent C_m-vector per pose, and the paper's Table 7 compares four ways of making
its ground truth: V_e / V_i (a vision-language model over the ego views / the map image), V_m (the semantic map)
and T (the text of a template description). Every way is a `MapEncoder` here, named by `data.map_target`:

- `template_text` (T, the default): the frozen sentence encoder's embedding of the description
  (`experiments.build_dataset.make_embedder`); it reads the text alone;
- `semantic_map` (V_m): pooled per-class fractions of the crop, a fixed seeded projection, L2-normalised
  (`envs_mjx.targets.semantic_latents`); it reads the crop alone;
- any other value `package.module:NAME` names a plug-in (e.g. a vision-language model, for V_e / V_i): NAME is a
  factory `NAME(cfg) -> encode` or `-> MapEncoder`, with `encode(crops, texts) -> (N, C_m)` as below. It must be
  importable in the build's worker processes (they are spawned: put its package on PYTHONPATH).

The inputs of one call, N poses of one house (`envs_mjx.targets.build_pose_grid`):
- crops (N, n, n) uint8: the heading-aligned top-down semantic map around each pose (agent at the centre, row 0
  ahead, column 0 on the left, pixels of `data.map_raster_resolution` metres, n = model.bev_size * bev_cell /
  resolution), values `scene_types.CLASS_ID` indices and `targets.EMPTY` (255) where nothing was seen;
- texts, N str: the template description of the same crop (`targets.describe_crop`);
- returns (N, C_m) float32, C_m = model.map_latent_dim, row k a function of (crops[k], texts[k]) alone (the build
  may batch and deduplicate rows as it likes). The build stores it as float16.

Where the build calls it (`experiments.build_dataset`): `template_text` once over the deduplicated descriptions of
all houses (its cached, resumable text pass), every other encoder per house on the computed poses of its pose
grid, in the house's build. The two built-ins are always built (houses/NNNNNN.npz `map_semantic` and
houses/NNNNNN_text.npz); a plug-in adds houses/NNNNNN_map.npz (`map_latents` (ny, nx, A, C_m) float16 and
`map_target`, the plug-in's name), and `envs_mjx.dataset.load_tables` reads whichever `data.map_target` names.
Nothing else in the dataset depends on the encoder (tests/test_map_semantics.py).
"""
from __future__ import annotations

import importlib
import re
from typing import Callable, NamedTuple

import numpy as np

from envs_mjx import targets as T

__all__ = ["MapEncoder", "BUILTIN", "is_builtin", "check_map_target", "make_encoder", "map_semantics",
           "PLUGIN_PATTERN"]

BUILTIN = ("template_text", "semantic_map")
PLUGIN_PATTERN = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$")     # package.module:NAME


class MapEncoder(NamedTuple):
    """encode(crops (N, n, n) uint8, texts list[str] (N,)) -> (N, C_m) float32; reads: which inputs it uses
    ('text', 'crop' or 'both'), so the build may skip computing or deduplicate by the other."""
    encode: Callable[[np.ndarray | None, list[str]], np.ndarray]
    reads: str = "both"


def is_builtin(name: str) -> bool:
    return name in BUILTIN


def check_map_target(name) -> None:
    """ValueError naming data.map_target unless it is a built-in or of the form package.module:NAME."""
    if not isinstance(name, str) or not (is_builtin(name) or PLUGIN_PATTERN.match(name)):
        raise ValueError(f"data.map_target = {name!r}: expected 'template_text', 'semantic_map' or a plug-in "
                         f"'package.module:NAME'")


def _template_text(cfg) -> MapEncoder:
    from experiments.build_dataset import make_embedder
    embed = make_embedder(cfg)
    return MapEncoder(lambda crops, texts: embed(list(texts)), reads="text")


def _semantic_map(cfg) -> MapEncoder:
    pool, dim = int(cfg.data.semantic_pool), int(cfg.model.map_latent_dim)
    return MapEncoder(lambda crops, texts: T.semantic_latents(np.asarray(crops), pool, dim), reads="crop")


_FACTORIES = {"template_text": _template_text, "semantic_map": _semantic_map}


def make_encoder(cfg, name: str | None = None) -> MapEncoder:
    """The MapEncoder called `name` (default cfg.data.map_target) for config cfg; a plug-in is imported here and
    its output checked on each call (shape (N, C_m), finite)."""
    name = cfg.data.map_target if name is None else name
    check_map_target(name)
    if is_builtin(name):
        return _FACTORIES[name](cfg)
    mod, attr = name.split(":")
    try:
        factory = getattr(importlib.import_module(mod), attr)
    except (ImportError, AttributeError) as e:
        raise ValueError(f"data.map_target = {name!r}: cannot import the plug-in ({type(e).__name__}: {e})") from None
    made = factory(cfg)
    enc = made if isinstance(made, MapEncoder) else MapEncoder(made)
    if enc.reads not in ("text", "crop", "both"):
        raise ValueError(f"data.map_target = {name!r}: MapEncoder.reads = {enc.reads!r}: expected 'text', 'crop' "
                         f"or 'both'")
    C = int(cfg.model.map_latent_dim)

    def checked(crops, texts):
        out = np.asarray(enc.encode(crops, texts), np.float32)
        if out.shape != (len(texts), C) or not np.isfinite(out).all():
            raise ValueError(f"data.map_target = {name!r}: the plug-in returned shape {out.shape} "
                             f"({'finite' if np.isfinite(out).all() else 'not finite'}), expected ({len(texts)}, {C}) "
                             f"finite")
        return out
    return MapEncoder(checked, enc.reads)


def map_semantics(crops, texts, encoder: MapEncoder) -> np.ndarray:
    """The hook: (N, C_m) float32 map-semantics targets of crops (N, n, n) uint8 and their descriptions texts (N,)
    under `encoder` (`make_encoder`)."""
    if crops is not None and len(crops) != len(texts):
        raise ValueError(f"map_semantics: {len(crops)} crops but {len(texts)} texts")
    return np.asarray(encoder.encode(crops, list(texts)), np.float32)
