"""Write the rendered scene as the dataset folders that the loaders and evaluators read (one per name of
:data:`LAYOUTS`): :func:`render_scene`."""

from __future__ import annotations

import hashlib
import io
import logging
import os
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import scipy.io
from scipy import ndimage

from ..data.cams import CAM_NUM_DEPTH, write_cam_file
from ..data.io import imwrite_atomic, write_image, write_pfm
from ..data.pairs import write_pair_file
from ..data.ply import write_ply
from ..data.views import view_selection_score
from ..utils.atomic import atomic_write_bytes, atomic_write_json
from .render import backproject, crop_margins, raw_camera, render_view, to_uint8
from .scene import affine, make_cameras, make_scene, scene_mesh

logger = logging.getLogger(__name__)


# Default image W x H: DTU's training-cam size, keeping all layouts at ~15 MB. The network needs multiples of
# 64 (320x256 is the smallest DTU-shaped size it takes).
DEFAULT_SIZE = (160, 128)


LAYOUTS = ("generic", "dtu_test", "dtu_training", "dtu_eval")


LIGHT_GAINS = (0.70, 0.80, 0.90, 1.00, 1.10, 1.20, 1.30)  # DTU's 7 lights, as brightness variations


TEST_LIGHT = 3  # the light of the generic / dtu_test images (DTU evaluates "l3")


# GT cloud voxel at W = 640 (scaled by 640 / W, see default_gt_voxel): DTU's STL spacing is 0.2 mm, but at
# 640x512 pixels are ~0.45 mm apart on the surface, and 0.4 mm keeps the cloud at ~1.4 M points (17 MB).
GT_VOXEL_MM = 0.4


OBS_RES_MM, OBS_MARGIN_MM = 2.0, 10.0  # ObsMask voxel size; DTU's margin (the "_10" of ObsMask1_10.mat)


PLANE = (0.0, 0.0, 1.0, -0.5)  # Plane1.mat: P . [X, 1] > 0 keeps points above the ground (z > 0.5 mm)


_PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 9, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_FILTERED]


def _pair_scores(depths: np.ndarray, K: np.ndarray, extrinsics: np.ndarray, stride: int) -> np.ndarray:
    """Symmetric MVSNet view-selection scores [V, V]: sum over shared points of G(triangulation angle)."""
    num_views, height, width = depths.shape
    centres = np.stack([-E[:3, :3].T @ E[:3, 3] for E in extrinsics])
    scores = np.zeros((num_views, num_views))
    for i in range(num_views):
        sub = np.zeros_like(depths[i])
        sub[::stride, ::stride] = depths[i][::stride, ::stride]
        X = backproject(sub, K, extrinsics[i])
        for j in range(num_views):
            if j == i:
                continue
            x = affine(X, extrinsics[j][:3, :3], extrinsics[j][:3, 3])
            z = x[:, 2]
            u = np.rint(K[0, 0] * x[:, 0] / z + K[0, 2]).astype(np.int64)
            v = np.rint(K[1, 1] * x[:, 1] / z + K[1, 2]).astype(np.int64)
            inside = (z > 0) & (u >= 0) & (u < width) & (v >= 0) & (v < height)
            d_j = np.zeros_like(z)
            d_j[inside] = depths[j][v[inside], u[inside]]
            seen = inside & (np.abs(d_j - z) < 0.01 * z)
            scores[i, j] = view_selection_score(X[seen], centres[i], centres[j]).sum()
    return scores + scores.T


def _voxel_dedup(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point per voxel (the first in input order), returned sorted by voxel key."""
    cells = np.floor(points / voxel).astype(np.int64)
    cells -= cells.min(0)
    dims = cells.max(0) + 1
    keys = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
    _, first = np.unique(keys, return_index=True)
    return points[first]


def _obs_mask(points: np.ndarray) -> dict:
    """DTU ObsMask fields: voxels (centre BB_min + i Res) within OBS_MARGIN_MM of a GT point."""
    res = OBS_RES_MM
    lo = np.floor(points.min(0) - OBS_MARGIN_MM - res)
    dims = np.ceil((points.max(0) + OBS_MARGIN_MM + res - lo) / res).astype(np.int64) + 1
    occupied = np.zeros(dims, bool)
    occupied[tuple(np.rint((points - lo) / res).astype(np.int64).T)] = True
    mask = ndimage.distance_transform_edt(~occupied, sampling=res) <= OBS_MARGIN_MM
    return {"ObsMask": mask, "BB": np.stack([lo, lo + (dims - 1) * res]), "Res": np.array([[res]])}


def _write_mat(path: Path, fields: dict) -> None:
    buf = io.BytesIO()
    scipy.io.savemat(buf, fields, do_compression=True)
    data = bytearray(buf.getvalue())
    # The 116-byte header text carries a creation time; a fixed text keeps the file reproducible.
    data[:116] = b"MATLAB 5.0 MAT-file, written by monomvsnet.synthetic".ljust(116)
    atomic_write_bytes(path, bytes(data))


def _write_png(path: Path, image: np.ndarray) -> None:
    """Write an RGB uint8 [H, W, 3] image, or a bool [H, W] mask as greyscale 0 / 255, as a PNG compressed
    with zlib level 9 and the "filtered" strategy (about 5% smaller than OpenCV's default, level 1)."""
    if image.dtype == bool:
        pixels = np.where(image, 255, 0).astype(np.uint8)
    else:
        pixels = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR)
    imwrite_atomic(path, pixels, _PNG_PARAMS)


def _depth_range(depth: np.ndarray) -> list:
    d_min = float(np.floor(0.95 * depth[depth > 0].min()))
    d_max = float(np.ceil(1.05 * depth[depth > 0].max()))
    return [d_min, (d_max - d_min) / (CAM_NUM_DEPTH - 1), CAM_NUM_DEPTH, d_max]


def _select_pairs(depths: np.ndarray, K: np.ndarray, extrinsics: np.ndarray) -> tuple[list, list]:
    num_views, _, width = depths.shape
    scores = _pair_scores(depths, K, extrinsics, stride=max(1, width // 80))
    pairs, pair_scores = [], []
    for i in range(num_views):
        order = [int(j) for j in np.argsort(-scores[i], kind="stable") if j != i][: min(10, num_views - 1)]
        pairs.append((i, order))
        pair_scores.append([round(float(scores[i, j]), 3) for j in order])
    return pairs, pair_scores


def check_size(num_views: int, width: int, height: int) -> None:
    if num_views < 2 or width % 4 or height % 4 or width <= 0 or height <= 0:
        raise ValueError(f"need >= 2 views and W, H divisible by 4, got {num_views} views, {width}x{height}")


def check_layouts(layouts: Sequence[str]) -> tuple[str, ...]:
    """The distinct names of ``layouts`` in :data:`LAYOUTS` order; a clear error for anything else."""
    if isinstance(layouts, str):
        raise TypeError(
            f"layouts must be a sequence of names, e.g. ('generic', 'dtu_eval'), not the string {layouts!r}"
        )
    names = list(layouts)
    unknown = [n for n in names if n not in LAYOUTS]
    if unknown or not names:
        what = f"unknown layout(s) {', '.join(map(repr, unknown))}" if unknown else "no layout given"
        raise ValueError(f"{what}; valid layouts: {', '.join(LAYOUTS)}")
    return tuple(n for n in LAYOUTS if n in names)


def check_lights(lights: int | Sequence[int]) -> tuple[int, ...]:
    """Light indices to write: an int N means lights 0..N-1; a sequence names indices in 0..6."""
    count = len(LIGHT_GAINS)
    if isinstance(lights, (int, np.integer)):
        if not 1 <= lights <= count:
            raise ValueError(
                f"lights must be 1..{count} (a count) or light indices 0..{count - 1}, got {lights}"
            )
        return tuple(range(int(lights)))
    indices = sorted({int(k) for k in lights})
    if not indices or indices[0] < 0 or indices[-1] >= count:
        raise ValueError(f"light indices must be in 0..{count - 1} (at least one), got {list(lights)}")
    return tuple(indices)


def default_gt_voxel(width: int) -> float:
    """GT cloud voxel (mm) for W pixel wide images: GT_VOXEL_MM at W = 640, scaled like the pixel size."""
    return round(GT_VOXEL_MM * 640 / width, 6)


def render_scene(
    out_dir: str | os.PathLike,
    seed: int = 0,
    num_views: int = 16,
    width: int = DEFAULT_SIZE[0],
    height: int = DEFAULT_SIZE[1],
    *,
    layouts: Sequence[str] = LAYOUTS,
    lights: int | Sequence[int] = 7,
    gt_voxel_mm: float | None = None,
) -> dict:
    """Render the scene and write the chosen layouts of the module docstring under ``out_dir``.

    Args:
        out_dir: output folder (created; existing files with the same names are overwritten, other files
            are left alone and are not listed in scene.json).
        seed: texture / colour / placement seed.
        num_views: number of cameras V (>= 2).
        width, height: image size W x H, both divisible by 4 (DTU training cams are for W/4 x H/4);
            the network needs multiples of 64.
        layouts: which of :data:`LAYOUTS` to write ("generic", "dtu_test", "dtu_training", "dtu_eval");
            mesh.ply comes with "dtu_eval", scene.json always. The rendering does not depend on the choice:
            a file is byte-identical whichever layouts are written with it.
        lights: the DTU-training lights to write, a count N (lights 0..N-1) or indices in 0..6.
        gt_voxel_mm: GT cloud voxel, default :func:`default_gt_voxel` (1.6 / 0.8 / 0.4 mm at W = 160 /
            320 / 640).

    Returns:
        The contents of ``scene.json``: seed, sizes (image, raw), intrinsics (image, raw, training),
        extrinsics [V][4][4], per-view ``depth_ranges`` [depth_min, depth_interval, CAM_NUM_DEPTH, depth_max],
        ``pairs`` (source ids per view), objects, ``layouts``, ``lights``, ``gt_voxel_mm``,
        ``num_gt_points`` (None without "dtu_eval") and ``files`` = {path: sha256} of the files written.

    Raises:
        ValueError, TypeError: bad sizes, layouts or lights.
    """
    check_size(num_views, width, height)
    layouts = check_layouts(layouts)
    light_ids = check_lights(lights)
    gt_voxel = default_gt_voxel(width) if gt_voxel_mm is None else float(gt_voxel_mm)
    if not gt_voxel > 0:
        raise ValueError(f"gt_voxel_mm must be > 0, got {gt_voxel_mm}")
    start = time.perf_counter()
    root = Path(out_dir)
    scene = make_scene(seed)
    K, extrinsics = make_cameras(num_views, width, height)
    K_train = K.copy()
    K_train[:2] /= 4.0
    gen, test, train = root / "generic", root / "dtu_test" / "scan1", root / "dtu_training"
    folders = {
        "generic": (gen / "images", gen / "cams", gen / "depths", gen / "masks"),
        "dtu_test": (test / "images", test / "cams"),
        "dtu_training": (
            train / "Cameras/train",
            train / "Rectified/scan1_train",
            train / "Depths_raw/scan1",
        ),
        "dtu_eval": (root / "dtu_eval/Points/stl", root / "dtu_eval/ObsMask"),
    }
    root.mkdir(parents=True, exist_ok=True)
    for layout in layouts:
        for folder in folders[layout]:
            folder.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    def out(path: Path) -> Path:
        written.append(path)
        return path

    cam_folders = [(gen / "cams", K)] if "generic" in layouts else []
    cam_folders += [(test / "cams", K)] if "dtu_test" in layouts else []
    cam_folders += [(train / "Cameras/train", K_train)] if "dtu_training" in layouts else []
    shade = bool({"generic", "dtu_test", "dtu_training"} & set(layouts))
    depths, ranges = [], []
    # NumPy and Open3D release the GIL in the heavy loops; map() keeps the view order.
    with ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1)) as pool:
        rendered = pool.map(lambda E: render_view(scene, K, E, width, height, shade=shade), extrinsics)
        for vid, (view, E) in enumerate(zip(rendered, extrinsics)):
            depths.append(view["depth"])
            ranges.append(_depth_range(view["depth"]))
            for folder, K_file in cam_folders:
                write_cam_file(out(folder / f"{vid:08d}_cam.txt"), E, K_file, *ranges[-1])
            image = to_uint8(view["radiance"]) if shade else None
            if "generic" in layouts:
                _write_png(out(gen / "images" / f"{vid:08d}.png"), image)
                write_pfm(out(gen / "depths" / f"{vid:08d}.pfm"), view["depth"])
                _write_png(out(gen / "masks" / f"{vid:08d}.png"), view["depth"] > 0)
            if "dtu_test" in layouts:
                write_image(out(test / "images" / f"{vid:08d}.jpg"), image)
            if "dtu_training" in layouts:
                raw_dir, rect_dir = train / "Depths_raw/scan1", train / "Rectified/scan1_train"
                for light in light_ids:
                    rgb = image if light == TEST_LIGHT else to_uint8(view["radiance"], LIGHT_GAINS[light])
                    _write_png(out(rect_dir / f"rect_{vid + 1:03d}_{light}_r5000.png"), rgb)
                write_pfm(out(raw_dir / f"depth_map_{vid:04d}.pfm"), view["depth_raw"])
                _write_png(out(raw_dir / f"depth_visual_{vid:04d}.png"), view["depth_raw"] > 0)
    depths = np.stack(depths)

    pairs, pair_scores = _select_pairs(depths, K, extrinsics)
    pair_files = {
        "generic": gen / "pair.txt",
        "dtu_test": test / "pair.txt",
        "dtu_training": train / "Cameras/pair.txt",
    }
    for layout in layouts:
        if layout in pair_files:
            write_pair_file(out(pair_files[layout]), pairs, pair_scores)
    num_gt_points = None
    if "dtu_eval" in layouts:
        points = np.concatenate([backproject(d, K, E) for d, E in zip(depths, extrinsics)])
        gt = _voxel_dedup(points, gt_voxel)
        num_gt_points = len(gt)
        write_ply(out(root / "dtu_eval/Points/stl/stl001_total.ply"), gt)
        _write_mat(out(root / "dtu_eval/ObsMask/ObsMask1_10.mat"), _obs_mask(gt))
        _write_mat(out(root / "dtu_eval/ObsMask/Plane1.mat"), {"P": np.array(PLANE).reshape(4, 1)})
        mesh = scene_mesh(scene.objects)
        labels = np.concatenate([np.full(len(o.triangles), i) for i, o in enumerate(scene.objects)])
        write_ply(
            out(root / "mesh.ply"),
            np.asarray(mesh.vertices),
            faces=np.asarray(mesh.triangles),
            face_labels=labels,
        )

    K_raw, raw_width, raw_height = raw_camera(K, width, height)
    info = {
        "seed": seed,
        "num_views": num_views,
        "width": width,
        "height": height,
        "raw_width": raw_width,
        "raw_height": raw_height,
        "crop_margins_xy": list(crop_margins(width, height)),
        "intrinsics": K.tolist(),
        "intrinsics_raw": K_raw.tolist(),
        "intrinsics_train": K_train.tolist(),
        "extrinsics": extrinsics.tolist(),
        "depth_ranges": ranges,
        "pairs": [src for _, src in pairs],
        "layouts": list(layouts),
        "lights": list(light_ids),
        "light_gains": list(LIGHT_GAINS),
        "objects": [o.name for o in scene.objects],
        "gt_voxel_mm": gt_voxel,
        "num_gt_points": num_gt_points,
        "files": {
            p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(set(written))
        },
    }
    atomic_write_json(root / "scene.json", info, indent=1, sort_keys=True)
    total = sum(p.stat().st_size for p in set(written)) + (root / "scene.json").stat().st_size
    logger.info(
        "rendered %d views %dx%d (%s) into %s in %.1f s: %d files, %.2f MB",
        num_views,
        width,
        height,
        ", ".join(layouts),
        root,
        time.perf_counter() - start,
        len(info["files"]) + 1,
        total / 1e6,
    )
    return info
