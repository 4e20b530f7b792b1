"""Tanks and Temples offline evaluation of a training scene (see :mod:`monomvsnet.eval.tanks`): alignment,
ICP refinement, precision / recall / F-score.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import open3d as o3d

from ...config.io import ConfigError
from ...data.io import MVSFormatError
from ...data.ply import read_ply_points
from ...utils.atomic import atomic_open, atomic_path, atomic_write_json

# Distance threshold tau per training scene (toolbox config.py; GT units, metres).
TRAINING_TAU = {
    "Barn": 0.01,
    "Caterpillar": 0.005,
    "Church": 0.025,
    "Courthouse": 0.025,
    "Ignatius": 0.003,
    "Meetingroom": 0.01,
    "Truck": 0.005,
}


MAX_POINTS = 4_000_000  # the toolbox's MAX_POINT_NUMBER for the last ICP round


FULL_VIDEO_FRAMES = 1600  # logs longer than this are full videos, mapped by _mapping_reference.txt


PLOT_STRETCH = 5  # cumulative histograms run to 5 tau in steps of tau / 100


ICP_CRITERIA = ("toolbox", "converged")


def read_trajectory(path: str | Path) -> list[tuple[list[int], np.ndarray]]:
    """Read a ``.log`` trajectory: per camera a metadata line of 3 ints and a 4x4 camera-to-world pose.

    Raises:
        MVSFormatError: naming the file and lines of a malformed entry (non-finite numbers included).
    """
    lines = [line for line in Path(path).read_text().splitlines() if line.strip()]
    if not lines or len(lines) % 5:
        raise MVSFormatError(
            path, f"expected 5 lines per camera (metadata + 4x4 pose), found {len(lines)} lines"
        )
    entries = []
    for i in range(0, len(lines), 5):
        where = f"{path} lines {i + 1}-{i + 5}"
        try:
            meta = [int(t) for t in lines[i].split()]
            rows = [[float(t) for t in lines[i + r].split()] for r in range(1, 5)]
        except ValueError as exc:
            raise MVSFormatError(where, f"not a trajectory entry ({exc})") from None
        if len(meta) != 3 or any(len(row) != 4 for row in rows):
            raise MVSFormatError(where, "expected 3 ints then 4 rows of 4 numbers")
        pose = np.array(rows)
        if not np.isfinite(pose).all():
            raise MVSFormatError(where, "non-finite value in the pose")
        entries.append((meta, pose))
    return entries


def write_trajectory(
    path: str | Path, poses: list[np.ndarray], metadata: list[list[int]] | None = None
) -> None:
    """Write camera-to-world 4x4 poses as a ``.log`` file (metadata ``i i 0`` by default)."""
    metadata = metadata or [[i, i, 0] for i in range(len(poses))]
    with atomic_open(path, "w") as f:
        for meta, pose in zip(metadata, poses):
            f.write(" ".join(str(int(m)) for m in meta) + "\n")
            f.write("\n".join(" ".join(f"{v:.12f}" for v in row) for row in np.asarray(pose)) + "\n")


def _centres(entries: list[tuple[list[int], np.ndarray]]) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.array([pose[:3, 3] for _, pose in entries])))


def _read_mapping(path: Path) -> list[int]:
    """Frame indices (1-based) of the sampled frames in a full-video log (``_mapping_reference.txt``)."""
    lines = path.read_text().split("\n")
    count = int(lines[0])
    return [int(lines[3 + k].split()[1]) for k in range(count)]


def trajectory_alignment(
    log: list, reference_log: list, gt_trans: np.ndarray, mapping: Path | None = None
) -> np.ndarray:
    """4x4 similarity from the reconstruction's frame to the GT frame, by RANSAC on camera centres."""
    if len(log) > FULL_VIDEO_FRAMES:
        if mapping is None or not mapping.is_file():
            raise FileNotFoundError(f"a log of {len(log)} frames needs the scene's _mapping_reference.txt")
        log = [log[i - 1] for i in _read_mapping(mapping)]
    if len(log) != len(reference_log):
        raise ValueError(f"the log has {len(log)} cameras, the reference COLMAP log {len(reference_log)}")
    target = _centres(reference_log).transform(gt_trans)
    corres = o3d.utility.Vector2iVector(np.stack([np.arange(len(log))] * 2, axis=1).astype(np.int32))
    reg = o3d.pipelines.registration
    o3d.utility.random.seed(0)
    result = reg.registration_ransac_based_on_correspondence(
        _centres(log),
        target,
        corres,
        0.2,
        reg.TransformationEstimationPointToPoint(with_scaling=True),
        6,
        [],
        criteria=reg.RANSACConvergenceCriteria(max_iteration=100000, confidence=0.999),
    )
    return np.asarray(result.transformation)


def _finite_number(value) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and bool(np.isfinite(value))


def check_crop_volume(path: str | Path) -> dict:
    """The crop volume JSON's contents, checked: open3d's reader would take a broken file for an
    empty volume (which crops every point away: F = 0).

    Raises:
        FileNotFoundError: no such file.
        MVSFormatError: not JSON, or a missing or malformed key (named), non-finite numbers, an empty
            axis range or a polygon of fewer than 3 points.
    """
    if not Path(path).is_file():
        raise FileNotFoundError(f"crop volume not found: {path}")
    try:
        data = json.loads(Path(path).read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MVSFormatError(path, f"not a JSON file ({exc})") from None
    if not isinstance(data, dict):
        raise MVSFormatError(path, f"expected a JSON object, found {type(data).__name__}")
    required = ("class_name", "orthogonal_axis", "axis_min", "axis_max", "bounding_polygon")
    missing = [k for k in required + ("version_major", "version_minor") if k not in data]
    if missing:
        raise MVSFormatError(path, f"crop volume lacks key(s) {missing}")
    if data["class_name"] != "SelectionPolygonVolume" or (data["version_major"], data["version_minor"]) != (
        1,
        0,
    ):
        raise MVSFormatError(
            path,
            f"class_name {data['class_name']!r} version {data['version_major']}.{data['version_minor']}: "
            "expected a SelectionPolygonVolume 1.0",
        )
    if str(data["orthogonal_axis"]).upper() not in ("X", "Y", "Z"):
        raise MVSFormatError(path, f"orthogonal_axis must be X, Y or Z, found {data['orthogonal_axis']!r}")
    for key in ("axis_min", "axis_max"):
        if not _finite_number(data[key]):
            raise MVSFormatError(path, f"{key} must be a finite number, found {data[key]!r}")
    if not data["axis_min"] < data["axis_max"]:
        raise MVSFormatError(path, f"axis_min {data['axis_min']} is not below axis_max {data['axis_max']}")
    polygon = data["bounding_polygon"]
    if (
        not isinstance(polygon, list)
        or len(polygon) < 3
        or not all(isinstance(q, list) and len(q) == 3 and all(map(_finite_number, q)) for q in polygon)
    ):
        raise MVSFormatError(path, "bounding_polygon must be a list of at least 3 points of 3 finite numbers")
    return data


def read_crop_volume(path: str | Path) -> o3d.visualization.SelectionPolygonVolume:
    """The toolbox's crop volume JSON (``SelectionPolygonVolume``: axis, axis_min/max, bounding_polygon),
    checked by :func:`check_crop_volume`."""
    check_crop_volume(path)
    return o3d.visualization.read_selection_polygon_volume(str(path))


def read_transform(path: str | Path) -> np.ndarray:
    """A 4x4 transform text file (``<Scene>_trans.txt``): 16 finite numbers, last row 0 0 0 1, invertible.

    Raises:
        MVSFormatError: naming the file and what is wrong.
    """
    try:
        values = np.loadtxt(path, dtype=np.float64, ndmin=1).reshape(-1)
    except ValueError as exc:
        raise MVSFormatError(path, f"not a table of numbers ({exc})") from None
    if values.size != 16:
        raise MVSFormatError(path, f"expected a 4x4 matrix (16 numbers), found {values.size} numbers")
    T = values.reshape(4, 4)
    if not np.isfinite(T).all():
        raise MVSFormatError(path, "non-finite value in the 4x4 matrix")
    if np.abs(T[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-9:
        raise MVSFormatError(path, f"last row must be 0 0 0 1, found {' '.join(f'{v:g}' for v in T[3])}")
    if abs(np.linalg.det(T[:3, :3])) < 1e-12:
        raise MVSFormatError(path, "the 3x3 part of the matrix is singular")
    return T


def _read_cloud(path: Path) -> o3d.geometry.PointCloud:
    """Points of a PLY as an open3d cloud, read by :func:`~.pointcloud.read_ply_points` (truncated files
    and non-finite coordinates are errors; open3d reads a truncated PLY with a warning only)."""
    if path.suffix.lower() != ".ply":
        return o3d.io.read_point_cloud(str(path))
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(read_ply_points(path)))


def write_crop_volume(
    path: str | Path, polygon: np.ndarray, axis_min: float, axis_max: float, axis: str = "Z"
) -> None:
    """Write a crop volume JSON that :func:`read_crop_volume` (and the toolbox) reads."""
    data = {
        "class_name": "SelectionPolygonVolume",
        "orthogonal_axis": axis,
        "axis_min": float(axis_min),
        "axis_max": float(axis_max),
        "bounding_polygon": np.asarray(polygon, dtype=float).tolist(),
        "version_major": 1,
        "version_minor": 0,
    }
    atomic_write_json(path, data, indent=1)


def crop_and_downsample(
    pcd: o3d.geometry.PointCloud,
    volume,
    voxel: float | None = None,
    trans: np.ndarray | None = None,
) -> o3d.geometry.PointCloud:
    """Transform, crop, then voxel-downsample (``voxel``) or cap at :data:`MAX_POINTS` (``voxel`` None)."""
    pcd = copy.deepcopy(pcd)
    if trans is not None:
        pcd.transform(trans)
    pcd = volume.crop_point_cloud(pcd)
    if voxel is not None:
        return pcd.voxel_down_sample(voxel)
    if len(pcd.points) > MAX_POINTS:
        return pcd.uniform_down_sample(int(round(len(pcd.points) / MAX_POINTS)))
    return pcd


def _icp(source, target, init, volume, voxel: float | None, threshold: float, max_itr: int, criteria: str):
    reg = o3d.pipelines.registration
    s = crop_and_downsample(source, volume, voxel, init)
    t = crop_and_downsample(target, volume, voxel)
    if criteria == "toolbox":  # ICPConvergenceCriteria(1e-6, max_itr) as the toolbox's open3d reads it
        stop = reg.ICPConvergenceCriteria(
            relative_fitness=1e-6, relative_rmse=float(max_itr), max_iteration=30
        )
    else:
        stop = reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=max_itr)
    result = reg.registration_icp(
        s, t, threshold, np.eye(4), reg.TransformationEstimationPointToPoint(with_scaling=True), stop
    )
    return np.asarray(result.transformation) @ init


def refine_alignment(
    pcd: o3d.geometry.PointCloud,
    gt: o3d.geometry.PointCloud,
    init: np.ndarray,
    volume,
    tau: float,
    criteria: str = "toolbox",
) -> np.ndarray:
    """The toolbox's three ICP rounds (voxel tau / 80 tau, voxel tau/2 / 20 tau, <= 4 M points / 2 tau).

    Args:
        criteria: "toolbox" (what the official code effectively runs, see the module docstring: the
            first two rounds, where every point is an inlier, stop after an iteration or two) or
            "converged" (the 20 iterations per round the toolbox meant, to 1e-6 relative change).
    """
    if criteria not in ICP_CRITERIA:
        raise ValueError(f"criteria must be one of {ICP_CRITERIA}, got {criteria!r}")
    trans = _icp(pcd, gt, init, volume, tau, 80 * tau, 20, criteria)
    trans = _icp(pcd, gt, trans, volume, tau / 2, 20 * tau, 20, criteria)
    return _icp(pcd, gt, trans, volume, None, 2 * tau, 20, criteria)


def precision_recall(
    pcd: o3d.geometry.PointCloud, gt: o3d.geometry.PointCloud, trans: np.ndarray, volume, tau: float
) -> dict:
    """Precision, recall and F-score at ``tau`` after transforming, cropping and downsampling to tau/2.

    Returns:
        dict with ``precision``, ``recall``, ``fscore`` (fractions), ``tau``, the distances
        ``d_precision`` (reconstruction to GT) and ``d_recall`` (GT to reconstruction) and the two
        cropped clouds ``source`` and ``target``.
    """
    s = crop_and_downsample(pcd, volume, tau / 2, trans)
    t = crop_and_downsample(gt, volume, tau / 2)
    d1 = np.asarray(s.compute_point_cloud_distance(t))
    d2 = np.asarray(t.compute_point_cloud_distance(s))
    p = float((d1 < tau).mean()) if len(d1) and len(d2) else 0.0
    r = float((d2 < tau).mean()) if len(d1) and len(d2) else 0.0
    f = 2 * p * r / (p + r) if p + r > 0 else 0.0
    return {"precision": p, "recall": r, "fscore": f, "tau": tau, "d_precision": d1, "d_recall": d2,
            "source": s, "target": t}  # fmt: skip


def hot_r(x: np.ndarray) -> np.ndarray:
    """matplotlib's ``hot_r`` colour map (the toolbox's error colours) for x in [0, 1] -> [N, 3] RGB."""
    x = 1.0 - np.clip(x, 0.0, 1.0)
    r = np.interp(x, [0.0, 0.365079, 1.0], [0.0416, 1.0, 1.0])
    g = np.interp(x, [0.0, 0.365079, 0.746032, 1.0], [0.0, 0.0, 1.0, 1.0])
    b = np.interp(x, [0.0, 0.746032, 1.0], [0.0, 0.0, 1.0])
    return np.stack([r, g, b], axis=1)


def evaluate_scene(
    ply: str | Path,
    gt_dir: str | Path,
    scene: str,
    log: str | Path | None = None,
    tau: float | None = None,
    out_dir: str | Path | None = None,
    icp_criteria: str = "toolbox",
) -> dict:
    """Align a reconstruction to the scene's GT and score it (module docstring).

    Args:
        ply: the reconstruction.
        gt_dir: folder with the toolbox's files of ``scene``.
        log: the reconstruction's trajectory; None: it is in the reference COLMAP frame.
        tau: threshold; default the scene's entry of :data:`TRAINING_TAU`.
        icp_criteria: see :func:`refine_alignment`.
        out_dir: if given, write ``{scene}.precision.ply`` / ``.recall.ply`` (errors coloured, clipped at
            3 tau), the cumulative histograms ``{scene}.precision.txt`` / ``.recall.txt`` and
            ``{scene}.json`` with the numbers and the final alignment.

    Returns:
        dict with ``scene``, ``tau``, ``precision``, ``recall``, ``fscore``, ``alignment`` (4x4 list).
    """
    gt_dir = Path(gt_dir)
    if tau is None:
        if scene not in TRAINING_TAU:
            raise ConfigError(
                f"no tau for scene {scene!r} (training scenes: {sorted(TRAINING_TAU)}); pass tau"
            )
        tau = TRAINING_TAU[scene]
    files = {
        "gt": gt_dir / f"{scene}.ply",
        "crop": gt_dir / f"{scene}.json",
        "trans": gt_dir / f"{scene}_trans.txt",
    }
    if log is not None:
        files["reference_log"] = gt_dir / f"{scene}_COLMAP_SfM.log"
    missing = [str(p) for p in [Path(ply), *files.values()] if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"evaluation of {scene}: missing file(s) {missing}")
    pcd = _read_cloud(Path(ply))
    gt = _read_cloud(files["gt"])
    if not len(pcd.points) or not len(gt.points):
        raise MVSFormatError(ply if not len(pcd.points) else files["gt"], "empty point cloud")
    gt_trans = read_transform(files["trans"])
    volume = read_crop_volume(files["crop"])
    if log is None:
        init = gt_trans
    else:
        mapping = gt_dir / f"{scene}_mapping_reference.txt"
        try:
            init = trajectory_alignment(
                read_trajectory(log), read_trajectory(files["reference_log"]), gt_trans, mapping
            )
        except MVSFormatError:
            raise
        except ValueError as exc:  # the log does not match the reference log
            raise MVSFormatError(log, f"{exc} ({files['reference_log']})") from None
    trans = refine_alignment(pcd, gt, init, volume, tau, icp_criteria)
    result = precision_recall(pcd, gt, trans, volume, tau)
    summary = {k: result[k] for k in ("precision", "recall", "fscore", "tau")}
    summary.update(scene=scene, alignment=trans.tolist(), initial_alignment=np.asarray(init).tolist())
    if out_dir is not None:
        _write_outputs(Path(out_dir), scene, result, summary)
    return summary


def _write_outputs(out: Path, scene: str, result: dict, summary: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    tau = result["tau"]
    bins = np.arange(0, tau * PLOT_STRETCH, tau / 100)
    for name, cloud, d in (
        ("precision", result["source"], result["d_precision"]),
        ("recall", result["target"], result["d_recall"]),
    ):
        cloud = copy.deepcopy(cloud)
        cloud.colors = o3d.utility.Vector3dVector(hot_r(d / (3 * tau)))
        with atomic_path(out / f"{scene}.{name}.ply") as tmp:  # Open3D picks the format by the extension
            if not o3d.io.write_point_cloud(str(tmp), cloud):
                raise OSError(f"Open3D could not write {out / f'{scene}.{name}.ply'}")
        hist, _ = np.histogram(d, bins)
        with atomic_open(out / f"{scene}.{name}.txt", "w") as f:
            np.savetxt(f, np.cumsum(hist) / max(len(d), 1))
    atomic_write_json(out / f"{scene}.json", summary)
