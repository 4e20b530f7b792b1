"""Whole-model checkpoints, ours (``{model, config, ...}``) and the authors' (``{model, epoch, ...}``),
and :func:`build_model`, the one way the project builds a network from a config and its weights.

    model = build_model(weights=WeightsSection(checkpoint="ours.ckpt"), overrides={"ndepths": [16, 8, 4, 4]})
    model = build_model(ModelConfig(), WeightsSection(mono="dav2_vits.pth", edge="TEED_model.pth"))

:func:`load_model` is its public front (``monomvsnet.load_model``), with inference's rules.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from ..config.io import ConfigError, check_partial
from ..config.model import ModelConfig
from ..utils.atomic import atomic_open
from ..utils.errors import CheckpointError
from .monomvsnet import MonoMVSNet
from .weights import check_and_load_state_dict, load_torch_file, state_dict_from

if TYPE_CHECKING:
    from ..config.sections import WeightsSection

logger = logging.getLogger(__name__)

# Model fields that change the state dict; named in the error for a checkpoint that does not fit.
ARCHITECTURE_FIELDS = (
    "group_channels",
    "mono_encoder",
    "use_mono_feature",
    "use_attention",
    "use_cvpe",
    "mono_sampling",
    "edge_guide",
    "return_mono_depth",
)
RANDOM_WEIGHTS_WARNING = (
    "RANDOM WEIGHTS (weights.random=true): the network is UNTRAINED, its depth maps are meaningless. "
    "Use weights.checkpoint=/path/to/model.ckpt for real results."
)
RANDOM_BACKBONES_WARNING = (
    "weights.random=true: Depth Anything V2 and TEED have RANDOM frozen weights. The monocular "
    "features, the monocular depth prior, the edge mask and the RC loss are meaningless; use this for "
    "tests and the CPU demo only."
)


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
    (:func:`monomvsnet.utils.atomic.atomic_open`; the folder is created if needed).

    A crash during the write leaves any previous file at ``path`` intact.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_open(path, "wb") as f:
        sink = _WriteErrors(f)
        try:
            torch.save(obj, sink)
        except RuntimeError:
            # torch's zip writer turns a failed write() into "[enforce fail at inline_container.cc]":
            # the OSError it swallowed (full disk, file-size limit) is the error.
            if sink.error is not None:
                raise sink.error from None
            raise


class _WriteErrors:
    """A binary file that keeps the OSError of a failed ``write`` (torch.save hides it)."""

    def __init__(self, f: Any) -> None:
        self._f = f
        self.error: OSError | None = None

    def write(self, data: Any) -> int:
        try:
            return self._f.write(data)
        except OSError as exc:
            self.error = exc
            raise

    def flush(self) -> None:
        self._f.flush()


def save_model_checkpoint(model: torch.nn.Module, path: str | Path, **extra: Any) -> None:
    """Save ``{model: state_dict, config: {model: ...}, **extra}`` atomically."""
    payload = {"model": model.state_dict(), "config": {"model": model.config.to_dict()}}
    payload.update(extra)
    atomic_torch_save(payload, path)


def with_overrides(base: ModelConfig, overrides: Mapping[str, Any] | None) -> ModelConfig:
    """``base`` with the fields ``overrides`` names set (each checked against :class:`ModelConfig`).

    Raises:
        ConfigError: an unknown field or a wrong value, naming ``model.KEY``; a combination the network
            cannot build (``ModelConfig.validate``'s message names the fields).
    """
    if not overrides:
        return base
    values = check_partial(ModelConfig, dict(overrides), "model")
    try:
        return ModelConfig(**{**base.to_dict(), **values})
    except ValueError as exc:
        raise ConfigError(
            f"{exc} (set over the checkpoint's or the released model config)", "model"
        ) from None


def _backbones(model_cfg: ModelConfig) -> list[tuple[str, str, str]]:
    """(attribute, weights field, official file name) of each frozen backbone ``model_cfg`` builds."""
    out = []
    if model_cfg.needs_mono:
        out.append(("mono", "mono", f"depth_anything_v2_{model_cfg.mono_encoder}.pth"))
    if model_cfg.needs_edge:
        out.append(("edge", "edge", "TEED_model.pth"))
    return out


def build_model(
    model_cfg: ModelConfig | None = None,
    weights: WeightsSection | None = None,
    *,
    overrides: Mapping[str, Any] | None = None,
    seed: int = 0,
    need_checkpoint: bool = False,
) -> MonoMVSNet:
    """The network (on the CPU, in train mode) of a model config, with the weights ``weights`` names.

    The config is a base with ``overrides`` over it: the base is ``model_cfg`` if given, else the config
    the checkpoint stores (ours), else the released one (``ModelConfig()``: the authors' checkpoints,
    random weights). The parameters are initialised from ``seed`` (the same on every rank), then the
    checkpoint is loaded (ours or the authors' format, :func:`read_checkpoint`), then the backbone files
    ``mono`` and ``edge`` over it. A frozen backbone that neither the checkpoint nor a file provides stays
    random only with ``weights.random=true``.

    Args:
        model_cfg: the whole config (training); None: the checkpoint's or the released one.
        weights: the weights section; None: random weights and no warning (the caller loads a full
            state itself, e.g. a resumed training run).
        overrides: model fields set over the base, by name (inference's ``model`` section: what the user
            set), each checked against :class:`ModelConfig`.
        seed: torch seed of the initial weights.
        need_checkpoint: the trained network must come from ``weights.checkpoint`` (inference,
            :meth:`~monomvsnet.config.sections.WeightsSection.check_trained_network`); without one only
            ``weights.random=true`` builds it (untrained, warned loudly). False (training): the trained
            part may start from random weights.

    Raises:
        ConfigError: no weights where they are needed (naming the ``weights.*`` key to set), a wrong
            ``model.*`` override, or a checkpoint that does not fit the model (listing the mismatching
            keys and the model fields).
        CheckpointError: an unreadable checkpoint or weight file.
    """
    if weights is not None and need_checkpoint:
        weights.check_trained_network()
    state = stored = None
    if weights is not None and weights.checkpoint is not None:
        state, stored = read_checkpoint(weights.checkpoint)
        if stored is None:
            logger.warning(
                "%s carries no model config (authors' format): using the configured model. The released "
                "checkpoints were most likely trained with the pre-fix CVPE camera matrix: set "
                "model.cvpe_camera=legacy (ModelConfig(cvpe_camera='legacy')) to reproduce them.",
                weights.checkpoint,
            )
    if model_cfg is None:
        model_cfg = stored if stored is not None else ModelConfig()
    model_cfg = with_overrides(model_cfg, overrides)
    if weights is not None:
        random_backbones = []
        for attr, key, file in _backbones(model_cfg):
            in_checkpoint = state is not None and any(k.startswith(attr + ".") for k in state)
            if in_checkpoint or getattr(weights, key) is not None:
                continue
            if not weights.random:
                where = (
                    f"{weights.checkpoint} holds no '{attr}.*' weights" if state is not None else "required"
                )
                raise ConfigError(
                    f"weights.{key}: {where}: set weights.{key}=/path/to/{file}"
                    + ("" if state is not None else ", or weights.checkpoint, or weights.random=true"),
                    f"weights.{key}",
                )
            random_backbones.append(attr)

    torch.manual_seed(seed)
    model = MonoMVSNet(model_cfg)
    if weights is None:
        return model
    if state is not None:
        _load_state(model, state, weights.checkpoint)
    for attr, key, _ in (("mono", "mono", ""), ("edge", "edge", "")):
        path = getattr(weights, key)
        if path is None:
            continue
        if getattr(model, attr) is None:
            logger.warning(
                "weights.%s=%s is not loaded: this model configuration builds no %s network", key, path, attr
            )
        elif attr == "mono":
            model.load_mono_weights(path)
        else:
            model.load_edge_weights(path)
    if weights.random and need_checkpoint and state is None:
        logger.warning("\n%s\n  %s\n%s", "!" * 100, RANDOM_WEIGHTS_WARNING, "!" * 100)
    elif random_backbones:
        logger.warning(RANDOM_BACKBONES_WARNING)
    return model


def load_model(
    checkpoint: str | Path | None = None,
    *,
    mono: str | Path | None = None,
    edge: str | Path | None = None,
    model: Mapping[str, Any] | None = None,
    device: str | torch.device = "cpu",
    random: bool = False,
    seed: int = 0,
) -> MonoMVSNet:
    """The trained network of a checkpoint, in eval mode on ``device``: ``monomvsnet.load_model``.

    The public front of :func:`build_model`, with inference's rules (``test.py`` loads the same network)::

        model = monomvsnet.load_model("dtu_best.ckpt", model={"cvpe_camera": "legacy"})
        model = monomvsnet.load_model("ours.ckpt", device="cuda")

    Args:
        checkpoint: ours (its stored model config is built) or the authors' ``dtu_best.ckpt`` /
            ``bld_best.ckpt`` (the released config); None only with ``random=True``.
        mono / edge: ``depth_anything_v2_vits.pth`` / ``TEED_model.pth``, loaded over the checkpoint's
            (needed when it lacks those parts).
        model: model fields to set over that config, by name (``{"ndepths": [16, 8, 4, 4]}``).
        device: where the network is moved.
        random: untrained weights from ``seed`` instead of a checkpoint (tests, demos; warned loudly).
        seed: torch seed of the initial weights.

    Raises:
        ConfigError: no checkpoint and not ``random`` (or both), a wrong ``model`` field, a checkpoint
            that does not fit the model; CheckpointError: an unreadable file.
    """
    from ..config.sections import WeightsSection

    weights = WeightsSection(
        checkpoint=None if checkpoint is None else str(checkpoint),
        mono=None if mono is None else str(mono),
        edge=None if edge is None else str(edge),
        random=random,
    )
    net = build_model(weights=weights, overrides=model, seed=seed, need_checkpoint=True)
    return net.to(device).eval()


def _load_state(model: MonoMVSNet, state: dict[str, torch.Tensor], source: str) -> None:
    """Load a checkpoint; a frozen backbone it lacks keeps its place-holder (a file or random fills it)."""
    for attr in ("mono", "edge"):
        part = getattr(model, attr)
        if part is not None and not any(k.startswith(attr + ".") for k in state):
            state = {**state, **{f"{attr}.{k}": v for k, v in part.state_dict().items()}}
    try:
        check_and_load_state_dict(model, state, str(source))
    except ValueError as exc:
        current = ", ".join(f"{k}={getattr(model.config, k)}" for k in ARCHITECTURE_FIELDS)
        raise ConfigError(
            f"{exc}\nThe checkpoint was trained with another model configuration than the one built "
            f"({current}). Set the model.* fields it was trained with (e.g. model.group_channels=[8,8,4,4]) "
            "in the YAML or on the command line; our checkpoints store theirs, the authors' use the "
            "released defaults.",
            "model",
        ) from None
