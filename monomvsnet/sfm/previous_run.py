"""An ``--overwrite`` run of ``monomvsnet-reconstruct`` as a transaction on OUT_DIR: the earlier outputs
wait in ``OUT_DIR/.previous-run/`` until the new run has succeeded, and come back when it fails or was
killed (:mod:`monomvsnet.sfm.reconstruct`).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from ..utils.atomic import remove_dir, remove_stale_temporaries
from .steps import ReconstructError

logger = logging.getLogger(__name__)

_STAGE_DIRS = ("sfm", "dense", "scene", "depth")
_STAGE_FILES = ("points.ply", "summary.json")
PREVIOUS_RUN = ".previous-run"  # --overwrite keeps the earlier outputs here until the new run succeeded


def restore_previous(out_dir: Path) -> None:
    """Put back the outputs that an ``--overwrite`` run moved aside, if it did not succeed.

    ``summary.json`` is written last: if it is there, the replacing run had finished and only the deletion
    of the aside copy was cut short. Otherwise the run's partial outputs are deleted and the earlier
    ones moved back.
    """
    previous = out_dir / PREVIOUS_RUN
    if not previous.is_dir():
        return
    if (out_dir / "summary.json").is_file():
        remove_dir(previous)
        return
    for name in _STAGE_DIRS + _STAGE_FILES:
        remove_dir(out_dir / name)
    for entry in previous.iterdir():
        os.replace(entry, out_dir / entry.name)
    previous.rmdir()
    logger.warning(
        "%s: the earlier outputs are back in place (the run that was to replace them failed)", out_dir
    )


def prepare_out_dir(out_dir: Path, overwrite: bool) -> Path | None:
    """Refuse earlier outputs without ``overwrite``; with it, move them to ``OUT_DIR/.previous-run/``.

    Returns:
        the folder holding the earlier outputs, or None if there were none.
    """
    restore_previous(out_dir)  # what a killed run left
    existing = [n for n in _STAGE_DIRS + _STAGE_FILES if (out_dir / n).exists()]
    if existing and not overwrite:
        raise ReconstructError(
            f"{out_dir} already holds outputs of an earlier run ({', '.join(existing)}): "
            "choose another folder or pass --overwrite"
        )
    out_dir.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(out_dir)
    if not existing:
        return None
    previous = out_dir / PREVIOUS_RUN
    previous.mkdir()
    for name in existing:
        os.replace(out_dir / name, previous / name)
    logger.info("--overwrite: the earlier outputs wait in %s until this run has succeeded", previous)
    return previous
