"""Atomic single-file checkpoints (p3nav_jax.checkpoint)."""
from __future__ import annotations

import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.configs import get_config, to_dict
from p3nav_jax import checkpoint as ckpt
from p3nav_jax.checkpoint import CheckpointError, latest_checkpoint, load_checkpoint, save_checkpoint
from p3nav_jax.optim import adamw_init


def _params():
    r = np.random.default_rng(0)
    return {
        "encoder": {"l0": {"w": jnp.asarray(r.normal(size=(4, 3)), jnp.float32),
                           "b": jnp.asarray(r.normal(size=3), jnp.float32)}},
        "planner": {"gate": jnp.float32(np.nan),                    # NaN payload must survive too
                    "neg_zero": jnp.asarray([-0.0, 0.0], jnp.float32),
                    "table": jnp.asarray(r.normal(size=(5, 2)), jnp.bfloat16),
                    "ids": jnp.arange(6, dtype=jnp.int32).reshape(2, 3),
                    "mask": jnp.asarray([True, False, True]),
                    "empty": jnp.zeros((0, 3), jnp.float32)},
        "layers": [{"w": jnp.ones((2, 2), jnp.float32)}, {"w": jnp.full((2, 2), 2.0, jnp.float32)}],
    }


def _state(params):
    state = adamw_init({k: v for k, v in params.items() if k != "planner"})
    state = jax.tree.map(lambda x: np.asarray(x) + np.float32(0.5), state)
    return {**state, "step": np.int32(17)}


def _assert_trees_bit_equal(a, b):
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        assert x.tobytes() == y.tobytes()


def test_round_trip_bit_exact(tmp_path):
    params, config = _params(), to_dict(get_config("tiny"))
    state = _state(params)
    extra = {"key_legacy": jax.random.PRNGKey(3), "key_typed": jax.random.split(jax.random.key(4), 3),
             "epoch": 2, "note": "hello", "loss": 0.25, "done": False, "nothing": None, "pair": (1, 2)}
    path = save_checkpoint(tmp_path, 17, params, state, config, extra=extra)
    assert Path(path).name == "ckpt_00000017.safetensors" and latest_checkpoint(tmp_path) == path
    out = load_checkpoint(path, expected_config=config)
    assert out["step"] == 17 and out["config"] == config and out["path"] == path
    _assert_trees_bit_equal(out["params"], params)
    _assert_trees_bit_equal(out["opt_state"], state)
    assert out["params"]["planner"]["table"].dtype == jnp.bfloat16
    assert out["extra"]["key_legacy"].dtype == np.uint32
    typed = out["extra"]["key_typed"]
    assert jax.dtypes.issubdtype(typed.dtype, jax.dtypes.prng_key) and typed.shape == (3,)
    assert np.array_equal(jax.random.key_data(typed), jax.random.key_data(extra["key_typed"]))
    assert np.array_equal(jax.random.uniform(typed[1], (4,)), jax.random.uniform(extra["key_typed"][1], (4,)))
    assert {k: out["extra"][k] for k in ("epoch", "note", "loss", "done", "nothing", "pair")} == \
        {"epoch": 2, "note": "hello", "loss": 0.25, "done": False, "nothing": None, "pair": (1, 2)}
    assert isinstance(out["params"]["layers"], list)
    # a directory argument loads the latest checkpoint in it
    assert load_checkpoint(tmp_path)["step"] == 17


def test_keep_last_n(tmp_path):
    params = {"w": jnp.ones((2, 2))}
    for step in (5, 10, 15, 20, 25):
        save_checkpoint(tmp_path, step, params, None, {"model": {}}, keep=3)
    assert [s for s, _ in ckpt.list_checkpoints(tmp_path)] == [15, 20, 25]
    # resuming from an older step never deletes the checkpoint just written
    save_checkpoint(tmp_path, 7, params, None, {"model": {}}, keep=2)
    assert [s for s, _ in ckpt.list_checkpoints(tmp_path)] == [7, 25]
    assert Path(latest_checkpoint(tmp_path)).name == "ckpt_00000025.safetensors"
    save_checkpoint(tmp_path, 30, params, None, {}, keep=None)
    assert len(ckpt.list_checkpoints(tmp_path)) == 3
    with pytest.raises(ValueError, match="keep"):
        save_checkpoint(tmp_path, 31, params, None, {}, keep=0)
    assert latest_checkpoint(tmp_path / "missing") is None


def test_interrupted_write_leaves_previous_checkpoint(tmp_path, monkeypatch):
    params = {"w": jnp.arange(4.0)}
    good = save_checkpoint(tmp_path, 1, params, None, {"model": {"d": 1}})

    seen = {}

    def crash(src, dst):
        seen["tmp"] = src
        assert os.path.getsize(src) > 0           # the temporary file was fully written
        raise KeyboardInterrupt("killed before rename")

    monkeypatch.setattr(ckpt.os, "replace", crash)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(tmp_path, 2, {"w": jnp.zeros(4)}, None, {"model": {"d": 1}})
    monkeypatch.undo()
    assert Path(seen["tmp"]).parent == tmp_path and not Path(seen["tmp"]).exists()  # cleaned up
    assert not (tmp_path / "ckpt_00000002.safetensors").exists()

    # a hard kill leaves the temporary file behind: it is ignored
    Path(seen["tmp"]).write_bytes(b"PK\x03\x04 partial")
    assert latest_checkpoint(tmp_path) == good
    out = load_checkpoint(latest_checkpoint(tmp_path))
    assert out["step"] == 1 and np.array_equal(out["params"]["w"], np.arange(4.0, dtype=np.float32))


def test_config_mismatch_names_fields(tmp_path):
    cfg = to_dict(get_config("tiny"))
    path = save_checkpoint(tmp_path, 3, {"w": jnp.ones(2)}, None, cfg)
    other = to_dict(get_config("tiny", ["model.d_model=64", "model.n_heads=2", "optim.lr=1e-5"]))
    with pytest.raises(CheckpointError) as e:
        load_checkpoint(path, expected_config=other)
    msg = str(e.value)
    assert "model.d_model" in msg and "checkpoint=32" in msg and "expected=64" in msg
    assert "model.n_heads" in msg and "2 field(s)" in msg and "optim.lr" not in msg  # training-only: ignored
    assert isinstance(e.value, ValueError)
    # stricter comparison on request, whole config with compare=None; dataclass configs accepted
    with pytest.raises(CheckpointError, match="optim.lr"):
        load_checkpoint(path, expected_config=get_config("tiny", ["optim.lr=1e-5"]), compare=None)
    assert load_checkpoint(path, expected_config=get_config("tiny", ["optim.lr=1e-5"]))["step"] == 3
    # a field missing on one side counts as a difference
    missing = to_dict(get_config("tiny"))
    del missing["model"]["bev_cell"]
    with pytest.raises(CheckpointError, match="model.bev_cell"):
        load_checkpoint(path, expected_config=missing)


def test_truncated_or_corrupt_file_gives_clear_error(tmp_path):
    path = Path(save_checkpoint(tmp_path / "a", 4, _params(), None, {"model": {}}))
    data = path.read_bytes()
    cases = {"truncated": data[: len(data) // 2], "empty": b"",
             "flipped": data[:200] + bytes([data[200] ^ 0xFF]) + data[201:], "foreign": b"not a checkpoint" * 10,
             "flipped_tensor": data[:-5] + bytes([data[-5] ^ 0x01]) + data[-4:],
             "flipped_metadata": data.replace(b'"model', b'"mode1', 1)}
    assert cases["flipped_metadata"] != data
    for name, blob in cases.items():
        bad = tmp_path / f"ckpt_{len(name):08d}.safetensors"
        bad.write_bytes(blob)
        with pytest.raises(CheckpointError, match=str(bad.name)):
            load_checkpoint(bad)
    other = tmp_path / "b" / "ckpt_00000001.npz"
    other.parent.mkdir()
    np.savez(other, x=np.ones(3))                              # a valid npz that is not a checkpoint
    with pytest.raises(CheckpointError, match="ckpt_00000001"):
        load_checkpoint(other)
    with pytest.raises(FileNotFoundError, match="nothing_here"):
        load_checkpoint(tmp_path / "nothing_here.npz")


def test_unsupported_leaves_are_rejected(tmp_path):
    with pytest.raises(ValueError, match="planner.f"):
        save_checkpoint(tmp_path, 0, {"planner": {"f": object()}}, None, {})
    with pytest.raises(ValueError, match="string"):
        save_checkpoint(tmp_path, 0, {1: jnp.ones(2)}, None, {})
    assert latest_checkpoint(tmp_path) is None and not any(tmp_path.iterdir())


def test_portable_safetensors_with_dotted_names(tmp_path):
    """Any safetensors reader opens a checkpoint: tensors under dotted names, JSON metadata beside them."""
    from safetensors import safe_open
    from safetensors.numpy import load_file
    params = {"encoder": {"l0": {"w": np.arange(6, dtype=np.float32).reshape(2, 3)}},
              "layers": [{"b": np.ones(2, np.int32)}]}
    path = save_checkpoint(tmp_path, 5, params, {"mu": {"encoder": {"l0": {"w": np.zeros((2, 3), np.float32)}}}},
                           {"model": {"d_model": 8}}, extra={"key": jax.random.key(1), "phase": "pretrain"})
    tensors = load_file(path)
    assert set(tensors) == {"params.encoder.l0.w", "params.layers.0.b", "opt_state.mu.encoder.l0.w", "extra.key"}
    assert np.array_equal(tensors["params.encoder.l0.w"], params["encoder"]["l0"]["w"])
    with safe_open(path, framework="numpy") as f:
        meta = f.metadata()
    assert meta["format"] == ckpt.FORMAT and meta["step"] == "5"
    assert json.loads(meta["config"]) == {"model": {"d_model": 8}}
    with pytest.raises(ValueError, match="without '.'"):
        save_checkpoint(tmp_path, 6, {"a.b": np.ones(1)}, None, {})


def _legacy_npz(path, step, w):
    """A version-1 checkpoint as the earlier writer made it: raw bits per leaf, JSON meta in __meta__."""
    meta = {"format": ckpt.FORMAT, "version": 1, "step": step, "config": {"model": {}},
            "trees": {"params": {"dict": {"w": {"path": ["w"], "array": "a0", "dtype": "float32",
                                                  "shape": list(w.shape)}}},
                      "opt_state": {"value": None}, "extra": {"value": None}}}
    np.savez(path, a0=w.view(np.uint32), __meta__=np.frombuffer(json.dumps(meta).encode(), np.uint8))


def test_old_npz_checkpoints_still_read(tmp_path):
    w = np.array([1.5, -2.0, np.nan], np.float32)
    _legacy_npz(tmp_path / "ckpt_00000003.npz", 3, w)
    out = load_checkpoint(tmp_path)
    assert out["step"] == 3 and out["params"]["w"].tobytes() == w.tobytes()
    # a newer safetensors checkpoint beside it is the latest; the same step in both formats: safetensors
    save_checkpoint(tmp_path, 3, {"w": np.zeros(3, np.float32)}, None, {"model": {}}, keep=None)
    assert [p for _, p in ckpt.list_checkpoints(tmp_path)] == [str(tmp_path / "ckpt_00000003.safetensors")]


def test_corrupt_latest_falls_back_to_newest_intact(tmp_path):
    for step in (1, 2, 3):
        save_checkpoint(tmp_path, step, {"w": np.full(2, step, np.float32)}, None, {"model": {}}, keep=None)
    last = tmp_path / "ckpt_00000003.safetensors"
    last.write_bytes(last.read_bytes()[:-3])
    warnings = []
    assert ckpt.latest_intact_checkpoint(tmp_path, warnings.append) == str(tmp_path / "ckpt_00000002.safetensors")
    assert len(warnings) == 1 and "ckpt_00000003" in warnings[0]
    for p in tmp_path.iterdir():
        p.write_bytes(b"junk")
    assert ckpt.latest_intact_checkpoint(tmp_path, warnings.append) is None
