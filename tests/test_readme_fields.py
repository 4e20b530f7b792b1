"""The manual's tables of config fields (docs/configuration.md) against the dataclasses: every field listed,
with its default.

A table follows a marker line ``<!-- fields: PREFIX=module:Class ... [skip=a,b] -->``: its first column
lists dotted keys (in backticks), its ``default`` column the default as YAML. The table must list
exactly the keys of the named dataclasses (nested sections expanded, each under its prefix; ``skip``
leaves sections out that another table documents); rows ending in ``.*`` stand for a section
documented elsewhere. The marker ``<!-- loader-fields -->`` is followed by the table of every loader's
fields and defaults.
"""

from __future__ import annotations

import dataclasses
import importlib
import re
from pathlib import Path

import pytest
import yaml

from monomvsnet.config.io import MISSING, extra_field, to_dict
from monomvsnet.data.registry import DATASETS

PAGE = Path(__file__).resolve().parents[1] / "docs" / "configuration.md"
ABSENT = "–"


def field_defaults(
    cls: type, prefix: str, skip: set[str] = frozenset(), obj: object = None
) -> dict[str, object]:
    """Dotted key -> default (as YAML writes it) of every leaf field of dataclass ``cls`` (of the instance
    ``obj`` where a default section is one, e.g. inference's default ``dataset``)."""
    out: dict[str, object] = {}
    extra = extra_field(cls)
    for f in dataclasses.fields(cls):
        key = f"{prefix}.{f.name}" if prefix else f.name
        if f.name == extra or key in skip or not f.init:
            continue
        if obj is not None:
            value = getattr(obj, f.name)
        elif f.default is not dataclasses.MISSING:
            value = f.default
        elif f.default_factory is not dataclasses.MISSING:
            value = f.default_factory()
        else:
            value = MISSING
        if dataclasses.is_dataclass(value):
            out.update(field_defaults(type(value), key, skip, value))
        else:
            out[key] = to_dict(value) if isinstance(value, (list, tuple, dict)) else value
    return out


def tables(text: str, marker: str) -> list[tuple[str, list[list[str]]]]:
    """(marker arguments, table rows as cells) of each table after ``<!-- MARKER ... -->``; a fields
    table's rows are cut to (field, default), the columns its header names so."""
    found = []
    for match in re.finditer(rf"^<!-- {marker}:?(.*?)-->\n((?:\|.*\|\n)+)", text, flags=re.M):
        lines = match.group(2).strip().splitlines()
        header = [c.strip() for c in lines[0].strip().strip("|").split("|")]
        rows = [[c.strip() for c in line.strip().strip("|").split("|")] for line in lines[2:]]
        if "default" in header:
            rows = [[row[0], row[header.index("default")]] for row in rows]
        found.append((match.group(1).strip(), rows))
    return found


def code(cell: str) -> str:
    inner = re.fullmatch(r"`([^`]*)`", cell)
    assert inner, f"expected one `code` value, got {cell!r}"
    return inner.group(1)


def same(readme_value: str, default: object) -> bool:
    value = yaml.safe_load(readme_value) if readme_value != "" else ""
    if isinstance(default, float) or isinstance(value, float):
        return isinstance(value, (int, float)) and abs(value - default) <= 1e-12 * max(1.0, abs(default))
    return value == default


def field_tables() -> list[tuple[str, list[list[str]]]]:
    found = tables(PAGE.read_text(), "fields")
    assert len(found) >= 5, "docs/configuration.md: training, inference, shared-section, model, loss tables"
    return found


@pytest.mark.parametrize("spec, rows", field_tables(), ids=lambda x: x if isinstance(x, str) else "")
def test_readme_field_table_matches_the_dataclasses(spec, rows):
    """Every field of the named dataclasses is listed once, with the dataclass default; nothing else."""
    expected: dict[str, object] = {}
    skip: set[str] = set()
    parts = spec.split()
    for part in parts:
        if part.startswith("skip="):
            skip = set(part[5:].split(","))
    for part in parts:
        if part.startswith("skip="):
            continue
        prefix, target = part.split("=")
        module, name = target.split(":")
        cls = getattr(importlib.import_module(module), name)
        expected.update(field_defaults(cls, prefix, {f"{prefix}.{s}" if prefix else s for s in skip}))
    listed = {}
    for row in rows:
        key = code(row[0])
        if key.endswith(".*"):
            continue
        assert key not in listed, f"{key} listed twice"
        listed[key] = code(row[1])
    assert sorted(listed) == sorted(expected), (
        f"missing: {sorted(set(expected) - set(listed))}, not fields: {sorted(set(listed) - set(expected))}"
    )
    for key, value in listed.items():
        assert same(value, expected[key]), f"{key}: the page says {value}, the dataclass {expected[key]!r}"


def test_readme_loader_table_lists_every_loader_field_and_default():
    """The loader-fields table has one column per loader and one row per field, each default as in the
    loader's config dataclass (``???`` required, ``–`` the loader has no such field)."""
    ((_, rows),) = tables(PAGE.read_text(), "loader-fields")
    header = re.search(r"<!-- loader-fields -->\n(\|.*\|)\n", PAGE.read_text()).group(1)
    names = [code(c.strip()) for c in header.strip("|").split("|")[1:]]
    assert names == list(DATASETS)
    defaults = {name: field_defaults(DATASETS[name].config_class, "") for name in names}
    keys = sorted({k for d in defaults.values() for k in d})
    assert [code(r[0]) for r in rows] == keys
    for row in rows:
        key = code(row[0])
        for name, cell in zip(names, row[1:]):
            if key not in defaults[name]:
                assert cell == ABSENT, f"{name}.{key}: the loader has no such field"
            else:
                assert same(code(cell), defaults[name][key]), (
                    f"{name}.{key}: {cell} vs {defaults[name][key]!r}"
                )
