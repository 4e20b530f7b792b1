"""An ``--overwrite`` run of ``monomvsnet-reconstruct`` as a transaction on OUT_DIR: the earlier outputs
wait in ``OUT_DIR/.previous-run/`` until the new run has succeeded, and come back when it fails or was
killed (:mod:`monomvsnet.sfm.reconstruct`).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from ..utils.atomic import remove_dir, remove_stale_temporaries
from ..utils.run_dir import MARKER, check_inputs_apart, check_not_protected, files_under, read_marker
from .steps import ReconstructError

logger = logging.getLogger(__name__)

_STAGE_DIRS = ("sfm", "dense", "scene", "depth")
_STAGE_FILES = ("points.ply", "summary.json")
OUTPUT_PARTS = _STAGE_DIRS + _STAGE_FILES  # what a run writes into OUT_DIR; nothing else there is touched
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
    for name in OUTPUT_PARTS:
        remove_dir(out_dir / name)
    for entry in previous.iterdir():
        os.replace(entry, out_dir / entry.name)
    previous.rmdir()
    logger.warning(
        "%s: the earlier outputs are back in place (the run that was to replace them failed)", out_dir
    )


def check_out_dir(out_dir: Path, image_dir: Path) -> None:
    """Refuse an OUT_DIR that is the working or home directory (or above one), that is or lies inside
    IMAGES_DIR, or one of whose output parts holds IMAGES_DIR."""
    check_not_protected(out_dir, "OUT_DIR", ReconstructError)
    check_inputs_apart(out_dir, {"IMAGES_DIR": image_dir}, "OUT_DIR", ReconstructError)
    for name in OUTPUT_PARTS:
        check_inputs_apart(out_dir / name, {"IMAGES_DIR": image_dir}, f"OUT_DIR/{name}", ReconstructError)


def prepare_out_dir(out_dir: Path, overwrite: bool) -> Path | None:
    """Refuse earlier outputs without ``overwrite``, and with it outputs that the marker of OUT_DIR does
    not list as this command's (:mod:`monomvsnet.utils.run_dir`); move the earlier outputs to
    ``OUT_DIR/.previous-run/``.

    Returns:
        the folder holding the earlier outputs, or None if there were none.
    """
    restore_previous(out_dir)  # what a killed run left
    existing = [n for n in OUTPUT_PARTS if (out_dir / n).exists()]
    if existing and not overwrite:
        raise ReconstructError(
            f"{out_dir} already holds outputs of an earlier run ({', '.join(existing)}): "
            "choose another folder or pass --overwrite"
        )
    marker = read_marker(out_dir)
    if existing and (marker is None or marker.get("kind") != "reconstruct"):
        raise ReconstructError(
            f"{out_dir} holds {', '.join(existing)} but no {MARKER} of monomvsnet-reconstruct: they were not "
            "made by this command and are not replaced; move them away by hand or choose another folder"
        )
    if existing:
        listed = marker["files"]
        foreign = [
            f"{name}/{f}"
            for name in existing
            if (out_dir / name).is_dir()
            for f in files_under(out_dir / name)
            if f"{name}/{f}" not in listed
        ] + [name for name in existing if (out_dir / name).is_file() and name not in listed]
        if foreign:
            raise ReconstructError(
                f"{out_dir}: {', '.join(foreign[:3])}{' ...' if len(foreign) > 3 else ''} were not made by "
                "monomvsnet-reconstruct; --overwrite would delete them: move them out first"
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
