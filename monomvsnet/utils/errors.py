"""User-facing errors and the one error contract of every command-line entry point.

A :class:`UserError` is a problem the user can fix: a file that is missing or malformed, a config
value that is out of range, a checkpoint that does not fit. Its message names the file, key or value
at fault on one line. Every CLI runs its ``main`` through :func:`run_cli`, which turns a UserError
(and the OS errors of a path the user gave or of the storage it writes to: a full disk, a file-size
limit, a read-only or busy target) into ``error: <message>`` on stderr and exit status 2.
``--debug`` on the command line, or ``MONOMVSNET_DEBUG=1`` in the environment, shows the traceback
instead. Anything else is a bug and keeps its traceback.

Errors raised inside DataLoader worker processes reach the main process re-raised with the worker's
traceback folded into the message; :func:`one_line` recovers the original one-line message, so the
user sees the same error with ``num_workers=0`` and ``num_workers=4``.
"""

from __future__ import annotations

import errno
import os
import re
import sys
from collections.abc import Callable, Sequence

DEBUG_ENV = "MONOMVSNET_DEBUG"
EXIT_USER_ERROR = 2
EXIT_INTERRUPTED = 130

# OS errors of a path the user gave: a user error, not a bug (the message names the path).
_PATH_ERRORS = (FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError)
# Failures of the machine's storage rather than of the code: a full disk, a file-size limit, a read-only,
# busy or foreign target. Reported as one line naming the path, with what the user can do about it.
_STORAGE_ERRNOS = {
    errno.ENOSPC: "no space left on the device",
    errno.EFBIG: "file too large (a file-size limit, ulimit -f, or the file system's largest file)",
    errno.EDQUOT: "disk quota exceeded",
    errno.EROFS: "read-only file system",
    errno.EBUSY: "busy (a mount point or a file in use cannot be replaced)",
    errno.EXDEV: "on another file system than its staging folder (a mount point inside the output?)",
    errno.ENAMETOOLONG: "file name too long",
    errno.ETXTBSY: "file busy",
    errno.EIO: "input/output error of the device",
    errno.EMLINK: "too many links",
    errno.ELOOP: "too many levels of symbolic links",
}


class UserError(Exception):
    """A problem with the user's input (file, config, checkpoint); the message says what and where."""


class CheckpointError(UserError, ValueError):
    """A checkpoint or weight file that is unreadable or does not fit the model."""


def one_line(exc: BaseException) -> str:
    """The message of ``exc`` on one line (a DataLoader worker's re-raised error: the original one)."""
    text = str(exc)
    if "Original Traceback" in text:
        # torch's ExceptionWrapper: "Caught X in DataLoader worker process N.\nOriginal Traceback ...
        # \n<module>.<Class>: <message>". The message is whatever follows the last "Class: " line.
        lines = [line for line in text.splitlines() if line.strip()]
        name = re.escape(type(exc).__name__)
        for i in range(len(lines) - 1, -1, -1):
            match = re.match(rf"^(?:[\w.]+\.)?{name}: (.*)$", lines[i])
            if match:
                text = "\n".join([match.group(1), *lines[i + 1 :]])
                break
    if is_storage_error(exc):
        cause = _STORAGE_ERRNOS[exc.errno]
        text = f"{exc.filename}: {cause}" if exc.filename else f"cannot write: {cause}"
    elif isinstance(exc, _PATH_ERRORS) and getattr(exc, "filename", None) and exc.strerror:
        text = f"{exc.filename}: {exc.strerror}"
    parts = [part.strip() for part in text.splitlines() if part.strip()]
    return "; ".join(parts) or type(exc).__name__


def is_storage_error(exc: BaseException) -> bool:
    """Whether ``exc`` is an OS failure of storage (full disk, file-size limit, read-only, busy, ...)."""
    return isinstance(exc, OSError) and exc.errno in _STORAGE_ERRNOS


def debug_requested(argv: Sequence[str]) -> bool:
    return "--debug" in argv or os.environ.get(DEBUG_ENV, "") not in ("", "0")


def run_cli(
    main: Callable[[list[str]], int | None], argv: Sequence[str] | None = None, prog: str = ""
) -> int:
    """Run ``main(argv)`` under the error contract; returns the exit status (0 on success).

    Args:
        main: the entry point; it receives ``argv`` without ``--debug`` and returns an exit status
            (None = 0).
        argv: the arguments (default ``sys.argv[1:]``).
        prog: shown before ``error:`` (e.g. ``fusion.py``); empty = ``error:`` alone.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = debug_requested(argv)
    argv = [a for a in argv if a != "--debug"]
    if not debug:
        _quiet_opencv()
    prefix = f"{prog}: " if prog else ""
    restore = _terminate_as_interrupt()
    try:
        status = main(argv)
    except (UserError, *_PATH_ERRORS) as exc:
        if debug:
            raise
        sys.stderr.write(f"{prefix}error: {one_line(exc)}\n")
        return EXIT_USER_ERROR
    except OSError as exc:
        if debug or not is_storage_error(exc):
            raise
        sys.stderr.write(f"{prefix}error: {one_line(exc)}\n")
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        if debug:
            raise
        sys.stderr.write(f"{prefix}interrupted\n")
        return EXIT_INTERRUPTED
    finally:
        restore()
    return int(status or 0)


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def _terminate_as_interrupt() -> Callable[[], None]:
    """SIGTERM (a job scheduler's stop, ``kill``) handled as Ctrl-C while a command runs, so that its
    cleanup runs (staging folders removed, no temporary left) and it ends with ``interrupted``, status
    130. Only where SIGTERM has its default action, in the main thread (training installs its own stop
    handler over this one). Returns the function that puts the previous handler back."""
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return lambda: None
    previous = signal.getsignal(signal.SIGTERM)
    if previous is not signal.SIG_DFL:
        return lambda: None
    signal.signal(signal.SIGTERM, _raise_interrupt)
    return lambda: signal.signal(signal.SIGTERM, previous)


def _quiet_opencv() -> None:
    """Silence OpenCV's own log lines (``[ERROR:0@0.4] ... grfmt_png.cpp``): every image is checked
    where it is read and a file that does not decode is reported as one error naming it. A process-wide
    setting, so only entry points call it (DataLoader workers inherit it)."""
    try:
        import cv2

        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    except (ImportError, AttributeError):
        pass
