"""Write the config field tables of docs/configuration.md from the dataclasses.

A table sits between a start marker and its end marker:

    <!-- fields: PREFIX=module:Class ... [skip=a,b] -->   ...   <!-- /fields -->
    <!-- loader-fields -->                                 ...   <!-- /loader-fields -->

A fields table gets one row per leaf field of the named dataclasses (nested sections expanded under
their prefix, ``skip`` sections left to another table): its dotted name, type, default (as YAML writes
it) and meaning. The name, type and default always come from the dataclass. The meaning is the one the
page already gives for that key (so a meaning written for readers survives regeneration); a field the
page does not list yet gets its source comment (the comment on its line, else the comment block above
it), which the writer can then edit in the page. Rows ending in ``.*`` stand for a section documented
elsewhere (a loader's fields) and are kept. The loader table has one column per loader of
``monomvsnet.data.registry.DATASETS`` and one row per field of their config dataclasses.

    python scripts/config_tables.py           # rewrite the tables in place
    python scripts/config_tables.py --check   # exit 1 if the page is not what the dataclasses give
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import inspect
import json
import re
import sys
from pathlib import Path

import yaml

from monomvsnet.config.io import MISSING, extra_field, to_dict
from monomvsnet.data.registry import DATASETS

PAGE = Path(__file__).resolve().parents[1] / "docs" / "configuration.md"
ABSENT = "–"
BLOCK = re.compile(r"^<!-- (fields|loader-fields):?(.*?)-->\n(.*?)^<!-- /\1 -->\n", flags=re.M | re.S)


def yaml_value(value: object) -> str:
    """``value`` as YAML flow text that reads back as ``value`` (``null``, ``true``, ``[0.9, 0.999]``)."""
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(yaml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {yaml_value(v)}" for k, v in value.items()) + "}"
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    text = str(value)
    if text == "" or yaml.safe_load(text) != value:
        return json.dumps(text)
    return text


def type_text(annotation: object) -> str:
    """The annotation as readers write it, without ``|`` (a table's column separator)."""
    text = annotation if isinstance(annotation, str) else getattr(annotation, "__name__", str(annotation))
    text = text.replace("typing.", "").replace(" | None", " or null")
    return text.replace(" | ", " or ")


def source_comments(cls: type) -> dict[str, str]:
    """Field name -> its source comment, first sentence (the line's own comment, else the block above)."""
    comments: dict[str, str] = {}
    block: list[str] = []
    for line in inspect.getsource(cls).splitlines():
        stripped = line.strip()
        if stripped.startswith("#"):
            text = stripped.lstrip("#").strip()
            block = [] if text.startswith("---") else [*block, text]
            continue
        match = re.match(r"^\s{4}(\w+)\s*:", line)
        if match and not line.startswith(" " * 5):
            trailing = re.search(r"\s#\s*(.*)$", line)
            text = trailing.group(1) if trailing else " ".join(block)
            comments[match.group(1)] = re.split(r"(?<=[a-z)])\.\s", text.strip(), maxsplit=1)[0].rstrip(".")
        block = []
    return comments


def leaf_fields(
    cls: type, prefix: str, skip: set[str], obj: object = None
) -> list[tuple[str, str, object, str]]:
    """(dotted key, type, default, source comment) of every leaf field; ``key.*`` for an extra section."""
    rows = []
    extra = extra_field(cls)
    comments = source_comments(cls)
    for f in dataclasses.fields(cls):
        key = f"{prefix}.{f.name}" if prefix else f.name
        if not f.init:
            continue
        if f.name == extra:
            rows.append((f"{prefix}.*", "", None, ""))
            continue
        if key in skip:
            rows.append((f"{key}.*", "", None, ""))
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
            rows.extend(leaf_fields(type(value), key, skip, value))
        else:
            value = to_dict(value) if isinstance(value, (list, tuple, dict)) else value
            rows.append((key, type_text(f.type), value, comments.get(f.name, "")))
    return rows


def cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def current_meanings(table: str) -> dict[str, str]:
    """Key -> meaning of a table as the page has it (the header names the columns)."""
    lines = [line for line in table.splitlines() if line.startswith("|")]
    if len(lines) < 2:
        return {}
    header = cells(lines[0])
    if "meaning" not in header:
        return {}
    at = header.index("meaning")
    out = {}
    for line in lines[2:]:
        row = cells(line)
        key = row[0].strip("`")
        out[key] = row[at] if at < len(row) else ""
    return out


def fields_table(spec: str, old: str) -> str:
    parts = spec.split()
    skip_names = next((p[5:].split(",") for p in parts if p.startswith("skip=")), [])
    meanings = current_meanings(old)
    rows = ["| field | type | default | meaning |", "|---|---|---|---|"]
    for part in parts:
        if part.startswith("skip="):
            continue
        prefix, target = part.split("=")
        module, name = target.split(":")
        cls = getattr(importlib.import_module(module), name)
        skip = {f"{prefix}.{s}" if prefix else s for s in skip_names}
        for key, type_name, default, comment in leaf_fields(cls, prefix, skip):
            if key.endswith(".*"):
                if key in meanings:  # a section documented elsewhere, where the page says so
                    rows.append(f"| `{key}` | | | {meanings[key]} |")
                continue
            meaning = meanings.get(key) or comment
            rows.append(f"| `{key}` | {type_name} | `{yaml_value(default)}` | {meaning} |")
    return "\n".join(rows) + "\n"


def loader_table() -> str:
    names = list(DATASETS)
    defaults = {
        name: {k: v for k, _, v, _ in leaf_fields(DATASETS[name].config_class, "", set())} for name in names
    }
    keys = sorted({k for d in defaults.values() for k in d if not k.endswith(".*")})
    rows = [
        "| field | " + " | ".join(f"`{n}`" for n in names) + " |",
        "|---|" + "---|" * len(names),
    ]
    for key in keys:
        values = [f"`{yaml_value(defaults[n][key])}`" if key in defaults[n] else ABSENT for n in names]
        rows.append(f"| `{key}` | " + " | ".join(values) + " |")
    return "\n".join(rows) + "\n"


def render(text: str) -> str:
    """The page with every marked table regenerated."""

    def table(match: re.Match) -> str:
        kind, spec, old = match.group(1), match.group(2).strip(), match.group(3)
        body = loader_table() if kind == "loader-fields" else fields_table(spec, old)
        head = f"<!-- {kind}: {spec} -->" if spec else f"<!-- {kind} -->"
        return f"{head}\n{body}<!-- /{kind} -->\n"

    return BLOCK.sub(table, text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if the page is stale, change nothing")
    parser.add_argument("--page", type=Path, default=PAGE, help="the page (default: docs/configuration.md)")
    args = parser.parse_args(argv)
    text = args.page.read_text()
    new = render(text)
    if args.check:
        if new != text:
            print(f"{args.page}: the config tables are stale; run python scripts/config_tables.py")
            return 1
        print(f"{args.page}: the config tables match the dataclasses")
        return 0
    if new != text:
        args.page.write_text(new)
    print(f"{args.page}: {len(BLOCK.findall(new))} tables written")
    return 0


if __name__ == "__main__":
    sys.exit(main())
