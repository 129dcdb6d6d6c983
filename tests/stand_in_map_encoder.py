"""A stand-in for a vision-language map encoder (`experiments.map_semantics` plug-in), for the tests:
`--set data.map_target=stand_in_map_encoder:histogram_encoder` with tests/ on the path.

Deterministic and cheap, and a function of what the dataset stores (the crop's BEV-resolution class map
`map_labels` and the description), so a test can recompute every stored target from the stored files."""

import numpy as np

from envs_mjx import targets as T
from envs_mjx.scene_types import NUM_CLASSES
from experiments.map_semantics import MapEncoder


def expected(labels: np.ndarray, texts: list[str], dim: int) -> np.ndarray:
    """(N, dim) float32 from labels (N, S, S) uint8 (EMPTY = 255) and texts: per-class counts of the BEV cells and
    the text's length and first letter, through a fixed cosine map (float64, then rounded)."""
    lab = np.asarray(labels).reshape(len(texts), -1)
    counts = np.stack([(lab == c).sum(1) for c in range(NUM_CLASSES)], 1).astype(np.float64)
    feats = np.concatenate([counts, np.array([[len(t), ord(t[0]) if t else 0] for t in texts], np.float64)], 1)
    w = np.cos(np.arange(feats.shape[1])[:, None] * (np.arange(dim)[None] + 1) * 0.7)
    z = np.tanh(feats @ w / (1.0 + feats.sum(1, keepdims=True)))
    return z.astype(np.float32)


def histogram_encoder(cfg) -> MapEncoder:
    S, dim = int(cfg.model.bev_size), int(cfg.model.map_latent_dim)
    return MapEncoder(lambda crops, texts: expected(T.bev_labels(crops, S), texts, dim), reads="both")


def wrong_width(cfg):
    """A plug-in returning one column too many (bad input)."""
    dim = int(cfg.model.map_latent_dim)
    return lambda crops, texts: np.zeros((len(texts), dim + 1), np.float32)


