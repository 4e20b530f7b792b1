"""Which folders and files the project owns, so that nothing it did not make is replaced or deleted.

Every folder that a command writes as a unit (test.py's output, fusion's output folder, a
colmap2mvs scene, a reconstruct workspace, the demo's folder, a training run) carries the marker
``.monomvsnet.json``: what made it (``kind``), when, with which command, and the files it made::

    {"made_by": "monomvsnet", "version": "0.1.0", "kind": "inference", "created": "...Z",
     "command": ["test.py", "--config", ...], "files": {"scan1/depth_est/00000000.pfm": "inference",
     "mvsnet001_l3.ply": "fusion:scan1", ...}}

The rules (:func:`check_output_folder`, :func:`check_owned_file`):

- a command replaces only a folder whose marker names its own kind, and only when every file in it
  is listed in the marker (a file the user added is named in the error);
- a folder without the marker that is not empty is never replaced;
- a folder that contains or lies inside one of the run's inputs, the current directory, the home
  directory or any folder above them is refused as an output;
- a single file (a fused PLY) is replaced or deleted only if the marker of its folder lists it as
  made by the same command for the same scan.

To replace such a folder anyway, move or delete it by hand (``rm -r OUT``) and rerun.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import importlib.metadata
import json
import logging
import os
import sys
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path

from .atomic import atomic_write_json, is_temporary, remove_dir, staging_dir_for
from .errors import UserError

logger = logging.getLogger(__name__)

MARKER = ".monomvsnet.json"
# Files that file managers put into any folder they show; they never stop a replacement.
IGNORED_NAMES = frozenset({".DS_Store", "Thumbs.db", "desktop.ini"})

PathLike = str | os.PathLike


def _version() -> str:
    """The installed package's version (read from its metadata: utils does not import the package root)."""
    try:
        return importlib.metadata.version("monomvsnet")
    except importlib.metadata.PackageNotFoundError:  # a source tree that is not installed
        return "unknown"


def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def read_marker(folder: PathLike) -> dict | None:
    """The marker of ``folder``, or None where there is none or it is not one of ours (unreadable JSON,
    another ``made_by``, no ``files`` table)."""
    path = Path(folder) / MARKER
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    if (
        not isinstance(data, dict)
        or data.get("made_by") != "monomvsnet"
        or not isinstance(data.get("files"), dict)
    ):
        return None
    return data


def files_under(folder: PathLike) -> list[str]:
    """Every file under ``folder`` as a relative POSIX path (the marker and file-manager files left out)."""
    folder = Path(folder)
    out = []
    for path in sorted(folder.rglob("*")):
        if (path.is_file() or path.is_symlink()) and path.name not in IGNORED_NAMES and path.name != MARKER:
            out.append(path.relative_to(folder).as_posix())
    return out


def marker_record(kind: str, files: Mapping[str, str]) -> dict:
    """The marker's content for a folder of ``kind`` holding ``files`` (relative path -> maker)."""
    return {
        "made_by": "monomvsnet",
        "version": _version(),
        "kind": kind,
        "created": _now(),
        "command": [Path(sys.argv[0]).name, *sys.argv[1:]] if sys.argv and sys.argv[0] else [],
        "files": dict(sorted(files.items())),
    }


def mark_folder(folder: PathLike, kind: str, parts: Iterable[str] | None = None) -> None:
    """Write the marker of a folder that a run of ``kind`` made: every file in it is the run's, or, with
    ``parts``, every file in or under those entries of the folder (a workspace that holds the user's files
    beside the run's)."""
    folder = Path(folder)
    files = files_under(folder)
    if parts is not None:
        prefixes = tuple(parts)
        files = [f for f in files if f in prefixes or f.startswith(tuple(p + "/" for p in prefixes))]
    atomic_write_json(folder / MARKER, marker_record(kind, {f: kind for f in files}))


@contextlib.contextmanager
def _locked(folder: Path) -> Iterator[None]:
    """An exclusive lock on ``folder`` (several fusions may record files in one folder at once)."""
    try:
        import fcntl
    except ImportError:  # not POSIX: no lock
        yield
        return
    if _key(folder) in _HELD:  # this process holds the folder's run lock: no other can write it
        yield
        return
    fd = os.open(folder, os.O_RDONLY)  # the folder itself: no lock file left behind
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def record_files(folder: PathLike, kind: str, entries: Mapping[str, str], forget: Iterable[str] = ()) -> None:
    """Add ``entries`` (relative path -> maker, e.g. ``"fusion:scan1"``) to the marker of ``folder``, and
    drop the paths in ``forget`` (files the run deleted). A folder without a marker gets one of ``kind``
    that lists only these files."""
    folder = Path(folder)
    with _locked(folder):
        marker = read_marker(folder) or marker_record(kind, {})
        files = dict(marker["files"])
        for rel in forget:
            files.pop(rel, None)
        files.update(entries)
        marker["files"] = dict(sorted(files.items()))
        atomic_write_json(folder / MARKER, marker)


def owner_of(folder: PathLike, rel: str) -> str | None:
    """Which command made ``folder/rel`` according to the folder's marker (None: not one of ours)."""
    marker = read_marker(folder)
    return None if marker is None else marker["files"].get(Path(rel).as_posix())


def _resolved(path: PathLike) -> Path:
    return Path(os.path.abspath(os.path.realpath(os.fspath(path))))


def _overlap(a: Path, b: Path) -> str | None:
    """How ``a`` and ``b`` overlap: "is", "contains", "is inside", or None."""
    if a == b:
        return "is"
    if a in b.parents:
        return "contains"
    if b in a.parents:
        return "is inside"
    return None


def check_not_protected(dest: PathLike, option: str, error: type[UserError] = UserError) -> None:
    """Refuse the current directory, the home directory or a folder above one of them as an output."""
    target = _resolved(dest)
    places = {"the current directory": Path.cwd()}
    with contextlib.suppress(RuntimeError, KeyError):
        places["the home directory"] = Path.home()
    for what, place in places.items():
        place = _resolved(place)
        if target == place or target in place.parents:
            relation = "is" if target == place else "contains"
            raise error(
                f"{option}={dest} {relation} {what} ({place}): an output folder is replaced as a whole, so "
                "choose a folder of its own, e.g. a new subfolder"
            )


def check_inputs_apart(
    dest: PathLike,
    inputs: Mapping[str, PathLike | None],
    option: str,
    error: type[UserError] = UserError,
    *,
    parts: Iterable[str] | None = None,
    inside_ok: bool = False,
) -> None:
    """Refuse an output folder that is, contains or lies inside one of the run's inputs (name -> path).

    Args:
        parts: the entries of ``dest`` that the run replaces (a training run's ``checkpoints``, ...): an
            input elsewhere in ``dest`` is left alone and so allowed.
        inside_ok: allow ``dest`` inside an input (a COLMAP workspace given as MODEL holding the output).
    """
    target = _resolved(dest)
    for name, path in inputs.items():
        if path is None or os.fspath(path) == "":
            continue
        source = _resolved(path)
        relation = _overlap(target, source)
        if relation == "contains" and parts is not None:
            if not any(_overlap(target / part, source) in ("is", "contains") for part in parts):
                continue
        if relation == "is inside" and inside_ok:
            continue
        if relation is not None:
            raise error(
                f"{option}={dest} {relation} {name}={path}, an input of this run: outputs go to a folder "
                "apart from the inputs"
            )


def unowned_files(folder: PathLike, marker: dict) -> list[str]:
    """The files under ``folder`` that its marker does not list (temporaries of killed runs excluded)."""
    listed = marker["files"]
    return [f for f in files_under(folder) if f not in listed and not is_temporary(Path(f).name)]


def check_output_folder(
    dest: PathLike,
    kind: str,
    *,
    replace: bool,
    option: str,
    hint: str,
    inputs: Mapping[str, PathLike | None] | None = None,
    error: type[UserError] = UserError,
    look_in: PathLike | None = None,
) -> bool:
    """Check that the unit folder ``dest`` may receive a run of ``kind``; raise ``error`` otherwise.

    Args:
        dest: the output folder (it may not exist yet).
        kind: what the run makes ("inference", "colmap2mvs", ...).
        replace: the user asked to replace an earlier run (``overwrite=true`` / ``--overwrite``).
        option: how the user named the folder, for the message (``output_dir``, ``OUT``).
        hint: how to ask for the replacement (``set overwrite=true to replace it``), for the message.
        inputs: the run's inputs, name -> path (:func:`check_inputs_apart`).
        error: the command's error class.
        look_in: where the earlier run's files are, if not in ``dest`` (a swap cut short moved them).

    Returns:
        whether ``dest`` holds an earlier run of ``kind`` that the run will replace.
    """
    check_not_protected(dest, option, error)
    check_inputs_apart(dest, inputs or {}, option, error)
    where = Path(look_in) if look_in is not None else Path(dest)
    if not where.exists() and not where.is_symlink():
        return False
    if not where.is_dir():
        raise error(f"{option}={dest}: exists and is not a folder")
    if not any(where.iterdir()):
        return False
    marker = read_marker(where)
    if marker is None:
        what = "is not empty" if not replace else "is not empty and was not made by monomvsnet"
        raise error(
            f"{option}={dest} {what} (no {MARKER} in it): it is never replaced; choose a new or empty "
            "folder, or move it away by hand if you mean to replace it"
        )
    if marker.get("kind") != kind:
        raise error(
            f"{option}={dest} holds the output of another command ({marker.get('kind')}, {MARKER}), not "
            f"a {kind} run: choose another folder"
        )
    if not replace:
        raise error(f"{option}={dest} already holds an earlier run: {hint}, or choose another folder")
    foreign = unowned_files(where, marker)
    if foreign:
        shown = ", ".join(foreign[:3]) + (f" and {len(foreign) - 3} more" if len(foreign) > 3 else "")
        raise error(
            f"{option}={dest} holds files that monomvsnet did not make ({shown}): they would be deleted with "
            "the earlier run; move them out of the folder first"
        )
    return True


def check_owned_file(
    folder: PathLike, rel: str, maker: str, option: str, error: type[UserError] = UserError
) -> bool:
    """Whether the existing file ``folder/rel`` may be replaced (or deleted) by a run that makes ``maker``
    (e.g. ``"fusion:scan1"``): the marker of ``folder`` must list it as such. A missing file: False.

    Raises:
        error: the file exists and is not listed as ``maker``'s (naming what made it, if anything).
    """
    path = Path(folder) / rel
    if not path.exists() and not path.is_symlink():
        return False
    owner = owner_of(folder, rel)
    if owner != maker:
        made = (
            f"made by {owner.replace(':', ' of ')}" if owner else f"not made by monomvsnet (not in {MARKER})"
        )
        raise error(
            f"{option}: {path} exists and is {made}; this run would replace it: choose another name or move "
            "the file away"
        )
    return True


# ------------------------------------------------------------------------------------ one run at a time


# The folders whose run lock this process holds (device, inode) -> descriptor. flock locks of one process
# through two descriptors exclude each other, so the record lock (_locked) is skipped inside them.
_HELD: dict[tuple[int, int], int] = {}


def _key(folder: Path) -> tuple[int, int]:
    st = os.stat(folder)
    return st.st_dev, st.st_ino


def release_lock(fd: int) -> None:
    """Release a lock of :func:`claim_staging` or :func:`lock_folder` (close its descriptor)."""
    for key, held in list(_HELD.items()):
        if held == fd:
            del _HELD[key]
    os.close(fd)


def _try_lock(folder: Path) -> int | None:
    """An exclusive, non-blocking lock on ``folder`` (its descriptor), or None if another process holds
    one. Not POSIX: always granted (no lock)."""
    try:
        import fcntl
    except ImportError:
        return os.open(folder, os.O_RDONLY)
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    return fd


def claim_staging(dest: PathLike, option: str, error: type[UserError] = UserError) -> tuple[Path, int]:
    """Create the empty staging folder of ``dest`` (:func:`monomvsnet.utils.atomic.staging_dir_for`) and
    lock it for this process until the returned descriptor is closed (the lock also ends with the process).

    A staging folder that no process holds is the remains of a killed run: it is deleted first (with a
    warning). One that another process holds is refused: two runs into one folder would delete each other's
    work.

    Returns:
        the staging folder and the lock's descriptor (:func:`release_lock` when the run has ended).
    """
    staging = staging_dir_for(dest)
    busy = error(
        f"{option}={dest}: another run is writing into it now (its staging folder {staging} is in use); "
        "wait for that run to end or choose another folder"
    )
    if staging.is_dir():
        fd = _try_lock(staging)
        if fd is None:
            raise busy
        os.close(fd)
    if staging.exists() or staging.is_symlink():
        remove_dir(staging)
        logger.warning("removed %s, the unfinished output of an interrupted run", staging)
    staging.parent.mkdir(parents=True, exist_ok=True)
    try:
        staging.mkdir()
    except FileExistsError:  # another run made it between the check and now
        raise busy from None
    fd = _try_lock(staging)
    if fd is None:
        raise busy
    _HELD[_key(staging)] = fd
    return staging, fd


def lock_folder(folder: PathLike, option: str, error: type[UserError] = UserError) -> int:
    """Lock the existing ``folder`` for this process (until the returned descriptor is closed, or the
    process ends): a second command that writes the same folder as a whole is refused while this one runs.

    Raises:
        error: another process holds the lock (naming the folder).
    """
    fd = _try_lock(Path(folder))
    if fd is None:
        raise error(
            f"{option}={folder}: another run is writing into it now; wait for that run to end or choose "
            "another folder"
        )
    _HELD[_key(Path(folder))] = fd
    return fd
