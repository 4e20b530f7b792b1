"""YAML files and dotted command-line overrides merged onto typed dataclass configs.

    cfg = load_config(RunConfig, "configs/dtu.yaml", ["train.lr=5e-4", "model.use_cvpe=false"])

Rules: a YAML file holds overrides only (the dataclass defaults are the base); every key must be a
field (unknown keys are errors naming the full dotted key and listing the valid ones); values are
checked against the field's type (bool, int, float, str, tuples/lists of those, fixed-length
tuples checked for their length, ``X | None``, nested dataclasses, ``dict`` for free-form sections);
override values are parsed as YAML, so ``true``/``false`` switch booleans both ways and ``[8,8,4,4]``
gives a list. A string value ``"???"`` marks a required field; :func:`check_required` reports every
one still unset.

Merging is per leaf: ``data.train.root=X`` sets one key and keeps every other key that the defaults or
the YAML gave ``data.train``; a nested dataclass section is always merged field by field. A free-form
``dict`` field (or a section's "extra" keys, :func:`extra_field`) is replaced as a whole only by an
explicit mapping value on the command line (``data.train={root: X, scans: [scan1]}``). A dict field
declared a partial dataclass (:func:`partial_of`) holds only the keys that were set, each checked
against that dataclass's field (:func:`check_partial`). Renamed keys are still read, moved to their new
names with a warning (:func:`upgrade_keys`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

import yaml

from ..utils.atomic import atomic_write_text
from ..utils.errors import UserError

logger = logging.getLogger(__name__)

T = TypeVar("T")
MISSING = "???"


class ConfigError(UserError, ValueError):
    """A configuration problem; the message names the dotted key (and the file, if any).

    Attributes:
        key: the key at fault as data, so that a caller can place it without reading the message: a
            full dotted key (``data.train.scans``) where the raiser knows it, a loader's own field name
            (``num_views``) when a loader raises it; None when no single key is at fault.
    """

    def __init__(self, message: str, key: str | None = None) -> None:
        super().__init__(message)
        self.key = key

    def __reduce__(self):
        # Survives the trip out of a DataLoader worker (pickling calls cls(*args) by default).
        return (type(self), (str(self), self.key))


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
        raise ConfigError(f"{key}: {value!r} does not match {_type_name(tp)}", key)
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping for section {tp.__name__}, got {value!r}", key)
        return merge(tp(), value, key)
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list, got {value!r}", key)
        args = typing.get_args(tp)
        if origin is tuple and args and (len(args) != 2 or args[1] is not Ellipsis):
            # tuple[float, float]: a fixed length, one type per position.
            if len(value) != len(args):
                raise ConfigError(
                    f"{key}: expected a list of {len(args)} values, got {len(value)}: {value!r}", key
                )
            return tuple(_coerce(v, a, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        item = args[0] if args else Any
        items = [_coerce(v, item, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping, got {value!r}", key)
        return _plain(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {value!r}", key)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}", key)
        return value
    if tp is float:
        if isinstance(value, str):
            # YAML 1.1 reads "5e-4" (no dot) as a string; accept any float literal.
            try:
                value = float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {value!r}", key)
        if not math.isfinite(value):
            # No setting of the project means "unbounded" or "undefined" by inf or nan.
            raise ConfigError(f"{key}: expected a finite number, got {value!r}", key)
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}", key)
        return value
    if isinstance(tp, type) and not isinstance(value, tp):
        raise ConfigError(f"{key}: expected {_type_name(tp)}, got {value!r}", key)
    return value


def extra_field(cls: Any) -> str | None:
    """The name of dataclass ``cls``'s "extra" field (``metadata={"extra": True}``, a dict), if any.

    Such a section takes keys beyond its declared fields and keeps them in that dict; YAML and
    :func:`to_dict` write them flat beside the declared fields (a dataset section's loader fields).
    Their types are checked by the section's owner, which knows what they are.
    """
    for f in dataclasses.fields(cls):
        if f.metadata.get("extra"):
            return f.name
    return None


def partial_of(cls: Any) -> dict[str, Any]:
    """Field metadata of a dict field that holds some fields of dataclass ``cls`` (:func:`check_partial`)."""
    return {"partial": cls}


def check_partial(cls: Any, values: Any, prefix: str) -> dict[str, Any]:
    """``values`` checked key by key against the fields of dataclass ``cls``: a partial ``cls``.

    A section that names only the fields the user set, to be applied over a base known later (inference's
    ``model``, over a checkpoint's stored config), keeps them as such a dict; each value is checked
    against its field's type here, and the whole only once it is applied.

    Raises:
        ConfigError: not a mapping, an unknown key or a wrongly typed value, naming ``prefix.KEY``.
    """
    if not isinstance(values, dict):
        raise ConfigError(f"{prefix}: expected a mapping of {cls.__name__} fields, got {values!r}", prefix)
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls) if f.init}
    _refuse_unknown(sorted(set(values) - fields), fields, prefix)
    return {k: _coerce(v, hints[k], f"{prefix}.{k}") for k, v in values.items()}


def _refuse_unknown(unknown: list[str], fields: set[str], prefix: str) -> None:
    """A ConfigError naming the sorted ``unknown`` keys under ``prefix`` and the valid ``fields``."""
    if not unknown:
        return
    where = f"{prefix}." if prefix else ""
    raise ConfigError(
        f"unknown config key(s) {[where + k for k in unknown]}; valid keys of {prefix or 'the config'}: "
        f"{sorted(fields)}",
        where + unknown[0],
    )


def merge(instance: T, values: dict[str, Any], prefix: str = "") -> T:
    """A copy of dataclass ``instance`` with ``values`` (nested dicts) merged in, type-checked."""
    hints = typing.get_type_hints(type(instance))
    extra = extra_field(type(instance))
    fields = {f.name for f in dataclasses.fields(instance) if f.init and f.name != extra}
    unknown = sorted(set(values) - fields)
    changes: dict[str, Any] = {}
    if extra is None:
        _refuse_unknown(unknown, fields, prefix)
    else:
        given = {k: values[k] for k in unknown}
        # A mapping given as one value replaces the extra keys as a whole; dotted keys merge.
        base = {} if isinstance(values, Replace) else getattr(instance, extra)
        changes[extra] = merge_dicts(base, given)
        values = {k: v for k, v in values.items() if k in fields}
    partials = {
        f.name: f.metadata["partial"] for f in dataclasses.fields(instance) if "partial" in f.metadata
    }
    for name, value in values.items():
        key = f"{prefix}.{name}" if prefix else name
        current = getattr(instance, name)
        if name in partials:
            base = {} if isinstance(value, Replace) else current
            changes[name] = {**base, **check_partial(partials[name], value, key)}
        elif dataclasses.is_dataclass(current) and isinstance(value, dict):
            changes[name] = merge(current, value, key)
        elif isinstance(current, dict) and isinstance(value, dict) and not isinstance(value, Replace):
            changes[name] = _coerce(merge_dicts(current, value), hints[name], key)
        else:
            changes[name] = _coerce(value, hints[name], key)
    try:
        return dataclasses.replace(instance, **changes)
    except ConfigError as exc:
        # A section's own check (__post_init__) names its field as data: place it under the prefix.
        if exc.key is None:
            raise ConfigError(f"{prefix or 'config'}: {exc}") from exc
        key = f"{prefix}.{exc.key}" if prefix else exc.key
        raise ConfigError(f"{key}: {exc}", key) from exc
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


# The largest config file read; the presets are about 2 kB.
MAX_CONFIG_BYTES = 1 << 20


def read_yaml(path: str | Path) -> dict[str, Any]:
    """A YAML mapping from ``path`` (an empty file is an empty mapping); errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file not found: {path}")
    size = path.stat().st_size
    if size > MAX_CONFIG_BYTES:
        raise ConfigError(f"{path}: {size} bytes is not a config file (at most {MAX_CONFIG_BYTES} bytes)")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{path}: not a YAML text file (not UTF-8 at byte {exc.start})") from None
    try:
        # Anchors and aliases are refused: a config needs none, and nested aliases can expand a small
        # file into gigabytes.
        if any(isinstance(event, yaml.AliasEvent) for event in yaml.parse(text, Loader=yaml.SafeLoader)):
            raise ConfigError(
                f"{path}: YAML aliases (*name) are not supported in a config; write the values out"
            )
        data = yaml.safe_load(text) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({exc})") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    return data


def _node(tree: dict[str, Any], parts: list[str], create: bool) -> dict[str, Any] | None:
    """The mapping at ``parts`` in the nested ``tree`` (created on the way if ``create``), else None."""
    node = tree
    for part in parts:
        child = node.get(part)
        if not isinstance(child, dict):
            if not create or child is not None:
                return None
            child = node[part] = {}
        node = child
    return node


def _copy(value: Any) -> Any:
    if isinstance(value, dict):
        return type(value)({k: _copy(v) for k, v in value.items()})
    return value


def upgrade_keys(values: dict[str, Any], renamed: dict[str, str], source: str = "") -> dict[str, Any]:
    """``values`` (one source: a YAML file or the overrides) with its deprecated keys moved to their new ones.

    Args:
        values: nested mapping as :func:`read_yaml` or :func:`parse_overrides` return it.
        renamed: old dotted key -> new dotted key; ``"a.fields.*": "a.*"`` moves every key under
            ``a.fields`` up into ``a`` (``a.fields={...}``, a mapping given as one value, becomes
            ``a={...}``).
        source: where the values come from, for the messages (``configs/x.yaml``, ``override``).

    Logs one warning line per deprecated key, naming its new key.

    Raises:
        ConfigError: an old key and its new key both given in this source.
    """
    out = _copy(values)
    where = f" ({source})" if source else ""

    def both(old: str, new: str) -> ConfigError:
        return ConfigError(
            f"{old} and {new} are both given{where}: {old} is the old name of {new}; keep {new}", new
        )

    def move(old: str, new: str, target: dict[str, Any], name: str, value: Any) -> None:
        if name in target:
            raise both(old, new)
        target[name] = value
        logger.warning("config key %s%s is deprecated: use %s", old, where, new)

    for old, new in renamed.items():
        contents = old.endswith(".*")
        old_parts = old.removesuffix(".*").split(".")
        new_parts = new.removesuffix(".*").split(".")
        parent = _node(out, old_parts[:-1], create=False)
        if parent is None or old_parts[-1] not in parent:
            continue
        value = parent.pop(old_parts[-1])
        old_key, new_key = ".".join(old_parts), ".".join(new_parts)
        if not contents:
            target = _node(out, new_parts[:-1], create=True)
            if target is None:
                raise ConfigError(f"{old_key}{where}: cannot move it to {new_key}", new_key)
            move(old_key, new_key, target, new_parts[-1], value)
            continue
        if value is None:
            continue
        if not isinstance(value, dict):
            raise ConfigError(f"{old_key}{where}: expected a mapping, got {value!r}", old_key)
        target = _node(out, new_parts, create=True)
        if target is None:
            raise ConfigError(f"{old_key}{where}: cannot move its keys to {new_key}", new_key)
        if isinstance(value, Replace):  # old.fields={...}: the new section replaced as a whole
            holder = _node(out, new_parts[:-1], create=False)
            clash = sorted(set(value) & set(target))
            if clash:
                raise both(f"{old_key}.{clash[0]}", f"{new_key}.{clash[0]}")
            holder[new_parts[-1]] = Replace({**target, **value})
            logger.warning("config key %s%s is deprecated: use %s", old_key, where, new_key)
            continue
        for name, item in value.items():
            move(f"{old_key}.{name}", f"{new_key}.{name}", target, name, item)
    return out


def load_config(cls: type[T], path: str | Path | None = None, overrides: list[str] | None = None) -> T:
    """Defaults of ``cls``, then the YAML file, then the dotted overrides.

    Keys that ``cls.RENAMED`` (old dotted key -> new, if the class has one) lists as renamed are moved
    to their new names in each source, with a warning (:func:`upgrade_keys`).
    """
    cfg = cls()
    renamed = getattr(cls, "RENAMED", {})
    if path is not None:
        try:
            cfg = merge(cfg, upgrade_keys(read_yaml(path), renamed, str(path)))
        except ConfigError as exc:
            if str(exc).startswith(f"{path}: "):  # read_yaml's own errors name the file
                raise
            raise ConfigError(f"{path}: {exc}", exc.key) from exc
    if overrides:
        cfg = merge(cfg, upgrade_keys(parse_overrides(list(overrides)), renamed, "command line"))
    return cfg


def check_required(cfg: Any, prefix: str = "") -> None:
    """Raise ConfigError listing every field still set to ``"???"`` (:func:`missing_keys`)."""
    missing = missing_keys(cfg, prefix)
    if missing:
        raise ConfigError(
            f"required config value(s) not set: {missing} (set them in the YAML or as KEY=VALUE)", missing[0]
        )


def missing_keys(cfg: Any, prefix: str = "") -> list[str]:
    """Dotted keys still set to ``"???"``, as the YAML writes them (a section's extra keys flat in it)."""
    tree = to_dict(cfg) if dataclasses.is_dataclass(cfg) else cfg
    if not isinstance(tree, dict):
        return []
    out = []
    for name, value in tree.items():
        key = f"{prefix}.{name}" if prefix else name
        out += [key] if isinstance(value, str) and value == MISSING else missing_keys(value, key)
    return out


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain nested dict (tuples as lists), e.g. to write the resolved config as YAML."""

    def plain(v):
        if dataclasses.is_dataclass(v):
            extra = extra_field(type(v))
            out = {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v) if f.name != extra}
            return out | (plain(getattr(v, extra)) if extra else {})
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(cfg)


def save_yaml(cfg: Any, path: str | Path) -> None:
    """Write the resolved config as YAML, atomically (a reader never sees half a file)."""
    atomic_write_text(path, yaml.safe_dump(to_dict(cfg), sort_keys=False))
