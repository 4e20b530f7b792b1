"""Readers and writers for the file formats of the MVS ecosystem.

Formats: PFM depth/confidence maps, MVSNet camera text files (``*_cam.txt``), ``pair.txt`` view
selections and RGB images.

Camera convention: ``extrinsic`` is the 4x4 world-to-camera (cam-from-world) matrix in OpenCV axes
(x right, y down, z forward); ``intrinsic`` is the 3x3 pinhole matrix in pixels of the image the file
belongs to.

Every reader raises :class:`MVSFormatError` for a malformed file. Its message names the file and, for
the text formats, the 1-based line number, so that a broken file among thousands can be found directly.

Beyond the syntax, :func:`read_cam_file` checks that the camera is one (finite values, positive focal
lengths, K's last row [0, 0, 1], an orthonormal rotation with det +1, E's last row [0, 0, 0, 1], a
positive depth range) and :func:`read_image` refuses a JPEG or PNG that is cut short (OpenCV decodes a
truncated JPEG with only a libjpeg warning, the missing rows grey). :func:`check_depth_values` is the
value check of depth and confidence maps where they enter fusion and evaluation; :func:`read_pfm`
itself reads any valid PFM.
"""

from __future__ import annotations

import errno
import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from ..atomic import atomic_write_bytes, atomic_write_text
from ..errors import UserError

logger = logging.getLogger(__name__)

PathLike = str | os.PathLike

# Depth hypotheses of an MVSNet camera file's depth line: depth_interval is the step of this many
# hypotheses from depth_min (the MVSNet/DTU convention). Written into the cam files we produce and the
# loaders' default for turning an interval into a range.
CAM_NUM_DEPTH = 192

_PFM_CHANNELS = {"Pf": 1, "PF": 3}


class MVSFormatError(UserError, ValueError):
    """A file does not follow the format it is read as.

    Attributes:
        path: the file, as given by the caller.
        problem: what is wrong, without the location.
        line: 1-based line number for text formats, else None.
        key: the loader config field whose value makes the file unusable (``num_views`` for a view
            with too few sources), or None when the file itself is at fault.
    """

    def __init__(
        self, path: PathLike, problem: str | None = None, line: int | None = None, key: str | None = None
    ) -> None:
        self.key = key
        if problem is None:
            # One-argument form: a whole message (how torch re-raises a DataLoader worker's error).
            self.path, self.problem, self.line = "", os.fspath(path), None
            super().__init__(self.problem)
            return
        self.path = os.fspath(path)
        self.problem = problem
        self.line = line
        where = self.path if line is None else f"{self.path} line {line}"
        super().__init__(f"{where}: {problem}")

    def __reduce__(self):
        # The default pickling calls cls(message), which does not match __init__; DataLoader workers
        # and multiprocessing pools need the exception to survive the trip between processes.
        return (self.__class__, (self.path, self.problem, self.line, self.key))


# ----------------------------------------------------------------------------------------------------
# PFM


def _pfm_header_line(path: PathLike, raw: bytes, pos: int, what: str) -> tuple[str, int]:
    end = raw.find(b"\n", pos)
    if end < 0:
        raise MVSFormatError(path, f"bad header: the file ends before the {what} line")
    try:
        text = raw[pos:end].decode("ascii").strip()
    except UnicodeDecodeError:
        raise MVSFormatError(path, f"bad header: the {what} line is not ASCII text") from None
    return text, end + 1


def read_pfm(path: PathLike) -> np.ndarray:
    """Read a PFM file (either endianness).

    Args:
        path: the ``.pfm`` file.

    Returns:
        float32 array in native byte order, C-contiguous and writable: [H, W] for a greyscale ("Pf")
        file, [H, W, 3] for a colour ("PF") file. Rows run top to bottom (the file stores them bottom
        row first).

    Raises:
        MVSFormatError: bad magic, dimensions or scale line, or a data size that does not match.
    """
    with open(path, "rb") as f:
        raw = f.read()
    magic, pos = _pfm_header_line(path, raw, 0, "magic")
    if magic not in _PFM_CHANNELS:
        raise MVSFormatError(path, f"bad header: expected 'PF' or 'Pf', found {magic[:40]!r}")
    channels = _PFM_CHANNELS[magic]

    dims, pos = _pfm_header_line(path, raw, pos, "dimensions")
    tokens = dims.split()
    if len(tokens) != 2 or not all(t.isdigit() and int(t) > 0 for t in tokens):
        raise MVSFormatError(
            path, f"bad dimensions line {dims[:40]!r}: expected 'width height', two positive integers"
        )
    width, height = int(tokens[0]), int(tokens[1])

    scale_text, pos = _pfm_header_line(path, raw, pos, "scale")
    try:
        scale = float(scale_text)
    except ValueError:
        scale = float("nan")
    if not np.isfinite(scale) or scale == 0.0:
        raise MVSFormatError(
            path, f"bad scale line {scale_text[:40]!r}: expected a non-zero number (negative = little-endian)"
        )

    expected = width * height * channels * 4
    found = len(raw) - pos
    if found != expected:
        raise MVSFormatError(
            path,
            f"expected {expected} bytes of float data ({width}x{height}x{channels} float32), found {found}",
        )
    # Only the sign of the scale is meaningful here: it encodes the byte order of the samples.
    dtype = "<f4" if scale < 0 else ">f4"
    data = np.frombuffer(raw, dtype=dtype, count=width * height * channels, offset=pos)
    shape = (height, width) if channels == 1 else (height, width, 3)
    # astype copies into a native-endian, C-ordered, writable array (frombuffer's view is read-only).
    return data.reshape(shape)[::-1].astype(np.float32, order="C")


def write_pfm(path: PathLike, array: np.ndarray, little_endian: bool = True) -> None:
    """Write a float array as PFM.

    Args:
        path: the ``.pfm`` file to create or overwrite.
        array: [H, W] or [H, W, 1] (written as greyscale "Pf") or [H, W, 3] (colour "PF"); any floating
            dtype, stored as float32. Rows are taken as top to bottom.
        little_endian: byte order of the samples; the scale line is -1 for little and 1 for big endian.

    Raises:
        TypeError: the array is not floating point (integers are refused rather than silently cast).
        ValueError: the shape is not one of the above or is empty.
    """
    arr = np.asarray(array)
    if not np.issubdtype(arr.dtype, np.floating):
        raise TypeError(
            f"write_pfm({os.fspath(path)}): expected a floating-point array, got dtype {arr.dtype}"
        )
    if arr.ndim == 3 and arr.shape[2] == 1:
        arr = arr[:, :, 0]
    if arr.ndim == 2:
        magic = "Pf"
    elif arr.ndim == 3 and arr.shape[2] == 3:
        magic = "PF"
    else:
        raise ValueError(
            f"write_pfm({os.fspath(path)}): expected [H, W], [H, W, 1] or [H, W, 3], got {arr.shape}"
        )
    height, width = arr.shape[:2]
    if height == 0 or width == 0:
        raise ValueError(f"write_pfm({os.fspath(path)}): empty array of shape {arr.shape}")
    scale = -1.0 if little_endian else 1.0
    header = f"{magic}\n{width} {height}\n{scale:f}\n".encode("ascii")
    data = np.ascontiguousarray(arr[::-1], dtype="<f4" if little_endian else ">f4")
    atomic_write_bytes(path, header + data.tobytes())


def check_depth_values(
    values: np.ndarray, path: PathLike, kind: str = "depth", allow_nan: bool = False
) -> None:
    """Check the values of a depth or confidence map read from ``path`` (fusion and evaluation inputs).

    Args:
        values: the map.
        path: its file, for the message.
        kind: "depth" (finite and >= 0; 0 = no depth) or "confidence" (finite).
        allow_nan: NaN is accepted (a depth prediction's "no depth", read as 0 by fusion and as an
            invalid pixel by the depth metrics); inf never is.

    Raises:
        MVSFormatError: naming the file, how many values are bad and the first one's pixel.
        ValueError: unknown ``kind``.
    """
    if kind not in ("depth", "confidence"):
        raise ValueError(f"kind must be 'depth' or 'confidence', got {kind!r}")
    arr = np.asarray(values)
    checks = [] if allow_nan else [(np.isnan(arr), "NaN")]
    checks.append((np.isinf(arr), "infinite"))
    if kind == "depth":
        with np.errstate(invalid="ignore"):
            checks.append((arr < 0, "negative"))
    for bad, what in checks:
        count = int(np.count_nonzero(bad))
        if count:
            first = np.unravel_index(int(np.argmax(bad)), arr.shape)
            row, col = int(first[0]), int(first[1])
            rule = "finite and >= 0 (0 = no depth)" if kind == "depth" else "finite"
            raise MVSFormatError(
                path,
                f"{count} {what} {kind} value(s) of {arr.size} (first at row {row}, column {col}: "
                f"{float(arr[first]):g}); {kind} values must be {rule}",
            )


# ----------------------------------------------------------------------------------------------------
# Text-format helpers


class _Lines:
    """Non-blank lines of a text file as (1-based line number, tokens), consumed in order."""

    def __init__(self, path: PathLike) -> None:
        self.path = path
        try:
            with open(path, encoding="utf-8-sig") as f:
                text = f.read()
        except UnicodeDecodeError:
            raise MVSFormatError(path, "not a UTF-8/ASCII text file") from None
        # split("\n") rather than splitlines(): the latter also breaks on form feeds and other
        # separators, which would make our line numbers disagree with an editor's.
        raw_lines = text.split("\n")
        self.items = [(i + 1, line.split()) for i, line in enumerate(raw_lines) if line.strip()]
        self.end_line = len(raw_lines) + 1 if text and not text.endswith("\n") else len(raw_lines)
        self.pos = 0

    def done(self) -> bool:
        return self.pos >= len(self.items)

    def next(self, what: str) -> tuple[int, list[str]]:
        if self.done():
            raise MVSFormatError(self.path, f"expected {what}, found the end of the file", self.end_line)
        item = self.items[self.pos]
        self.pos += 1
        return item

    def numbers(self, lineno: int, tokens: list[str], count: int | None, what: str) -> list[float]:
        if count is not None and len(tokens) != count:
            raise MVSFormatError(self.path, f"expected {count} numbers, found {len(tokens)} ({what})", lineno)
        values = []
        for tok in tokens:
            try:
                value = float(tok)
            except ValueError:
                raise MVSFormatError(
                    self.path, f"expected a number, found {tok[:40]!r} ({what})", lineno
                ) from None
            if not np.isfinite(value):
                raise MVSFormatError(self.path, f"non-finite value {tok!r} ({what})", lineno)
            values.append(value)
        return values

    def integer(self, lineno: int, tok: str, what: str) -> int:
        try:
            value = int(tok)
        except ValueError:
            raise MVSFormatError(
                self.path, f"expected a non-negative integer, found {tok[:40]!r} ({what})", lineno
            ) from None
        if value < 0:
            raise MVSFormatError(
                self.path, f"expected a non-negative integer, found {tok!r} ({what})", lineno
            )
        return value


def _fmt(value: float) -> str:
    # repr gives the shortest text that parses back to the same float64, so a float32 input widened
    # to float64 is re-read bit-exactly.
    return repr(float(value))


# ----------------------------------------------------------------------------------------------------
# Camera files


@dataclass(frozen=True, eq=False)
class CamFile:
    """Contents of an MVSNet ``*_cam.txt`` file.

    Attributes:
        extrinsic: [4, 4] float64 world-to-camera matrix.
        intrinsic: [3, 3] float64 pinhole matrix (pixels of the image the file belongs to).
        depth_min: nearest depth, or None when the file has no depth line.
        depth_interval: spacing of the file's depth hypotheses, or None (no depth line, or a
            "d_min d_max" line).
        num_depth: number of hypotheses the file declares (third number), or None.
        depth_max: farthest depth (fourth number, or second in "min_max" files), or None.
    """

    extrinsic: np.ndarray
    intrinsic: np.ndarray
    depth_min: float | None = None
    depth_interval: float | None = None
    num_depth: int | None = None
    depth_max: float | None = None


def _parse_depth_line(lines: _Lines, lineno: int, tokens: list[str], depth_line: str) -> dict:
    values = lines.numbers(lineno, tokens, None, "depth line")
    if all(v == 0.0 for v in values):
        # Cams written by the test scripts put the zero last row of the intrinsic slot here.
        logger.debug("%s line %d: all-zero depth line, no depth range", lines.path, lineno)
        return {}
    if depth_line == "min_max":
        if len(values) != 2:
            raise MVSFormatError(
                lines.path, f"expected 2 numbers, found {len(values)} (depth_min depth_max)", lineno
            )
        d_min, d_max = values
        if not d_min > 0.0:
            raise MVSFormatError(lines.path, f"depth_min must be positive, found {tokens[0]!r}", lineno)
        if not d_max > d_min:
            raise MVSFormatError(
                lines.path,
                f"depth_max {d_max:g} is not greater than depth_min {d_min:g}; "
                "is this a 'depth_min depth_interval' line (depth_line='interval')?",
                lineno,
            )
        return {"depth_min": d_min, "depth_max": d_max}

    if not 2 <= len(values) <= 4:
        raise MVSFormatError(
            lines.path,
            f"expected 2 to 4 numbers, found {len(values)} (depth_min depth_interval [num_depth depth_max])",
            lineno,
        )
    out = {"depth_min": values[0], "depth_interval": values[1]}
    if values[0] <= 0.0:
        raise MVSFormatError(lines.path, f"depth_min must be positive, found {tokens[0]!r}", lineno)
    if values[1] <= 0.0:
        raise MVSFormatError(lines.path, f"depth_interval must be positive, found {tokens[1]!r}", lineno)
    if len(values) >= 3:
        if not values[2].is_integer() or values[2] < 1:
            raise MVSFormatError(
                lines.path, f"num_depth must be a positive integer, found {tokens[2]!r}", lineno
            )
        out["num_depth"] = int(values[2])
    if len(values) == 4:
        if not values[3] > values[0]:
            raise MVSFormatError(
                lines.path, f"depth_max {values[3]:g} is not greater than depth_min {values[0]:g}", lineno
            )
        out["depth_max"] = values[3]
    return out


ROTATION_TOL = 1e-3  # max |R R^T - I| and |det R - 1| of a camera file's rotation
_EXACT_TOL = 1e-6  # K's last row and E's last row


def camera_problem(extrinsic: np.ndarray, intrinsic: np.ndarray) -> str | None:
    """What is wrong with a pinhole camera, or None: finite values, fx, fy > 0, K = [[fx, s, cx],
    [0, fy, cy], [0, 0, 1]], the rotation of ``extrinsic`` orthonormal with det +1 (within
    :data:`ROTATION_TOL`) and its last row [0, 0, 0, 1]."""
    E, K = np.asarray(extrinsic, dtype=np.float64), np.asarray(intrinsic, dtype=np.float64)
    if E.shape != (4, 4) or K.shape != (3, 3):
        return f"expected a 4x4 extrinsic and a 3x3 intrinsic, found {E.shape} and {K.shape}"
    if not (np.isfinite(E).all() and np.isfinite(K).all()):
        return "non-finite value in the camera matrices"
    fx, fy = K[0, 0], K[1, 1]
    if not (fx > 0 and fy > 0):
        return f"intrinsic focal lengths must be positive, found fx={fx:g}, fy={fy:g}"
    if np.abs(K[2] - [0.0, 0.0, 1.0]).max() > _EXACT_TOL or abs(K[1, 0]) > _EXACT_TOL:
        return (
            f"intrinsic is not a pinhole matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]]: row 2 is "
            f"{' '.join(f'{v:g}' for v in K[1])}, row 3 is {' '.join(f'{v:g}' for v in K[2])}"
        )
    if np.abs(E[3] - [0.0, 0.0, 0.0, 1.0]).max() > _EXACT_TOL:
        return f"extrinsic last row must be 0 0 0 1, found {' '.join(f'{v:g}' for v in E[3])}"
    R = E[:3, :3]
    ortho = float(np.abs(R @ R.T - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if ortho > ROTATION_TOL or abs(det - 1.0) > ROTATION_TOL:
        return (
            f"extrinsic rotation is not a rotation (|R R^T - I| = {ortho:.3g}, det R = {det:.6g}; "
            f"expected orthonormal with det +1 within {ROTATION_TOL:g})"
        )
    return None


def read_cam_file(path: PathLike, *, depth_line: str = "interval", check: bool = True) -> CamFile:
    """Read an MVSNet camera file.

    Layout (blank lines and extra whitespace are ignored): an ``extrinsic`` line, 4 rows of 4 numbers,
    an ``intrinsic`` line, 3 rows of 3 numbers, then an optional depth line. A missing depth line or one
    of all zeros (as written by the test scripts) leaves the depth fields None.

    Args:
        path: the ``*_cam.txt`` file.
        depth_line: "interval" for ``depth_min depth_interval [num_depth depth_max]`` (DTU, BlendedMVS)
            or "min_max" for ``depth_min depth_max`` (Tanks and Temples ``cams_1``).
        check: also check that the matrices are a camera (:func:`camera_problem`); False reads any
            numbers (e.g. to inspect a broken file).

    Returns:
        The parsed :class:`CamFile`.

    Raises:
        MVSFormatError: naming the file, the line and what was expected; or the file and what is wrong
            with the camera.
        ValueError: unknown ``depth_line``.
    """
    if depth_line not in ("interval", "min_max"):
        raise ValueError(f"depth_line must be 'interval' or 'min_max', got {depth_line!r}")
    lines = _Lines(path)
    matrices = []
    for name, size in (("extrinsic", 4), ("intrinsic", 3)):
        lineno, tokens = lines.next(f"the '{name}' header")
        if [t.lower() for t in tokens] != [name]:
            raise MVSFormatError(
                path, f"expected the '{name}' header, found {' '.join(tokens)[:60]!r}", lineno
            )
        rows = []
        for r in range(size):
            lineno, tokens = lines.next(f"{name} row {r + 1} of {size}")
            rows.append(lines.numbers(lineno, tokens, size, f"{name} row {r + 1}"))
        matrices.append(np.array(rows, dtype=np.float64))

    depth: dict = {}
    if not lines.done():
        lineno, tokens = lines.next("the depth line")
        depth = _parse_depth_line(lines, lineno, tokens, depth_line)
    if not lines.done():
        lineno, tokens = lines.next("the end of the file")
        raise MVSFormatError(
            path, f"unexpected content after the depth line: {' '.join(tokens)[:60]!r}", lineno
        )
    if check:
        problem = camera_problem(matrices[0], matrices[1])
        if problem is not None:
            raise MVSFormatError(path, problem)
    return CamFile(extrinsic=matrices[0], intrinsic=matrices[1], **depth)


def write_cam_file(
    path: PathLike,
    extrinsic: np.ndarray,
    intrinsic: np.ndarray,
    depth_min: float | None = None,
    depth_interval: float | None = None,
    num_depth: int | None = None,
    depth_max: float | None = None,
) -> None:
    """Write an MVSNet camera file that :func:`read_cam_file` reads back exactly (float64).

    The depth line is ``depth_min depth_interval [num_depth [depth_max]]``; with ``depth_interval`` and
    ``num_depth`` None and ``depth_max`` given it is the ``depth_min depth_max`` variant (read it back with
    ``depth_line="min_max"``); with ``depth_min`` None it is left out.

    Args:
        path: the file to create or overwrite.
        extrinsic: [4, 4] world-to-camera matrix.
        intrinsic: [3, 3] pinhole matrix.
        depth_min, depth_interval, num_depth, depth_max: depth range fields, see above.

    Raises:
        ValueError: wrong matrix shapes, non-finite values, or a combination of depth fields that the
            positional format cannot express.
    """
    ext = np.asarray(extrinsic, dtype=np.float64)
    intr = np.asarray(intrinsic, dtype=np.float64)
    if ext.shape != (4, 4) or intr.shape != (3, 3):
        raise ValueError(
            f"write_cam_file: expected extrinsic [4, 4] and intrinsic [3, 3], got {ext.shape}, {intr.shape}"
        )
    if not (np.isfinite(ext).all() and np.isfinite(intr).all()):
        raise ValueError("write_cam_file: camera matrices contain non-finite values")

    if depth_min is None:
        if any(v is not None for v in (depth_interval, num_depth, depth_max)):
            raise ValueError("write_cam_file: depth fields given without depth_min")
        depth_fields: list[str] = []
    elif depth_interval is not None:
        if depth_max is not None and num_depth is None:
            raise ValueError("write_cam_file: depth_max needs num_depth in the 'interval' layout")
        depth_fields = [_fmt(depth_min), _fmt(depth_interval)]
        if num_depth is not None:
            depth_fields.append(str(int(num_depth)))
        if depth_max is not None:
            depth_fields.append(_fmt(depth_max))
    elif depth_max is not None and num_depth is None:
        depth_fields = [_fmt(depth_min), _fmt(depth_max)]
    else:
        raise ValueError("write_cam_file: depth_min needs depth_interval or (alone) depth_max")

    out = ["extrinsic", *(" ".join(_fmt(v) for v in row) for row in ext), ""]
    out += ["intrinsic", *(" ".join(_fmt(v) for v in row) for row in intr), ""]
    if depth_fields:
        out.append(" ".join(depth_fields))
    atomic_write_text(path, "\n".join(out) + "\n", encoding="ascii")


def depth_range_from_cam(
    cam: CamFile, interval_scale: float = 1.0, num_depth: int = CAM_NUM_DEPTH, mode: str = "train"
) -> tuple[float, float]:
    """Depth range the reference loaders derive from a camera file.

    * "train" (DTU training): d_max = d_min + num_depth * interval * interval_scale.
    * "test" (DTU test): num_depth values d_min + k * interval * interval_scale, k = 0..num_depth-1, so
      d_max = d_min + (num_depth - 1) * interval * interval_scale; when the file declares its own
      num_depth n, interval becomes n * file_interval / num_depth (the file's d_min + n * interval range
      re-split into num_depth steps; the file's fourth number is not used).
    * "file" (Tanks and Temples, BlendedMVS): the file's (depth_min, depth_max) unchanged.

    For DTU (d_min 425, interval 2.5, scale 1.06) this gives 933.8 in "train" and 931.15 in "test".

    Args:
        cam: the parsed camera file.
        interval_scale: factor on the file's interval ("train" and "test").
        num_depth: number of hypotheses of the loader ("train" and "test").
        mode: "train", "test" or "file".

    Returns:
        (depth_min, depth_max).

    Raises:
        ValueError: unknown mode, or the camera lacks the fields the mode needs.
    """
    if mode not in ("train", "test", "file"):
        raise ValueError(f"mode must be 'train', 'test' or 'file', got {mode!r}")
    if cam.depth_min is None:
        raise ValueError("camera file has no depth line")
    if mode == "file":
        if cam.depth_max is None:
            raise ValueError(
                "camera file has no depth_max (mode 'file' needs a 'd_min d_max' or 4-number line)"
            )
        return cam.depth_min, cam.depth_max
    if cam.depth_interval is None:
        raise ValueError(
            f"camera file has no depth_interval (mode {mode!r}); was it read with depth_line='min_max'?"
        )
    if mode == "train":
        return cam.depth_min, cam.depth_min + num_depth * cam.depth_interval * interval_scale
    interval = cam.depth_interval
    if cam.num_depth is not None:
        interval = cam.num_depth * cam.depth_interval / num_depth
    return cam.depth_min, cam.depth_min + (num_depth - 1) * interval * interval_scale


# ----------------------------------------------------------------------------------------------------
# pair.txt


def _describe_views(views: Sequence[int]) -> str:
    ordered = sorted(views)
    if not ordered:
        return "none"
    if ordered == list(range(ordered[0], ordered[-1] + 1)):
        return f"{ordered[0]}..{ordered[-1]}"
    shown = ", ".join(str(v) for v in ordered[:10])
    return shown + (", ..." if len(ordered) > 10 else "")


def read_pair_file(path: PathLike, num_views: int | None = None) -> list[tuple[int, list[int]]]:
    """Read a ``pair.txt`` view-selection file.

    Layout: the number of views N, then per view a line with the reference id and a line
    ``n id_1 score_1 ... id_n score_n``. Scores may be floats and are checked but not returned.

    Args:
        path: the pair file.
        num_views: if given, ids must be < num_views; otherwise every source id must itself be listed
            as a reference view in the file.

    Returns:
        [(ref_id, [src_id, ...]), ...] in file order, sources in file order (best first by convention).

    Raises:
        MVSFormatError: naming the file, the line and what is wrong.
    """
    if num_views is not None and num_views < 0:
        raise ValueError(f"num_views must be non-negative, got {num_views}")
    lines = _Lines(path)
    lineno, tokens = lines.next("the number of views")
    if len(tokens) != 1:
        raise MVSFormatError(
            path, f"expected 1 integer (the number of views), found {len(tokens)} values", lineno
        )
    count = lines.integer(lineno, tokens[0], "number of views")

    pairs: list[tuple[int, list[int]]] = []
    src_lines: list[int] = []
    ref_lines: dict[int, int] = {}
    for block in range(count):
        if lines.done():
            raise MVSFormatError(path, f"expected {count} view blocks, found {block}", lines.end_line)
        lineno, tokens = lines.next("a reference view id")
        if len(tokens) != 1:
            raise MVSFormatError(
                path, f"expected 1 integer (reference view id), found {len(tokens)} values", lineno
            )
        ref = lines.integer(lineno, tokens[0], "reference view id")
        if num_views is not None and ref >= num_views:
            raise MVSFormatError(
                path, f"reference view {ref} does not exist (views are 0..{num_views - 1})", lineno
            )
        if ref in ref_lines:
            raise MVSFormatError(
                path, f"reference view {ref} listed twice (first at line {ref_lines[ref]})", lineno
            )
        ref_lines[ref] = lineno

        lineno, tokens = lines.next(
            f"the source list of reference view {ref} (view block {block + 1} of {count})"
        )
        n_src = lines.integer(lineno, tokens[0], "number of source views")
        if len(tokens) != 1 + 2 * n_src:
            raise MVSFormatError(
                path,
                f"expected {1 + 2 * n_src} entries ({n_src} source views as id/score pairs after the count), "
                f"found {len(tokens)}",
                lineno,
            )
        srcs = [lines.integer(lineno, tok, "source view id") for tok in tokens[1::2]]
        lines.numbers(lineno, tokens[2::2], None, "source view score")
        pairs.append((ref, srcs))
        src_lines.append(lineno)

    if not lines.done():
        lineno, tokens = lines.next("the end of the file")
        raise MVSFormatError(
            path, f"unexpected content after the {count} view blocks: {' '.join(tokens)[:60]!r}", lineno
        )

    if num_views is not None:
        valid, described = set(range(num_views)), _describe_views(range(num_views))
    else:
        valid, described = set(ref_lines), _describe_views(list(ref_lines))
    for (_, srcs), lineno in zip(pairs, src_lines):
        for src in srcs:
            if src not in valid:
                raise MVSFormatError(
                    path, f"source view {src} does not exist (views are {described})", lineno
                )
    return pairs


def write_pair_file(
    path: PathLike,
    pairs: Sequence[tuple[int, Sequence[int]]],
    scores: Sequence[Sequence[float]] | None = None,
) -> None:
    """Write a ``pair.txt`` file.

    Args:
        path: the file to create or overwrite.
        pairs: [(ref_id, [src_id, ...]), ...], written in this order.
        scores: per pair, one score per source; defaults to 0.0 everywhere, because the readers here
            use only the ids and their order.

    Raises:
        ValueError: negative ids, or scores that do not match the source lists.
    """
    if scores is not None and len(scores) != len(pairs):
        raise ValueError(f"write_pair_file: {len(scores)} score lists for {len(pairs)} pairs")
    out = [str(len(pairs))]
    for i, (ref, srcs) in enumerate(pairs):
        view_scores = [0.0] * len(srcs) if scores is None else list(scores[i])
        if len(view_scores) != len(srcs):
            raise ValueError(
                f"write_pair_file: view {ref} has {len(srcs)} sources but {len(view_scores)} scores"
            )
        if int(ref) < 0 or any(int(s) < 0 for s in srcs):
            raise ValueError(f"write_pair_file: negative view id in pair of view {ref}")
        out.append(str(int(ref)))
        out.append(" ".join([str(len(srcs))] + [f"{int(s)} {_fmt(c)}" for s, c in zip(srcs, view_scores)]))
    atomic_write_text(path, "\n".join(out) + "\n", encoding="ascii")


# ----------------------------------------------------------------------------------------------------
# Images


def read_image(path: PathLike) -> np.ndarray:
    """Read an image as RGB.

    Args:
        path: any format OpenCV decodes (JPEG, PNG, ...). Greyscale is expanded to 3 channels, alpha
            is dropped and 16-bit images are reduced to 8 bit (``cv2.IMREAD_COLOR``).

    Returns:
        [H, W, 3] uint8 RGB.

    Raises:
        FileNotFoundError: the file does not exist.
        MVSFormatError: OpenCV cannot decode it, or it is a truncated JPEG or PNG
            (:func:`image_file_problem`).
    """
    bgr = imread_checked(path, cv2.IMREAD_COLOR, "image", "the image (corrupt or unsupported format)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def imread_checked(path: PathLike, flags: int, kind: str, what: str) -> np.ndarray:
    """``cv2.imread`` that names the file: FileNotFoundError ("{kind} file not found") if it does not
    exist, MVSFormatError ("OpenCV could not decode {what}") if OpenCV cannot decode it, and
    MVSFormatError if it is a JPEG or PNG that is cut short (:func:`image_file_problem`)."""
    name = os.fspath(path)
    if not os.path.isfile(name):
        raise FileNotFoundError(errno.ENOENT, f"{kind} file not found", name)
    image = cv2.imread(name, flags)
    if image is None:
        raise MVSFormatError(path, f"OpenCV could not decode {what}")
    problem = image_file_problem(path)
    if problem is not None:
        raise MVSFormatError(path, problem)
    return image


_JPEG_STANDALONE = {0x01, *range(0xD0, 0xD8)}  # TEM and RST0-7 carry no length
_PNG_END = b"IEND\xaeB`\x82"  # the IEND chunk type and its CRC
_JPEG_TRUNCATED = "truncated JPEG: no end-of-image marker (FFD9) after the image data"


def _jpeg_problem(raw: bytes) -> str | None:
    # Walk the marker segments to the first start-of-scan of the main image (an EXIF thumbnail inside
    # APP1 has its own end marker, so "an FFD9 anywhere" is not enough), then look for the end-of-image
    # marker after it: entropy-coded data stuffs every FF byte (FF00), so FFD9 cannot occur inside it.
    pos, end = 2, len(raw)
    while True:
        while pos < end and raw[pos] == 0xFF and pos + 1 < end and raw[pos + 1] == 0xFF:
            pos += 1  # fill bytes
        if pos + 2 > end:
            return "truncated JPEG: the file ends inside its header"
        if raw[pos] != 0xFF:
            # Not the marker structure we expect; settle for the last marker of the file.
            return None if raw.rstrip(b"\x00 \t\r\n").endswith(b"\xff\xd9") else _JPEG_TRUNCATED
        marker = raw[pos + 1]
        if marker in _JPEG_STANDALONE:
            pos += 2
            continue
        if marker == 0xD9:
            return "truncated JPEG: end-of-image marker before any image data"
        if pos + 4 > end:
            return "truncated JPEG: the file ends inside its header"
        length = int.from_bytes(raw[pos + 2 : pos + 4], "big")
        pos += 2 + length
        if marker == 0xDA:
            break
    if raw.find(b"\xff\xd9", min(pos, end)) < 0:
        return _JPEG_TRUNCATED
    return None


def image_file_problem(path: PathLike) -> str | None:
    """Why an image file that OpenCV may still decode is incomplete, or None.

    A JPEG must have its end-of-image marker (FFD9) after the main image's data (trailing bytes after
    it are allowed), a PNG its IEND chunk; other formats are left to the decoder. OpenCV decodes a
    truncated JPEG with a libjpeg warning only ("Premature end of JPEG file"), the missing part grey.
    """
    with open(path, "rb") as f:
        raw = f.read()
    if raw[:2] == b"\xff\xd8":
        return _jpeg_problem(raw)
    if raw[:8] == b"\x89PNG\r\n\x1a\n" and raw.rfind(_PNG_END) < 8:
        return "truncated PNG: no IEND chunk at the end"
    return None


def write_image(path: PathLike, rgb: np.ndarray) -> None:
    """Write an RGB uint8 image; the format follows the file extension (OpenCV defaults, JPEG quality 95).

    Args:
        path: the file to create or overwrite; its folder must exist.
        rgb: [H, W, 3] uint8 RGB.

    Raises:
        TypeError: the array is not uint8.
        ValueError: wrong shape, or an extension OpenCV cannot encode.
        OSError: OpenCV failed to write the file.
    """
    name = os.fspath(path)
    arr = np.asarray(rgb)
    if arr.dtype != np.uint8:
        raise TypeError(f"write_image({name}): expected uint8, got {arr.dtype}")
    if arr.ndim != 3 or arr.shape[2] != 3:
        raise ValueError(f"write_image({name}): expected [H, W, 3], got {arr.shape}")
    imwrite_atomic(name, cv2.cvtColor(np.ascontiguousarray(arr), cv2.COLOR_RGB2BGR))


def imwrite_atomic(path: PathLike, image: np.ndarray, params: Sequence[int] = ()) -> None:
    """Atomic ``cv2.imwrite``: encode by the file extension (``cv2.imencode``), write the bytes atomically.

    Args:
        path: the file to create or overwrite; its folder must exist.
        image: what ``cv2.imwrite`` takes (BGR or greyscale, uint8 or uint16 for PNG).
        params: OpenCV encoder parameters, e.g. ``[cv2.IMWRITE_PNG_COMPRESSION, 9]``.

    Raises:
        ValueError: an extension OpenCV cannot encode, or an image it cannot encode.
        OSError: the file could not be written.
    """
    name = os.fspath(path)
    ext = os.path.splitext(name)[1]
    try:
        ok, encoded = cv2.imencode(ext, image, list(params))
    except cv2.error as exc:
        raise ValueError(f"{name}: OpenCV cannot write this file: {exc}".splitlines()[0]) from exc
    if not ok:
        raise ValueError(f"{name}: OpenCV could not encode the image as {ext or 'a file without extension'}")
    atomic_write_bytes(name, encoded.tobytes())
