"""ETH3D multi-view benchmark: a Python re-implementation of the official evaluation program
(ETH3D/multi-view-evaluation, ``ETH3DMultiViewEvaluation``), scores comparable to it.

    python -m monomvsnet.eval.eth3d --reconstruction fused.ply \\
        --gt /path/to/eth3d/courtyard/dslr_scan_eval/scan_alignment.mlp [--tolerances 0.01,0.02,...] \\
        [--json eval/courtyard.json]

Inputs as the official program takes them: the reconstruction as a PLY with float32 vertex ``x, y, z``
(in the frame of the scene's ``dslr_calibration_undistorted`` cameras, metres) and the ground truth as the
MeshLab project ``scan_alignment.mlp`` that names the laser scans (PLYs with float32 ``x, y, z`` in each
scanner's own frame, the scanner at the origin) and gives each a 4x4 scan-to-global matrix.

The protocol (read from the official ``main.cc``, ``accuracy.cc``, ``completeness.cc``, ``util.h``):

* **Tolerances** are sorted increasingly (defaults: the benchmark's 0.01, 0.02, 0.05, 0.1, 0.2, 0.5 m).
* **Voxels.** Both measures are averaged over voxels of ``voxel_size`` (0.01 m), in two grids: cell
  ``floor(p / voxel_size + shift)`` per axis with shift 0 and with shift 0.5 (half a cell). The cells of
  both grids are pooled: a measure is the mean over all cells of both grids of the per-cell fraction.
* **Completeness.** Every scan point (moved to the global frame) counts; it is complete at tolerance t
  when the nearest reconstruction point is within t (distance <= t). Per cell: complete / all scan points
  in the cell. An empty reconstruction scores 0.
* **Accuracy** uses the scanner beams. For a reconstruction point p, in a scan's frame at distance r
  from the scanner, the beam radius is ``beam_start_radius + r * tan(beam_divergence_halfangle)``
  (defaults 0.5 * 2.25 mm and 0.011 degrees). A scan point s "sees" p when p lies within the beam radius
  of the ray from the scanner through s, ahead of the scanner (``dot(s / |s|, p) >= 0``).
  p is *accurate* at t when some scan point that sees it (in any scan) is within t of p; otherwise it is
  *inaccurate* at t when it lies in front of some scan point that sees it (its distance along that ray
  is below the scan point's range: free space the laser passed through); otherwise it is *unobserved*
  at t and does not count. Per cell and tolerance: accurate / (accurate + inaccurate), over the cells
  that have at least one counted point; no such cell: accuracy 0.
* **F1** = 2 P R / (P + R) with P the accuracy and R the completeness; 0 when both are 0.

Quirks of the official program that we keep, so that numbers are comparable:

* A point behind the scanned surface (occluded) is never inaccurate: it is accurate at the tolerances
  that reach the surface and unobserved (left out) below them, so a layer of points a few cm behind a
  wall raises the accuracy at large tolerances and does not lower it at small ones.
* Cell fractions are averaged, not points: a cell with one outlier weighs as much as a full cell.
* Completeness has no observed-space test: every scan point counts, wherever it is.
* Only float32 coordinates are read (the program stops on any other vertex type); we refuse the same
  files, with a one-line error. Relative scan file names are resolved against the .mlp's folder, only the
  first ``MeshGroup`` is read, and a matrix whose last row is not 0 0 0 1 is refused.

What differs, without changing the numbers beyond float rounding: the program searches scan points in a
1024 x 2048 grid over inclination and azimuth with the bounding box of each beam cone; we search the
same cone exactly with a KD-tree over the scan points' unit directions (the beam test "within radius b of
the ray" is "within angle asin(b / r) of its direction"). Scan points at the scanner's origin (no
direction) see nothing. Distances are computed in float64 (the program uses float32); voxel cells are
computed in float32 as the program does. The work is done in chunks of points, so memory stays bounded
by the clouds themselves plus one chunk (see :class:`ETH3DEvalConfig`).
"""

from .evaluate import DEFAULT_TOLERANCES, ETH3DEvalConfig, accuracy, completeness, evaluate, format_table
from .mlp import ScanInfo, read_mlp, read_xyz_float32, write_mlp

__all__ = [
    "DEFAULT_TOLERANCES",
    "ETH3DEvalConfig",
    "ScanInfo",
    "accuracy",
    "completeness",
    "evaluate",
    "format_table",
    "read_mlp",
    "read_xyz_float32",
    "write_mlp",
]
