"""The whole P3Nav agent: parameters, instruction encoding and the one agent step every caller uses.

    params = init(key, cfg)                         {'text', 'perception', 'planner', 'heads': {'mlm', 'og'}}
    text   = encode_instruction(params, tokens, mask, cfg)          once per episode
    state  = init_agent_state(cfg, batch)                           empty graph memory
    state, out = agent_step(params, state, obs, text, cfg, key)     one planning step

`agent_step` is the composition of three public functions, which pretraining, fine-tuning and evaluation call
directly where they need to hold something apart (fine-tuning keeps the frozen `perceive` outside the gradient,
pretraining perceives all poses of a mini-batch at once and scans `plan`, teacher forcing picks the node itself).
Each casts the matmul kernels to cfg.compute_dtype (`layers.cast_kernels`; a no-op for float32 or for kernels a
caller cast already):
 1. `perceive`: Model I (`perception.perceive_and_predict`) -> Features (candidates in the agent frame).
 2. `plan`: the planner inputs (end-to-end, or the modular re-encoding) and node embeddings; the graph memory
    (`graph_memory.graph_step`, vmapped) localises the agent at obs.pose and merges / inserts the candidates
    converted to the world frame; the planner scores (ISG, PFE, GMC, fusion) over STOP and the graph nodes; the
    OG logits over the objects.
 3. `act(state, out, node)`: the target position (world frame; the current pose for STOP) and the hop list on the
    graph from the current node (`graph_memory.shortest_path`), which the environment executes hop by hop
    (`envs_mjx.agent_env`); the target is committed to the graph, so the next step turns the reached ghost into
    a visited node. `agent_step` chooses the node as the argmax (or a sample) of s_final over STOP and the
    reachable unvisited ghosts.

Frames: obs.pose = (x, y, yaw) in the world frame (yaw counter-clockwise); the agent frame has x forward, y left
(`geometry`). Everything is batched with a leading B, pure, jittable and vmappable.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import text as text_lib
from .config import ModelConfig
from .fusion import select_action
from .graph_memory import STOP, GraphMemory, commit, graph_step, init_graphs, shortest_path
from .geometry import to_world_frame
from .layers import Params, cast_kernels, init_program, split_key
from .observation import Observation
from .perception import Features, perceive_and_predict, perception_init
from .planner import (PlannerScores, embedding_dim, node_embeddings, planner_init, planner_inputs, planner_scores,
                      project_text)
from .pretrain_heads import mlm_init, og_init, og_logits


class Instruction(NamedTuple):
    """Encoded instruction. hidden (B, L, text_hidden) text encoder output; mask (B, L) bool; feats (B, L, C) the
    planner's projection T' (shared by ISG, PFE, GMC and OG)."""
    hidden: jax.Array
    mask: jax.Array
    feats: jax.Array


class AgentState(NamedTuple):
    graph: GraphMemory           # batched (leading B)


class StepOutput(NamedTuple):
    """Everything one step produces. N graph slots, P candidates, N_o object queries."""
    features: Features           # Model I outputs (all heads)
    scores: PlannerScores        # s_isg, s_pfe, s_local, s_gmc, s_final (over STOP + nodes), allowed, alpha, beta
    cand_world: jax.Array        # (B, P, 2) candidate waypoints, world frame
    cand_mask: jax.Array         # (B, P) bool
    cand_node: jax.Array         # (B, P) int32 graph node of each candidate, -1 none
    cur_node: jax.Array          # (B,) int32 the node the agent stands on
    og_logits: jax.Array         # (B, N_o) object grounding logits
    obj_world: jax.Array         # (B, N_o, 2) predicted box centres, world frame
    node: jax.Array              # (B,) int32 chosen node (0 = STOP); -1 before `act`
    stop: jax.Array              # (B,) bool
    target_pos: jax.Array        # (B, 2) world position of the chosen node (the current node's for STOP)
    path: jax.Array              # (B, N - 1) int32 hop list from the current node to `node`, -1 padded
    path_len: jax.Array          # (B,) int32


# ---------------------------------------------------------------------------------------------- init
def text_config(cfg: ModelConfig, vocab_size: int) -> text_lib.TextConfig:
    return text_lib.TextConfig(vocab_size=vocab_size, hidden=cfg.text_hidden, n_layers=cfg.text_layers,
                               n_heads=cfg.text_heads, intermediate=cfg.text_intermediate,
                               max_len=cfg.text_max_positions)


@functools.lru_cache(maxsize=1)
def vocab_size() -> int:
    """Size of the WordPiece vocabulary shared by MiniLM and the random text encoder."""
    return text_lib.load_tokenizer().get_vocab_size()


@init_program
def _init_rest(key, cfg: ModelConfig, word_table: jax.Array) -> Params:
    kp, kl, km, ko = jax.random.split(key, 4)
    return {"perception": perception_init(kp, cfg), "planner": planner_init(kl, cfg),
            "heads": {"mlm": mlm_init(km, cfg, word_table), "og": og_init(ko, cfg)}}


def init(key, cfg: ModelConfig, *, text_params: Params | None = None) -> Params:
    """All parameters: {'text', 'perception', 'planner', 'heads': {'mlm', 'og'}}.

    text: `text_params` when given, else the pretrained MiniLM (cfg.text_encoder == 'minilm') or a random BERT of
    the text_* sizes over the same vocabulary ('random'). Everything else is initialised by one jitted program.
    """
    kt, kr = jax.random.split(key)
    if text_params is None:
        if cfg.text_encoder == "minilm":
            text_params, _ = text_lib.load_pretrained()
        elif cfg.text_encoder == "random":
            text_params = text_lib.init(kt, text_config(cfg, vocab_size()))
        else:
            raise ValueError(f"model.text_encoder must be 'minilm' or 'random', got {cfg.text_encoder!r}")
    hidden = text_params["embeddings"]["word"]["table"].shape[1]
    if hidden != cfg.text_hidden:
        raise ValueError(f"text encoder width {hidden} != cfg.text_hidden {cfg.text_hidden}")
    return {"text": text_params, **_init_rest(kr, cfg, text_params["embeddings"]["word"]["table"])}


def param_shapes(cfg: ModelConfig) -> Params:
    """ShapeDtypeStructs of `init(key, cfg)` without computing anything. The MiniLM tree is the random
    encoder's tree at MiniLM's sizes (the ModelConfig text_* defaults), so no weights are read."""
    rcfg = dataclasses.replace(cfg, text_encoder="random")
    return jax.eval_shape(lambda k: init(k, rcfg), jax.random.key(0))


# ------------------------------------------------------------------------------------------ text
def encode_instruction(params: Params, tokens: jax.Array, mask: jax.Array, cfg: ModelConfig, *, key=None,
                       train: bool = False) -> Instruction:
    """tokens, mask (B, L) (`text.tokenize`) -> Instruction (text encoder output and the planner's T')."""
    rate = cfg.dropout if (train and key is not None) else 0.0
    params = cast_kernels(params, cfg.compute_dtype)
    hidden = text_lib.encode(params["text"], tokens, mask, key=key if train else None, dropout_rate=rate)
    return Instruction(hidden=hidden, mask=jnp.asarray(mask) > 0, feats=project_text(params["planner"], hidden))


# ------------------------------------------------------------------------------------------ state
def init_agent_state(cfg: ModelConfig, batch: int) -> AgentState:
    """Empty graph memories for `batch` episodes."""
    return AgentState(graph=init_graphs(cfg, batch, embedding_dim(cfg)))


def _check_obs(obs: Observation, text: Instruction, state: AgentState) -> int:
    if getattr(obs, "pose", None) is None or obs.pose.ndim != 2 or obs.pose.shape[-1] != 3:
        raise ValueError(f"obs.pose must be (B, 3) world (x, y, yaw), got "
                         f"{None if getattr(obs, 'pose', None) is None else obs.pose.shape}")
    b = obs.pose.shape[0]
    if obs.depth.ndim != 4 or obs.depth.shape[0] != b:
        raise ValueError(f"obs.depth must be (B={b}, K, H, W), got {obs.depth.shape}")
    if text.feats.ndim != 3 or text.feats.shape[0] != b or text.mask.shape != text.feats.shape[:2]:
        raise ValueError(f"text must be an Instruction with feats (B={b}, L, C) and mask (B, L), got "
                         f"{text.feats.shape}, {text.mask.shape}")
    if state.graph.cur.shape != (b,):
        raise ValueError(f"agent_state must hold B={b} graphs, got cur {state.graph.cur.shape}")
    return b


# ------------------------------------------------------------------------------------------- step
def perceive(params: Params, obs: Observation, cfg: ModelConfig, *, key=None, train: bool = False) -> Features:
    """Step 1, Model I on one batch of observations -> Features. params: the whole tree (`init`)."""
    return perceive_and_predict(cast_kernels(params["perception"], cfg.compute_dtype), obs, cfg, key=key,
                                train=train)


def _og(params: Params, inputs, text: Instruction, cfg: ModelConfig, key, train: bool) -> jax.Array:
    return og_logits(params["heads"]["og"], inputs.obj, text.feats, text.mask, cfg, key=key, train=train)


def ground_objects(params: Params, feats: Features, text: Instruction, cfg: ModelConfig, *, key=None,
                   train: bool = False) -> jax.Array:
    """The OG logits (B, N_o) `plan` gives for these features (they do not depend on the graph memory), for
    callers that need them at one step only. key: the OG head's own dropout key (`plan` splits its own)."""
    params = cast_kernels(params, cfg.compute_dtype)
    return _og(params, planner_inputs(params["planner"], feats, cfg), text, cfg, key, train)


def plan(params: Params, agent_state: AgentState, feats: Features, pose: jax.Array, text: Instruction,
         cfg: ModelConfig, *, key=None, train: bool = False, with_og: bool = True,
         text_attn: bool = False) -> tuple[AgentState, StepOutput]:
    """Step 2: everything after Model I. feats: `perceive`'s Features; pose (B, 3) world; with_og False skips the
    OG head (its logits are zeros; fine-tuning does not train it); text_attn: also return the planner's attention
    over the instruction tokens (out.scores.text_attn (B, N, L), `planner.PlannerScores`; nothing else changes).
    The action fields of the output are placeholders until `act`."""
    k_pl, k_og = split_key(key, 2)
    params = cast_kernels(params, cfg.compute_dtype)
    pose = pose.astype(jnp.float32)
    inputs = planner_inputs(params["planner"], feats, cfg)
    here_emb, cand_emb = node_embeddings(inputs, cfg)
    cand_world = to_world_frame(inputs.cand_pos, pose)
    step = jax.vmap(lambda g, p, e, c, m, ce: graph_step(g, p, e, c, m, ce, cfg))
    graph, cand_node = step(agent_state.graph, pose[:, :2], here_emb, cand_world, inputs.cand_mask, cand_emb)
    scores = planner_scores(params["planner"], inputs, graph, cand_node, pose, text.feats, text.mask, cfg, key=k_pl,
                            train=train, text_attn=text_attn)
    og = _og(params, inputs, text, cfg, k_og, train) if with_og else jnp.zeros(feats.obj.shape[:2])
    b, n = pose.shape[0], graph.valid.shape[-1]
    out = StepOutput(features=feats, scores=scores, cand_world=cand_world, cand_mask=inputs.cand_mask,
                     cand_node=cand_node, cur_node=graph.cur, og_logits=og,
                     obj_world=to_world_frame(feats.obj_boxes[..., :2], pose),
                     node=jnp.full((b,), -1, jnp.int32), stop=jnp.zeros((b,), bool), target_pos=pose[:, :2],
                     path=jnp.full((b, n - 1), -1, jnp.int32), path_len=jnp.zeros((b,), jnp.int32))
    return AgentState(graph=graph), out


def act(agent_state: AgentState, out: StepOutput, node: jax.Array) -> tuple[AgentState, StepOutput]:
    """Step 3: send the agent to `node` (B,) (0 = STOP): target position, hop list, and commit it to the graph.
    The caller is responsible for `node` being allowed (out.scores.allowed) when it is not the planner's choice."""
    g = agent_state.graph
    node = jnp.asarray(node, jnp.int32)
    stop = node == STOP
    pos = jnp.take_along_axis(g.pos, jnp.maximum(node, 0)[:, None, None], 1)[:, 0]
    cur_pos = jnp.take_along_axis(g.pos, g.cur[:, None, None], 1)[:, 0]
    path, path_len = jax.vmap(shortest_path)(g, node)
    g = jax.vmap(commit)(g, node)
    out = out._replace(node=node, stop=stop, target_pos=jnp.where(stop[:, None], cur_pos, pos), path=path,
                       path_len=path_len)
    return AgentState(graph=g), out


def agent_step(params: Params, agent_state: AgentState, obs: Observation, text: Instruction, cfg: ModelConfig,
               key=None, *, sample: bool = False, train: bool = False,
               text_attn: bool = False) -> tuple[AgentState, StepOutput]:
    """One planning step: perceive, plan, choose (argmax of s_final, or a softmax sample when `sample`), act.

    params: `init`; agent_state: `init_agent_state` or the previous step's; obs: `Observation` with its pose;
    text: `encode_instruction`; key: needed when sample or (train and dropout > 0); text_attn: also return the
    planner's attention over the instruction tokens (`plan`; the row of the chosen node is
    out.scores.text_attn[b, out.node[b]])."""
    _check_obs(obs, text, agent_state)
    k_pp, k_pl, k_act = split_key(key, 3)
    feats = perceive(params, obs, cfg, key=k_pp, train=train)
    state, out = plan(params, agent_state, feats, obs.pose, text, cfg, key=k_pl, train=train, text_attn=text_attn)
    return act(state, out, select_action(out.scores.s_final, k_act, sample))
