"""Atomic, single-file, portable checkpoints of parameter and optimiser pytrees.

One checkpoint is one file `ckpt_{step:08d}.safetensors` in the safetensors format (an 8-byte header length,
a JSON header, the raw tensor bytes), so any safetensors reader opens it without this package:
- every array leaf is one tensor named by its dotted key path under its tree: `params.encoder.l0.w`,
  `opt_state.mu.planner.gate`, `extra.key` (list / tuple items by their index), dtype and shape as stored;
- the header's `__metadata__` (string -> string) holds `format`, `version`, `step`, `config` (JSON), `trees`
  (JSON skeletons of 'params', 'opt_state' and 'extra': nested dicts / lists / tuples whose leaves are tensor
  names, with the PRNG implementation of typed keys, or plain JSON values) and `sha256` of the tensor bytes.
Typed PRNG keys (`jax.random.key`) are stored as their key data and re-wrapped on load; legacy uint32 keys
are ordinary arrays. The checksum catches corrupted bytes (safetensors itself has none), so a damaged file
fails loudly; `latest_intact_checkpoint` then falls back to the newest intact one with a warning.

Checkpoints of the previous format (`ckpt_*.npz`, raw bits in an uncompressed NumPy zip, version 1) are still
read; new ones are always safetensors.

Writes are atomic: the file goes to a hidden temporary file in the same directory, is flushed and fsynced,
renamed over the final name with `os.replace`, and the directory is fsynced. A crash at any point leaves
either the old set of checkpoints or the old set plus the complete new one; `latest_checkpoint` only
considers final names, never temporary files.

Host-side I/O only (not jittable). Loaded leaves are NumPy arrays (typed PRNG keys: JAX key arrays);
`jax.jit` or `jax.device_put` moves them to the device.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
import struct
import tempfile
import warnings
import zipfile
from pathlib import Path
from typing import Any, Iterable

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["CheckpointError", "save_checkpoint", "latest_checkpoint", "list_checkpoints", "load_checkpoint",
           "config_differences", "latest_intact_checkpoint", "intact_checkpoint_path", "read_config"]

FORMAT = "p3nav-jax-checkpoint"
VERSION = 2                     # safetensors; version 1 is the .npz format (read only)
_NPZ_VERSION = 1
_FINAL = re.compile(r"ckpt_(\d+)\.(safetensors|npz)")
_TMP_PREFIX = ".tmp-ckpt_"
_TREES = ("params", "opt_state", "extra")


class CheckpointError(ValueError):
    """A checkpoint file that cannot be read (truncated, corrupt, not a checkpoint) or does not match."""


# ----------------------------------------------------------------------------------------------- encoding
def _is_key_array(x) -> bool:
    return isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


# safetensors dtype codes of the dtypes a checkpoint may hold (numpy / ml_dtypes names)
_ST_DTYPES = {"float64": "F64", "float32": "F32", "float16": "F16", "bfloat16": "BF16", "int64": "I64",
              "int32": "I32", "int16": "I16", "int8": "I8", "uint64": "U64", "uint32": "U32", "uint16": "U16",
              "uint8": "U8", "bool": "BOOL", "float8_e4m3fn": "F8_E4M3", "float8_e5m2": "F8_E5M2"}
_NP_DTYPES = {v: k for k, v in _ST_DTYPES.items()}


def _storable(dtype: np.dtype) -> bool:
    """The dtypes safetensors names (plain numeric, bool, bfloat16, float8) whose name maps back to them."""
    if dtype.name not in _ST_DTYPES or dtype.fields is not None:
        return False
    try:
        return jnp.dtype(dtype.name) == dtype
    except TypeError:
        return False


def _encode(tree, tree_name: str, arrays: dict, path: tuple = ()):
    """JSON skeleton of `tree`; array leaves go to `arrays` under their dotted name `tree_name.key.path`."""
    where = ".".join(map(str, path)) or "<root>"
    if isinstance(tree, dict):
        for k in tree:
            if not isinstance(k, str) or "." in k or not k:
                raise ValueError(f"checkpoint: {tree_name} key {k!r} at {where} must be a non-empty string "
                                 f"without '.'")
        return {"dict": {k: _encode(v, tree_name, arrays, path + (k,)) for k, v in tree.items()}}
    if isinstance(tree, (list, tuple)) and not hasattr(tree, "_fields"):
        kind = "list" if isinstance(tree, list) else "tuple"
        return {kind: [_encode(v, tree_name, arrays, path + (i,)) for i, v in enumerate(tree)]}
    if tree is None or isinstance(tree, (bool, int, float, str)):
        return {"value": tree}
    if isinstance(tree, (jax.Array, np.ndarray, np.generic)):
        entry = {}
        if _is_key_array(tree):
            entry["prng_impl"] = str(jax.random.key_impl(tree))
            tree = jax.random.key_data(tree)
        host = np.asarray(jax.device_get(tree))
        if not _storable(host.dtype):
            raise ValueError(f"checkpoint: {tree_name} leaf {where} has unsupported dtype {host.dtype}")
        name = ".".join((tree_name,) + tuple(map(str, path)))
        arrays[name] = host.copy(order="C")        # (not ascontiguousarray: it makes 0-d arrays 1-d)
        entry["tensor"] = name
        return entry
    raise ValueError(f"checkpoint: {tree_name} leaf {where} of type "
                     f"{type(tree).__name__} is not an array, dict, list, tuple, None or JSON scalar")


def _decode(skel, tensor):
    """The tree of a skeleton; tensor(entry) -> the NumPy array of an array leaf's entry."""
    if "dict" in skel:
        return {k: _decode(v, tensor) for k, v in skel["dict"].items()}
    if "list" in skel:
        return [_decode(v, tensor) for v in skel["list"]]
    if "tuple" in skel:
        return tuple(_decode(v, tensor) for v in skel["tuple"])
    if "value" in skel:
        return skel["value"]
    value = tensor(skel)
    if "prng_impl" in skel:
        return jax.random.wrap_key_data(value, impl=skel["prng_impl"])
    return value


def _plain_config(config) -> Any:
    """A config dataclass or nested dict as JSON-normalised plain data (tuples become lists)."""
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        config = dataclasses.asdict(config)
    return json.loads(json.dumps(config))


# ----------------------------------------------------------------------------------------------- files
def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # platforms without directory fds: the rename is still atomic
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def list_checkpoints(directory) -> list[tuple[int, str]]:
    """[(step, path)] of complete checkpoints in `directory`, ascending by step; temporary files ignored."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    by_step: dict[int, tuple[bool, str]] = {}
    for entry in directory.iterdir():
        m = _FINAL.fullmatch(entry.name)
        if m and entry.is_file():
            new = (m.group(2) == "safetensors", str(entry))     # a step in both formats: the safetensors one
            by_step[int(m.group(1))] = max(by_step.get(int(m.group(1)), new), new)
    return [(step, path) for step, (_, path) in sorted(by_step.items())]


def latest_checkpoint(directory) -> str | None:
    """Path of the highest-step complete checkpoint in `directory`, or None (also for a missing directory)."""
    found = list_checkpoints(directory)
    return found[-1][1] if found else None


def save_checkpoint(directory, step: int, params, opt_state, config_dict, *, keep: int | None = 3,
                    extra=None) -> str:
    """Write `ckpt_{step:08d}.safetensors` atomically into `directory` and return its path.

    params, opt_state, extra: pytrees of nested dicts (string keys without '.'), lists, tuples and array /
    JSON-scalar leaves (`extra` e.g. data-loader position or a PRNG key). config_dict: nested dict (or config
    dataclass), stored as JSON. keep: complete checkpoints retained afterwards (highest steps win; the
    one just written is never deleted); None keeps all."""
    from safetensors.numpy import save as st_save
    if keep is not None and keep < 1:
        raise ValueError(f"save_checkpoint: keep must be >= 1 or None, got {keep}")
    step = int(step)
    if step < 0:
        raise ValueError(f"save_checkpoint: step must be >= 0, got {step}")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)

    arrays: dict[str, np.ndarray] = {}
    trees = {name: _encode(tree, name, arrays) for name, tree in zip(_TREES, (params, opt_state, extra))}
    meta = {"format": FORMAT, "version": str(VERSION), "step": str(step),
            "config": json.dumps(_plain_config(config_dict)), "trees": json.dumps(trees)}
    meta["sha256"] = _digest(arrays, meta)
    blob = st_save(arrays, metadata=meta)

    final = directory / f"ckpt_{step:08d}.safetensors"
    fd, tmp = tempfile.mkstemp(prefix=_TMP_PREFIX + f"{step:08d}.", suffix=".safetensors.partial", dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; checkpoints are meant to be shared
        os.replace(tmp, final)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    _fsync_dir(directory)

    if keep is not None:
        stale = [p for _, p in list_checkpoints(directory) if p != str(final)]
        for path in stale[:max(len(stale) - (keep - 1), 0)]:
            os.unlink(path)
    return str(final)


# ----------------------------------------------------------------------------------------------- loading
def _flatten_config(d, prefix: str = "") -> dict[str, Any]:
    if not isinstance(d, dict):
        return {prefix: d}
    out = {}
    for k, v in d.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if isinstance(v, dict) and v:
            out.update(_flatten_config(v, key))
        else:
            out[key] = v
    return out


_MISSING = "<missing>"


def config_differences(stored, expected, compare: Iterable[str] | None = ("model",)) -> list[str]:
    """['model.d_model: checkpoint=32, expected=64', ...] for every differing dotted field under the
    `compare` prefixes (None: the whole config). A field present on one side only counts as differing."""
    a, b = _flatten_config(_plain_config(stored)), _flatten_config(_plain_config(expected))
    prefixes = None if compare is None else [compare] if isinstance(compare, str) else list(compare)

    def selected(key):
        return prefixes is None or any(key == p or key.startswith(p + ".") for p in prefixes)

    diffs = []
    for key in sorted(set(a) | set(b)):
        if not selected(key):
            continue
        va, vb = a.get(key, _MISSING), b.get(key, _MISSING)
        if va != vb:
            diffs.append(f"{key}: checkpoint={va!r}, expected={vb!r}")
    return diffs


def load_checkpoint(path, expected_config=None, *, compare: Iterable[str] | None = ("model",)) -> dict:
    """Read a checkpoint file (or the latest one in a directory) ->
    {'step', 'params', 'opt_state', 'config', 'extra', 'path'}.

    expected_config: nested dict or config dataclass. When given, the stored config is compared on the
    dotted prefixes in `compare`, by default only the 'model' section: the parameter shapes are a function
    of the model config alone, while optimiser settings legitimately change between pre-training and
    fine-tuning and environment settings between training and evaluation. Pass e.g.
    compare=('model', 'env.render') to be stricter, or None for the whole config. Any difference raises a
    CheckpointError (a ValueError) naming every differing field with both values.
    A truncated, corrupt or foreign file raises CheckpointError naming the file."""
    path = Path(path)
    if path.is_dir():
        latest = latest_checkpoint(path)
        if latest is None:
            raise FileNotFoundError(f"no checkpoint (ckpt_<step>.safetensors) in directory {str(path)!r}")
        path = Path(latest)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint file {str(path)!r} does not exist")
    try:
        meta, trees = _read_npz(path) if path.suffix == ".npz" else _read_safetensors(path)
    except CheckpointError as e:
        raise CheckpointError(f"checkpoint {str(path)!r}: {e}") from None
    except (zipfile.BadZipFile, OSError, EOFError, KeyError, ValueError, TypeError, UnicodeDecodeError,
            struct.error) as e:
        raise CheckpointError(f"checkpoint {str(path)!r} is truncated or corrupt ({type(e).__name__}: {e})") from e

    if expected_config is not None:
        diffs = config_differences(meta["config"], expected_config, compare)
        if diffs:
            raise CheckpointError(f"checkpoint {str(path)!r} was written with a different config "
                                  f"({len(diffs)} field(s) differ):\n  " + "\n  ".join(diffs))
    return {"step": int(meta["step"]), "params": trees["params"], "opt_state": trees["opt_state"],
            "config": meta["config"], "extra": trees["extra"], "path": str(path)}


def _digest(arrays: dict, meta: dict) -> str:
    """sha256 over the metadata fields (but the digest) and the tensors in name order (name, dtype, shape and
    bytes of each)."""
    h = hashlib.sha256(json.dumps({k: v for k, v in meta.items() if k != "sha256"}, sort_keys=True).encode())
    for name in sorted(arrays):
        a = arrays[name]
        h.update(f"{name}|{a.dtype.name}|{list(a.shape)}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _read_safetensors(path: Path) -> tuple[dict, dict]:
    """(meta with config decoded, trees) of a safetensors checkpoint; the header is parsed here (the
    safetensors package's NumPy reader has no bfloat16), every tensor checked against the header and the
    checksum."""
    data = path.read_bytes()
    if len(data) < 8:
        raise CheckpointError(f"truncated ({len(data)} bytes)")
    n = struct.unpack("<Q", data[:8])[0]
    if n > len(data) - 8:
        raise CheckpointError(f"truncated (header of {n} bytes, file of {len(data)})")
    header = json.loads(data[8:8 + n].decode("utf-8"))
    meta = header.pop("__metadata__", None) or {}
    if meta.get("format") != FORMAT:
        raise CheckpointError(f"not a {FORMAT} file (format={meta.get('format')!r})")
    if meta.get("version") != str(VERSION):
        raise CheckpointError(f"unsupported checkpoint version {meta.get('version')!r} (reader: {VERSION})")
    body = memoryview(data)[8 + n:]
    arrays = {}
    for name, info in header.items():
        dtype = jnp.dtype(_NP_DTYPES[info["dtype"]])
        lo, hi = info["data_offsets"]
        count = int(np.prod(info["shape"], dtype=np.int64))
        if not 0 <= lo <= hi <= len(body) or hi - lo != count * dtype.itemsize:
            raise CheckpointError(f"tensor {name!r}: data offsets {lo}..{hi} do not fit the file")
        arrays[name] = np.frombuffer(body[lo:hi], dtype=dtype, count=count).reshape(info["shape"]).copy()
    if _digest(arrays, meta) != meta.get("sha256"):
        raise CheckpointError("checksum mismatch: the file is corrupt")
    skeletons = json.loads(meta["trees"])

    def tensor(entry):
        if entry["tensor"] not in arrays:
            raise CheckpointError(f"tensor {entry['tensor']!r} named in the metadata is missing")
        return arrays[entry["tensor"]]
    trees = {name: _decode(skeletons[name], tensor) for name in _TREES}
    return {**meta, "config": json.loads(meta["config"])}, trees


def _read_npz(path: Path) -> tuple[dict, dict]:
    """(meta, trees) of a checkpoint in the version-1 .npz format (raw bits per leaf, zip CRCs)."""
    with np.load(path, allow_pickle=False) as archive:
        meta = json.loads(bytes(archive["__meta__"]).decode("utf-8"))
        if meta.get("format") != FORMAT:
            raise CheckpointError(f"not a {FORMAT} file (format={meta.get('format')!r})")
        if meta.get("version") != _NPZ_VERSION:
            raise CheckpointError(f"unsupported .npz checkpoint version {meta.get('version')!r} "
                                  f"(reader: {_NPZ_VERSION})")

        def tensor(entry):
            return archive[entry["array"]].view(jnp.dtype(entry["dtype"])).reshape(entry["shape"])
        trees = {name: _decode(meta["trees"][name], tensor) for name in _TREES}
    return meta, trees


def read_config(path) -> tuple[int, dict]:
    """(step, config dict) of a checkpoint from its metadata alone (the tensors are not read)."""
    path = Path(path)
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as archive:
                meta = json.loads(bytes(archive["__meta__"]).decode("utf-8"))
            return int(meta["step"]), meta["config"]
        with open(path, "rb") as f:
            n = struct.unpack("<Q", f.read(8))[0]
            meta = json.loads(f.read(n).decode("utf-8")).get("__metadata__") or {}
        return int(meta["step"]), json.loads(meta["config"])
    except (zipfile.BadZipFile, OSError, EOFError, KeyError, ValueError, TypeError, UnicodeDecodeError,
            struct.error) as e:
        raise CheckpointError(f"checkpoint {str(path)!r} is truncated or corrupt ({type(e).__name__}: {e})") from e


def intact_checkpoint_path(path, field: str, warn=None) -> str:
    """A checkpoint argument resolved to a file: `path` itself unless it is a folder, then the folder's newest
    intact checkpoint (`latest_intact_checkpoint`, warn as there); FileNotFoundError naming `field` (e.g.
    '--checkpoint DIR') when the folder holds none."""
    if not Path(path).is_dir():
        return str(path)
    found = latest_intact_checkpoint(path, warn=warn)
    if found is None:
        raise FileNotFoundError(f"{field}: no intact checkpoint (ckpt_<step>.safetensors) in this folder")
    return found


def latest_intact_checkpoint(directory, warn=None) -> str | None:
    """Path of the newest checkpoint in `directory` that reads back intact, or None when none does. Each
    newer one that is corrupt is reported through warn(message) (default: warnings.warn) and skipped, so a
    file damaged by a crash or a full disk does not block resuming from the one before it."""
    warn = warn or (lambda msg: warnings.warn(msg, stacklevel=2))
    for _, path in reversed(list_checkpoints(directory)):
        try:
            load_checkpoint(path)
        except CheckpointError as e:
            warn(f"warning: skipping a damaged checkpoint: {e}")
            continue
        return path
    return None
