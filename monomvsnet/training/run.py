"""Run folders around the :class:`~monomvsnet.training.trainer.Trainer`: build it from a
:class:`~monomvsnet.training.config.RunConfig`, resume from a checkpoint, and the command line
(``train.py``, ``monomvsnet-train``).
"""

from __future__ import annotations

import argparse
import logging
import os
from collections.abc import Sequence
from functools import partial
from pathlib import Path

import torch
import torch.distributed as tdist
from torch.utils.data import Dataset

from ..config.io import ConfigError
from ..data.registry import DATASETS, loader_error
from ..eval.metrics import mvs_metrics, mvs_visuals
from ..models.checkpoint import build_model
from ..models.weights import load_torch_file
from ..utils.distributed import (
    DistInfo,
    init_distributed,
)
from ..utils.errors import CheckpointError, UserError, one_line, run_cli
from ..utils.process import setup_training_process
from .checkpoints import STEP_CHECKPOINT, list_checkpoints
from .config import (
    RunConfig,
    check_run_config,
    dataset_config,
    load_run_config,
)
from .losses import MonoMVSLoss
from .trainer import MODEL_INPUTS, Trainer

logger = logging.getLogger(__name__)


# ---------------------------------------------------------------------------- wiring the MVS pieces
def build_datasets(cfg: RunConfig) -> tuple[Dataset, Dataset | None]:
    """The train and (if configured) validation loaders; a loader's complaint names its config key."""
    out = []
    for split in ("train", "val"):
        if split == "val" and cfg.data.val is None:
            out.append(None)
            continue
        name, ds_cfg = dataset_config(cfg.data, split)
        try:
            out.append(DATASETS[name](ds_cfg))
        except (UserError, ValueError, OSError) as exc:
            raise loader_error(exc, f"data.{split}", name) from exc
    return out[0], out[1]


def build_trainer(
    cfg: RunConfig, checkpoint: str | Path | None = None, dist: DistInfo | None = None
) -> Trainer:
    """Process group, datasets, model (:func:`monomvsnet.models.checkpoint.build_model`), loss and
    :class:`Trainer`; resumed from ``checkpoint`` if given.

    Nothing is written: with ``checkpoint``, the model of ``cfg`` (the run's config.yaml with the
    overrides) has loaded the checkpoint when this returns, so a mismatch fails with the run untouched.
    An unreadable ``checkpoint`` falls back to the next older one (:func:`read_resume_checkpoint`).

    Raises:
        CheckpointError: no readable checkpoint, or one that does not fit the configured model.
    """
    dist = dist or init_distributed(cfg.compute.device)
    train_set, val_set = build_datasets(cfg)
    # Initialised from train.seed (the same on every rank) and the weights; a resumed run's checkpoint
    # loads every weight below.
    model = build_model(cfg.model, None if checkpoint is not None else cfg.weights, seed=cfg.train.seed)
    model.set_runtime(cfg.compute)  # how it runs (fast kernels, FPN chunks): not part of the model config
    loss = MonoMVSLoss(cfg.loss, generator=torch.Generator(device=dist.device))
    visuals = partial(mvs_visuals, error_max=cfg.log.error_vis_max)
    trainer = Trainer(cfg, model, loss, train_set, val_set, mvs_metrics, visuals, MODEL_INPUTS, dist)
    if checkpoint is not None:
        state, used, damaged = read_resume_checkpoint(checkpoint)
        try:
            trainer.load_state_dict(state, str(used))
        except CheckpointError as exc:
            raise CheckpointError(
                f"--resume: {one_line(exc)}; the overrides given with --resume must keep the architecture "
                "of the checkpoint's model (RUN_DIR/config.yaml is unchanged)"
            ) from None
        except (ValueError, KeyError, RuntimeError, TypeError) as exc:  # optimizer / scheduler state
            raise CheckpointError(
                f"--resume: {used} cannot be continued with this configuration ({one_line(exc)}); "
                "RUN_DIR/config.yaml is unchanged"
            ) from None
        if dist.is_main:
            for bad in damaged:  # out of the way of list_checkpoints, kept for inspection
                os.replace(bad, bad.with_name(bad.name + ".corrupt"))
    return trainer


TRAINING_STATE_KEYS = ("model", "optimizer", "scheduler", "scaler", "epoch", "step", "step_in_epoch", "rng")


def read_resume_checkpoint(checkpoint: str | Path) -> tuple[dict, Path, list[Path]]:
    """The training state of ``checkpoint``, or, if it is unreadable, of the newest older readable one.

    A file that torch cannot read (truncated, corrupt) or that lacks a training state is skipped with a
    warning naming it and the checkpoint used instead. Only ``checkpoints/step_*.pt`` of the same run
    folder older than ``checkpoint`` are tried.

    Returns:
        (state, the file it came from, the unreadable newer files).

    Raises:
        CheckpointError: no readable checkpoint, listing every file tried and why.
    """
    checkpoint = Path(checkpoint)
    candidates = [checkpoint]
    match = STEP_CHECKPOINT.match(checkpoint.name)
    if match and checkpoint.parent.name == "checkpoints":
        step = int(match.group(1))
        older = [p for p in list_checkpoints(checkpoint.parent.parent) if int(p.stem.split("_")[1]) < step]
        candidates += older[::-1]
    problems: list[tuple[Path, str]] = []
    for path in candidates:
        try:
            state = load_torch_file(path)
            missing = [k for k in TRAINING_STATE_KEYS if not isinstance(state, dict) or k not in state]
            if missing:
                raise CheckpointError(f"{path}: not a training checkpoint (no {', '.join(missing)})")
        except (CheckpointError, FileNotFoundError) as exc:
            problems.append((path, one_line(exc)))
            continue
        for bad, why in problems:
            logger.warning(
                "checkpoint %s is unreadable (%s): resuming from %s instead; the damaged file is renamed to "
                "%s.corrupt",
                *(bad, why, path, bad.name),
            )
        return state, path, [bad for bad, _ in problems]
    raise CheckpointError(
        "no readable checkpoint to resume from: " + "; ".join(f"{p} ({why})" for p, why in problems)
    )


def prepare(argv: Sequence[str] | None = None) -> tuple[RunConfig, Path | None]:
    """Parse the command line, merge and check the configuration (nothing is built or written yet)."""
    parser = argparse.ArgumentParser(description="Train MonoMVSNet.")  # prog: train.py or monomvsnet-train
    parser.add_argument(
        "--config",
        help="YAML file of overrides of the defaults, or a shipped preset's name (dtu, configs/dtu.yaml)",
    )
    parser.add_argument("--resume", metavar="RUN_DIR", help="continue the run in RUN_DIR exactly")
    parser.add_argument(
        "overrides", nargs="*", metavar="KEY=VALUE", help="dotted overrides, e.g. train.lr=5e-4"
    )
    args = parser.parse_args(argv)
    checkpoint = None
    if args.resume:
        if args.config:
            raise ConfigError("--resume uses RUN_DIR/config.yaml; give overrides only, not --config")
        run_dir = Path(args.resume)
        found = list_checkpoints(run_dir)
        if not (run_dir / "config.yaml").is_file() or not found:
            raise ConfigError(f"--resume {run_dir}: no config.yaml or no checkpoints/step_*.pt there")
        cfg, checkpoint = load_run_config(run_dir / "config.yaml", args.overrides), found[-1]
        cfg.log.run_dir = str(run_dir)
    else:
        cfg = load_run_config(args.config, args.overrides)
    check_run_config(cfg, resuming=checkpoint is not None)
    return cfg, checkpoint


def cli_main(argv: Sequence[str] | None = None, prog: str = "monomvsnet-train") -> int:
    """``train.py`` under the CLI error contract (:func:`~monomvsnet.utils.errors.run_cli`): the exit
    status.

    The process keeps freed memory for reuse (:func:`monomvsnet.utils.process.setup_training_process`): every
    step allocates the same large activations again, which glibc's default policy hands back to the
    system and page-faults afresh (320x256, 3 views, batch 2: about 0.93x the step time at the same
    peak RSS; docs/performance.md, "Memory policy"). Each torchrun worker runs this too.
    """

    def run(args: list[str]) -> int:
        setup_training_process()
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
        main(args)
        return 0

    return run_cli(run, argv, prog=prog)


def main(argv: Sequence[str] | None = None) -> Trainer:
    """``train.py``: check the configuration, build everything, train (errors are raised)."""
    return train(*prepare(argv))


def train(cfg: RunConfig, checkpoint: str | Path | None = None) -> Trainer:
    """Build everything of a checked configuration (:func:`check_run_config`) and train; resume from
    ``checkpoint`` if given. Sets torch's CPU thread count when ``compute.threads`` asks for one."""
    if cfg.compute.threads:
        torch.set_num_threads(cfg.compute.threads)
    trainer = build_trainer(cfg, checkpoint)
    try:
        trainer.fit()
    finally:
        trainer.close()
        if tdist.is_initialized():
            tdist.destroy_process_group()
    return trainer
