"""The report page: one static HTML file, its pictures embedded (``data:`` URIs), no script, no style
sheet or font from anywhere else, so it opens without network access."""

from __future__ import annotations

import base64
import html
import math

TABLE_METRICS = ("mae", "e2", "e4", "e8", "invalid")

_STYLE = """
body { font-family: sans-serif; margin: 1.5em; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 0.9em; }
th, td { border: 1px solid #bbb; padding: 0.2em 0.6em; text-align: right; }
th:first-child, td:first-child { text-align: left; }
img.row { max-width: 100%; display: block; margin: 0.4em 0 1em; }
pre { background: #f4f4f4; padding: 0.6em; overflow-x: auto; font-size: 0.85em; }
"""


def _fmt(x, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "-"
    if isinstance(x, bool) or isinstance(x, int):
        return str(x)
    return f"{x:.{digits}f}"


def table(header: list[str], rows: list[list]) -> str:
    """An HTML table; cells are formatted numbers or escaped text."""
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join(
        "<tr>" + "".join(f"<td>{html.escape(c if isinstance(c, str) else _fmt(c))}</td>" for c in r) + "</tr>"
        for r in rows
    )
    return f"<table><tr>{head}</tr>{body}</table>"


def png_tag(png: bytes, alt: str) -> str:
    """An ``<img>`` with the PNG embedded."""
    data = base64.b64encode(png).decode("ascii")
    return f'<img class="row" alt="{html.escape(alt)}" src="data:image/png;base64,{data}">'


def section(title: str, *parts: str, level: int = 2) -> str:
    return f"<h{level}>{html.escape(title)}</h{level}>" + "".join(parts)


def pre(text: str) -> str:
    return f"<pre>{html.escape(text)}</pre>"


def paragraph(text: str) -> str:
    return f"<p>{html.escape(text)}</p>"


def page(title: str, body: list[str]) -> str:
    """The whole HTML document."""
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{html.escape(title)}</title><style>{_STYLE}</style></head>"
        f"<body><h1>{html.escape(title)}</h1>{''.join(body)}</body></html>\n"
    )


def metrics_row(name: str, m: dict | None, fusion: dict | None) -> list:
    """A table row: depth metrics (or dashes) and the fusion counts (kept points, kept share of the
    pixels with depth)."""
    cells: list = [name] + [m.get(k) if m else None for k in TABLE_METRICS]
    if fusion is not None:
        share = fusion["kept"] / fusion["valid"] if fusion["valid"] else 0.0
        cells += [fusion["kept"], 100.0 * share]
    return cells


def metrics_header(unit: str, with_fusion: bool) -> list[str]:
    header = ["view", f"MAE ({unit})", f">2 {unit} (%)", f">4 {unit} (%)", f">8 {unit} (%)", "no depth (%)"]
    return header + (["fused points", "kept (% of depth px)"] if with_fusion else [])
