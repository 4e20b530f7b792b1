"""The run folder and checkpoints of a :class:`~monomvsnet.training.trainer.Trainer` (:class:`RunFolder`):
opening the folder (its lock, stale temporaries out, an earlier run moved aside under
``log.overwrite=true``, config.yaml, the TensorBoard writer), the step checkpoints and ``best.pt``. What a
checkpoint holds is the Trainer's :meth:`~monomvsnet.training.trainer.Trainer.state_dict`.

The failure behaviour (atomic writes, the earlier run kept until the first checkpoint, the fallback past an
unreadable checkpoint on ``--resume``) is described in :mod:`monomvsnet.training.trainer`.
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path

from torch.utils.tensorboard import SummaryWriter

from ..config.io import ConfigError, save_yaml
from ..models.checkpoint import RANDOM_BACKBONES_WARNING, atomic_torch_save
from ..utils.atomic import remove_dir, remove_stale_temporaries
from ..utils.run_dir import lock_folder, mark_folder, release_lock
from .config import PREVIOUS_RUN, RUN_PARTS, RunConfig, check_run_dir, earlier_run

logger = logging.getLogger(__name__)

STEP_CHECKPOINT = re.compile(r"^step_(\d+)\.pt$")


class RunFolder:
    """``log.run_dir`` of a training run: opened by rank 0 before its first step, then one checkpoint per
    save (written by rank 0; every rank gets its path).

    Args:
        cfg: the run configuration (``log`` says where and how; the whole of it goes into config.yaml).
        is_main: whether this process writes (rank 0).
    """

    def __init__(self, cfg: RunConfig, is_main: bool) -> None:
        self.cfg, self.is_main = cfg, is_main
        self.root = Path(cfg.log.run_dir)
        self.checkpoints = self.root / "checkpoints"
        self.opened = False
        self.previous: Path | None = None  # the earlier run, moved aside until our first checkpoint
        self._lock = None

    def open(self, resumed: bool) -> SummaryWriter:
        """Rank 0, before the first step: stale temporaries out, the earlier run aside (log.overwrite),
        then config.yaml (atomically); returns the TensorBoard writer of ``tb/``.

        Args:
            resumed: the run continues a checkpoint of this folder (no check for an earlier run).

        Raises:
            ConfigError: a new run into a folder that holds one, without ``log.overwrite=true``.
        """
        self.opened = True
        run, folder = self.root, self.checkpoints
        run.mkdir(parents=True, exist_ok=True)
        # Held while the trainer lives: a second train.py (or --resume) into RUN is refused meanwhile.
        self._lock = lock_folder(run, "log.run_dir", ConfigError)
        remove_stale_temporaries(run)
        remove_stale_temporaries(folder)
        if not resumed:
            check_run_dir(self.cfg.log)
            if earlier_run(run) or (run / PREVIOUS_RUN).exists():
                self._move_previous_run_aside()
        folder.mkdir(parents=True, exist_ok=True)
        save_yaml(self.cfg, run / "config.yaml")
        mark_folder(run, "training", RUN_PARTS)
        writer = SummaryWriter(str(run / "tb"))
        if self.cfg.weights.random:
            writer.add_text("warnings/random_backbones", RANDOM_BACKBONES_WARNING, 0)
        return writer

    def _move_previous_run_aside(self) -> None:
        """log.overwrite=true: the earlier config.yaml, checkpoints/ and tb/ into RUN/.previous-run/."""
        run = self.root
        previous = run / PREVIOUS_RUN
        parts = RUN_PARTS
        if previous.exists():
            if list_checkpoints(run) or (run / "checkpoints" / "best.pt").exists():
                remove_dir(previous)  # what is in the run folder now is newer: keep that one
            else:  # an overwrite run that died before its first checkpoint: the real run is the aside one
                for name in parts:
                    remove_dir(run / name)
                self.previous = previous
                return
        previous.mkdir(parents=True)
        for name in parts:
            if (run / name).exists():
                os.replace(run / name, previous / name)
        self.previous = previous
        logger.warning(
            "log.overwrite=true: moved the earlier run in %s (config.yaml, checkpoints/, tb/) to %s; it is "
            "deleted once this run has saved its first checkpoint",
            run,
            previous,
        )

    def step_path(self, step: int) -> Path:
        """The checkpoint of ``step``: ``checkpoints/step_{step:08d}.pt``."""
        return self.checkpoints / f"step_{step:08d}.pt"

    def save(self, state: dict, step: int, best: bool = False) -> Path:
        """Write ``state`` as the checkpoint of ``step`` (and ``best.pt``) on rank 0, atomically; keep the
        last ``log.keep_last``. Returns its path (on every rank).

        The first one of a ``log.overwrite=true`` run deletes the earlier run it replaces.
        """
        path = self.step_path(step)
        if self.is_main:
            atomic_torch_save(state, path)
            if best:
                atomic_torch_save(state, self.checkpoints / "best.pt")
            for old in list_checkpoints(self.root)[: -self.cfg.log.keep_last]:
                old.unlink()
            logger.info("saved %s%s", path, " (best)" if best else "")
            if self.previous is not None:
                remove_dir(self.previous)
                logger.info("deleted the earlier run %s (replaced by this one)", self.previous)
                self.previous = None
        return path

    def close(self) -> None:
        """The folder's lock released (a later run may write into it)."""
        lock, self._lock = self._lock, None
        if lock is not None:
            release_lock(lock)


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """The step checkpoints of a run folder, oldest first."""
    folder = Path(run_dir) / "checkpoints"
    found = [(int(m.group(1)), p) for p in folder.glob("step_*.pt") if (m := STEP_CHECKPOINT.match(p.name))]
    return [p for _, p in sorted(found)]
