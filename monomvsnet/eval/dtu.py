"""DTU point-cloud evaluation: the official MATLAB protocol (``BaseEvalMain_web.m``, ``PointCompareMain.m``,
``reducePts_haa.m``, ``MaxDistCP.m``, ``ComputeStat_web.m``), seedable and vectorised.

    python -m monomvsnet.eval.dtu --pred OUT_DIR --gt "SampleSet/MVS Data" [--scans 1 4 9] [--seed 0]
        [--out DIR] [--vis]

Per scan, with the submitted points ``mvsnet{scan:03d}_l3.ply`` (only x, y, z are read):

1. Decimate to 0.2 mm: visit the points in a random order (``--seed``); a visited point still kept
   removes every point within 0.2 mm (distance <= 0.2) and keeps itself (:func:`reduce_points`).
2. ``Ddata`` = distance of each kept point to the nearest GT point (``Points/stl/stl{scan:03d}_total.ply``),
   ``Dstl`` = distance of each GT point to the nearest kept point; both as ``MaxDistCP`` with 60 mm
   (exact below 60 mm; 60 outside the 60 mm tiles of the box ``BB``).
3. Accuracy = mean ``Ddata`` over kept points inside ``ObsMask`` (``ObsMask/ObsMask{scan}_10.mat``; voxel
   index ``round((X - BB_min) / Res) + 1``, MATLAB rounding, inside the grid) with ``Ddata < 20``.
   Completeness = mean ``Dstl`` over GT points above the plane ``P`` (``ObsMask/Plane{scan}.mat``,
   ``P' [X; 1] > 0``) with ``Dstl < 20``. Overall = (Acc + Comp) / 2.
4. Over scans: Acc, Comp = means of the per-scan values; Overall = (Acc + Comp) / 2.

The only expected difference from MATLAB is the random decimation order (MATLAB's ``randperm``); the
published port jzhangbs/DTUeval-python shows that this moves the numbers by about 0.015 % on average.

Writes ``dtu_eval.csv`` and ``dtu_eval.json`` to ``--out`` (default: ``--pred``) and, with ``--vis``,
``vis/vis_{scan:03d}_{d2s,s2d}.ply``: white to red = error 0 to 10 mm, green = beyond 20 mm (an
outlier), blue = not counted (outside the mask, under the plane).
"""

from __future__ import annotations

import argparse
import csv
import logging
import math
import re
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import scipy.io

from ..data.io import MVSFormatError
from ..data.ply import read_ply_points, write_ply
from ..utils.atomic import atomic_open, atomic_write_json
from ..utils.errors import run_cli
from .pointcloud import capped_nn_distance, error_colours, reduce_points

logger = logging.getLogger(__name__)

DTU_TEST_SCANS = (1, 4, 9, 10, 11, 12, 13, 15, 23, 24, 29, 32, 33, 34, 48, 49, 62, 75, 77, 110, 114, 118)


@dataclass(frozen=True)
class DTUProtocol:
    """The constants of the MATLAB code."""

    reduce_dist: float = 0.2  # dst: decimation radius (mm)
    patch_dist: float = 60.0  # MaxDist of PointCompareMain / MaxDistCP (mm)
    max_dist: float = 20.0  # outlier cut of BaseEvalMain_web / ComputeStat_web (mm)
    margin: int = 10  # ObsMask{scan}_{margin}.mat
    vis_max: float = 10.0  # error visualisation saturates here (mm)


@dataclass
class DTUScanResult:
    """One scan's numbers (mm)."""

    scan: int
    acc: float
    comp: float
    overall: float
    num_points: int  # submitted points
    num_reduced: int  # after the 0.2 mm decimation
    num_acc: int  # points that enter the accuracy mean
    num_comp: int  # GT points that enter the completeness mean
    seconds: float


@dataclass
class DTUGroundTruth:
    """GT of one scan: STL points [M, 3], ObsMask [X, Y, Z] bool, BB [2, 3], Res, plane P [4]."""

    stl: np.ndarray
    obs_mask: np.ndarray
    bb: np.ndarray
    res: float
    plane: np.ndarray


def load_ground_truth(gt_dir: str | Path, scan: int, margin: int = 10) -> DTUGroundTruth:
    """Read ``Points/stl/stl{scan:03d}_total.ply``, ``ObsMask/ObsMask{scan}_{margin}.mat`` and
    ``ObsMask/Plane{scan}.mat`` under ``gt_dir`` (SampleSet "MVS Data")."""
    gt_dir = Path(gt_dir)
    stl_path = gt_dir / "Points" / "stl" / f"stl{scan:03d}_total.ply"
    mask_path = gt_dir / "ObsMask" / f"ObsMask{scan}_{margin}.mat"
    plane_path = gt_dir / "ObsMask" / f"Plane{scan}.mat"
    for path in (stl_path, mask_path, plane_path):
        if not path.is_file():
            raise FileNotFoundError(f"DTU ground truth of scan {scan} not found: {path}")
    mask = _load_mat(mask_path, ("ObsMask", "BB", "Res"))
    plane = _load_mat(plane_path, ("P",))["P"]
    obs_mask = np.asarray(mask["ObsMask"])
    bb = _mat_numbers(mask_path, mask, "BB", 6)
    res = _mat_numbers(mask_path, mask, "Res", 1)[0]
    if obs_mask.ndim != 3:
        raise MVSFormatError(mask_path, f"ObsMask must be a 3-D grid, found shape {obs_mask.shape}")
    if not res > 0:
        raise MVSFormatError(mask_path, f"Res must be positive, found {res:g}")
    return DTUGroundTruth(
        stl=read_ply_points(stl_path),
        obs_mask=obs_mask.astype(bool),
        bb=bb.reshape(2, 3),
        res=float(res),
        plane=_mat_numbers(plane_path, {"P": plane}, "P", 4),
    )


def _load_mat(path: Path, keys: tuple[str, ...]) -> dict:
    try:
        data = scipy.io.loadmat(str(path))
    except (ValueError, NotImplementedError, OSError) as exc:
        raise MVSFormatError(path, f"cannot read the MATLAB file ({exc})") from exc
    missing = [k for k in keys if k not in data]
    if missing:
        raise MVSFormatError(path, f"missing variable(s) {missing}")
    return data


def _mat_numbers(path: Path, data: dict, key: str, size: int) -> np.ndarray:
    """Variable ``key`` of a MATLAB file as ``size`` finite float64 numbers."""
    try:
        values = np.asarray(data[key], dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise MVSFormatError(path, f"variable {key} is not numeric") from None
    if values.size != size or not np.isfinite(values).all():
        raise MVSFormatError(
            path, f"variable {key} must be {size} finite number(s), found {values.size} values"
        )
    return values


def matlab_round(x: np.ndarray) -> np.ndarray:
    """MATLAB ``round``: halves away from zero (numpy rounds them to even)."""
    return np.sign(x) * np.floor(np.abs(x) + 0.5)


def in_obs_mask(points: np.ndarray, gt: DTUGroundTruth) -> np.ndarray:
    """[N] bool: the voxel ``round((X - BB_min) / Res + 1)`` (1-based) is inside the grid and observed."""
    idx = matlab_round((points - gt.bb[0]) / gt.res + 1.0).astype(np.int64) - 1
    inside = np.all((idx >= 0) & (idx < np.asarray(gt.obs_mask.shape)), axis=1)
    out = np.zeros(len(points), bool)
    i = idx[inside]
    out[inside] = gt.obs_mask[i[:, 0], i[:, 1], i[:, 2]]
    return out


def evaluate_points(
    points: np.ndarray, gt: DTUGroundTruth, rng: np.random.Generator, protocol: DTUProtocol = DTUProtocol()
) -> dict:
    """The per-scan protocol of the module docstring.

    Args:
        points: [N, 3] submitted points (mm).
        gt: the scan's ground truth.
        rng: decimation order.
        protocol: constants.

    Returns:
        ``acc``, ``comp``, ``overall`` (NaN when nothing enters a mean), counts, and the per-point
        arrays ``reduced`` [K, 3], ``d_data`` [K], ``data_in_mask`` [K], ``d_stl`` [M], ``stl_above`` [M].
    """
    points = np.asarray(points, dtype=np.float64)
    reduced = points[reduce_points(points, protocol.reduce_dist, rng)]
    d_data = capped_nn_distance(reduced, gt.stl, gt.bb, protocol.patch_dist)
    d_stl = capped_nn_distance(gt.stl, reduced, gt.bb, protocol.patch_dist)
    data_in_mask = in_obs_mask(reduced, gt)
    stl_above = gt.stl @ gt.plane[:3] + gt.plane[3] > 0
    acc_sel = data_in_mask & (d_data < protocol.max_dist)
    comp_sel = stl_above & (d_stl < protocol.max_dist)
    acc = float(d_data[acc_sel].mean()) if acc_sel.any() else math.nan
    comp = float(d_stl[comp_sel].mean()) if comp_sel.any() else math.nan
    return {
        "acc": acc,
        "comp": comp,
        "overall": (acc + comp) / 2,
        "num_points": len(points),
        "num_reduced": len(reduced),
        "num_acc": int(acc_sel.sum()),
        "num_comp": int(comp_sel.sum()),
        "reduced": reduced,
        "d_data": d_data,
        "data_in_mask": data_in_mask,
        "d_stl": d_stl,
        "stl_above": stl_above,
    }


def evaluate_scan(
    ply: str | Path,
    gt_dir: str | Path,
    scan: int,
    seed: int = 0,
    vis_dir: str | Path | None = None,
    protocol: DTUProtocol = DTUProtocol(),
) -> DTUScanResult:
    """Evaluate one submitted PLY; with ``vis_dir``, also write the two coloured error clouds."""
    start = time.perf_counter()
    gt = load_ground_truth(gt_dir, scan, protocol.margin)
    out = evaluate_points(read_ply_points(ply), gt, np.random.default_rng(seed), protocol)
    if vis_dir is not None:
        vis_dir = Path(vis_dir)
        vis_dir.mkdir(parents=True, exist_ok=True)
        colours = error_colours(out["d_data"], out["data_in_mask"], protocol.max_dist, protocol.vis_max)
        write_ply(vis_dir / f"vis_{scan:03d}_d2s.ply", out["reduced"], colours)
        colours = error_colours(out["d_stl"], out["stl_above"], protocol.max_dist, protocol.vis_max)
        write_ply(vis_dir / f"vis_{scan:03d}_s2d.ply", gt.stl, colours)
    keys = ("acc", "comp", "overall", "num_points", "num_reduced", "num_acc", "num_comp")
    return DTUScanResult(scan=scan, seconds=time.perf_counter() - start, **{k: out[k] for k in keys})


def mean_result(results: list[DTUScanResult]) -> dict:
    """Acc and Comp averaged over scans (each scan weighs the same), Overall = (Acc + Comp) / 2."""
    acc = float(np.mean([r.acc for r in results]))
    comp = float(np.mean([r.comp for r in results]))
    return {"acc": acc, "comp": comp, "overall": (acc + comp) / 2, "num_scans": len(results)}


def find_scans(pred_dir: Path, pattern: str) -> list[int]:
    """Scan numbers of the files in ``pred_dir`` named like ``pattern`` (e.g. mvsnet{scan:03d}_l3.ply)."""
    if "{scan" not in pattern:
        raise ValueError(f"pattern {pattern!r} must contain {{scan}} (e.g. mvsnet{{scan:03d}}_l3.ply)")
    prefix, rest = pattern.split("{scan", 1)
    regex = re.compile(re.escape(prefix) + r"(\d+)" + re.escape(rest.split("}", 1)[1]))
    scans = set()
    for path in pred_dir.iterdir() if pred_dir.is_dir() else ():
        match = regex.fullmatch(path.name)
        if match and pattern.format(scan=int(match.group(1))) == path.name:
            scans.add(int(match.group(1)))
    return sorted(scans)


def format_table(results: list[DTUScanResult], mean: dict) -> str:
    lines = [f"{'scan':>6} {'acc':>8} {'comp':>8} {'overall':>8} {'points':>10} {'reduced':>10} {'sec':>6}"]
    for r in results:
        lines.append(
            f"{r.scan:>6} {r.acc:8.4f} {r.comp:8.4f} {r.overall:8.4f} {r.num_points:>10} {r.num_reduced:>10} "
            f"{r.seconds:6.1f}"
        )
    lines.append(f"{'mean':>6} {mean['acc']:8.4f} {mean['comp']:8.4f} {mean['overall']:8.4f}")
    return "\n".join(lines)


def write_reports(out_dir: Path, results: list[DTUScanResult], mean: dict, settings: dict) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    fields = list(asdict(results[0]))
    with atomic_open(out_dir / "dtu_eval.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        for r in results:
            writer.writerow(asdict(r))
        writer.writerow(
            {"scan": "mean", "acc": mean["acc"], "comp": mean["comp"], "overall": mean["overall"]}
        )
    report = {"scans": [asdict(r) for r in results], "mean": mean, "settings": settings}
    atomic_write_json(out_dir / "dtu_eval.json", report)  # NaN (e.g. an empty cloud) -> null


def main(argv: list[str] | None = None) -> int:
    """``python -m monomvsnet.eval.dtu``: the exit status (2 with ``error: ...`` for a user error)."""
    return run_cli(_main, argv, prog="monomvsnet.eval.dtu")


def _main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pred", required=True, help="folder with the fused clouds")
    parser.add_argument("--gt", required=True, help='DTU "SampleSet/MVS Data" (Points/stl, ObsMask)')
    parser.add_argument("--scans", type=int, nargs="*", help="scan numbers (default: every PLY found)")
    parser.add_argument("--pattern", default="mvsnet{scan:03d}_l3.ply", help="PLY name of a scan")
    parser.add_argument("--seed", type=int, default=0, help="decimation order")
    parser.add_argument("--out", help="where dtu_eval.csv/json go (default: --pred)")
    parser.add_argument("--vis", action="store_true", help="write coloured error PLYs to OUT/vis/")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    pred_dir, out_dir = Path(args.pred), Path(args.out or args.pred)
    scans = args.scans if args.scans else find_scans(pred_dir, args.pattern)
    if not scans:
        parser.error(f"no file named like {args.pattern!r} in {pred_dir}")
    results = []
    for scan in scans:
        ply = pred_dir / args.pattern.format(scan=scan)
        if not ply.is_file():
            raise FileNotFoundError(f"scan {scan}: point cloud not found: {ply}")
        results.append(evaluate_scan(ply, args.gt, scan, args.seed, out_dir / "vis" if args.vis else None))
        r = results[-1]
        logger.info(
            "scan %d: acc %.4f comp %.4f overall %.4f (%.1f s)", scan, r.acc, r.comp, r.overall, r.seconds
        )
    mean = mean_result(results)
    settings = {"pred": str(pred_dir), "gt": args.gt, "seed": args.seed, "pattern": args.pattern}
    settings.update(asdict(DTUProtocol()))
    write_reports(out_dir, results, mean, settings)
    sys.stdout.write(format_table(results, mean) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
