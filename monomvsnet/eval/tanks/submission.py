"""Tanks and Temples leaderboard submission: collect ``<Scene>.ply`` and ``<Scene>.log`` per scene and write
``md5_check.txt`` (see :mod:`monomvsnet.eval.tanks`).
"""

from __future__ import annotations

import base64
import hashlib
import logging
from pathlib import Path

from ...config.io import ConfigError
from ...config.resources import shipped_split_list
from ...data.io import MVSFormatError
from ...data.ply import ply_vertex_count
from ...data.views import read_scan_list
from ...utils.atomic import atomic_copy, atomic_write_text
from ...utils.errors import UserError
from .evaluate import read_trajectory

logger = logging.getLogger(__name__)


SPLITS = ("intermediate", "advanced")


class SubmissionError(UserError, FileNotFoundError):
    """Files missing or unusable for a submission; the message lists every problem."""


def split_scenes(split: str) -> list[str]:
    """Scene names of a split, from the shipped ``datasets/tnt/{split}.txt``."""
    if split not in SPLITS:
        raise ConfigError(f"split must be one of {SPLITS}, got {split!r}")
    return read_scan_list(shipped_split_list("tnt", split))


def _find(folder: Path, scene: str, suffix: str) -> Path | None:
    for path in (folder / f"{scene}{suffix}", folder / scene / f"{scene}{suffix}"):
        if path.is_file():
            return path
    return None


def md5_base64(path: Path) -> str:
    """base64 of the file's MD5 digest (``upload_t2_results.py``'s ``md5_check.txt`` entries)."""
    digest = hashlib.md5()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return base64.b64encode(digest.digest()).decode("ascii")


def package_submission(
    input_dir: str | Path, split: str, out_dir: str | Path, logs_dir: str | Path | None = None
) -> list[Path]:
    """Collect ``<Scene>.ply`` and ``<Scene>.log`` of every scene of ``split`` into ``out_dir``.

    Args:
        input_dir: fused clouds (and logs, unless ``logs_dir`` is given).
        logs_dir: where the ``<Scene>.log`` files are (e.g. the preprocessed data's split folder).

    Returns:
        The files written, ``md5_check.txt`` last.

    Raises:
        SubmissionError: listing every missing or unusable file (nothing is written then).
    """
    input_dir, out_dir = Path(input_dir), Path(out_dir)
    logs = Path(logs_dir) if logs_dir is not None else input_dir
    problems, pairs = [], []
    for scene in split_scenes(split):
        ply, log = _find(input_dir, scene, ".ply"), _find(logs, scene, ".log")
        if ply is None:
            problems.append(f"{scene}.ply: not in {input_dir} (nor {input_dir / scene})")
        else:
            try:
                if ply_vertex_count(ply) <= 0:
                    problems.append(f"{ply}: the PLY file has no vertices")
            except MVSFormatError as exc:
                problems.append(f"{exc} (unreadable)")
        if log is None:
            problems.append(f"{scene}.log: not in {logs} (nor {logs / scene})")
        else:
            try:
                read_trajectory(log)
            except ValueError as exc:
                problems.append(str(exc))
        pairs.append((scene, ply, log))
    if problems:
        raise SubmissionError(f"cannot package the {split} submission:\n  " + "\n  ".join(problems))
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for scene, ply, log in pairs:
        for src, suffix in ((ply, ".ply"), (log, ".log")):
            dst = out_dir / f"{scene}{suffix}"
            if src.resolve() != dst.resolve():
                atomic_copy(src, dst)
            written.append(dst)
    # As upload_t2_results.py: every scene of both groups, an empty digest for a file not present.
    lines = []
    for scene in sorted(split_scenes("intermediate") + split_scenes("advanced")):
        for suffix in (".ply", ".log"):
            path = out_dir / f"{scene}{suffix}"
            lines.append(f"{scene}{suffix}###{md5_base64(path) if path.is_file() else ''}")
    atomic_write_text(out_dir / "md5_check.txt", "\n".join(lines) + "\n")
    written.append(out_dir / "md5_check.txt")
    logger.info("%s submission (%d scenes) in %s", split, len(pairs), out_dir)
    return written
