"""Point-cloud primitives shared by fusion and evaluation: binary PLY I/O, the DTU 0.2 mm decimation,
capped nearest-neighbour distances and error colouring.

Points are ``[N, 3]`` arrays in millimetres (DTU world frame); colours ``[N, 3]`` uint8 RGB.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import plyfile
from scipy.spatial import cKDTree

from ..data.io import MVSFormatError
from ..utils.atomic import atomic_open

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


def reduce_points(
    points: np.ndarray, radius: float, rng: np.random.Generator, chunk: int = 4_000_000
) -> np.ndarray:
    """The DTU decimation (MATLAB ``reducePts_haa``): keep-mask of a greedy pass in random order.

    The points are visited in the order ``rng.permutation(N)``; a visited point that is still kept
    removes every point within ``radius`` (distance <= radius) and keeps itself. The sequential pass is
    computed exactly, without a per-point loop: within a chunk of the visiting order, a point is kept
    as soon as no undecided point within ``radius`` comes earlier, and its later neighbours are removed
    (the parallel greedy independent-set rounds, whose result equals the sequential one); points of a
    chunk near a point kept by an earlier chunk are removed first. ``chunk`` bounds the memory of the
    neighbour pairs.

    Args:
        points: [N, 3].
        radius: 0.2 (mm) for DTU.
        rng: source of the visiting order (seed it for reproducible numbers).
        chunk: points per chunk of the visiting order.

    Returns:
        [N] bool, True for the points that survive.
    """
    n = len(points)
    keep = np.zeros(n, bool)
    if n == 0:
        return keep
    order = rng.permutation(n)
    for start in range(0, n, chunk):
        ids = order[start : start + chunk]
        alive = np.ones(len(ids), bool)
        if keep.any():
            dist, _ = cKDTree(points[keep]).query(points[ids], k=1, distance_upper_bound=2.0 * radius)
            alive = ~(dist <= radius)
        local = np.flatnonzero(alive)  # increasing = visiting order
        keep[ids[local[_greedy_in_order(points[ids[local]], radius)]]] = True
    return keep


def _greedy_in_order(points: np.ndarray, radius: float) -> np.ndarray:
    """Keep-mask of the sequential greedy pass over ``points`` in their array order."""
    pairs = cKDTree(points).query_pairs(radius, output_type="ndarray")  # i < j, distance <= radius
    undecided = np.ones(len(points), bool)
    kept = np.zeros(len(points), bool)
    while len(pairs):
        earlier, later = pairs[:, 0], pairs[:, 1]
        has_earlier = np.zeros(len(points), bool)
        has_earlier[later] = True
        winners = undecided & ~has_earlier
        kept |= winners
        undecided &= ~winners
        undecided[later[winners[earlier]]] = False
        pairs = pairs[undecided[earlier] & undecided[later]]
    return kept | undecided


def capped_nn_distance(
    query: np.ndarray, target: np.ndarray, bb: np.ndarray, max_dist: float = 60.0
) -> np.ndarray:
    """Distance from each query point to the nearest target point, as MATLAB ``MaxDistCP`` gives it.

    ``MaxDistCP`` tiles the box ``bb`` into ``max_dist`` cubes; query points outside the tiles get
    ``max_dist``, and inside them every distance below ``max_dist`` is exact (a KD-tree over the
    targets in the cube grown by ``max_dist``). Here: an exact KD-tree query, ``max_dist`` where no
    target is closer than ``max_dist`` or the query lies outside the tiles.

    Args:
        query: [N, 3].
        target: [M, 3].
        bb: [2, 3] box, row 0 min xyz, row 1 max xyz.
        max_dist: 60 (mm) in the DTU code.

    Returns:
        [N] float64 distances.
    """
    if len(target) == 0:
        return np.full(len(query), float(max_dist))
    dist, _ = cKDTree(target).query(query, k=1, distance_upper_bound=max_dist, workers=-1)
    dist = np.minimum(dist, max_dist)
    lo = bb[0]
    hi = lo + (np.floor((bb[1] - bb[0]) / max_dist) + 1) * max_dist
    inside = np.all((query >= lo) & (query < hi), axis=1)
    dist[~inside] = max_dist
    return dist


def error_colours(
    dist: np.ndarray, counted: np.ndarray, max_dist: float = 20.0, vis_max: float = 10.0
) -> np.ndarray:
    """Colours of an error visualisation: white (0) to red (>= ``vis_max``) for counted points with
    ``dist < max_dist``, green for counted points at or beyond ``max_dist`` (outliers), blue for points
    that do not count (outside the mask / under the plane).

    Returns:
        [N, 3] uint8 RGB.
    """
    t = np.clip(dist / vis_max, 0.0, 1.0)
    gb = np.rint(255.0 * (1.0 - t)).astype(np.uint8)
    rgb = np.stack([np.full_like(gb, 255), gb, gb], axis=1)
    rgb[counted & (dist >= max_dist)] = (0, 255, 0)
    rgb[~counted] = (0, 0, 255)
    return rgb
