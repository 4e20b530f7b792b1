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

from ..atomic import atomic_open

PathLike = str | os.PathLike


def write_ply(path: PathLike, xyz: np.ndarray, rgb: np.ndarray | None = None) -> None:
    """Write a binary little-endian PLY with float32 ``x, y, z`` and optional uint8 ``red, green, blue``.

    The file is written next to its destination and renamed into place
    (:func:`monomvsnet.atomic.atomic_open`), so an interrupted run never leaves a truncated PLY behind
    and an existing file is replaced only by a complete one.

    Args:
        path: destination file; its folder must exist.
        xyz: [N, 3] coordinates (cast to float32).
        rgb: [N, 3] uint8 colours, or None for a cloud without colour.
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
    path = Path(path)
    ply = plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex")], text=False, byte_order="<")
    with atomic_open(path, "wb") as f:
        ply.write(f)


def read_ply_points(path: PathLike) -> np.ndarray:
    """The vertex ``x, y, z`` of a PLY file (binary or ASCII) as float64 ``[N, 3]``.

    Raises:
        FileNotFoundError: no such file.
        ValueError: not a PLY, or no vertex element with x, y, z (the message names the file).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"point cloud not found: {path}")
    try:
        ply = plyfile.PlyData.read(str(path))
        vertex = ply["vertex"].data
        return np.stack([vertex["x"], vertex["y"], vertex["z"]], axis=1).astype(np.float64)
    except (KeyError, ValueError, plyfile.PlyParseError) as exc:
        raise ValueError(f"{path}: not a PLY point cloud with vertex x, y, z ({exc})") from exc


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
