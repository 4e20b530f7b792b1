"""Atomic output: every file the package writes appears complete, or not at all, never truncated.

A writer writes a temporary file next to its destination, ``.{NAME}.{8 random chars}.tmp`` (with the
destination's extension appended for writers that choose the format by it, e.g.
``.00000000.png.k2j4x_9a.tmp.png``), flushes and fsyncs it, and renames it over ``NAME`` with
:func:`os.replace` (atomic on POSIX within one filesystem, which the same folder guarantees). On any
exception, KeyboardInterrupt included, the temporary file is removed and an existing ``NAME`` keeps its
old content. Only a hard kill (SIGKILL, power loss) can leave a temporary behind; the commands remove
those at their next start with :func:`remove_stale_temporaries`.

    atomic_write_text(path, text)             atomic_write_bytes(path, data)
    atomic_write_json(path, obj)              # NaN/inf -> null, always valid JSON
    with atomic_open(path, "wb") as f: ...    # a stream: torch.save, PLY, CSV
    with atomic_path(path) as tmp: ...        # a library that wants a file name (keeps the extension)
    atomic_copy(src, dst)

Whole folders (test.py's output, reconstruct's steps) are built in a sibling staging folder and swapped
into place by :func:`replace_dir`.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

import numpy as np

logger = logging.getLogger(__name__)

PathLike = str | os.PathLike
TEMP_SUFFIX = ".tmp"
# ".NAME." + mkstemp's 8 characters + ".tmp" [+ ".ext"]: what atomic_path creates, and only that.
TEMP_PATTERN = re.compile(r"^\..+\.[a-z0-9_]{8}\.tmp(\.[A-Za-z0-9]{1,5})?$")


def _process_umask() -> int:
    """The umask, read without changing it where Linux allows (os.umask would race with threads)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


# mkstemp creates 0600 files; outputs get the mode a plain open() would give them.
_FILE_MODE = 0o666 & ~_process_umask()


def is_temporary(name: str) -> bool:
    """Whether a file name is one of :func:`atomic_path`'s temporaries."""
    return bool(TEMP_PATTERN.match(name))


def _fsync_dir(folder: Path) -> None:
    """Make a rename in ``folder`` durable (best effort: not every filesystem supports it)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: PathLike, keep_suffix: bool = True) -> Iterator[Path]:
    """A temporary file name next to ``path``; renamed over ``path`` when the block ends without error.

    Args:
        path: the destination; its folder must exist.
        keep_suffix: end the temporary name with ``path``'s extension too (``.x.png.abcd1234.tmp.png``),
            for writers that choose the format by it (OpenCV, Open3D).

    The block writes the file (it exists, empty); it is then fsynced and renamed. On an exception in the
    block or in the rename, the temporary is removed and the exception propagates; an OSError that names
    no file (a ``write`` on a full disk) or the temporary is raised again naming ``path``.
    """
    path = Path(path)
    ext = path.suffix if keep_suffix and re.fullmatch(r"\.[A-Za-z0-9]{1,5}", path.suffix) else ""
    suffix = TEMP_SUFFIX + ext
    try:
        fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    except OSError as exc:  # name the destination, not the temporary
        raise type(exc)(exc.errno, f"failed to write the file ({exc.strerror})", os.fspath(path)) from None
    os.close(fd)
    tmp = Path(name)
    try:
        os.chmod(tmp, _FILE_MODE)
        yield tmp
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        if exc.filename is None or os.fspath(exc.filename) == os.fspath(tmp):
            # A write() failure (full disk, file-size limit) names no file, or only the temporary.
            raise type(exc)(exc.errno, exc.strerror, os.fspath(path)) from exc
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


@contextmanager
def atomic_open(path: PathLike, mode: str = "w", **kwargs: Any) -> Iterator[IO]:
    """``open(tmp, mode)`` of a temporary next to ``path``, renamed over ``path`` after the block.

    ``mode`` is "w" or "wb" (plus open()'s ``encoding``, ``newline``, ...).
    """
    if mode not in ("w", "wb", "wt"):
        raise ValueError(f"atomic_open({path}): mode must be 'w' or 'wb', got {mode!r}")
    with atomic_path(path, keep_suffix=False) as tmp:
        with open(tmp, mode, **kwargs) as f:
            yield f


def atomic_write_bytes(path: PathLike, data: bytes | bytearray | memoryview) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_open(path, "wb") as f:
        f.write(data)


def atomic_write_text(path: PathLike, text: str, encoding: str = "utf-8") -> None:
    """Write ``text`` to ``path`` atomically (no newline translation)."""
    with atomic_open(path, "w", encoding=encoding, newline="") as f:
        f.write(text)


def atomic_copy(src: PathLike, dst: PathLike) -> None:
    """Copy the bytes of ``src`` to ``dst`` atomically (FileNotFoundError naming ``src`` if missing)."""
    with open(src, "rb") as fin, atomic_open(dst, "wb") as fout:
        shutil.copyfileobj(fin, fout, 1 << 20)


def json_safe(obj: Any) -> Any:
    """``obj`` with NaN and +-inf floats replaced by None (JSON null), recursively.

    Also turns NumPy scalars and arrays into Python numbers and lists and tuples into lists; dict keys
    are kept; anything else is returned as it is (``json.dumps``'s ``default`` may handle it).
    """
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        value = float(obj)
        return value if math.isfinite(value) else None
    return obj


def json_text(obj: Any, indent: int | None = 2, default: Callable[[Any], Any] | None = None, **kwargs) -> str:
    """Strictly valid JSON of ``obj`` (after :func:`json_safe`; ``allow_nan=False``), ending in a newline."""
    return json.dumps(json_safe(obj), indent=indent, default=default, allow_nan=False, **kwargs) + "\n"


def atomic_write_json(
    path: PathLike, obj: Any, indent: int | None = 2, default: Callable[[Any], Any] | None = None, **kwargs
) -> None:
    """Write ``obj`` as JSON (:func:`json_text`: NaN/inf as null) to ``path`` atomically."""
    atomic_write_text(path, json_text(obj, indent=indent, default=default, **kwargs))


def remove_stale_temporaries(
    folder: PathLike, recursive: bool = False, targets: Iterable[str] | None = None
) -> list[Path]:
    """Delete the temporaries that killed runs left in ``folder`` (and, if ``recursive``, below it).

    Only names matching :data:`TEMP_PATTERN` are touched. Call it at the start of a run, before any
    process of that run writes into the folder (a live writer's temporary would be deleted too).

    Args:
        folder: where to look; a missing folder has none.
        recursive: also every folder below it.
        targets: only the temporaries of these destination file names (e.g. ``["scan1.ply"]``), for a
            folder that other runs may be writing other files into at the same time.

    Returns:
        the removed files (a missing folder: none).
    """
    folder = Path(folder)
    if not folder.is_dir():
        return []
    candidates = folder.rglob(".*") if recursive else folder.glob(".*")
    wanted = None if targets is None else tuple(f".{name}." for name in targets)
    removed = []
    for path in candidates:
        if not is_temporary(path.name) or (wanted is not None and not path.name.startswith(wanted)):
            continue
        if path.is_file() and not path.is_symlink():
            try:
                path.unlink()
            except FileNotFoundError:
                continue
            removed.append(path)
    if removed:
        logger.warning(
            "removed %d temporary file(s) left by an interrupted run in %s (e.g. %s)",
            len(removed),
            folder,
            removed[0].name,
        )
    return removed


# ---------------------------------------------------------------------------------------- whole folders


def ensure_writable_dir(folder: PathLike) -> None:
    """Create ``folder`` (and its parents) if needed and prove that a file can be written in it, before
    a command spends time on work it could not save.

    Raises:
        OSError: the folder cannot be created or written (the caller words the error for its setting).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryFile(dir=folder):
        pass


def staging_dir_for(dest: PathLike) -> Path:
    """The sibling folder in which a replacement of folder ``dest`` is built: ``.{name}.incomplete``.

    Deterministic, so that every process of a torchrun job finds it without communication; a folder
    of that name is always the remains of an unfinished (killed or failed) run.
    """
    dest = Path(dest)
    return dest.parent / f".{dest.name}.incomplete"


def aside_dir_for(dest: PathLike) -> Path:
    """Where :func:`replace_dir` keeps the old ``dest`` between its two renames: ``.{name}.replaced``."""
    dest = Path(dest)
    return dest.parent / f".{dest.name}.replaced"


def recover_interrupted_swap(dest: PathLike) -> None:
    """Repair what a kill during :func:`replace_dir` left: the old ``dest`` moved aside.

    If ``dest`` is missing and its aside copy exists, the swap was cut between its two renames: the old
    folder is renamed back (a warning says so). If both exist the swap had finished and the aside copy is
    deleted.
    """
    dest = Path(dest)
    aside = aside_dir_for(dest)
    if not aside.exists():
        return
    if dest.exists():
        shutil.rmtree(aside, ignore_errors=True)
    else:
        os.replace(aside, dest)
        logger.warning("%s: restored the earlier result that an interrupted run had moved aside", dest)


def remove_dir(path: PathLike) -> None:
    """Delete a folder tree (or file) if it exists."""
    path = Path(path)
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def replace_dir(staging: PathLike, dest: PathLike) -> None:
    """Move the finished folder ``staging`` to ``dest``, replacing an existing ``dest`` as a whole.

    The old ``dest`` is renamed aside, ``staging`` renamed into place, then the old one is deleted: at
    every moment ``dest`` is either all old or all new (or, for the instant between the two renames,
    missing; :func:`recover_interrupted_swap` repairs a kill in that instant). Both must be on one
    filesystem (siblings are).
    """
    staging, dest = Path(staging), Path(dest)
    aside = aside_dir_for(dest)
    remove_dir(aside)
    if dest.exists() or dest.is_symlink():
        os.replace(dest, aside)
    os.replace(staging, dest)
    _fsync_dir(dest.parent)
    remove_dir(aside)
