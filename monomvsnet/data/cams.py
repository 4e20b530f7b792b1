"""MVSNet camera text files (``*_cam.txt``): read, check and write.

Camera convention: ``extrinsic`` is the 4x4 world-to-camera (cam-from-world) matrix in OpenCV axes
(x right, y down, z forward); ``intrinsic`` is the 3x3 pinhole matrix in pixels of the image the file
belongs to. :func:`read_cam_file` checks that the camera is one (finite values, positive focal
lengths, K's last row [0, 0, 1], an orthonormal rotation with det +1, E's last row [0, 0, 0, 1], a
positive depth range). A malformed file raises :class:`~monomvsnet.data.io.MVSFormatError` naming the
file and the 1-based line.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..utils.atomic import atomic_write_text
from .io import MVSFormatError, PathLike

logger = logging.getLogger(__name__)


# Depth hypotheses of an MVSNet camera file's depth line: depth_interval is the step of this many
# hypotheses from depth_min (the MVSNet/DTU convention). Written into the cam files we produce and the
# loaders' default for turning an interval into a range.
CAM_NUM_DEPTH = 192


class NumberedLines:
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


def format_number(value: float) -> str:
    # repr gives the shortest text that parses back to the same float64, so a float32 input widened
    # to float64 is re-read bit-exactly.
    return repr(float(value))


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


def _parse_depth_line(lines: NumberedLines, lineno: int, tokens: list[str], depth_line: str) -> dict:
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
    lines = NumberedLines(path)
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
        depth_fields = [format_number(depth_min), format_number(depth_interval)]
        if num_depth is not None:
            depth_fields.append(str(int(num_depth)))
        if depth_max is not None:
            depth_fields.append(format_number(depth_max))
    elif depth_max is not None and num_depth is None:
        depth_fields = [format_number(depth_min), format_number(depth_max)]
    else:
        raise ValueError("write_cam_file: depth_min needs depth_interval or (alone) depth_max")

    out = ["extrinsic", *(" ".join(format_number(v) for v in row) for row in ext), ""]
    out += ["intrinsic", *(" ".join(format_number(v) for v in row) for row in intr), ""]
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
