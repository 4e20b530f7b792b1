"""Reading checkpoints and loading them strictly, with an error that lists every mismatch.

Used by every weight loader of the project (Depth Anything V2, TEED, whole-model checkpoints), so
that a wrong or partial file fails loudly with the file name and the offending keys instead of
silently leaving random weights in place.
"""

import logging
from collections.abc import Iterable, Sequence
from pathlib import Path

import torch
from torch import nn

from ..utils.errors import CheckpointError

logger = logging.getLogger(__name__)

# Long key lists are cut to this many entries in error messages.
_MAX_LISTED = 20
# Containers in which training scripts commonly nest the state dict.
_NESTED_KEYS = ("model", "state_dict")


def _is_state_dict(obj: object) -> bool:
    return (
        isinstance(obj, dict)
        and len(obj) > 0
        and all(isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in obj.items())
    )


def read_state_dict(
    path: str | Path, prefixes_to_strip: Sequence[str] = ("module.",)
) -> dict[str, torch.Tensor]:
    """Read a state dict from a ``torch.save`` file onto the CPU, without executing pickled code.

    Accepts a raw state dict or a dict holding one under ``"model"`` or ``"state_dict"`` (the
    layout of training checkpoints). A prefix from ``prefixes_to_strip`` (e.g. the ``module.``
    added by ``DataParallel``/``DistributedDataParallel``) is removed when *every* key carries it,
    so that a model whose own first sub-module happens to share the name is left alone.

    Args:
        path: Checkpoint file.
        prefixes_to_strip: Key prefixes to remove, tried in order.

    Returns:
        ``{key: tensor}`` with CPU tensors.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        ValueError: if the file cannot be read by ``torch.load(weights_only=True)`` or holds no
            dict of tensors; the message names the file.
    """
    path = Path(path)
    return state_dict_from(load_torch_file(path), str(path), prefixes_to_strip)


def load_torch_file(path: str | Path) -> object:
    """``torch.load(path, weights_only=True)`` onto the CPU, with errors that name the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch.load raises many types (UnpicklingError, RuntimeError, EOFError, ...)
        reason = f"{type(exc).__name__}: {exc}".splitlines()[0]
        raise CheckpointError(f"{path}: not a readable PyTorch checkpoint ({reason})") from exc


def state_dict_from(
    obj: object, source: str, prefixes_to_strip: Sequence[str] = ("module.",)
) -> dict[str, torch.Tensor]:
    """The state dict held by a loaded checkpoint object (see :func:`read_state_dict`)."""
    if isinstance(obj, dict) and not _is_state_dict(obj):
        for key in _NESTED_KEYS:
            if _is_state_dict(obj.get(key)):
                obj = obj[key]
                break
    if not _is_state_dict(obj):
        if isinstance(obj, dict):
            found = f"dict with keys {sorted(map(str, obj))[:10]}"
        else:
            found = type(obj).__name__
        raise CheckpointError(
            f"{source}: expected a state dict (name -> tensor), optionally under one of "
            f"{list(_NESTED_KEYS)}; found {found}"
        )
    state = dict(obj)
    for prefix in prefixes_to_strip:
        if prefix and all(k.startswith(prefix) for k in state):
            state = {k[len(prefix) :]: v for k, v in state.items()}
    return state


def _format_group(title: str, items: Iterable[str]) -> str:
    items = list(items)
    shown = items[:_MAX_LISTED]
    more = f"\n    ... and {len(items) - len(shown)} more" if len(items) > len(shown) else ""
    body = "".join(f"\n    {item}" for item in shown) if shown else " none"
    return f"  {title} ({len(items)}):{body}{more}"


def check_and_load_state_dict(module: nn.Module, state: dict[str, torch.Tensor], source: str) -> None:
    """Load ``state`` into ``module`` after checking that every tensor is accounted for.

    Args:
        module: Model to fill in place.
        state: ``{key: tensor}`` whose keys must equal ``module.state_dict()``'s, shape for shape.
        source: Where ``state`` came from (usually the file path), quoted in errors and logs.

    Raises:
        ValueError: listing the missing keys, the unexpected keys and the shape mismatches
            (``name: expected [...], got [...]``) if any of the three groups is non-empty.
    """
    expected = module.state_dict()
    missing = [k for k in expected if k not in state]
    unexpected = [k for k in state if k not in expected]
    mismatched = [
        f"{k}: expected {list(expected[k].shape)}, got {list(state[k].shape)}"
        for k in expected
        if k in state and expected[k].shape != state[k].shape
    ]
    if missing or unexpected or mismatched:
        raise CheckpointError(
            f"{source}: state dict does not match {type(module).__name__}\n"
            + "\n".join(
                [
                    _format_group("missing keys", missing),
                    _format_group("unexpected keys", unexpected),
                    _format_group("shape mismatches", mismatched),
                ]
            )
        )
    module.load_state_dict(state, strict=True)
    logger.info("Loaded %d tensors from %s into %s", len(state), source, type(module).__name__)
