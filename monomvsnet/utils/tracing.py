"""Whether torch is tracing the model for an export: the one lookup of ``torch.compiler``'s flags.

The lowest layer holds it because both the camera maths (:mod:`monomvsnet.geometry`) and the network
take other, export-friendly forms of the same values while exported.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch


def _compiler_check(name: str):
    """``torch.compiler.<name>``, or None on a torch that lacks it (is_exporting came with torch 2.7,
    after the package's torch floor)."""
    return getattr(getattr(torch, "compiler", None), name, None)


def compiler_flag(name: str) -> bool:
    """``torch.compiler.<name>()``, False on a torch that lacks it."""
    check = _compiler_check(name)
    return bool(check is not None and check())


def has_export_flag() -> bool:
    """Whether this torch tells the model it is being exported (the ONNX export needs it: without it the
    export branches of the model are not taken)."""
    return _compiler_check("is_exporting") is not None


def is_exporting() -> bool:
    """True while torch.export (and so the ONNX export) traces the model."""
    return compiler_flag("is_exporting")


def running_sum(terms: Iterable[torch.Tensor]) -> torch.Tensor:
    """``t0 + t1 + t2 + ...``, added left to right (so the same values), each addition traced after the
    next term is built.

    For exported graphs: ONNX Runtime runs a graph in the order of a depth-first walk from its outputs
    that takes a node's later-traced input first. Of ``((t0 + t1) + t2) + t3`` traced in that order it
    computes every term before the first addition (all of them alive at once); traced this way the walk
    goes down the partial sums first and adds term by term, two terms alive at a time.
    """
    acc = pending = None
    for term in terms:
        if pending is not None:
            acc = pending if acc is None else acc + pending
        pending = term
    if pending is None:
        raise ValueError("running_sum of no terms")
    return pending if acc is None else acc + pending
