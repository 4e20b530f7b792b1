"""Typed configuration of a training run, and the checks that run before any work starts.

    cfg = load_run_config("configs/dtu.yaml", ["train.lr=5e-4", "model.use_cvpe=false"])
    check_run_config(cfg)               # required keys, choices, files and folders, by dotted key

A run is ``RunConfig{model, loss, data, weights, compute, train, log}``: ``model``/``loss`` are the
network's and the objective's own dataclasses (:mod:`monomvsnet.config.model`, :mod:`.losses`),
``data.train``/``data.val``, ``weights`` and ``compute`` the sections that inference shares
(:mod:`monomvsnet.config.sections`), the rest lives here. YAML files in ``configs/`` hold overrides of
these defaults only; :mod:`monomvsnet.config.io` does the merging and rejects unknown keys and wrong
types, naming the dotted key. The keys renamed when the sections were shared (:data:`RENAMED`) are still
read, with a warning naming the new key.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from ..config.io import MISSING, ConfigError, load_config, missing_keys
from ..config.model import ModelConfig
from ..config.resources import preset_path, split_list
from ..config.sections import ComputeSection, DatasetSection, WeightsSection
from ..data.common import MVSDataConfig
from ..data.registry import dataset_config as section_config
from ..utils.run_dir import MARKER, check_inputs_apart, check_not_protected, read_marker
from .losses import LossConfig

BEST_MODES = ("min", "max")
RUN_PARTS = ("config.yaml", "checkpoints", "tb")  # what a run writes into log.run_dir, nothing else
# Old key -> new key (still read, with a warning): the sections shared with inference.
RENAMED = {
    "data.train.fields.*": "data.train.*",
    "data.val.fields.*": "data.val.*",
    "train.amp": "compute.autocast",
    "train.device": "compute.device",
    "train.init_from": "weights.checkpoint",
    "train.mono_weights": "weights.mono",
    "train.edge_weights": "weights.edge",
    "train.random_backbones": "weights.random",
    "model.fast_kernels": "compute.fast_kernels",
    "model.fpn_decode_chunk": "compute.fpn_decode_chunk",
}


@dataclass
class DataConfig:
    """Training and (optional) validation data.

    ``val`` inherits everything from ``train``: its ``name`` defaults to the train name and its
    loader fields override the train fields, so a dataset root is written once.
    """

    train: DatasetSection = field(default_factory=DatasetSection)
    val: DatasetSection | None = None
    num_workers: int = 2  # DataLoader worker processes per training process


@dataclass
class TrainConfig:
    """Optimisation and schedule (defaults: the authors' DTU run, ``train_dtu.py``)."""

    seed: int = 0  # model init (same on every rank); data order, loss sampling (derived per rank)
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
    # A step whose loss or gradient is NaN/inf is skipped; this many in a row stop the run.
    max_nonfinite_steps: int = 5


@dataclass
class LogConfig:
    """Run folder, TensorBoard, progress bar and checkpoints."""

    run_dir: str = MISSING  # config.yaml, checkpoints/, tb/ go here
    summary_every: int = 100  # steps between scalar summaries
    image_every: int = 1000  # steps between image summaries (0 = never; validation logs images too)
    checkpoint_every: int = 0  # steps between extra checkpoints (0 = at epoch ends and at the stop only)
    epoch_checkpoints: bool = True  # a checkpoint at every epoch end (false: only when best.pt improves)
    keep_last: int = 3  # step checkpoints kept (best.pt is kept apart)
    best_metric: str = "abs_depth_error"  # validation key that selects best.pt
    best_mode: str = "min"
    progress: bool = True  # tqdm bar on rank 0 over the whole run (its remaining time is the run's)
    error_vis_max: float = 20.0  # depth error drawn white in the error image (dataset units, mm)
    # A new run (no --resume) into a run_dir that holds an earlier run (config.yaml or checkpoints) is an
    # error unless this is true; then the earlier config.yaml, checkpoints/ and tb/ are moved to
    # run_dir/.previous-run/ at the start and deleted once the new run has saved its first checkpoint.
    overwrite: bool = False


@dataclass
class RunConfig:
    """A training run; ``weights`` initialise the network, ``compute`` says where and how it runs."""

    RENAMED: ClassVar[dict[str, str]] = RENAMED

    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    data: DataConfig = field(default_factory=DataConfig)
    weights: WeightsSection = field(default_factory=WeightsSection)
    compute: ComputeSection = field(default_factory=ComputeSection)
    train: TrainConfig = field(default_factory=TrainConfig)
    log: LogConfig = field(default_factory=LogConfig)


def load_run_config(path: str | Path | None, overrides: list[str] | None = None) -> RunConfig:
    """Defaults, then the YAML file, then the dotted overrides (errors name the key).

    ``path`` is a YAML file or a shipped preset (``dtu``, ``configs/dtu.yaml``: see
    :func:`monomvsnet.config.resources.preset_path`).
    """
    cfg = load_config(RunConfig, preset_path(path) if path is not None else None, overrides)
    for split in ("train", "val"):  # loader fields type-checked as soon as the loader is known
        section = getattr(cfg.data, split)
        if section is not None and (section.name or cfg.data.train.name) not in ("", MISSING):
            dataset_config(cfg.data, split, required=False)
    return cfg


def dataset_config(cfg: DataConfig, split: str, required: bool = True) -> tuple[str, MVSDataConfig]:
    """The loader name and its typed config of split ``"train"`` or ``"val"`` (val inherits train's).

    Raises:
        ConfigError: unknown dataset name, unknown or wrongly typed field, missing required field,
            each naming the dotted key (``data.train.num_views``).
    """
    if split == "train":
        return section_config(cfg.train, "data.train", required=required)
    return section_config(cfg.val, "data.val", base=cfg.train, required=required)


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
    check_not_protected(log.run_dir, "log.run_dir", ConfigError)
    found = earlier_run(log.run_dir)
    if found and not log.overwrite:
        raise ConfigError(
            f"log.run_dir={log.run_dir} already holds a run ({', '.join(found)}): continue it with "
            f"--resume {log.run_dir}, choose another log.run_dir, or set log.overwrite=true to start over "
            "(the earlier run is deleted once the new one has saved its first checkpoint)"
        )
    marker = read_marker(log.run_dir)
    if marker is not None and marker.get("kind") != "training":
        raise ConfigError(
            f"log.run_dir={log.run_dir} holds the output of another command ({marker.get('kind')}, "
            f"{MARKER}): choose another log.run_dir"
        )
    if found and marker is None:
        raise ConfigError(
            f"log.run_dir={log.run_dir} holds {', '.join(found)} but no {MARKER} of a training run: "
            "log.overwrite=true replaces only a run folder that train.py made; move them away by hand or "
            "choose another log.run_dir"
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
        raise ConfigError(
            f"{key}: required ({what}); set it, or weights.checkpoint, or weights.random=true", key
        )
    if not os.path.isfile(path):
        raise ConfigError(f"{key}: file not found: {path} ({what})", key)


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
    t, log, w = cfg.train, cfg.log, cfg.weights
    cfg.compute.validate("compute")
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
    check_run_dir(log, resuming)

    # Weight files first: a wrong path must fail before any data is touched. A resumed run takes
    # every weight from its own checkpoint.
    if not resuming:
        if w.checkpoint is not None and not os.path.isfile(w.checkpoint):
            raise ConfigError(f"weights.checkpoint: file not found: {w.checkpoint}", "weights.checkpoint")
        if not (w.random or w.checkpoint):
            if cfg.model.needs_mono:
                what = f"depth_anything_v2_{cfg.model.mono_encoder}.pth"
                _need_file(w.mono, "weights.mono", what)
            if cfg.model.needs_edge:
                _need_file(w.edge, "weights.edge", "TEED_model.pth")
        for key in ("mono", "edge"):
            path = getattr(w, key)
            if path is not None and w.random:
                raise ConfigError(
                    f"weights.{key} is set but weights.random=true; choose one", f"weights.{key}"
                )
            if path is not None and not os.path.isfile(path):
                raise ConfigError(f"weights.{key}: file not found: {path}", f"weights.{key}")

    splits = ["train"] + (["val"] if cfg.data.val is not None else [])
    inputs = {f"weights.{k}": getattr(w, k) for k in ("checkpoint", "mono", "edge")}
    for split in splits:
        _, ds_cfg = dataset_config(cfg.data, split)
        inputs[f"data.{split}.root"] = ds_cfg.root
        if not os.path.isdir(ds_cfg.root):
            key = f"data.{split}.root"
            raise ConfigError(f"{key}: dataset folder not found: {ds_cfg.root}", key)
        scans = ds_cfg.scans
        if isinstance(scans, str):  # a list file: as given, else a shipped split list
            try:
                split_list(scans)
            except ConfigError as exc:
                raise ConfigError(f"data.{split}.scans: {exc}", f"data.{split}.scans") from None
    if log.run_dir != MISSING:
        # Only the run's own parts are ever replaced (an init checkpoint beside them is safe).
        check_inputs_apart(log.run_dir, inputs, "log.run_dir", ConfigError, parts=RUN_PARTS)
