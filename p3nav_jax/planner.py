"""The P3Nav planner (paper Sec. 3.3 and appendix C): ISG + PFE + GMC, hierarchically fused.

    T --Linear, LN--> T' (C)                                 (once per episode, `project_text`)
    Features --planner_inputs--> B, O, M, W, S_hat           (end-to-end, or re-encoded symbols: modular)
    s_isg (P + 1) = ISG(B, O, M, W, T') read at [centre, candidate cells]      planner_isg
    s_pfe (P + 1) = PFE(G_f = [M_centre, S_hat], T')                              planner_pfe
    s_gmc (N)     = GMC(G_g, T')                                                   planner_gmc
    s_local = fuse(s_isg, s_pfe); s_final = fuse(s_local on the nodes, s_gmc)      fusion

Graph node embeddings (E = 2C, stored in `graph_memory`): a visited node holds [mean of B over the grid, mean
of M over the grid] of the step it was (last) visited; a ghost holds [B at the candidate's cell, S_hat of the
candidate] (running mean over merged candidates): the scene decoder's prediction of the map semantics there.

Modular variant (`cfg.modular`, the "modular vs end-to-end" ablation, paper Table 6): every Model I output is
cut from the graph (stop_gradient) and the planner reads re-encodings of the decoded symbols instead of the
decoders' features: O' = MLP([sigmoid(class logits), box (cx / R, cy / R, log w, log l, sin, cos, log h)]);
M' = Linear(map latent m) + a learned grid embedding; W' = MLP([heatmap average-pooled to the BEV grid / 10,
candidate cells (the waypoint list splatted to one-hot cells)]) + a learned grid embedding;
S_hat' = Linear(future scene latent) per candidate. B, the perception's BEV representation, has no symbolic
form; the modular planner reads it with stop_gradient. So no gradient from any planner loss reaches Model I.
The re-encoders exist in both variants (the parameter tree does not depend on the flag); end-to-end they are
unused and get zero gradient.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .config import ModelConfig
from .fusion import fuse_global, fuse_local, fusion_init, fusion_weights, local_to_nodes, mask_scores
from .graph_memory import GraphMemory, target_mask
from .geometry import xy_to_cell
from .layers import Params, dense, dense_init, init_program, layer_norm, layer_norm_init, mlp, mlp_init, split_key
from .planner_gmc import gmc_init, gmc_logits, gmc_nodes, goal_distance
from .planner_isg import isg, isg_init
from .planner_pfe import centre_cell, local_range, pfe, pfe_init
from .target_encoding import HEATMAP_PEAK, encode_boxes


class PlannerInputs(NamedTuple):
    """What the planner reads. B, M, W (B, S*S, C); O (B, N_o, C); S_hat (B, P, C); candidates (B, P, 2) agent
    frame + mask (B, P)."""
    bev: jax.Array
    obj: jax.Array
    map: jax.Array
    wp: jax.Array
    scene: jax.Array
    cand_pos: jax.Array
    cand_mask: jax.Array


class PlannerScores(NamedTuple):
    """Planner outputs. Local vectors are [STOP, candidate 0..P-1]; node vectors index the graph slots."""
    isg_cells: jax.Array     # (B, S*S) ISG logit of every BEV cell
    s_isg: jax.Array         # (B, P + 1)
    s_pfe: jax.Array         # (B, P + 1)
    s_local: jax.Array       # (B, P + 1) fused local, -inf at invalid candidates
    s_gmc: jax.Array         # (B, N) raw global logits
    local_nodes: jax.Array   # (B, N) s_local mapped onto the nodes (fusion.local_to_nodes)
    s_final: jax.Array       # (B, N) fused, -inf where not allowed
    allowed: jax.Array       # (B, N) bool choosable targets (STOP and reachable unvisited ghosts)
    alpha: jax.Array         # () sigmoid(w)
    beta: jax.Array          # () sigmoid(v)
    # (B, N, L) GMC's last graph layer's cross-attention from each node over the instruction tokens, averaged over
    # the heads (rows: distributions over the unmasked tokens, 0 on padding); None unless asked for (text_attn)
    text_attn: jax.Array | None = None
    # (B, N) predicted geodesic distance of each node to the goal, in planner_gmc.GOAL_DIST_UNIT metres (GMC's
    # auxiliary head; fine-tuning's train.goal_dist_weight target)
    goal_dist: jax.Array | None = None


def embedding_dim(cfg: ModelConfig) -> int:
    """E: width of a graph node embedding."""
    return 2 * cfg.d_model


# ------------------------------------------------------------------------------------------------ init
def _modular_init(key, cfg: ModelConfig) -> Params:
    c, s2, cm = cfg.d_model, cfg.bev_size ** 2, cfg.map_latent_dim
    ko, km, kmp, kw, kwp, ks = jax.random.split(key, 6)
    return {"obj": mlp_init(ko, (cfg.num_object_classes + 7, c, c)), "map": dense_init(km, cm, c),
            "map_pos": jax.random.normal(kmp, (s2, c)), "wp": mlp_init(kw, (2, c, c)),
            "wp_pos": jax.random.normal(kwp, (s2, c)), "scene": dense_init(ks, cm, c)}


@init_program
def planner_init(key, cfg: ModelConfig) -> Params:
    """{'text_proj': {'dense', 'ln'}, 'isg', 'pfe', 'gmc', 'fusion': {'w', 'v'}, 'modular'}."""
    kt, ki, kp, kg, km = jax.random.split(key, 5)
    return {"text_proj": {"dense": dense_init(kt, cfg.text_hidden, cfg.d_model, init="xavier"),
                          "ln": layer_norm_init(cfg.d_model)},
            "isg": isg_init(ki, cfg), "pfe": pfe_init(kp, cfg), "gmc": gmc_init(kg, cfg, embedding_dim(cfg)),
            "fusion": fusion_init(), "modular": _modular_init(km, cfg)}


# -------------------------------------------------------------------------------------------- inputs
def project_text(params: Params, hidden: jax.Array) -> jax.Array:
    """Instruction hidden states (B, L, text_hidden) -> T' (B, L, C) shared by ISG, PFE, GMC and OG."""
    p = params["text_proj"]
    return layer_norm(p["ln"], dense(p["dense"], hidden))


def _object_symbols(logits: jax.Array, boxes: jax.Array, cfg: ModelConfig) -> jax.Array:
    """(B, N_o, classes), (B, N_o, 7) -> (B, N_o, classes + 7) normalised symbols."""
    enc = encode_boxes(boxes)
    enc = jnp.concatenate([enc[..., :2] / local_range(cfg), enc[..., 2:]], -1)
    return jnp.concatenate([jax.nn.sigmoid(logits), enc], -1)


def _waypoint_grid(heatmap: jax.Array, cand_pos: jax.Array, cand_mask: jax.Array, cfg: ModelConfig) -> jax.Array:
    """(B, S*S, 2): heatmap average-pooled to the BEV grid / 10, and the candidate list as one-hot cells."""
    b, s, u = heatmap.shape[0], cfg.bev_size, cfg.waypoint_upsample
    pooled = heatmap.reshape(b, s, u, s, u).mean((2, 4)).reshape(b, s * s) / HEATMAP_PEAK
    idx, inside = xy_to_cell(cand_pos, s, cfg.bev_cell)
    hit = (idx[..., None] == jnp.arange(s * s)) & (cand_mask.astype(bool) & inside)[..., None]
    return jnp.stack([pooled, hit.any(1).astype(pooled.dtype)], -1)


def planner_inputs(params: Params, features, cfg: ModelConfig) -> PlannerInputs:
    """Model I `Features` -> what the planner reads (end-to-end: the features; modular: see module docstring)."""
    f = features
    cand_pos, cand_mask = jax.lax.stop_gradient(f.cand_pos), f.cand_mask.astype(bool)
    if not cfg.modular:
        return PlannerInputs(bev=f.bev, obj=f.obj, map=f.map, wp=f.wp, scene=f.scene, cand_pos=cand_pos,
                             cand_mask=cand_mask)
    sg = jax.lax.stop_gradient
    mp = params["modular"]
    obj = mlp(mp["obj"], _object_symbols(sg(f.obj_logits), sg(f.obj_boxes), cfg))
    mapf = dense(mp["map"], sg(f.map_latent))[:, None] + mp["map_pos"]
    wp = mlp(mp["wp"], _waypoint_grid(sg(f.heatmap), cand_pos, cand_mask, cfg)) + mp["wp_pos"]
    scene = dense(mp["scene"], sg(f.scene_latent)) * cand_mask[..., None]
    return PlannerInputs(bev=sg(f.bev), obj=obj, map=mapf, wp=wp, scene=scene, cand_pos=cand_pos,
                         cand_mask=cand_mask)


def node_embeddings(inputs: PlannerInputs, cfg: ModelConfig) -> tuple[jax.Array, jax.Array]:
    """(embedding of the current visited node (B, E), embeddings of the candidates (B, P, E)); module docstring."""
    s = cfg.bev_size
    here = jnp.concatenate([inputs.bev.mean(1), inputs.map.mean(1)], -1)
    idx, _ = xy_to_cell(inputs.cand_pos, s, cfg.bev_cell)
    at_cand = jnp.take_along_axis(inputs.bev, idx[..., None], 1)                       # (B, P, C)
    return here, jnp.concatenate([at_cand, inputs.scene], -1)


# -------------------------------------------------------------------------------------------- scores
def planner_scores(params: Params, inputs: PlannerInputs, graph: GraphMemory, cand_node: jax.Array,
                   pose: jax.Array, text: jax.Array, text_mask: jax.Array, cfg: ModelConfig, *, key=None,
                   train: bool = False, text_attn: bool = False) -> PlannerScores:
    """Score STOP and the graph nodes.

    inputs: `planner_inputs(...)`; graph: batched graph AFTER this step's update (`graph_memory.graph_step`);
    cand_node (B, P) the node of each candidate; pose (B, 3) world (x, y, yaw); text (B, L, C) = T', mask (B, L);
    text_attn: also return GMC's text cross-attention weights (`PlannerScores.text_attn`; every score is computed
    as without it).
    """
    ks = split_key(key, 3)
    cells, s_isg = isg(params["isg"], inputs.bev, inputs.obj, inputs.map, inputs.wp, text, text_mask,
                       inputs.cand_pos, cfg, key=ks[0], train=train)
    s_pfe = pfe(params["pfe"], inputs.map, inputs.scene, text, text_mask, inputs.cand_pos, inputs.cand_mask, cfg,
                key=ks[1], train=train)
    g_nodes, attn = gmc_nodes(params["gmc"], graph, pose, text, text_mask, cfg, key=ks[2], train=train,
                              text_attn=text_attn)
    s_gmc = gmc_logits(params["gmc"], g_nodes)
    s_local = fuse_local(params["fusion"], s_isg, s_pfe)
    local_ok = jnp.concatenate([jnp.ones_like(inputs.cand_mask[:, :1]), inputs.cand_mask], 1)
    nodes = local_to_nodes(s_local, cand_node, inputs.cand_mask, graph.visited, graph.cur)
    allowed = jax.vmap(target_mask)(graph)
    s_final = mask_scores(fuse_global(params["fusion"], nodes, s_gmc), allowed)
    alpha, beta = fusion_weights(params["fusion"])
    return PlannerScores(isg_cells=cells, s_isg=s_isg, s_pfe=s_pfe, s_local=mask_scores(s_local, local_ok),
                         s_gmc=s_gmc, local_nodes=nodes, s_final=s_final, allowed=allowed, alpha=alpha, beta=beta,
                         text_attn=attn, goal_dist=goal_distance(params["gmc"], g_nodes))


__all__ = ["PlannerInputs", "PlannerScores", "embedding_dim", "planner_init", "project_text", "planner_inputs",
           "node_embeddings", "planner_scores", "centre_cell"]
