"""p3nav_jax.text: the BERT / all-MiniLM-L6-v2 instruction encoder, its tokenizer helpers and MLM pieces.

References: an independent float64 NumPy BERT forward written here over the raw HF state dict (its own key
names and torch (out, in) layouts), the torch model's published numbers, and exact counting arguments.
"""
import json
import math
import shutil
import unicodedata

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from safetensors.numpy import load_file
from scipy.special import erf

from p3nav_jax import text

L = 16                       # every real-model batch is (3, L) so one compiled program serves all tests
NAV = ["Walk past the sofa, then turn left.",
       "Exit the   bedroom and wait near the CAFÉ table.",
       "Go up the stairs and stop at the second door on the right."]


@pytest.fixture(scope="module")
def pretrained():
    return text.load_pretrained()


@pytest.fixture(scope="module")
def fns():
    return jax.jit(text.encode), jax.jit(text.sentence_embedding)


def _batch(tok, sentences, max_len=L):
    return text.tokenize(tok, sentences, max_len=max_len)


# ------------------------------------------------------------------------------------------ tokenizer
def _normalise(s: str) -> str:
    """BERT-uncased normalisation: lower case, accents stripped (NFD, drop combining marks), single spaces."""
    s = "".join(c for c in unicodedata.normalize("NFD", s.lower()) if unicodedata.category(c) != "Mn")
    return " ".join(s.split())


def test_tokenizer_round_trip_and_layout(pretrained):
    _, tok = pretrained
    ids, mask = text.tokenize(tok, NAV)
    sp = text.special_token_ids(tok)
    assert ids.dtype == np.int32 and mask.dtype == np.int32 and ids.shape == mask.shape
    lengths = mask.sum(1)
    assert ids.shape[1] == lengths.max()                      # padded to the longest
    for i, s in enumerate(NAV):
        n = lengths[i]
        assert mask[i, :n].all() and not mask[i, n:].any()
        assert ids[i, 0] == sp["[CLS]"] and ids[i, n - 1] == sp["[SEP]"]
        assert (ids[i, n:] == sp["[PAD]"]).all() and sp["[PAD]"] == 0
        assert tok.decode(ids[i, :n].tolist()) == _normalise(s)
        assert sp["[CLS]"] not in ids[i, 1:] and sp["[SEP]"] not in ids[i, : n - 1]


def test_tokenize_max_len_truncates_keeping_sep(pretrained):
    _, tok = pretrained
    full, full_mask = text.tokenize(tok, NAV)
    ids, mask = text.tokenize(tok, NAV + ["stop."], max_len=7)
    assert ids.shape == (4, 7)
    sep = tok.token_to_id("[SEP]")
    for i in range(3):                                        # all longer than 7: first 5 pieces + [SEP]
        np.testing.assert_array_equal(ids[i, :6], full[i, :6])
        assert ids[i, 6] == sep and mask[i].all()
    np.testing.assert_array_equal(mask[3], [1, 1, 1, 1, 0, 0, 0])   # [CLS] stop . [SEP] + padding
    with pytest.raises(ValueError, match="max_len"):
        text.tokenize(tok, NAV, max_len=1)
    with pytest.raises(ValueError, match="sentences"):
        text.tokenize(tok, "a single string")


# ------------------------------------------------------------------------------------ float64 reference
def _np_layer_norm(x, w, b, eps=1e-12):
    mu = x.mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(((x - mu) ** 2).mean(-1, keepdims=True) + eps) * w + b


def _np_bert(sd, ids, mask, n_heads=12, n_layers=6):
    """Float64 BertModel forward over the HF state dict (torch Linear: y = x W^T + b)."""
    g = lambda k: sd[k].astype(np.float64)
    lin = lambda x, name: x @ g(name + ".weight").T + g(name + ".bias")
    n, l = ids.shape
    x = g("embeddings.word_embeddings.weight")[ids] + g("embeddings.position_embeddings.weight")[:l] \
        + g("embeddings.token_type_embeddings.weight")[0]
    x = _np_layer_norm(x, g("embeddings.LayerNorm.weight"), g("embeddings.LayerNorm.bias"))
    d = x.shape[-1]
    dh = d // n_heads
    ext = (1.0 - mask[:, None, None, :]) * np.finfo(np.float64).min     # HF's extended attention mask
    for i in range(n_layers):
        p = f"encoder.layer.{i}."
        heads = lambda t: t.reshape(n, l, n_heads, dh).transpose(0, 2, 1, 3)
        q, k, v = (heads(lin(x, p + "attention.self." + t)) for t in ("query", "key", "value"))
        s = q @ k.transpose(0, 1, 3, 2) / math.sqrt(dh) + ext
        s = np.exp(s - s.max(-1, keepdims=True))
        ctx = (s / s.sum(-1, keepdims=True)) @ v
        ctx = ctx.transpose(0, 2, 1, 3).reshape(n, l, d)
        x = _np_layer_norm(x + lin(ctx, p + "attention.output.dense"),
                           g(p + "attention.output.LayerNorm.weight"), g(p + "attention.output.LayerNorm.bias"))
        h = lin(x, p + "intermediate.dense")
        h = 0.5 * h * (1.0 + erf(h / math.sqrt(2.0)))
        x = _np_layer_norm(x + lin(h, p + "output.dense"),
                           g(p + "output.LayerNorm.weight"), g(p + "output.LayerNorm.bias"))
    return x


def test_matches_float64_numpy_reference(pretrained, fns):
    params, tok = pretrained
    enc, emb = fns
    sentences = ["turn left at the kitchen", "walk straight past the long wooden dining table", "stop"]
    ids, mask = _batch(tok, sentences)
    sd = load_file(str(text.model_dir() / "model.safetensors"))
    ref = _np_bert(sd, ids, mask.astype(np.float64))
    hidden = np.asarray(enc(params, ids, mask))
    real = mask.astype(bool)
    np.testing.assert_allclose(hidden[real], ref[real], atol=1e-4, rtol=0)
    m = mask[..., None].astype(np.float64)
    pooled = (ref * m).sum(1) / m.sum(1)
    np.testing.assert_allclose(np.asarray(emb(params, ids, mask)),
                               pooled / np.linalg.norm(pooled, axis=-1, keepdims=True), atol=1e-5, rtol=0)


def test_matches_published_torch_mean_pooling(pretrained, fns):
    """Mean-pooled, unnormalised last hidden state of 'Each sentence is converted', batched with 'This is an
    example sentence', as printed from the torch/transformers model in ToluClassics/mlx-transformers issue #23
    (its first three components are all the thread shows in full)."""
    params, tok = pretrained
    enc, _ = fns
    ids, mask = _batch(tok, ["This is an example sentence", "Each sentence is converted", "filler"])
    pooled = np.asarray(text.mean_pool(enc(params, ids, mask), mask))
    np.testing.assert_allclose(pooled[1, :3], [5.41010201e-01, 6.43181562e-01, 3.37639935e-02], rtol=2e-5, atol=1e-6)


def test_padding_invariance_unit_norm_and_semantics(pretrained, fns):
    params, tok = pretrained
    _, emb = fns
    short = "go to the kitchen"
    alone = np.asarray(jax.jit(text.sentence_embedding)(params, *text.tokenize(tok, [short])))
    ids, mask = _batch(tok, [short, "walk into the kitchen", "the stock market fell"])
    e = np.asarray(emb(params, ids, mask))
    ids2, mask2 = _batch(tok, ["walk out of the bedroom and down the long hallway", short, "stop"])
    assert mask2[0].sum() > mask2[1].sum()                   # the short one really is padded in this batch
    np.testing.assert_allclose(np.asarray(emb(params, ids2, mask2))[1], alone[0], atol=1e-5, rtol=0)
    np.testing.assert_allclose(e[0], alone[0], atol=1e-5, rtol=0)
    np.testing.assert_allclose(np.linalg.norm(e, axis=-1), 1.0, atol=1e-5)
    assert e[0] @ e[1] > e[0] @ e[2] + 0.3


# --------------------------------------------------------------------------------------------- loading
# worst |difference| and least cosine of a copy's sentence embeddings against the original's (the NAV sentences;
# the copy with int8 word embeddings measured 1.0e-3 and 0.99998 on 2026-12-22)
COPY_WORST, COPY_LEAST_COS = 5e-3, 0.9999


@pytest.mark.parametrize("int8", [False, True])
def test_packed_copy_loads_and_embeds_close_to_the_original(pretrained, fns, tmp_path, int8):
    from experiments.pack_text_model import pack
    from safetensors.numpy import load_file as load_st

    params, tok = pretrained
    pkg, err = pack(tmp_path, int8=int8)
    assert 0 < err < 1e-3
    stored = load_st(str(pkg / "model" / "model.safetensors"))
    key = "embeddings.word_embeddings.weight"
    assert (stored[key].dtype == np.int8) == int8 and ((key + text.ROW_SCALE) in stored) == int8
    copy, tok2 = text.load_pretrained(folder=pkg / "model")
    assert jax.tree.structure(copy) == jax.tree.structure(params)
    assert all(a.dtype == b.dtype == jnp.float32 for a, b in zip(jax.tree.leaves(copy), jax.tree.leaves(params)))
    ids, mask = _batch(tok, NAV)
    assert np.array_equal(np.asarray(_batch(tok2, NAV)[0]), np.asarray(ids))
    _, emb = fns
    e, e_copy = np.asarray(emb(params, ids, mask)), np.asarray(emb(copy, ids, mask))
    assert np.max(np.abs(e - e_copy)) < COPY_WORST and np.min(np.sum(e * e_copy, -1)) > COPY_LEAST_COS
    with pytest.raises(FileExistsError):
        pack(tmp_path)


def test_row_quantisation_round_trips_within_half_a_step():
    from experiments.pack_text_model import quantize_rows

    w = np.random.default_rng(0).normal(size=(50, 8)).astype(np.float32) * np.geomspace(1e-3, 10, 50)[:, None]
    w[3] = 0.0                                                        # an all-zero row keeps its zeros
    q, scale = quantize_rows(w)
    bias = w[0].copy()
    back = text.dequantize_rows({"w": q, "w" + text.ROW_SCALE: scale, "b": bias})
    assert set(back) == {"w", "b"} and back["w"].dtype == np.float32 and back["b"] is bias
    step = scale.astype(np.float32)[:, None]
    assert np.all(np.abs(back["w"] - w) <= 0.5 * step + 1e-3 * np.abs(w) + 1e-12)
    assert np.all(back["w"][3] == 0) and np.abs(q).max() == 127


def test_loader_errors_name_the_missing_file_or_key(pretrained, tmp_path):
    src = text.model_dir()
    for f in ("config.json", "tokenizer.json"):
        shutil.copy(src / f, tmp_path / f)
    with pytest.raises(FileNotFoundError, match="model.safetensors"):
        text.load_pretrained(folder=tmp_path)
    sd = load_file(str(src / "model.safetensors"))
    cfg = text.config_from_hf(json.loads((src / "config.json").read_text()))
    assert cfg == text.TextConfig()                                    # MiniLM's sizes are the defaults
    del sd["encoder.layer.3.attention.self.key.bias"]
    with pytest.raises(ValueError, match="encoder.layer.3.attention.self.key.bias"):
        text.params_from_state_dict(sd, cfg)
    with pytest.raises(ValueError, match="hidden_act"):
        text.config_from_hf({**json.loads((src / "config.json").read_text()), "hidden_act": "relu"})
    with pytest.raises(ValueError, match="unknown pretrained"):
        text.load_pretrained("bert-base-uncased")
    params, _ = pretrained
    assert text.config_of(params) == cfg
    shapes = jax.tree_util.tree_map(jnp.shape, params)
    assert shapes == jax.tree_util.tree_map(jnp.shape, jax.eval_shape(lambda k: text.init(k, cfg), jax.random.key(0)))


# ------------------------------------------------------------------------------------------------- MLM
def test_mask_tokens_statistics():
    n, l, vocab, mask_id = 256, 64, 1000, 103
    rng = np.random.default_rng(0)
    ids = rng.integers(104, vocab, (n, l)).astype(np.int32)
    lengths = rng.integers(5, l + 1, n)
    mask = (np.arange(l)[None] < lengths[:, None]).astype(np.int32)
    ids[:, 0] = 101
    ids[np.arange(n), lengths - 1] = 102
    ids[mask == 0] = 0
    masked, labels, lm = jax.jit(text.mask_tokens, static_argnums=(3, 4))(
        jax.random.key(1), ids, mask, (0, 101, 102, 103), vocab)
    masked, labels, lm = map(np.asarray, (masked, labels, lm))
    eligible = (mask == 1) & ~np.isin(ids, [0, 101, 102, 103])
    assert not (lm & ~eligible).any()                       # never on specials or padding
    np.testing.assert_array_equal(masked[~lm], ids[~lm])     # unselected tokens untouched
    np.testing.assert_array_equal(labels[lm], ids[lm])
    assert (labels[~lm] == text.IGNORE_LABEL).all()
    k = eligible.sum()
    sel = lm.sum()

    def close(count, total, p):                              # within 5 binomial standard deviations
        return abs(count - p * total) < 5 * math.sqrt(total * p * (1 - p))

    assert close(sel, k, 0.15)
    to_mask = (masked[lm] == mask_id).sum()
    kept = (masked[lm] == ids[lm]).sum()
    assert close(to_mask, sel, 0.8)
    assert close(kept, sel, 0.1 + 0.1 / vocab)               # 10 % keep, plus random draws that hit the original
    assert close(sel - to_mask - kept, sel, 0.1 - 0.1 * 2 / vocab)   # random draws that changed the token
    replaced = masked[lm & (masked != mask_id) & (masked != ids)]
    assert replaced.min() >= 0 and replaced.max() < vocab
    assert len(np.unique(replaced)) > 0.5 * min(len(replaced), vocab)   # spread over the vocabulary


def test_mlm_head_tied_matches_numpy():
    d, v = 8, 20
    rng = np.random.default_rng(0)
    table = jnp.asarray(rng.normal(size=(v, d)), jnp.float32)
    head = text.mlm_head_init(jax.random.key(0), d, v, tie_to=table)
    assert "decoder" not in head
    head = {**head, "bias": jnp.arange(v, dtype=jnp.float32) * 0.1}
    h = jnp.asarray(rng.normal(size=(2, 3, d)), jnp.float32)
    logits = np.asarray(jax.jit(text.mlm_logits)(head, h, table))
    t = np.asarray(h, np.float64) @ np.asarray(head["transform"]["w"], np.float64)
    t = 0.5 * t * (1 + erf(t / math.sqrt(2)))
    t = _np_layer_norm(t, 1.0, 0.0)
    np.testing.assert_allclose(logits, t @ np.asarray(table, np.float64).T + np.arange(v) * 0.1, atol=1e-4)
    with pytest.raises(ValueError, match="word_embeddings"):
        text.mlm_logits(head, h)
    with pytest.raises(ValueError, match="tie_to"):
        text.mlm_head_init(jax.random.key(0), d, v, tie_to=table.T)
    untied = jax.eval_shape(lambda k: text.mlm_head_init(k, d, v), jax.random.key(0))
    assert untied["decoder"]["w"].shape == (d, v)


# ------------------------------------------------------------------------------------------ tiny random
def test_tiny_random_encoder_shapes_gradients_and_dropout():
    cfg = text.TextConfig(vocab_size=50, hidden=16, n_layers=1, n_heads=4, intermediate=32, max_len=12)
    kp, kh, kd = jax.random.split(jax.random.key(0), 3)
    params = text.init(kp, cfg)
    head = text.mlm_head_init(kh, cfg.hidden, cfg.vocab_size, tie_to=params["embeddings"]["word"]["table"])
    assert text.config_of(params) == cfg
    ids = np.array([[1, 5, 7, 9, 2, 0], [1, 8, 2, 0, 0, 0]], np.int32)
    mask = (ids > 0).astype(np.int32)

    @jax.jit                                    # one program: eager dispatch compiles every op separately
    def forward(p):
        return (text.encode(p, ids, mask), text.sentence_embedding(p, ids, mask),
                text.sentence_embedding(p, ids[1:, :3], mask[1:, :3]),
                text.encode(p, ids, mask, key=kd, dropout_rate=0.0),
                text.encode(p, ids, mask, key=kd, dropout_rate=0.3))

    hidden, emb, alone, no_drop, dropped = map(np.asarray, forward(params))   # numpy: no eager op compiles
    assert hidden.shape == (2, 6, 16) and emb.shape == (2, 16)
    np.testing.assert_allclose(emb[1], alone[0], atol=1e-6)          # padding invariance of the random model
    np.testing.assert_array_equal(no_drop, hidden)                    # dropout only with a positive rate
    assert np.isfinite(dropped).all() and np.abs(dropped - hidden).max() > 1e-3

    def loss(p, hp):
        logits = text.mlm_logits(hp, text.encode(p, ids, mask), p["embeddings"]["word"]["table"])
        nll = -jnp.take_along_axis(jax.nn.log_softmax(logits), ids[..., None], -1)[..., 0]
        return (nll * mask).sum() / mask.sum()

    gp, gh = jax.tree_util.tree_map(np.asarray, jax.jit(jax.grad(loss, argnums=(0, 1)))(params, head))
    assert all(np.isfinite(g).all() for g in jax.tree_util.tree_leaves((gp, gh)))
    assert np.abs(gp["layers"]["l0"]["attn"]["q"]["w"]).sum() > 0 and np.abs(gh["transform"]["w"]).sum() > 0
    assert np.abs(gp["embeddings"]["word"]["table"]).sum() > 0
    with pytest.raises(ValueError, match="positions"):
        text.encode(params, np.ones((1, 13), np.int32), np.ones((1, 13), np.int32))
    with pytest.raises(ValueError, match="divisible"):
        text.TextConfig(hidden=10, n_heads=4)


def test_build_text_encoder_from_tiny_preset():
    from experiments.configs import get_config

    model_cfg = get_config("tiny").model
    params, tok = text.build_text_encoder(jax.random.key(0), model_cfg)
    cfg = text.config_of(params)
    assert cfg.hidden == model_cfg.text_hidden and cfg.n_layers == model_cfg.text_layers
    assert cfg.vocab_size == tok.get_vocab_size() == 30522
    ids, mask = text.tokenize(tok, NAV)
    assert jax.jit(text.sentence_embedding)(params, ids, mask).shape == (3, model_cfg.text_hidden)
