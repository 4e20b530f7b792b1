"""PLY files: binary little-endian writing (points, optionally colours and labelled triangles) and a
checked reading of vertex coordinates, binary or ASCII.

Points are ``[N, 3]`` arrays; colours ``[N, 3]`` uint8 RGB. Fusion, the synthetic renderer and the
evaluations read and write clouds through this module.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import plyfile

from ..utils.atomic import atomic_open
from .io import MVSFormatError

PathLike = str | os.PathLike

_PLY_SIZES = {
    "char": 1, "int8": 1, "uchar": 1, "uint8": 1, "short": 2, "int16": 2, "ushort": 2, "uint16": 2,
    "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8,
}  # fmt: skip


def write_ply(
    path: PathLike,
    xyz: np.ndarray,
    rgb: np.ndarray | None = None,
    faces: np.ndarray | None = None,
    face_labels: np.ndarray | None = None,
) -> None:
    """Write a binary little-endian PLY with float32 ``x, y, z`` and optional uint8 ``red, green, blue``,
    optionally with triangles.

    The file is written next to its destination and renamed into place
    (:func:`monomvsnet.utils.atomic.atomic_open`), so an interrupted run never leaves a truncated PLY behind
    and an existing file is replaced only by a complete one.

    Args:
        path: destination file; its folder must exist.
        xyz: [N, 3] coordinates (cast to float32).
        rgb: [N, 3] uint8 colours, or None for a cloud without colour.
        faces: [F, 3] vertex indices of triangles (int32 ``vertex_indices`` lists with a uint8 count), or
            None for a point cloud.
        face_labels: [F] per-triangle label, stored as the uint8 face property ``object``; needs ``faces``.
    """
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"write_ply({path}): xyz must be [N, 3], got {xyz.shape}")
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.shape != xyz.shape or rgb.dtype != np.uint8:
            raise ValueError(f"write_ply({path}): rgb must be uint8 {xyz.shape}, got {rgb.dtype} {rgb.shape}")
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    vertex = np.empty(len(xyz), fields)
    for k, name in enumerate("xyz"):
        vertex[name] = xyz[:, k]
    if rgb is not None:
        for k, name in enumerate(("red", "green", "blue")):
            vertex[name] = rgb[:, k]
    elements = [plyfile.PlyElement.describe(vertex, "vertex")]
    if faces is not None:
        elements.append(_face_element(path, np.asarray(faces), face_labels))
    elif face_labels is not None:
        raise ValueError(f"write_ply({path}): face_labels without faces")
    ply = plyfile.PlyData(elements, text=False, byte_order="<")
    with atomic_open(Path(path), "wb") as f:
        ply.write(f)


def _face_element(path: PathLike, faces: np.ndarray, labels: np.ndarray | None) -> plyfile.PlyElement:
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"write_ply({path}): faces must be [F, 3], got {faces.shape}")
    fields = [("vertex_indices", "<i4", (3,))]
    if labels is not None:
        labels = np.asarray(labels)
        if labels.shape != (len(faces),):
            raise ValueError(f"write_ply({path}): face_labels must be [{len(faces)}], got {labels.shape}")
        fields.append(("object", "u1"))
    face = np.empty(len(faces), fields)
    face["vertex_indices"] = faces
    if labels is not None:
        face["object"] = labels
    return plyfile.PlyElement.describe(face, "face", len_types={"vertex_indices": "u1"})


def _ply_header(path: Path) -> tuple[str, list[tuple[str, int, int | None]], int]:
    """(format, [(element, count, bytes per row or None for list properties)], header bytes)."""
    elements: list[list] = []
    fmt = ""
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise MVSFormatError(path, "not a PLY file (no 'ply' magic line)")
        while True:
            raw = f.readline()
            if not raw:
                raise MVSFormatError(path, "bad PLY header: no 'end_header' line")
            words = raw.decode("ascii", "replace").split()
            if words[:1] == ["end_header"]:
                return fmt, [(n, c, r) for n, c, r in elements], f.tell()
            if words[:1] == ["format"] and len(words) >= 2:
                fmt = words[1]
            elif words[:1] == ["element"] and len(words) == 3:
                if not words[2].isdigit():
                    raise MVSFormatError(path, f"bad PLY header: element {words[1]} count {words[2]!r}")
                elements.append([words[1], int(words[2]), 0])
            elif words[:1] == ["property"] and elements:
                size = _PLY_SIZES.get(words[1]) if len(words) == 3 else None
                elements[-1][2] = None if size is None or elements[-1][2] is None else elements[-1][2] + size


def ply_vertex_count(path: PathLike) -> int:
    """Number of vertices of a PLY file, checked against the file's size (binary files with fixed-size
    rows; others are parsed in full).

    Raises:
        FileNotFoundError: no such file.
        MVSFormatError: not a PLY, no vertex element, or a data size that does not match the header
            (a truncated file, or more data than the header declares).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"point cloud not found: {path}")
    fmt, elements, header = _ply_header(path)
    counts = {name: count for name, count, _ in elements}
    if "vertex" not in counts:
        raise MVSFormatError(path, "PLY header declares no vertex element")
    if fmt.startswith("binary") and all(row is not None for _, _, row in elements):
        expected = sum(count * row for _, count, row in elements)
        found = path.stat().st_size - header
        vertex_row = next(row for name, _, row in elements if name == "vertex")
        if found < expected:
            raise MVSFormatError(
                path,
                f"truncated PLY: the header declares {counts['vertex']} vertices ({expected} bytes of data), "
                f"the file has {found} bytes of data",
            )
        if found - expected >= max(vertex_row, 1):
            raise MVSFormatError(
                path,
                f"the header declares {counts['vertex']} vertices ({expected} bytes of data), the file has "
                f"{found} bytes of data: the header's vertex count does not match the data",
            )
        return counts["vertex"]
    return len(read_ply_points(path))


def read_ply_points(path: PathLike) -> np.ndarray:
    """The vertex ``x, y, z`` of a PLY file (binary or ASCII) as float64 ``[N, 3]``.

    Raises:
        FileNotFoundError: no such file.
        MVSFormatError: not a PLY, no vertex element with x, y, z, a data size that does not match the
            header's vertex count (a truncated file), or non-finite coordinates (the message names the
            file).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"point cloud not found: {path}")
    fmt, _, _ = _ply_header(path)
    if fmt.startswith("binary"):
        ply_vertex_count(path)  # the size check: plyfile ignores data beyond the declared count
    try:
        ply = plyfile.PlyData.read(str(path))
        vertex = ply["vertex"].data
        points = np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1).astype(np.float64)
    except (KeyError, ValueError, plyfile.PlyParseError) as exc:
        raise MVSFormatError(path, f"not a PLY point cloud with vertex x, y, z ({exc})") from exc
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise MVSFormatError(
            path,
            f"{int(bad.sum())} of {len(points)} vertices have non-finite coordinates (first: vertex "
            f"{int(np.argmax(bad))})",
        )
    return points
