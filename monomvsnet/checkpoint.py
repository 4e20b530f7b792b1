"""Whole-model checkpoints: ours (``{model, config, ...}``) and the authors' (``{model, epoch, ...}``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from .atomic import atomic_open
from .config import ModelConfig
from .errors import CheckpointError
from .models.weights import load_torch_file, state_dict_from


def read_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], ModelConfig | None]:
    """Read the model state dict and, for our checkpoints, the stored model config.

    Accepts our training checkpoints, the authors' released ``dtu_best.ckpt``/``bld_best.ckpt``
    (``module.``-prefixed keys are stripped) and a bare state dict. Loading never executes
    pickled code (``weights_only=True``).

    Raises:
        FileNotFoundError / ValueError: naming the file, for a missing or non-checkpoint file.
    """
    raw = load_torch_file(path)
    state = state_dict_from(raw, str(path), prefixes_to_strip=("module.",))
    cfg = None
    stored = raw.get("config") if isinstance(raw, dict) else None
    if isinstance(stored, dict):
        # A full run config stores the model's under "model"; a model-only one is flat.
        model_cfg = stored.get("model", stored)
        try:
            cfg = ModelConfig.from_dict(model_cfg)
        except (TypeError, ValueError) as exc:
            raise CheckpointError(f"{path}: stored model config is invalid: {exc}") from exc
    return state, cfg


def atomic_torch_save(obj: Any, path: str | Path) -> None:
    """``torch.save`` to a temporary file in the same folder, then rename over ``path``
    (:func:`monomvsnet.atomic.atomic_open`; the folder is created if needed).

    A crash during the write leaves any previous file at ``path`` intact.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path, "wb") as f:
        torch.save(obj, f)


def save_model_checkpoint(model: torch.nn.Module, path: str | Path, **extra: Any) -> None:
    """Save ``{model: state_dict, config: {model: ...}, **extra}`` atomically."""
    payload = {"model": model.state_dict(), "config": {"model": model.config.to_dict()}}
    payload.update(extra)
    atomic_torch_save(payload, path)
