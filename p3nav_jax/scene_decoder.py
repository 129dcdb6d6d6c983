"""Scene decoder: future map semantics at the candidate waypoints.

N_s > P learned queries (embedding 2C split into positional and content parts, as the object decoder). Query i < P
takes candidate waypoint i as its reference point (normalised BEV (u, v), clipped to the grid); the remaining
N_s - P queries keep learned reference points (sigmoid(Linear(query_pos))) and serve as context. Every query's
positional embedding also gets MLP(reference) so that a query knows where it samples. Per layer (post-norm):
self-attention over the queries (invalid candidates masked as keys), deformable cross-attention to M from the
reference point, FFN. Queries unmatched to a waypoint are dropped: S_hat = outputs of the first P queries times
the candidate mask (B, P, C). A Linear head maps S_hat to the map-latent space (B, P, C_m).

Loss (`scene_loss`): predicted candidates are matched to GT waypoints by planar distance
(`matching.masked_assignment_batched`, invalid candidates / GT never matched; pairs farther than
scene_match_max_dist are dropped), then MSE of the predicted latent against the GT waypoint's future map latent,
averaged over matched pairs of the batch. Candidate positions carry no gradient (NMS is an argmax).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .blocks import check_bev, query_decoder_layers, query_decoder_layers_init
from .config import ModelConfig
from .geometry import xy_to_normalized
from .layers import Params, dense, dense_init, init_program, mlp, mlp_init
from .matching import masked_assignment_batched


def check_scene_sizes(cfg: ModelConfig) -> None:
    if cfg.num_scene_queries <= cfg.num_waypoints:
        raise ValueError(f"num_scene_queries (N_s={cfg.num_scene_queries}) must exceed num_waypoints "
                         f"(P={cfg.num_waypoints})")


@init_program
def scene_decoder_init(key, cfg: ModelConfig) -> Params:
    check_scene_sizes(cfg)
    kq, kr, kp, kl, kh = jax.random.split(key, 5)
    c = cfg.d_model
    layers = query_decoder_layers_init(kl, cfg, cfg.scene_layers)
    return {"query": jax.random.normal(kq, (cfg.num_scene_queries, 2 * c)),
            "ref": dense_init(kr, c, 2, init="xavier"), "ref_pos": mlp_init(kp, (2, c, c)),
            "layers": layers, "head": dense_init(kh, c, cfg.map_latent_dim)}


def scene_decoder(params: Params, mapf: jax.Array, cand_pos: jax.Array, cand_mask: jax.Array, cfg: ModelConfig, *,
                  key=None, train: bool = False) -> tuple[jax.Array, jax.Array]:
    """M (B, S*S, C), candidates (B, P, 2) metres, mask (B, P) -> (S_hat (B, P, C), latent (B, P, C_m))."""
    check_bev(mapf, cfg, "map features")
    check_scene_sizes(cfg)
    b, p = mapf.shape[0], cfg.num_waypoints
    if cand_pos.shape != (b, p, 2) or cand_mask.shape != (b, p):
        raise ValueError(f"candidates must be (B, P, 2) = {(b, p, 2)} with mask (B, P), got {cand_pos.shape}, "
                         f"{cand_mask.shape}")
    cand_mask = cand_mask.astype(bool)
    pos, tgt = jnp.split(params["query"], 2, -1)                                     # (N_s, C) each
    learned = jax.nn.sigmoid(dense(params["ref"], pos[p:]))                          # (N_s - P, 2)
    wp_ref = jnp.clip(xy_to_normalized(jax.lax.stop_gradient(cand_pos), cfg.bev_size, cfg.bev_cell), 0.0, 1.0)
    ref = jnp.concatenate([wp_ref, jnp.broadcast_to(learned, (b,) + learned.shape)], 1)   # (B, N_s, 2)
    qpos = pos + mlp(params["ref_pos"], ref)
    key_mask = jnp.concatenate([cand_mask, jnp.ones((b, cfg.num_scene_queries - p), bool)], 1)
    x = jnp.broadcast_to(tgt, (b,) + tgt.shape)
    x = query_decoder_layers(params["layers"], x, qpos, ref, mapf, cfg, cfg.scene_layers, key_mask=key_mask, key=key,
                             train=train)
    s_hat = x[:, :p] * cand_mask[..., None]
    return s_hat, dense(params["head"], s_hat) * cand_mask[..., None]


def match_waypoints(cand_pos: jax.Array, cand_mask: jax.Array, wp_pos: jax.Array, wp_mask: jax.Array,
                    cfg: ModelConfig) -> jax.Array:
    """(B, P) index of the GT waypoint matched to each candidate, -1 when unmatched (minimum total distance)."""
    cand_pos, wp_pos = jax.lax.stop_gradient(cand_pos), jax.lax.stop_gradient(wp_pos)
    dist = jnp.linalg.norm(cand_pos[:, :, None] - wp_pos[:, None], axis=-1)            # (B, P, Pg)
    assign = masked_assignment_batched(dist, cand_mask.astype(bool), wp_mask.astype(bool))
    d = jnp.take_along_axis(dist, jnp.maximum(assign, 0)[..., None], 2)[..., 0]
    return jnp.where((assign >= 0) & (d <= cfg.scene_match_max_dist), assign, -1)


def scene_loss(latent: jax.Array, cand_pos: jax.Array, cand_mask: jax.Array, wp_pos: jax.Array, wp_mask: jax.Array,
               future: jax.Array, cfg: ModelConfig) -> jax.Array:
    """latent (B, P, C_m); candidates (B, P, 2) + mask; GT wp_pos (B, Pg, 2), wp_mask (B, Pg), future (B, Pg, C_m)."""
    b, pg = wp_mask.shape
    if wp_pos.shape != (b, pg, 2) or future.shape != (b, pg, latent.shape[-1]):
        raise ValueError(f"wp_pos must be (B, Pg, 2) and future_latent (B, Pg, C_m={latent.shape[-1]}), got "
                         f"{wp_pos.shape}, {future.shape}")
    assign = match_waypoints(cand_pos, cand_mask, wp_pos, wp_mask, cfg)
    tgt = jnp.take_along_axis(future, jnp.maximum(assign, 0)[..., None], 1)            # (B, P, C_m)
    matched = assign >= 0
    err = jnp.where(matched, ((latent - tgt) ** 2).mean(-1), 0.0)
    return err.sum() / jnp.maximum(matched.sum(), 1)
