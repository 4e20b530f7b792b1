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
import os
from collections.abc import Sequence

import cv2
import numpy as np

from ..utils.atomic import atomic_write_bytes
from ..utils.errors import UserError

PathLike = str | os.PathLike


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
