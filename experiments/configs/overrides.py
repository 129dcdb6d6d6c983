"""`--set a.b=value` overrides for nested frozen dataclass configs.

Values are parsed to the declared type of the field they replace, so a typo in a key or a value of the
wrong type fails loudly at start-up instead of silently training the wrong model.
"""
from __future__ import annotations

import copy
import dataclasses
import difflib
import types
import typing
from typing import Any


class ConfigError(ValueError):
    """A config key or value that does not fit the config's schema."""


def _field_map(cfg) -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(cfg)}


def valid_keys(cfg, prefix: str = "") -> list[str]:
    """All dotted leaf keys of a nested dataclass config, e.g. ['model.bev_size', 'seed', ...]."""
    keys = []
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            keys += valid_keys(value, prefix + f.name + ".")
        else:
            keys.append(prefix + f.name)
    return keys


def _parse_bool(text: str) -> bool:
    low = text.strip().lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"not a boolean: {text!r}")


def parse_value(text: str, annotation: Any, key: str) -> Any:
    """Parse `text` to `annotation` (int, float, bool, str, Optional[X], tuple[X, ...], Literal[...])."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    try:
        if annotation is bool:
            return _parse_bool(text)
        if annotation is int:
            return int(text)
        if annotation is float:
            return float(text)
        if annotation is str:
            return text
        if origin is typing.Literal:
            for a in args:
                if str(a) == text:
                    return a
            raise ValueError(f"must be one of {list(args)}")
        if origin in (typing.Union, types.UnionType):
            if text.strip().lower() == "none" and type(None) in args:
                return None
            errors = []
            for a in args:
                if a is type(None):
                    continue
                try:
                    return parse_value(text, a, key)
                except ConfigError as e:
                    errors.append(str(e))
            raise ValueError("; ".join(errors))
        if origin is tuple:
            parts = [p for p in text.strip("()[] ").split(",") if p.strip()]
            if len(args) == 2 and args[1] is Ellipsis:
                return tuple(parse_value(p.strip(), args[0], key) for p in parts)
            if len(parts) != len(args):
                raise ValueError(f"expected {len(args)} comma-separated values")
            return tuple(parse_value(p.strip(), a, key) for p, a in zip(parts, args))
    except (ValueError, TypeError) as e:
        raise ConfigError(f"config key {key!r}: cannot parse {text!r} as {_type_name(annotation)} ({e})") from None
    raise ConfigError(f"config key {key!r}: unsupported field type {annotation!r}")


def _type_name(annotation: Any) -> str:
    return getattr(annotation, "__name__", None) or str(annotation).replace("typing.", "")


def _resolved_types(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def replace_path(cfg, key: str, value: Any, full_key: str | None = None):
    """Return a copy of `cfg` with the dotted `key` set to `value` (already typed)."""
    full_key = full_key or key
    head, _, rest = key.partition(".")
    fields = _field_map(cfg)
    if head not in fields:
        raise ConfigError(f"unknown config key {full_key!r}; valid keys are:\n  " + "\n  ".join(valid_keys(cfg)))
    current = getattr(cfg, head)
    if rest:
        if not dataclasses.is_dataclass(current):
            raise ConfigError(f"config key {full_key!r}: {head!r} is a leaf, not a section")
        return dataclasses.replace(cfg, **{head: replace_path(current, rest, value, full_key)})
    if dataclasses.is_dataclass(current):
        raise ConfigError(f"config key {full_key!r} is a section; set one of its fields, e.g. {full_key}.<field>")
    return dataclasses.replace(cfg, **{head: value})


def _unknown_key(root, key: str) -> ConfigError:
    keys = valid_keys(root)
    close = difflib.get_close_matches(key, keys, n=3, cutoff=0.8)
    hint = f" (did you mean {', '.join(map(repr, close))}?)" if close else ""
    return ConfigError(f"unknown config key {key!r}{hint}; valid keys are:\n  " + "\n  ".join(keys))


def _leaf_annotation(root, key: str) -> Any:
    """Declared type of the leaf at dotted `key`; ConfigError for unknown keys, for a leaf used as a
    section (`seed.x`) and for a section used as a leaf (`model=3`)."""
    cfg, parts = root, key.split(".")
    for i, head in enumerate(parts):
        if not dataclasses.is_dataclass(cfg):
            raise ConfigError(f"config key {key!r}: {'.'.join(parts[:i])!r} is a leaf, not a section")
        if head not in _field_map(cfg):
            raise _unknown_key(root, key)
        if i == len(parts) - 1:
            if dataclasses.is_dataclass(getattr(cfg, head)):
                raise ConfigError(f"config key {key!r} is a section; set one of its fields, e.g. {key}.<field>")
            return _resolved_types(type(cfg))[head]
        cfg = getattr(cfg, head)


def apply_overrides(cfg, overrides: list[str] | tuple[str, ...]):
    """Apply `["a.b=value", ...]` to a nested frozen dataclass config; errors list the valid keys."""
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} must look like key=value (e.g. model.bev_size=11)")
        key, text = item.split("=", 1)
        key = key.strip()
        annotation = _leaf_annotation(cfg, key)
        cfg = replace_path(cfg, key, parse_value(text, annotation, key))
    return cfg


def _tuples_to_lists(value):
    if isinstance(value, dict):
        return {k: _tuples_to_lists(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_tuples_to_lists(v) for v in value]
    return value


def to_dict(cfg) -> dict:
    """Plain nested dict (tuples turned into lists, i.e. what a JSON round trip gives) for JSON and checkpoints."""
    return _tuples_to_lists(dataclasses.asdict(cfg))


# Fields added after configs were first stored (run directories, checkpoints, dataset manifests), each with the
# value that reproduces what was built or trained before it existed. A stored config without such a field is read
# as holding that value (`with_later_fields`), so an earlier run still resumes and an earlier dataset is still
# found to have the settings asked for. A field whose default changed behaviour has no entry: a stored config
# without it does differ.
LATER_FIELDS = {"data.min_goals_per_start": 1}


def with_later_fields(stored: dict) -> dict:
    """A copy of the to_dict config `stored` with each LATER_FIELDS key it lacks set to its earlier-behaviour
    value, where the key's section is stored at all (a partial config, e.g. a manifest's data sections, stays
    partial)."""
    out = copy.deepcopy(stored)
    for key, value in LATER_FIELDS.items():
        *sections, leaf = key.split(".")
        node = out
        for name in sections:
            node = node.get(name) if isinstance(node, dict) else None
        if isinstance(node, dict) and leaf not in node:
            node[leaf] = value
    return out


def _lists_to_tuples(annotation, value):
    """Turn JSON lists back into the (possibly nested, possibly Optional) tuple types a field declares."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        tuple_args = [a for a in args if typing.get_origin(a) is tuple]
        return _lists_to_tuples(tuple_args[0], value) if tuple_args and isinstance(value, list) else value
    if origin is tuple and isinstance(value, (list, tuple)):
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_lists_to_tuples(args[0], v) for v in value)
        if len(args) == len(value):
            return tuple(_lists_to_tuples(a, v) for a, v in zip(args, value))
        return tuple(value)
    return value


def from_dict(cls, data: dict, *, allow_missing: bool = False):
    """Inverse of `to_dict` for a dataclass type; unknown or missing keys are errors naming the key.

    allow_missing=True fills missing keys with the field defaults instead (e.g. a config stored before a
    field was added)."""
    hints = _resolved_types(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = set(data) - set(names)
    if unknown:
        raise ConfigError(f"{cls.__name__}: unknown keys {sorted(unknown)}; valid keys are {sorted(names)}")
    missing = [n for n in names if n not in data]
    if missing and not allow_missing:
        raise ConfigError(f"{cls.__name__}: missing keys {missing} (pass allow_missing=True to use defaults)")
    kwargs = {}
    for name in names:
        if name not in data:
            continue
        ann, value = hints[name], data[name]
        if dataclasses.is_dataclass(ann) and isinstance(value, dict):
            value = from_dict(ann, value, allow_missing=allow_missing)
        else:
            value = _lists_to_tuples(ann, value)
        kwargs[name] = value
    return cls(**kwargs)
