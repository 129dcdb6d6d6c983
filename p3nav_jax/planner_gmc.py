"""Global memory correction (GMC, paper Sec. 3.3): s_gmc = MLP(GraphCrossAttn(G_g, T)) over the global graph.

Following BSG / BEVBert / DUET's global map encoder (docs/reference.md "BEVBert / ETPNav planning"):
- node input (DUET's gmap embeddings): Linear(node embedding) + a type embedding (STOP / visited / ghost)
  + a step embedding (the node's step id: the step it was last visited at, 0 for ghosts and STOP; clipped to
  `planner_max_steps`) + MLP(position feature relative to the agent), then LayerNorm. The STOP node's content is a
  learned token instead of Linear(embedding) and its position feature is 0.
  Position feature of node n: [unit vector of its agent-frame bearing (x, y), Euclidean distance / D,
  path distance from the current node / D] with D = graph_max_dist (DUET's MAX_DIST = 30), distances clipped at
  2 D (unreachable).
- graph layer (`planner_pfe.graph_layer`): text cross-attention, then self-attention over the valid nodes with
  the additive bias Linear(pairwise path distance / D) shared by the heads (DUET's sprel_linear; STOP's row and
  column have distance 0 as in DUET), then FFN. `gmc_layers` layers.
- MLP to one logit per node (B, N). Visited and invalid nodes are masked as targets by the fusion, not here;
  they remain keys of the self-attention (context), as in DUET.
- A second MLP on the same node states predicts each node's geodesic distance to the goal, in units of
  GOAL_DIST_UNIT metres (`goal_distance`; not in the paper). It is an auxiliary target of fine-tuning
  (train.goal_dist_weight): at every step every node of the graph needs the goal, which in a house where several
  goals share a start only the instruction tells, so the text is needed densely, not only at the steps where two
  routes part (issue 40: the action loss alone left the planner language-blind).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .config import ModelConfig
from .geometry import to_agent_frame
from .graph_memory import STOP, GraphMemory
from .layers import (Params, dense, dense_init, embedding, embedding_init, init_program, layer_norm, layer_norm_init,
                     mlp, mlp_init, scan_layers, scan_layers_aux, split_key)
from .planner_pfe import graph_layer, graph_layer_init

NODE_STOP, NODE_VISITED, NODE_GHOST = 0, 1, 2
GOAL_DIST_UNIT = 5.0       # metres per unit of the goal-distance head's output (targets clipped at GOAL_DIST_CLIP)
GOAL_DIST_CLIP = 20.0


@init_program(static_argnames=("cfg", "emb_dim"))
def gmc_init(key, cfg: ModelConfig, emb_dim: int) -> Params:
    c = cfg.d_model
    ke, ks, kt, kst, kp, kd, kl, kh = jax.random.split(key, 8)
    layer_keys = jax.random.split(kl, max(cfg.gmc_layers, 1))
    return {"emb_proj": dense_init(ke, emb_dim, c), "stop": 0.02 * jax.random.normal(ks, (c,)),
            "type": embedding_init(kt, 3, c), "step": embedding_init(kst, cfg.planner_max_steps + 1, c),
            "pos_mlp": mlp_init(kp, (4, c, c)), "ln_in": layer_norm_init(c), "dist_bias": dense_init(kd, 1, 1),
            "layers": {f"l{i}": graph_layer_init(layer_keys[i], cfg) for i in range(cfg.gmc_layers)},
            "head": mlp_init(kh, (c, c, 1)),
            # its own fold of the key, so the other modules' initialisation is the one before the head existed
            "goal_head": mlp_init(jax.random.fold_in(key, 1), (c, c, 1))}


def node_inputs(params: Params, graph: GraphMemory, pose: jax.Array, cfg: ModelConfig) -> jax.Array:
    """Batched graph (leading B), poses (B, 3) -> node input features (B, N, C)."""
    n = graph.valid.shape[-1]
    scale = cfg.graph_max_dist
    is_stop = (jnp.arange(n) == STOP)[None]                                            # (1, N)
    content = jnp.where(is_stop[..., None], params["stop"], dense(params["emb_proj"], graph.emb))
    kind = jnp.where(is_stop, NODE_STOP, jnp.where(graph.visited, NODE_VISITED, NODE_GHOST))
    step = jnp.clip(graph.step, 0, cfg.planner_max_steps)
    rel = jax.lax.stop_gradient(to_agent_frame(graph.pos, pose))                       # (B, N, 2)
    d = jnp.linalg.norm(rel, axis=-1, keepdims=True)
    unit = jnp.where(d > 0, rel / jnp.where(d > 0, d, 1.0), 0.0)
    path = jnp.take_along_axis(graph.dist, graph.cur[:, None, None], 1)[:, 0]           # (B, N)
    path = jnp.minimum(path, 2.0 * scale)[..., None]
    feat = jnp.concatenate([unit, jnp.minimum(d, 2.0 * scale) / scale, path / scale], -1)
    feat = jnp.where(is_stop[..., None], 0.0, feat)
    x = content + embedding(params["type"], kind) + embedding(params["step"], step) + mlp(params["pos_mlp"], feat)
    return layer_norm(params["ln_in"], x)


def distance_bias(params: Params, graph: GraphMemory, cfg: ModelConfig) -> jax.Array:
    """(B, 1, N, N) additive attention bias Linear(path distance / D); STOP pairs at distance 0 (DUET)."""
    n = graph.valid.shape[-1]
    stop_pair = (jnp.arange(n) == STOP)[:, None] | (jnp.arange(n) == STOP)[None, :]
    d = jnp.where(stop_pair, 0.0, jnp.minimum(graph.dist, 2.0 * cfg.graph_max_dist)) / cfg.graph_max_dist
    return dense(params["dist_bias"], d[..., None])[..., 0][:, None]


def gmc_nodes(params: Params, graph: GraphMemory, pose: jax.Array, text: jax.Array, text_mask: jax.Array,
              cfg: ModelConfig, *, key=None, train: bool = False, text_attn: bool = False):
    """Batched graph, poses (B, 3), T (B, L, C) projected + mask (B, L) -> (node states after the graph layers
    (B, N, C), the LAST layer's text cross-attention weights averaged over the heads (B, N, L) with text_attn and
    gmc_layers >= 1, else None): per node a distribution over the unmasked instruction tokens, 0 on padding)."""
    x = node_inputs(params, graph, pose, cfg)
    bias = distance_bias(params, graph, cfg)
    keys = split_key(key, 5 * max(cfg.gmc_layers, 1))
    tmask = text_mask.astype(bool)
    per_layer = [(params["layers"][f"l{i}"], keys[5 * i:5 * i + 5]) for i in range(cfg.gmc_layers)]
    if text_attn and per_layer:
        layer = lambda p, x: graph_layer(p[0], x, graph.valid, bias, text, tmask, cfg, p[1], train, text_attn=True)
        x, attn = scan_layers_aux(layer, per_layer, x)
        return x, attn[-1]
    layer = lambda p, x: graph_layer(p[0], x, graph.valid, bias, text, tmask, cfg, p[1], train)
    return scan_layers(layer, per_layer, x), None


def gmc_logits(params: Params, nodes: jax.Array) -> jax.Array:
    """Node states (B, N, C) -> s_gmc (B, N) raw logits."""
    return mlp(params["head"], nodes)[..., 0]


def goal_distance(params: Params, nodes: jax.Array) -> jax.Array:
    """Node states (B, N, C) -> predicted geodesic distance of each node to the goal (B, N), in GOAL_DIST_UNIT."""
    return mlp(params["goal_head"], nodes)[..., 0]


def gmc(params: Params, graph: GraphMemory, pose: jax.Array, text: jax.Array, text_mask: jax.Array,
        cfg: ModelConfig, *, key=None, train: bool = False, text_attn: bool = False):
    """s_gmc (B, N) raw logits (`gmc_nodes`' arguments); with text_attn, (s_gmc, its attention weights or None)."""
    x, attn = gmc_nodes(params, graph, pose, text, text_mask, cfg, key=key, train=train, text_attn=text_attn)
    s = gmc_logits(params, x)
    return (s, attn) if text_attn else s
