"""The output folder of a run: the checks before it, the staging folder it is written into, and the swap
that replaces ``output_dir`` with it once every view is written (behaviour: :mod:`monomvsnet.inference`)."""

from __future__ import annotations

import logging
import os
from pathlib import Path

from ..config.io import MISSING, ConfigError
from ..utils.atomic import (
    aside_dir_for,
    ensure_writable_dir,
    recover_interrupted_swap,
    replace_dir,
    staging_dir_for,
)
from ..utils.run_dir import check_output_folder, claim_staging, mark_folder, release_lock
from .config import InferenceConfig

logger = logging.getLogger(__name__)


def output_target(path: str | os.PathLike) -> Path:
    """The folder a run replaces: ``output_dir``, or the folder it links to if it is a symbolic link."""
    path = Path(path)
    return path.resolve() if path.is_symlink() else path


def run_inputs(cfg: InferenceConfig) -> dict[str, str | None]:
    """The files and folders the run reads (dataset roots, weights, the ONNX model), by config key: an
    output_dir may be none of them, nor contain or lie inside one."""
    roots = cfg.dataset.fields.get("root")
    roots = roots if isinstance(roots, (list, tuple)) else [roots]
    inputs: dict[str, str | None] = {
        f"dataset.root[{i}]" if len(roots) > 1 else "dataset.root": r for i, r in enumerate(roots)
    }
    if cfg.runtime == "onnxruntime":
        inputs["onnx_model"] = cfg.onnx_model
    else:
        inputs.update({f"weights.{k}": getattr(cfg.weights, k) for k in ("checkpoint", "mono", "edge")})
    return {k: v for k, v in inputs.items() if isinstance(v, (str, os.PathLike)) and v != MISSING}


def check_earlier_run(path: Path, overwrite: bool, inputs: dict[str, str | None] | None = None) -> bool:
    """Refuse an ``output_dir`` that holds an earlier run unless ``overwrite``, and with it every folder
    that :func:`monomvsnet.utils.run_dir.check_output_folder` refuses (not made by test.py, holding files
    test.py did not make, overlapping an input, the working or home directory).

    Reads only, so that every rank can check before any of them writes. An earlier run that an
    interrupted swap moved aside (:func:`monomvsnet.utils.atomic.recover_interrupted_swap`) counts too.

    Returns:
        whether an earlier run will be replaced.
    """
    target = output_target(path)
    aside = aside_dir_for(target)
    return check_output_folder(
        path,
        "inference",
        replace=overwrite,
        option="output_dir",
        hint="set overwrite=true to replace it (as a whole, once the new run has succeeded)",
        inputs=inputs,
        error=ConfigError,
        look_in=target if target.exists() or not aside.exists() else aside,
    )


def check_output_dir(path: Path) -> tuple[Path, int]:
    """Create the run's staging folder next to ``path``, lock it for this run and prove it writable, before
    any data or weights are read (rank 0 only). A staging folder of a killed run is deleted first, one
    that another running test.py holds is refused, and an earlier result that a killed swap left moved
    aside is put back.

    Returns:
        the staging folder (:func:`monomvsnet.utils.atomic.staging_dir_for`) and its lock's descriptor
        (:func:`monomvsnet.utils.run_dir.claim_staging`).
    """
    target = output_target(path)
    staging = staging_dir_for(target)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        recover_interrupted_swap(target)
        staging, lock = claim_staging(target, "output_dir", ConfigError)
    except OSError as exc:
        raise ConfigError(
            f"output_dir={path}: not a writable folder ({exc.strerror or exc}; the run is written to "
            f"{staging} next to it and moved into place when it has succeeded)"
        ) from None
    try:
        ensure_writable_dir(staging)
    except OSError as exc:
        release_lock(lock)
        raise ConfigError(f"output_dir={path}: cannot write into {staging} ({exc.strerror or exc})") from None
    return staging, lock


def publish(staging: Path, final_dir: Path) -> None:
    """Mark the complete run in ``staging`` as inference's and move it to ``final_dir``, replacing an
    earlier run there as a whole."""
    mark_folder(staging, "inference")
    replaced = final_dir.is_dir() and any(final_dir.iterdir())
    replace_dir(staging, final_dir)
    if replaced:
        logger.info("replaced the earlier run in %s (overwrite=true)", final_dir)
