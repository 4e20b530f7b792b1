"""The ETH3D accuracy / completeness / F1 computation (protocol in :mod:`monomvsnet.eval.eth3d`)."""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from ...utils.errors import UserError
from .mlp import ScanInfo, read_mlp, read_xyz_float32

logger = logging.getLogger(__name__)

DEFAULT_TOLERANCES = (0.01, 0.02, 0.05, 0.1, 0.2, 0.5)  # metres, the benchmark's
GRID_SHIFTS = (0.0, 0.5)  # the two voxel grids, offset by half a cell
_AXIS_BITS = 19  # cell coordinates packed into one int64 with room for a 6-bit label
_LABEL_BITS = 64 - 1 - 3 * _AXIS_BITS


@dataclass
class ETH3DEvalConfig:
    """Parameters of the evaluation (the official program's options and defaults).

    Attributes:
        tolerances: evaluation distances in metres (sorted before use).
        voxel_size: cell size of the averaging grids, metres.
        beam_start_radius: beam radius at the scanner, metres (half of 2.25 mm).
        beam_divergence_halfangle_deg: beam half-angle, degrees.
        chunk: points per chunk (bounds the temporary memory: about 1 kB per point of a chunk).
        workers: KD-tree query threads (-1: all cores).
    """

    tolerances: tuple[float, ...] = DEFAULT_TOLERANCES
    voxel_size: float = 0.01
    beam_start_radius: float = 0.5 * 0.00225
    beam_divergence_halfangle_deg: float = 0.011
    chunk: int = 200_000
    workers: int = 1

    def __post_init__(self) -> None:
        tols = tuple(float(t) for t in self.tolerances)
        if not tols or any(not (t >= 0.0 and math.isfinite(t)) for t in tols):
            raise UserError(
                f"tolerances must be non-negative numbers, at least one; got {list(self.tolerances)}"
            )
        if 2 * (len(tols) + 1) > 2**_LABEL_BITS:
            raise UserError(f"at most {2 ** (_LABEL_BITS - 1) - 1} tolerances, got {len(tols)}")
        self.tolerances = tuple(sorted(tols))
        if not self.voxel_size > 0:
            raise UserError(f"voxel size must be positive, got {self.voxel_size}")
        if not (self.beam_start_radius >= 0 and 0 <= self.beam_divergence_halfangle_deg < 90):
            raise UserError(
                "beam start radius must be >= 0 and the divergence half-angle in [0, 90) degrees, got "
                f"{self.beam_start_radius}, {self.beam_divergence_halfangle_deg}"
            )
        if self.chunk < 1:
            raise UserError(f"chunk must be >= 1, got {self.chunk}")


def _to_frame(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]


def _cell_keys(points: np.ndarray, voxel_size: float, shift: float) -> np.ndarray:
    """Packed int64 cell ids of ``floor(p / voxel + shift)``, evaluated in float32 as the program does."""
    inv = np.float32(1.0 / np.float32(voxel_size))
    cells = np.floor(points.astype(np.float32) * inv + np.float32(shift)).astype(np.int64)
    half = 1 << (_AXIS_BITS - 1)
    if len(cells) and (cells.min() < -half or cells.max() >= half):
        raise UserError(
            f"points lie more than {half * voxel_size:g} m from the origin (voxel size {voxel_size:g} m): "
            "is the cloud in metres, in the frame of the scene?"
        )
    cells += half
    return (cells[:, 0] << (2 * _AXIS_BITS)) | (cells[:, 1] << _AXIS_BITS) | cells[:, 2]


class _CellCounts:
    """Counts of (cell, label) pairs accumulated over chunks, then a dense [cells, labels] table."""

    def __init__(self, num_labels: int) -> None:
        self.num_labels = num_labels
        self.codes: list[np.ndarray] = []
        self.counts: list[np.ndarray] = []
        self.pending = 0

    def add(self, keys: np.ndarray, labels: np.ndarray) -> None:
        codes, counts = np.unique((keys << _LABEL_BITS) | labels, return_counts=True)
        self.codes.append(codes)
        self.counts.append(counts)
        self.pending += len(codes)
        if len(self.codes) > 1 and self.pending > 8 * len(codes):
            self._merge()

    def _merge(self) -> None:
        codes, inverse = np.unique(np.concatenate(self.codes), return_inverse=True)
        counts = np.bincount(inverse, weights=np.concatenate(self.counts), minlength=len(codes))
        self.codes, self.counts, self.pending = [codes], [counts.astype(np.int64)], len(codes)

    def table(self) -> np.ndarray:
        """[cells, num_labels] int64 counts of the occupied cells."""
        if not self.codes:
            return np.zeros((0, self.num_labels), np.int64)
        self._merge()
        codes, counts = self.codes[0], self.counts[0]
        cells, inverse = np.unique(codes >> _LABEL_BITS, return_inverse=True)
        flat = inverse * self.num_labels + (codes & ((1 << _LABEL_BITS) - 1))
        return (
            np.bincount(flat, weights=counts, minlength=len(cells) * self.num_labels)
            .reshape(len(cells), self.num_labels)
            .astype(np.int64)
        )


def completeness(
    scans: Sequence[tuple[ScanInfo, np.ndarray]], reconstruction: np.ndarray, cfg: ETH3DEvalConfig
) -> np.ndarray:
    """Completeness per tolerance, in [0, 1].

    Args:
        scans: (scan info, [N_k, 3] scan points in the scan frame) per scan.
        reconstruction: [M, 3] points in the global frame.
        cfg: the evaluation parameters (sorted tolerances).

    Returns:
        [T] float64.
    """
    tols = np.asarray(cfg.tolerances)
    num_t = len(tols)
    if len(reconstruction) == 0:
        return np.zeros(num_t)
    tree = cKDTree(reconstruction.astype(np.float64))
    grids = [_CellCounts(num_t + 1) for _ in GRID_SHIFTS]
    for info, points in scans:
        for start in range(0, len(points), cfg.chunk):
            gt = _to_frame(info.global_T_scan, points[start : start + cfg.chunk])
            dist, _ = tree.query(gt, k=1, distance_upper_bound=tols[-1] * (1 + 1e-9), workers=cfg.workers)
            first = np.searchsorted(tols, dist, side="left")  # complete at tolerance index >= first
            for grid, shift in zip(grids, GRID_SHIFTS):
                grid.add(_cell_keys(gt, cfg.voxel_size, shift), first)
    total, cells = np.zeros(num_t), 0
    for grid in grids:
        table = grid.table()  # cells, T+1: scan points by first complete tolerance (T: none)
        complete = np.cumsum(table[:, :num_t], axis=1)
        total += (complete / table.sum(axis=1, keepdims=True)).sum(axis=0)
        cells += len(table)
    return total / max(cells, 1)


def _classify_in_scan(
    directions: cKDTree,
    scan: np.ndarray,
    ranges: np.ndarray,
    p: np.ndarray,
    tols2: np.ndarray,
    cfg: ETH3DEvalConfig,
) -> tuple[np.ndarray, np.ndarray]:
    """For points ``p`` [M, 3] in a scan's frame: the first tolerance index at which each is accurate
    (T: none) and whether it lies in front of a scan point whose beam holds it."""
    num_t = len(tols2)
    r = np.linalg.norm(p, axis=1)
    beam = cfg.beam_start_radius + r * math.tan(math.radians(cfg.beam_divergence_halfangle_deg))
    first = np.full(len(p), num_t, np.int64)
    front = np.zeros(len(p), bool)
    # The beam test "within beam of the ray through s, ahead of the scanner" is the cone of half-angle
    # asin(beam / r) around p's direction; unit vectors within that angle are within its chord.
    wide = beam >= r  # within a beam radius of the scanner: every ray ahead of it holds the point
    with np.errstate(divide="ignore", invalid="ignore"):
        chord = np.where(wide, math.sqrt(2.0), 2.0 * np.sin(0.5 * np.arcsin(np.minimum(beam / r, 1.0))))
        unit = np.where(r[:, None] > 0, p / r[:, None], 0.0)
    chord = chord * (1 + 1e-9) + 1e-12  # the exact test below decides points on the cone's boundary
    todo = np.flatnonzero(~wide)
    k = 8
    while len(todo):
        k = min(k, directions.n)
        _, idx = directions.query(
            unit[todo], k=k, distance_upper_bound=float(chord[todo].max()), workers=cfg.workers
        )
        idx = idx.reshape(len(todo), k)
        valid = idx < directions.n
        safe = np.where(valid, idx, 0)
        u = directions.data[safe]  # M,k,3 unit directions of the candidates
        q = p[todo][:, None]  # M,1,3
        along = np.einsum("mkc,mkc->mk", u, np.broadcast_to(q, u.shape))
        perp2 = np.sum((q - along[..., None] * u) ** 2, axis=-1)
        inside = valid & (along >= 0) & (perp2 <= beam[todo][:, None] ** 2)
        d2 = np.where(inside, np.sum((scan[safe] - q) ** 2, axis=-1), np.inf).min(axis=1)
        first[todo] = np.searchsorted(tols2, d2, side="left")
        front[todo] = (inside & (along < ranges[safe])).any(axis=1)
        # A point whose k-th candidate is still inside its cone may have more: query it again with 2k.
        chord_dist = np.linalg.norm(u[:, -1] - unit[todo], axis=1)
        more = valid[:, -1] & (chord_dist <= chord[todo]) & (k < directions.n)
        todo, k = todo[more], 2 * k
    for i in np.flatnonzero(wide):  # rare: points within a few mm of a scanner, checked against all
        along = scan @ unit[i] if r[i] > 0 else np.zeros(len(scan))
        ahead = along >= 0
        d2 = np.sum((scan[ahead] - p[i]) ** 2, axis=1)
        first[i] = np.searchsorted(tols2, d2.min() if len(d2) else np.inf, side="left")
        front[i] = bool(np.any(along[ahead] < ranges[ahead]))
    return first, front


def accuracy(
    scans: Sequence[tuple[ScanInfo, np.ndarray]], reconstruction: np.ndarray, cfg: ETH3DEvalConfig
) -> np.ndarray:
    """Accuracy per tolerance, in [0, 1] (0 when no cell has an accurate or inaccurate point).

    Args:
        scans: (scan info, [N_k, 3] scan points in the scan frame, the scanner at the origin) per scan.
        reconstruction: [M, 3] points in the global frame.
        cfg: the evaluation parameters (sorted tolerances).

    Returns:
        [T] float64.
    """
    tols = np.asarray(cfg.tolerances)
    num_t = len(tols)
    tols2 = tols**2
    first = np.full(len(reconstruction), num_t, np.int16)  # first accurate tolerance index (T: none)
    front = np.zeros(len(reconstruction), bool)  # in front of a scan point whose beam holds it
    for info, points in scans:  # one scan's direction tree at a time
        pts = points.astype(np.float64)
        ranges = np.linalg.norm(pts, axis=1)
        pts, ranges = pts[ranges > 0], ranges[ranges > 0]  # a point at the scanner has no ray
        if not len(pts):
            continue
        tree = cKDTree(pts / ranges[:, None])
        scan_T_global = np.linalg.inv(info.global_T_scan)
        for start in range(0, len(reconstruction), cfg.chunk):
            # Points accurate at every tolerance already: no other scan can change them.
            ids = start + np.flatnonzero(first[start : start + cfg.chunk] > 0)
            p = _to_frame(scan_T_global, reconstruction[ids])
            f, b = _classify_in_scan(tree, pts, ranges, p, tols2, cfg)
            first[ids] = np.minimum(first[ids], f)
            front[ids] |= b
        del tree
    grids = [_CellCounts(2 * (num_t + 1)) for _ in GRID_SHIFTS]
    for start in range(0, len(reconstruction), cfg.chunk):
        chunk = reconstruction[start : start + cfg.chunk]
        labels = 2 * first[start : start + cfg.chunk].astype(np.int64) + front[start : start + cfg.chunk]
        for grid, shift in zip(grids, GRID_SHIFTS):
            grid.add(_cell_keys(chunk, cfg.voxel_size, shift), labels)
    total, valid_cells = np.zeros(num_t), np.zeros(num_t)
    for grid in grids:
        table = grid.table().reshape(-1, num_t + 1, 2)  # cells, first accurate index, in front
        by_first = table.sum(axis=2)
        accurate = np.cumsum(by_first[:, :num_t], axis=1)  # first <= t
        in_front = table[:, :, 1]
        inaccurate = in_front.sum(axis=1, keepdims=True) - np.cumsum(in_front[:, :num_t], axis=1)  # first > t
        counted = accurate + inaccurate
        with np.errstate(divide="ignore", invalid="ignore"):
            total += np.where(counted > 0, accurate / counted, 0.0).sum(axis=0)
        valid_cells += (counted > 0).sum(axis=0)
    return np.where(valid_cells > 0, total / np.maximum(valid_cells, 1), 0.0)


def f1_scores(acc: np.ndarray, comp: np.ndarray) -> np.ndarray:
    """2 P R / (P + R), 0 where both are 0 (the program's rule)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where((acc <= 0) & (comp <= 0), 0.0, 2 * acc * comp / (acc + comp))


def evaluate(
    reconstruction_ply: str | os.PathLike, gt_mlp: str | os.PathLike, cfg: ETH3DEvalConfig | None = None
) -> dict:
    """Score a reconstruction PLY against the scans of an ETH3D ``scan_alignment.mlp``.

    Returns:
        {"tolerances", "completeness", "accuracy", "f1"} (lists in [0, 1], by increasing tolerance),
        "num_points", "num_gt_points", "num_scans", and the parameters used.

    Raises:
        UserError / MVSFormatError: unreadable inputs (see :func:`~.mlp.read_mlp`,
            :func:`~.mlp.read_xyz_float32`), each with a one-line message naming the file.
    """
    cfg = cfg or ETH3DEvalConfig()
    scan_infos = read_mlp(gt_mlp)
    recon = read_xyz_float32(reconstruction_ply, "reconstruction")
    scans = [(info, read_xyz_float32(info.path, f"scan {info.label!r}")) for info in scan_infos]
    if len(recon) == 0:
        logger.warning("the reconstruction %s has no points: every score is 0", reconstruction_ply)
    comp = completeness(scans, recon, cfg)
    acc = accuracy(scans, recon, cfg)
    return {
        "tolerances": list(cfg.tolerances),
        "completeness": comp.tolist(),
        "accuracy": acc.tolist(),
        "f1": f1_scores(acc, comp).tolist(),
        "num_points": int(len(recon)),
        "num_gt_points": int(sum(len(p) for _, p in scans)),
        "num_scans": len(scans),
        "voxel_size": cfg.voxel_size,
        "beam_start_radius": cfg.beam_start_radius,
        "beam_divergence_halfangle_deg": cfg.beam_divergence_halfangle_deg,
    }


def format_table(result: dict) -> str:
    """The four result lines of the official program (fractions, space-separated), then a table in %."""

    def line(values: Sequence[float]) -> str:
        return " ".join(f"{v:g}" for v in values)

    rows = [
        f"Tolerances: {line(result['tolerances'])}",
        f"Completenesses: {line(result['completeness'])}",
        f"Accuracies: {line(result['accuracy'])}",
        f"F1-scores: {line(result['f1'])}",
        "",
        f"{'tolerance (m)':>14} {'completeness %':>15} {'accuracy %':>11} {'F1 %':>7}",
    ]
    for t, c, a, f in zip(result["tolerances"], result["completeness"], result["accuracy"], result["f1"]):
        rows.append(f"{t:>14g} {100 * c:>15.2f} {100 * a:>11.2f} {100 * f:>7.2f}")
    return "\n".join(rows)
