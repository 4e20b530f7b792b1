"""YAML files and dotted command-line overrides merged onto typed dataclass configs.

    cfg = load_config(RunConfig, "configs/dtu.yaml", ["train.lr=5e-4", "model.use_cvpe=false"])

Rules: a YAML file holds overrides only (the dataclass defaults are the base); every key must be a
field (unknown keys are errors naming the full dotted key and listing the valid ones); values are
checked against the field's type (bool, int, float, str, tuples/lists of those, fixed-length
tuples checked for their length, ``X | None``, nested dataclasses, ``dict`` for free-form sections);
override values are parsed as YAML, so ``true``/``false`` switch booleans both ways and ``[8,8,4,4]``
gives a list. A string value ``"???"`` marks a required field; :func:`check_required` reports every
one still unset.

Merging is per leaf: ``data.train.fields.root=X`` sets one key and keeps every other key that the
defaults or the YAML gave ``data.train.fields``; a nested dataclass section is always merged field by
field. A free-form ``dict`` field is replaced as a whole only by an explicit mapping value on the
command line (``data.train.fields={root: X, scans: [scan1]}``).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

from .atomic import atomic_write_text
from .errors import UserError

T = TypeVar("T")
MISSING = "???"


class ConfigError(UserError, ValueError):
    """A configuration problem; the message names the dotted key (and the file, if any)."""


class Replace(dict):
    """A mapping given as one explicit value (``key={a: 1}``): it replaces a dict field instead of merging."""


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Check ``value`` against type ``tp`` and convert lists to tuples etc.; raise naming ``key``."""
    if isinstance(value, str) and value == MISSING:
        return value
    origin = typing.get_origin(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        for arg in (a for a in args if a is not type(None)):
            try:
                return _coerce(value, arg, key)
            except ConfigError:
                continue
        raise ConfigError(f"{key}: {value!r} does not match {_type_name(tp)}")
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping for section {tp.__name__}, got {value!r}")
        return merge(tp(), value, key)
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        args = typing.get_args(tp)
        if origin is tuple and args and (len(args) != 2 or args[1] is not Ellipsis):
            # tuple[float, float]: a fixed length, one type per position.
            if len(value) != len(args):
                raise ConfigError(
                    f"{key}: expected a list of {len(args)} values, got {len(value)}: {value!r}"
                )
            return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        item = args[0] if args else Any
        items = [_coerce(v, item, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping, got {value!r}")
        return _plain(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str):
            # YAML 1.1 reads "5e-4" (no dot) as a string; accept any float literal.
            try:
                value = float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    if isinstance(tp, type) and not isinstance(value, tp):
        raise ConfigError(f"{key}: expected {_type_name(tp)}, got {value!r}")
    return value


def merge(instance: T, values: dict[str, Any], prefix: str = "") -> T:
    """A copy of dataclass ``instance`` with ``values`` (nested dicts) merged in, type-checked."""
    hints = typing.get_type_hints(type(instance))
    fields = {f.name for f in dataclasses.fields(instance) if f.init}
    unknown = sorted(set(values) - fields)
    if unknown:
        where = f"{prefix}." if prefix else ""
        raise ConfigError(
            f"unknown config key(s) {[where + k for k in unknown]}; valid keys of "
            f"{prefix or 'the config'}: {sorted(fields)}"
        )
    changes = {}
    for name, value in values.items():
        key = f"{prefix}.{name}" if prefix else name
        current = getattr(instance, name)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            changes[name] = merge(current, value, key)
        elif isinstance(current, dict) and isinstance(value, dict) and not isinstance(value, Replace):
            changes[name] = _coerce(merge_dicts(current, value), hints[name], key)
        else:
            changes[name] = _coerce(value, hints[name], key)
    try:
        return dataclasses.replace(instance, **changes)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{prefix or 'config'}: {exc}") from exc


def _plain(value: Any) -> Any:
    """``value`` with every :class:`Replace` turned back into a plain dict (what a config stores)."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_plain(v) for v in value]
    return value


def merge_dicts(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``update`` merged in, key by key and recursively; a :class:`Replace` replaces."""
    out = dict(base)
    for k, v in update.items():
        if isinstance(v, dict) and not isinstance(v, Replace) and isinstance(out.get(k), dict):
            out[k] = merge_dicts(out[k], v)
        else:
            out[k] = _plain(v)
    return out


def parse_overrides(overrides: list[str]) -> dict[str, Any]:
    """``["train.lr=5e-4", "model.ndepths=[16,8,4,4]"]`` -> nested dict (values parsed as YAML)."""
    nested: dict[str, Any] = {}
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected KEY=VALUE, e.g. train.lr=5e-4")
        key, raw = item.split("=", 1)
        try:
            value = yaml.safe_load(raw) if raw.strip() else ""
        except yaml.YAMLError as exc:
            raise ConfigError(f"override {item!r}: cannot parse the value ({exc})") from exc
        if isinstance(value, dict):
            value = Replace(value)
        parts = key.strip().split(".")
        if not all(parts):
            raise ConfigError(f"override {item!r}: empty name in the dotted key {key!r}")
        node = nested
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"override {item!r}: {part} is set as a value and as a section")
        # a.b={x: 1} after a.b.y=2 replaces it; a.b.y=2 after a.b={x: 1} adds y to that mapping.
        node[parts[-1]] = value
    return nested


def read_yaml(path: str | Path) -> dict[str, Any]:
    """A YAML mapping from ``path`` (an empty file is an empty mapping); errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc})") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    return data


def load_config(cls: type[T], path: str | Path | None = None, overrides: list[str] | None = None) -> T:
    """Defaults of ``cls``, then the YAML file, then the dotted overrides."""
    cfg = cls()
    if path is not None:
        try:
            cfg = merge(cfg, read_yaml(path))
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from exc
    if overrides:
        cfg = merge(cfg, parse_overrides(list(overrides)))
    return cfg


def check_required(cfg: Any, prefix: str = "") -> None:
    """Raise ConfigError listing every field still set to ``"???"``."""
    missing = list(_missing(cfg, prefix))
    if missing:
        raise ConfigError(
            f"required config value(s) not set: {missing} (set them in the YAML or as KEY=VALUE)"
        )


def _missing(cfg: Any, prefix: str):
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        key = f"{prefix}.{f.name}" if prefix else f.name
        if isinstance(value, str) and value == MISSING:
            yield key
        elif dataclasses.is_dataclass(value):
            yield from _missing(value, key)


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain nested dict (tuples as lists), e.g. to write the resolved config as YAML."""

    def plain(v):
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(cfg)


def save_yaml(cfg: Any, path: str | Path) -> None:
    """Write the resolved config as YAML, atomically (a reader never sees half a file)."""
    atomic_write_text(path, yaml.safe_dump(to_dict(cfg), sort_keys=False))
