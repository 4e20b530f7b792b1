"""Typed configuration of a training run, and the checks that run before any work starts.

    cfg = load_run_config("configs/dtu.yaml", ["train.lr=5e-4", "model.use_cvpe=false"])
    check_run_config(cfg)               # required keys, choices, files and folders, by dotted key

A run is ``RunConfig{model, loss, data, train, log}``: ``model``/``loss`` are the network's and the
objective's own dataclasses (:mod:`monomvsnet.config`), the other three live here. YAML files in
``configs/`` hold overrides of these defaults only; :mod:`monomvsnet.config_io` does the merging and
rejects unknown keys and wrong types, naming the dotted key.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .config import LossConfig, ModelConfig
from .config_io import MISSING, ConfigError, check_required, load_config, merge
from .data.common import MVSDataConfig
from .data.registry import DATASETS
from .resources import preset_path, split_list

AMP_MODES = ("none", "bf16", "fp16")
DEVICES = ("auto", "cpu", "cuda")
BEST_MODES = ("min", "max")


@dataclass
class DatasetSection:
    """One dataset: a :data:`monomvsnet.data.registry.DATASETS` name and that loader's config fields."""

    name: str = ""  # required for data.train; data.val defaults to the train name
    # Fields of the loader's config dataclass (root, scans, num_views, mode, ...), type-checked
    # against it by :func:`dataset_config`.
    fields: dict[str, Any] = field(default_factory=dict)


@dataclass
class DataConfig:
    """Training and (optional) validation data.

    ``val`` inherits everything from ``train``: its ``name`` defaults to the train name and its
    ``fields`` override the train fields, so a dataset root is written once.
    """

    train: DatasetSection = field(default_factory=DatasetSection)
    val: DatasetSection | None = None
    num_workers: int = 2  # DataLoader worker processes per training process


@dataclass
class TrainConfig:
    """Optimisation, schedule, precision and weights (defaults: the authors' DTU run, ``train_dtu.py``)."""

    seed: int = 0  # model init (same on every rank); data order, loss sampling (derived per rank)
    device: str = "auto"  # "auto" = CUDA when available, else CPU
    epochs: int = 15
    max_steps: int | None = None  # stop early after this many optimiser steps (the schedule is unchanged)
    batch_size: int = 4  # per process; the global batch is batch_size x world size
    # Adam with coupled L2 weight decay over the trainable parameters.
    lr: float = 1e-3
    weight_decay: float = 1e-4
    betas: tuple[float, float] = (0.9, 0.999)
    # LR x lr_gamma after each milestone epoch; the schedule is stepped every iteration.
    milestones: tuple[int, ...] = (10, 12, 14)
    lr_gamma: float = 0.5
    # Linear warm-up from warmup_factor x lr to lr over the first warmup_iters iterations.
    warmup_iters: int = 500
    warmup_factor: float = 1.0 / 3.0
    grad_clip: float = 0.0  # max global gradient norm; 0 = no clipping (the authors do not clip)
    # Mixed precision on CUDA: "bf16" (autocast) or "fp16" (autocast + GradScaler). On the CPU a
    # request is logged as a warning and the run uses float32.
    amp: str = "none"
    # A step whose loss or gradient is NaN/inf is skipped; this many in a row stop the run.
    max_nonfinite_steps: int = 5
    # Start from a whole-model checkpoint (ours or the authors' dtu_best.ckpt); it holds the
    # backbones too, so the two weight files below are then optional.
    init_from: str | None = None
    mono_weights: str | None = None  # depth_anything_v2_vit{s,b,l}.pth
    edge_weights: str | None = None  # TEED_model.pth
    # Tests and the CPU demo only: train with random frozen backbones (warned loudly).
    random_backbones: bool = False


@dataclass
class LogConfig:
    """Run folder, TensorBoard, progress bar and checkpoints."""

    run_dir: str = MISSING  # config.yaml, checkpoints/, tb/ go here
    summary_every: int = 100  # steps between scalar summaries
    image_every: int = 1000  # steps between image summaries (0 = never; validation logs images too)
    checkpoint_every: int = 0  # steps between extra checkpoints (0 = at epoch ends and at the stop only)
    keep_last: int = 3  # step checkpoints kept (best.pt is kept apart)
    best_metric: str = "abs_depth_error"  # validation key that selects best.pt
    best_mode: str = "min"
    progress: bool = True  # tqdm bar on rank 0
    error_vis_max: float = 20.0  # depth error drawn white in the error image (dataset units, mm)
    # A new run (no --resume) into a run_dir that holds an earlier run (config.yaml or checkpoints) is an
    # error unless this is true; then the earlier config.yaml, checkpoints/ and tb/ are moved to
    # run_dir/.previous-run/ at the start and deleted once the new run has saved its first checkpoint.
    overwrite: bool = False


@dataclass
class RunConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    log: LogConfig = field(default_factory=LogConfig)


def load_run_config(path: str | Path | None, overrides: list[str] | None = None) -> RunConfig:
    """Defaults, then the YAML file, then the dotted overrides (errors name the key).

    ``path`` is a YAML file or a shipped preset (``dtu``, ``configs/dtu.yaml``: see
    :func:`monomvsnet.resources.preset_path`).
    """
    return load_config(RunConfig, preset_path(path) if path is not None else None, overrides)


def dataset_config(cfg: DataConfig, split: str) -> tuple[str, MVSDataConfig]:
    """The loader name and its typed config of split ``"train"`` or ``"val"``.

    Raises:
        ConfigError: unknown dataset name, unknown or wrongly typed field, missing required field,
            each naming the dotted key (``data.train.fields.num_views``).
    """
    section = cfg.train if split == "train" else cfg.val
    prefix = f"data.{split}"
    name = section.name
    fields = dict(section.fields)
    if split == "val":
        name = name or cfg.train.name
        fields = {**cfg.train.fields, **fields}
    if not name:
        raise ConfigError(f"{prefix}.name: required (one of {sorted(DATASETS)})")
    if name not in DATASETS:
        raise ConfigError(f"{prefix}.name: unknown dataset {name!r}; choose one of {sorted(DATASETS)}")
    config_class = DATASETS[name].config_class
    placeholders = {
        f.name: MISSING
        for f in dataclasses.fields(config_class)
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    }
    ds_cfg = merge(config_class(**placeholders), fields, f"{prefix}.fields")
    check_required(ds_cfg, f"{prefix}.fields")
    return name, ds_cfg


PREVIOUS_RUN = ".previous-run"  # where log.overwrite=true keeps the earlier run until the first checkpoint


def earlier_run(run_dir: str | os.PathLike) -> list[str]:
    """What in ``run_dir`` belongs to an earlier run: ``config.yaml`` and ``checkpoints/*.pt``."""
    run_dir = Path(run_dir)
    found = ["config.yaml"] if (run_dir / "config.yaml").is_file() else []
    folder = run_dir / "checkpoints"
    checkpoints = sorted(folder.glob("*.pt")) if folder.is_dir() else []
    if checkpoints:
        found.append(f"{len(checkpoints)} checkpoint(s) in checkpoints/")
    return found


def check_run_dir(log: LogConfig, resuming: bool = False) -> None:
    """Refuse a new run into a ``log.run_dir`` that holds an earlier one, unless ``log.overwrite``.

    Raises:
        ConfigError: naming the folder, what is there, and the three ways on.
    """
    if resuming or log.run_dir == MISSING:
        return
    found = earlier_run(log.run_dir)
    if found and not log.overwrite:
        raise ConfigError(
            f"log.run_dir={log.run_dir} already holds a run ({', '.join(found)}): continue it with "
            f"--resume {log.run_dir}, choose another log.run_dir, or set log.overwrite=true to start over "
            "(the earlier run is deleted once the new one has saved its first checkpoint)"
        )


def _choice(value: str, allowed: tuple[str, ...], key: str) -> None:
    if value not in allowed:
        raise ConfigError(f"{key}={value!r}; expected one of {allowed}")


def _positive(cfg: Any, names: tuple[str, ...], prefix: str, minimum: int = 1) -> None:
    for name in names:
        if getattr(cfg, name) < minimum:
            raise ConfigError(f"{prefix}.{name}={getattr(cfg, name)} must be >= {minimum}")


def _need_file(path: str | None, key: str, what: str) -> None:
    if path is None or path == MISSING:
        raise ConfigError(f"{key}: required ({what}); set it, or train.init_from, or train.random_backbones")
    if not os.path.isfile(path):
        raise ConfigError(f"{key}: file not found: {path} ({what})")


def missing_keys(obj: Any, prefix: str = "") -> list[str]:
    """Dotted keys still set to ``"???"``, inside dataclasses and free-form dicts (dataset fields)."""
    if dataclasses.is_dataclass(obj):
        items = [(f.name, getattr(obj, f.name)) for f in dataclasses.fields(obj)]
    elif isinstance(obj, dict):
        items = list(obj.items())
    else:
        return []
    out = []
    for name, value in items:
        key = f"{prefix}.{name}" if prefix else name
        out += [key] if isinstance(value, str) and value == MISSING else missing_keys(value, key)
    return out


def check_run_config(cfg: RunConfig, resuming: bool = False) -> None:
    """Every check that needs no data: values, weight files, dataset folders. Runs before any work.

    Args:
        cfg: the merged configuration.
        resuming: the run continues from its own checkpoint, which holds the backbones, so no
            weight file is needed.

    Raises:
        ConfigError: naming the dotted key of the first problem found.
    """
    missing = missing_keys(cfg)
    if missing:
        raise ConfigError(f"required config value(s) not set: {missing} (set them in the YAML or as K=V)")
    t, log = cfg.train, cfg.log
    _choice(t.amp, AMP_MODES, "train.amp")
    _choice(t.device, DEVICES, "train.device")
    _choice(log.best_mode, BEST_MODES, "log.best_mode")
    _positive(t, ("epochs", "batch_size", "max_nonfinite_steps"), "train")
    _positive(log, ("summary_every", "keep_last"), "log")
    _positive(log, ("image_every", "checkpoint_every"), "log", minimum=0)
    _positive(cfg.data, ("num_workers",), "data", minimum=0)
    _positive(t, ("warmup_iters",), "train", minimum=0)
    if t.max_steps is not None and t.max_steps < 1:
        raise ConfigError(f"train.max_steps={t.max_steps} must be >= 1 (or null for no limit)")
    if t.lr <= 0 or t.weight_decay < 0 or t.grad_clip < 0 or not 0 < t.warmup_factor <= 1:
        raise ConfigError("train: need lr > 0, weight_decay >= 0, grad_clip >= 0, 0 < warmup_factor <= 1")
    if list(t.milestones) != sorted(t.milestones):
        raise ConfigError(f"train.milestones={list(t.milestones)} must be increasing")
    if t.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise ConfigError("train.device='cuda' but CUDA is not available (use auto or cpu)")
    check_run_dir(log, resuming)

    # Weight files first: a wrong path must fail before any data is touched. A resumed run takes
    # every weight from its own checkpoint.
    if not resuming:
        if t.init_from is not None and not os.path.isfile(t.init_from):
            raise ConfigError(f"train.init_from: file not found: {t.init_from}")
        if not (t.random_backbones or t.init_from):
            if cfg.model.needs_mono:
                what = f"depth_anything_v2_{cfg.model.mono_encoder}.pth"
                _need_file(t.mono_weights, "train.mono_weights", what)
            if cfg.model.needs_edge:
                _need_file(t.edge_weights, "train.edge_weights", "TEED_model.pth")
        for key in ("mono_weights", "edge_weights"):
            path = getattr(t, key)
            if path is not None and t.random_backbones:
                raise ConfigError(f"train.{key} is set but train.random_backbones=true; choose one")
            if path is not None and not os.path.isfile(path):
                raise ConfigError(f"train.{key}: file not found: {path}")

    splits = ["train"] + (["val"] if cfg.data.val is not None else [])
    for split in splits:
        _, ds_cfg = dataset_config(cfg.data, split)
        if not os.path.isdir(ds_cfg.root):
            raise ConfigError(f"data.{split}.fields.root: dataset folder not found: {ds_cfg.root}")
        scans = ds_cfg.scans
        if isinstance(scans, str):  # a list file: as given, else a shipped split list
            try:
                split_list(scans)
            except ConfigError as exc:
                raise ConfigError(f"data.{split}.fields.scans: {exc}") from None
