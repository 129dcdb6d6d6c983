"""Pretraining heads and losses (paper Sec. 4.1; HAMT / BEVBert / BSG auxiliary tasks, docs/reference.md):

- MLM: BERT masking of the instruction (`text.mask_tokens`), the text encoder, one post-norm decoder layer whose
  cross-attention reads the step's BEV B (so the masked words can be recovered from what is seen, as the
  cross-modal MLM of HAMT / DUET), then BERT's MLM head tied to the word-embedding table. Cross-entropy over the
  selected tokens.
- SAP (single-step action prediction): cross-entropy of the global (s_gmc over the choosable nodes), local
  (s_local over [STOP, valid candidates]) and fused (s_final) scores against the expert's next node. The local
  label is STOP for STOP, else the first valid candidate localised onto the target node; samples whose target is
  not among the local options (a far frontier) have no local term. Weighted by sap_w_global / local / fused.
- OG (object grounding, SynREVERIE; also RGS at evaluation): one graph layer over the object features O
  (text cross-attention, self-attention, FFN) and an MLP to one logit per object query; cross-entropy against the
  query matched to the target object.
Every cross-entropy is a mean over the samples that have a valid, choosable label (0 when there are none).
"""
from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp

from . import text as text_lib
from .attention import decoder_layer, decoder_layer_init
from .config import ModelConfig
from .layers import Params, init_program, mlp, mlp_init, split_key
from .planner_pfe import graph_layer, graph_layer_init


# ------------------------------------------------------------------------------------------ helpers
def masked_cross_entropy(logits: jax.Array, label: jax.Array, ok: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Mean CE over rows where `ok` and the label's logit is finite. logits (B, K) (-inf = impossible),
    label (B,) int, ok (B,) bool -> (loss, number of rows used)."""
    k = logits.shape[-1]
    lab = jnp.clip(label, 0, k - 1)
    picked = jnp.take_along_axis(logits, lab[:, None], 1)[:, 0]
    use = ok.astype(bool) & (label >= 0) & (label < k) & jnp.isfinite(picked)
    logp = jax.nn.log_softmax(jnp.where(use[:, None], logits, 0.0), -1)
    nll = -jnp.take_along_axis(logp, lab[:, None], 1)[:, 0]
    n = use.sum()
    return jnp.where(use, nll, 0.0).sum() / jnp.maximum(n, 1), n


# ---------------------------------------------------------------------------------------------- MLM
@init_program
def mlm_init(key, cfg: ModelConfig, word_table: jax.Array) -> Params:
    """{'cross': decoder layer (text width, memory d_model), 'head': BERT MLM head tied to `word_table` (V, D)}."""
    kc, kh = jax.random.split(key)
    v, d = word_table.shape
    return {"cross": decoder_layer_init(kc, d, cfg.text_heads, cfg.text_intermediate, d_mem=cfg.d_model),
            "head": text_lib.mlm_head_init(kh, d, v, tie_to=word_table)}


def mlm_logits(text_params: Params, mlm_params: Params, ids: jax.Array, mask: jax.Array, bev: jax.Array,
               cfg: ModelConfig, *, key=None, train: bool = False) -> jax.Array:
    """(masked) ids, mask (B, L), B (B, S*S, C) -> vocabulary logits (B, L, V)."""
    k_enc, k_dec = split_key(key if train else None, 2)
    rate = cfg.dropout if train else 0.0
    hidden = text_lib.encode(text_params, ids, mask, key=k_enc, dropout_rate=rate)
    hidden = decoder_layer(mlm_params["cross"], hidden, bev, cfg.text_heads, self_mask=mask > 0, key=k_dec,
                           dropout=rate, deterministic=not train, ln_eps=text_lib.BERT_LN_EPS)
    return text_lib.mlm_logits(mlm_params["head"], hidden, text_params["embeddings"]["word"]["table"])


def mlm_loss(text_params: Params, mlm_params: Params, ids: jax.Array, mask: jax.Array, bev: jax.Array, key,
             cfg: ModelConfig, *, special_ids: Sequence[int], mask_id: int = 103, train: bool = False) -> jax.Array:
    """Mask tokens (BERT 80/10/10 with probability cfg.mlm_prob), predict them; mean CE over masked tokens."""
    k_mask, k_drop = jax.random.split(key)
    vocab = text_params["embeddings"]["word"]["table"].shape[0]
    masked, labels, label_mask = text_lib.mask_tokens(k_mask, ids, mask, special_ids, vocab, cfg.mlm_prob, mask_id)
    logits = mlm_logits(text_params, mlm_params, masked, mask, bev, cfg, key=k_drop, train=train)
    logp = jax.nn.log_softmax(logits, -1)
    nll = -jnp.take_along_axis(logp, labels[..., None], -1)[..., 0]
    return jnp.where(label_mask, nll, 0.0).sum() / jnp.maximum(label_mask.sum(), 1)


# ---------------------------------------------------------------------------------------------- SAP
def local_label(target_node: jax.Array, cand_node: jax.Array, cand_mask: jax.Array) -> jax.Array:
    """Index into [STOP, candidates] of the expert's target node (B,), -1 when it is not a local option."""
    hit = cand_mask.astype(bool) & (cand_node == target_node[:, None]) & (target_node[:, None] >= 1)
    first = jnp.argmax(hit, -1) + 1
    return jnp.where(target_node == 0, 0, jnp.where(hit.any(-1), first, -1)).astype(jnp.int32)


def sap_loss(scores, cand_node: jax.Array, cand_mask: jax.Array, target_node: jax.Array, valid: jax.Array,
             cfg: ModelConfig) -> dict:
    """scores: `planner.PlannerScores`; target_node (B,) expert's next node (0 = STOP); valid (B,) bool.

    -> {'sap_global', 'sap_local', 'sap_fused', 'sap'} (sap = weighted sum)."""
    valid = valid.astype(bool)
    g = jnp.where(scores.allowed, scores.s_gmc, -jnp.inf)
    out = {"sap_global": masked_cross_entropy(g, target_node, valid)[0],
           "sap_local": masked_cross_entropy(scores.s_local, local_label(target_node, cand_node, cand_mask),
                                             valid)[0],
           "sap_fused": masked_cross_entropy(scores.s_final, target_node, valid)[0]}
    out["sap"] = (cfg.sap_w_global * out["sap_global"] + cfg.sap_w_local * out["sap_local"]
                  + cfg.sap_w_fused * out["sap_fused"])
    return out


# ----------------------------------------------------------------------------------------------- OG
@init_program
def og_init(key, cfg: ModelConfig) -> Params:
    kl, kh = jax.random.split(key)
    return {"layer": graph_layer_init(kl, cfg), "head": mlp_init(kh, (cfg.d_model, cfg.d_model, 1))}


def og_logits(params: Params, obj: jax.Array, text: jax.Array, text_mask: jax.Array, cfg: ModelConfig, *,
              key=None, train: bool = False) -> jax.Array:
    """O (B, N_o, C), T' (B, L, C) + mask -> one logit per object query (B, N_o)."""
    keys = split_key(key if train else None, 5)
    ones = jnp.ones(obj.shape[:2], bool)
    x = graph_layer(params["layer"], obj, ones, None, text, text_mask.astype(bool), cfg, keys, train)
    return mlp(params["head"], x)[..., 0]


def og_loss(logits: jax.Array, target_obj: jax.Array, valid: jax.Array) -> jax.Array:
    """CE of the object logits (B, N_o) against the target query index (B,) (-1 = no target)."""
    return masked_cross_entropy(logits, target_obj, valid)[0]
