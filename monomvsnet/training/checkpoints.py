"""The run folder and checkpoints of a :class:`~monomvsnet.training.trainer.Trainer`: opening the folder
(stale temporaries out, an earlier run moved aside under ``log.overwrite=true``, config.yaml, the
TensorBoard writer), the full training state and its restore, the step checkpoints and ``best.pt``.

The failure behaviour (atomic writes, the earlier run kept until the first checkpoint, the fallback past an
unreadable checkpoint on ``--resume``) is described in :mod:`monomvsnet.training.trainer`.
"""

from __future__ import annotations

import logging
import math
import os
import re
from pathlib import Path

from torch.utils.tensorboard import SummaryWriter

from ..config.io import ConfigError, save_yaml, to_dict
from ..models.checkpoint import RANDOM_BACKBONES_WARNING, atomic_torch_save
from ..models.weights import check_and_load_state_dict
from ..utils.atomic import remove_dir, remove_stale_temporaries
from ..utils.distributed import capture_rng_state, gather_objects, restore_rng_state
from ..utils.run_dir import lock_folder, mark_folder
from .config import PREVIOUS_RUN, RUN_PARTS, check_run_dir, earlier_run

logger = logging.getLogger(__name__)

STEP_CHECKPOINT = re.compile(r"^step_(\d+)\.pt$")


class CheckpointMixin:
    """The run-folder and checkpoint methods of :class:`~monomvsnet.training.trainer.Trainer`, which sets
    the attributes they use."""

    def open_run_dir(self) -> None:
        """Rank 0, before the first step: stale temporaries out, the earlier run aside (log.overwrite),
        then config.yaml (atomically) and the TensorBoard writer.

        Raises:
            ConfigError: a new run into a folder that holds one, without ``log.overwrite=true``.
        """
        self._opened = True
        run, folder = self.run_dir, self.run_dir / "checkpoints"
        run.mkdir(parents=True, exist_ok=True)
        # Held while the trainer lives: a second train.py (or --resume) into RUN is refused meanwhile.
        self._run_lock = lock_folder(run, "log.run_dir", ConfigError)
        remove_stale_temporaries(run)
        remove_stale_temporaries(folder)
        if not self.resumed:
            check_run_dir(self.cfg.log)
            if earlier_run(run) or (run / PREVIOUS_RUN).exists():
                self._move_previous_run_aside()
        folder.mkdir(parents=True, exist_ok=True)
        save_yaml(self.cfg, run / "config.yaml")
        mark_folder(run, "training", RUN_PARTS)
        self.writer = SummaryWriter(str(run / "tb"))
        if self.cfg.weights.random:
            self.writer.add_text("warnings/random_backbones", RANDOM_BACKBONES_WARNING, 0)

    def _move_previous_run_aside(self) -> None:
        """log.overwrite=true: the earlier config.yaml, checkpoints/ and tb/ into RUN/.previous-run/."""
        run = self.run_dir
        previous = run / PREVIOUS_RUN
        parts = RUN_PARTS
        if previous.exists():
            if list_checkpoints(run) or (run / "checkpoints" / "best.pt").exists():
                remove_dir(previous)  # what is in the run folder now is newer: keep that one
            else:  # an overwrite run that died before its first checkpoint: the real run is the aside one
                for name in parts:
                    remove_dir(run / name)
                self._previous = previous
                return
        previous.mkdir(parents=True)
        for name in parts:
            if (run / name).exists():
                os.replace(run / name, previous / name)
        self._previous = previous
        logger.warning(
            "log.overwrite=true: moved the earlier run in %s (config.yaml, checkpoints/, tb/) to %s; it is "
            "deleted once this run has saved its first checkpoint",
            run,
            previous,
        )

    def _update_best(self, val: dict[str, float] | None) -> bool:
        key, mode = self.cfg.log.best_metric, self.cfg.log.best_mode
        value = None if val is None else val.get(key)
        if value is None or not math.isfinite(value):
            return False
        if self.best is None or (value < self.best if mode == "min" else value > self.best):
            self.best = value
            return True
        return False

    def state_dict(self) -> dict:
        """The full training state (a collective call under DDP: every rank's RNG states are gathered)."""
        rngs = gather_objects(capture_rng_state(self._generators(), self.device), self.dist)
        return {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "epoch": self.epoch,
            "step": self.step,
            "step_in_epoch": self.step_in_epoch,
            "best": self.best,
            "world_size": self.dist.world_size,
            "rng": rngs,
            "config": to_dict(self.cfg),
        }

    def load_state_dict(self, state: dict, source: str = "checkpoint") -> None:
        """Continue from :meth:`state_dict` (RNG states last, so nothing after this draws before training)."""
        check_and_load_state_dict(self.model, state["model"], source)
        self.optimizer.load_state_dict(state["optimizer"])
        for group in self.optimizer.param_groups:  # a checkpoint's group settings replace ours; keep this one
            group["foreach"] = self.optimizer.defaults["foreach"]
        self.scheduler.load_state_dict(state["scheduler"])
        if state["scaler"]:
            self.scaler.load_state_dict(state["scaler"])
        self.epoch, self.step, self.step_in_epoch = state["epoch"], state["step"], state["step_in_epoch"]
        self.best = state["best"]
        self.resumed = True
        if state["world_size"] == self.dist.world_size:
            restore_rng_state(state["rng"][self.dist.rank], self._generators(), self.device)
        else:
            logger.warning(
                "%s was written by %d processes, this run has %d: the data order and random streams "
                "continue differently from the original run",
                *(source, state["world_size"], self.dist.world_size),
            )
        logger.info("resumed from %s at epoch %d, step %d", source, self.epoch, self.step)

    def save_checkpoint(self, best: bool = False) -> Path:
        """Write ``checkpoints/step_{step:08d}.pt`` (and ``best.pt``) on rank 0, atomically; keep the last N.

        The first one of a ``log.overwrite=true`` run deletes the earlier run it replaces.
        """
        state = self.state_dict()
        folder = self.run_dir / "checkpoints"
        path = folder / f"step_{self.step:08d}.pt"
        if self.dist.is_main:
            if not self._opened:
                self.open_run_dir()
            atomic_torch_save(state, path)
            if best:
                atomic_torch_save(state, folder / "best.pt")
            for old in list_checkpoints(self.run_dir)[: -self.cfg.log.keep_last]:
                old.unlink()
            logger.info("saved %s%s", path, " (best)" if best else "")
            if self._previous is not None:
                remove_dir(self._previous)
                logger.info("deleted the earlier run %s (replaced by this one)", self._previous)
                self._previous = None
        self._saved_step = self.step
        return path


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """The step checkpoints of a run folder, oldest first."""
    folder = Path(run_dir) / "checkpoints"
    found = [(int(m.group(1)), p) for p in folder.glob("step_*.pt") if (m := STEP_CHECKPOINT.match(p.name))]
    return [p for _, p in sorted(found)]
