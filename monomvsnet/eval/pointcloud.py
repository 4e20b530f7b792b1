"""Point-cloud primitives of the DTU evaluation: the 0.2 mm decimation, capped nearest-neighbour
distances and error colouring (PLY files are read and written by :mod:`monomvsnet.data.ply`).

Points are ``[N, 3]`` arrays in millimetres (DTU world frame); colours ``[N, 3]`` uint8 RGB.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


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
