"""The ETH3D ground-truth files: the MeshLab project (``.mlp``) that lists the laser scans with their
scan-to-global matrices, and the float32 point clouds the official evaluation reads."""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import plyfile

from ...data.io import MVSFormatError
from ...data.ply import ply_vertex_count
from ...utils.atomic import atomic_write_text

PathLike = str | os.PathLike


@dataclass
class ScanInfo:
    """One scan of a MeshLab project.

    Attributes:
        label: the mesh label.
        path: the scan PLY (relative names resolved against the project's folder).
        global_T_scan: [4, 4] scan-to-global matrix (the scanner sits at the scan frame's origin).
    """

    label: str
    path: Path
    global_T_scan: np.ndarray


def read_mlp(path: PathLike, check_files: bool = True) -> list[ScanInfo]:
    """The scans of the first ``MeshGroup`` of a MeshLab project, in file order.

    Args:
        path: the ``.mlp`` file.
        check_files: raise when a named scan file does not exist.

    Raises:
        FileNotFoundError: no such project file.
        MVSFormatError: not MeshLab project XML, no scan, a mesh without ``filename`` or without a
            4x4 ``MLMatrix44`` of finite numbers, a last matrix row other than 0 0 0 1, or (with
            ``check_files``) a named scan file that does not exist; the message names the project and
            the mesh.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"ground-truth MeshLab project not found: {path}")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise MVSFormatError(path, f"not a MeshLab project (XML error: {exc})") from None
    group = root.find("MeshGroup")
    meshes = [] if group is None else group.findall("MLMesh")
    if not meshes:
        raise MVSFormatError(path, "no MeshGroup/MLMesh entry: the project names no scan")
    scans = []
    for i, mesh in enumerate(meshes):
        name = mesh.get("filename")
        label = mesh.get("label") or name or f"mesh {i}"
        where = f"mesh {i} ({label!r})"
        if not name:
            raise MVSFormatError(path, f"{where} has no filename attribute")
        node = mesh.find("MLMatrix44")
        try:
            values = [float(v) for v in (node.text or "").split()] if node is not None else []
        except ValueError:
            values = []
        if len(values) != 16 or not np.isfinite(values).all():
            raise MVSFormatError(path, f"{where}: expected an MLMatrix44 of 16 finite numbers")
        matrix = np.array(values, dtype=np.float64).reshape(4, 4)
        if not np.array_equal(matrix[3], [0.0, 0.0, 0.0, 1.0]):
            raise MVSFormatError(
                path, f"{where}: the last row of the scan's matrix is {matrix[3].tolist()}, not 0 0 0 1"
            )
        scan_path = Path(name) if os.path.isabs(name) else path.parent / name
        if check_files and not scan_path.is_file():
            raise MVSFormatError(path, f"{where} names the scan {scan_path}, which does not exist")
        scans.append(ScanInfo(label=label, path=scan_path, global_T_scan=matrix))
    return scans


def write_mlp(path: PathLike, scans: list[tuple[str, np.ndarray]]) -> None:
    """Write a MeshLab project naming ``scans`` = [(file name relative to the project, [4, 4]
    scan-to-global)], in the layout of ETH3D's ``scan_alignment.mlp``."""
    lines = ["<!DOCTYPE MeshLabDocument>", "<MeshLabProject>", " <MeshGroup>"]
    for name, matrix in scans:
        matrix = np.asarray(matrix, dtype=np.float64)
        if matrix.shape != (4, 4):
            raise ValueError(f"write_mlp: the matrix of {name} must be 4x4, got {matrix.shape}")
        rows = "\n".join(" ".join(repr(float(v)) for v in row) + " " for row in matrix)
        lines += [f'  <MLMesh label="{name}" filename="{name}">', f"   <MLMatrix44>\n{rows}\n</MLMatrix44>"]
        lines.append("  </MLMesh>")
    lines += [" </MeshGroup>", " <RasterGroup/>", "</MeshLabProject>", ""]
    atomic_write_text(Path(path), "\n".join(lines))


def read_xyz_float32(path: PathLike, what: str = "point cloud") -> np.ndarray:
    """The vertex ``x, y, z`` of a PLY whose coordinates are float32, as float32 ``[N, 3]``.

    Args:
        path: the PLY file (binary or ASCII).
        what: the role of the file in messages ("reconstruction", "scan").

    Raises:
        FileNotFoundError: no such file.
        MVSFormatError: not a PLY, truncated, no vertex ``x``/``y``/``z``, a coordinate that is not
            float32 (the official evaluation reads only float32), or non-finite coordinates.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    ply_vertex_count(path)  # the header and size checks (truncated files)
    try:
        ply = plyfile.PlyData.read(str(path), mmap="r")
        vertex = ply["vertex"]
    except (KeyError, ValueError, plyfile.PlyParseError) as exc:
        raise MVSFormatError(path, f"{what}: not a PLY point cloud ({exc})") from None
    types = {p.name: p.val_dtype for p in vertex.properties if isinstance(p, plyfile.PlyProperty)}
    missing = [axis for axis in "xyz" if axis not in types]
    if missing:
        raise MVSFormatError(path, f"{what}: the vertex element has no {', '.join(missing)} coordinate")
    wrong = {a: types[a] for a in "xyz" if np.dtype(types[a]).kind != "f" or np.dtype(types[a]).itemsize != 4}
    if wrong:
        listed = ", ".join(f"{a} is {np.dtype(t).name}" for a, t in wrong.items())
        raise MVSFormatError(
            path, f"{what}: vertex coordinates must be float32 as the ETH3D evaluation reads them ({listed})"
        )
    data = vertex.data
    points = np.empty((len(data), 3), np.float32)
    for k, axis in enumerate("xyz"):
        points[:, k] = data[axis]
    bad = ~np.isfinite(points).all(axis=1)
    if bad.any():
        raise MVSFormatError(
            path, f"{what}: {int(bad.sum())} of {len(points)} vertices have non-finite coordinates"
        )
    return points
