"""JSON reports that are valid JSON: a metric that could not be computed (NaN, inf) is ``null``."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np


def json_safe(value: Any) -> Any:
    """``value`` with NaN and infinite floats replaced by None and numpy scalars and arrays made plain
    Python (dicts, lists and tuples converted recursively; dict keys kept)."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def json_text(value: Any, indent: int | None = 2) -> str:
    """``json.dumps`` of :func:`json_safe` (``allow_nan=False``: strict JSON that any parser reads)."""
    return json.dumps(json_safe(value), indent=indent, allow_nan=False)
