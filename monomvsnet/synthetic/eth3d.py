"""The synthetic scene in the two ETH3D layouts that :class:`~monomvsnet.data.eth3d.ETH3DDataset` reads,
with a laser-scan ground truth for :mod:`monomvsnet.eval.eth3d`.

    python -m monomvsnet.synthetic.eth3d --out DIR [--seed 0] [--views 8] [--size 320x256]

Written under DIR (scene name ``synthetic``; the renderer's millimetres become metres, x 0.001)::

    official/synthetic/images/dslr_images_undistorted/DSC_{vid:04d}.JPG
    official/synthetic/dslr_calibration_undistorted/{cameras,images,points3D}.txt
    official/synthetic/dslr_scan_eval/scan_alignment.mlp, scan1.ply, scan2.ply
    mvsnet/synthetic/images/{vid:08d}.jpg        the same JPEG bytes
    mvsnet/synthetic/cams_1/{vid:08d}_cam.txt    depth line "depth_min depth_max"
    mvsnet/synthetic/pair.txt

The COLMAP model has one PINHOLE camera per view and lists the images in reverse name order with ids
that are not the view ids (a loader must sort by name). Its sparse points are the GT surface under every
``sparse_stride``-th pixel of each view, observed by every view that sees that point (rendered depth within
0.5 %). The preprocessed layout is written from the same model by the rules of the conversion
(:mod:`monomvsnet.data.sparse`: depth ranges and MVSNet-score pairs), as PatchmatchNet's preprocessing
derives it from the calibration. The two scans are the rendered depth of views 0 and V - 1 at
``scan_factor`` times the resolution, in the camera's frame (the scanner at its centre, z forward), with
the camera-to-world matrix as the scan's alignment.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

from ..data.cams import write_cam_file
from ..data.colmap_text import write_text_model
from ..data.io import write_image
from ..data.pairs import write_pair_file
from ..data.ply import write_ply
from ..data.sparse import SparseViewConfig, depth_ranges, select_sources, view_selection_scores
from ..eval.eth3d.mlp import write_mlp
from ..sfm.colmap_model import SparseScene
from ..utils.atomic import atomic_copy
from .render import backproject, render_view, to_uint8
from .scene import make_cameras, make_scene

SCENE = "synthetic"
MM_TO_M = 1e-3


def _sparse_model(depths: np.ndarray, K: np.ndarray, extrinsics: np.ndarray, stride: int) -> SparseScene:
    """SparseScene (metres) of the rendered views with GT sparse points and visibility tracks."""
    num_views, height, width = depths.shape
    points = []
    for v in range(num_views):
        sub = np.zeros_like(depths[v])
        sub[stride // 2 :: stride, stride // 2 :: stride] = depths[v][
            stride // 2 :: stride, stride // 2 :: stride
        ]
        points.append(backproject(sub, K, extrinsics[v]))
    points = np.concatenate(points)
    obs_point, obs_view = [], []
    for v in range(num_views):
        x = points @ extrinsics[v][:3, :3].T + extrinsics[v][:3, 3]
        z = x[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.rint(K[0, 0] * x[:, 0] / z + K[0, 2])
            r = np.rint(K[1, 1] * x[:, 1] / z + K[1, 2])
        inside = (z > 0) & (u >= 0) & (u < width) & (r >= 0) & (r < height)
        seen = np.zeros(len(points), bool)
        ids = np.flatnonzero(inside)
        d = depths[v][r[ids].astype(np.int64), u[ids].astype(np.int64)]
        seen[ids] = np.abs(d - z[ids]) < 0.005 * z[ids]
        obs_point.append(np.flatnonzero(seen))
        obs_view.append(np.full(int(seen.sum()), v))
    metres = extrinsics.copy()
    metres[:, :3, 3] *= MM_TO_M
    order = np.argsort(np.concatenate(obs_point), kind="stable")
    return SparseScene(
        names=[f"dslr_images_undistorted/DSC_{v:04d}.JPG" for v in range(num_views)],
        intrinsics=np.repeat(K[None], num_views, 0),
        extrinsics=metres,
        sizes=np.array([(width, height)] * num_views, dtype=np.int64),
        points=points * MM_TO_M,
        obs_point=np.concatenate(obs_point)[order],
        obs_view=np.concatenate(obs_view)[order],
    )


def _scan(
    scene, K: np.ndarray, E: np.ndarray, width: int, height: int, factor: int
) -> tuple[np.ndarray, np.ndarray]:
    """(scan points [N, 3] in metres in the camera frame, camera-to-world [4, 4] in metres)."""
    K_hi = K.copy()
    K_hi[:2] *= factor
    K_hi[:2, 2] = (K[:2, 2] + 0.5) * factor - 0.5  # the same field of view under the pixel-centre rule
    depth = render_view(scene, K_hi, E, width * factor, height * factor, shade=False)["depth"]
    points = backproject(depth, K_hi, np.eye(4)) * MM_TO_M
    cam_to_world = np.linalg.inv(E)
    cam_to_world[:3, 3] *= MM_TO_M
    return points, cam_to_world


def write_eth3d_scene(
    out_dir: str | os.PathLike,
    seed: int = 0,
    num_views: int = 8,
    width: int = 320,
    height: int = 256,
    sparse_stride: int = 8,
    scan_factor: int = 2,
) -> dict:
    """Render the scene and write both ETH3D layouts and the scan GT (module docstring).

    Returns:
        {"official": scene folder, "mvsnet": scene folder, "mlp": the GT project, "num_gt_points",
        "sparse": the :class:`SparseScene` written}.
    """
    root = Path(out_dir)
    official, mvsnet = root / "official" / SCENE, root / "mvsnet" / SCENE
    scene = make_scene(seed)
    K, extrinsics = make_cameras(num_views, width, height)
    views = [render_view(scene, K, E, width, height, shade=True) for E in extrinsics]
    depths = np.stack([v["depth"] for v in views])
    sparse = _sparse_model(depths, K, extrinsics, sparse_stride)
    for sub in ("images/dslr_images_undistorted", "dslr_calibration_undistorted", "dslr_scan_eval"):
        (official / sub).mkdir(parents=True, exist_ok=True)
    for sub in ("images", "cams_1"):
        (mvsnet / sub).mkdir(parents=True, exist_ok=True)
    for v, view in enumerate(views):
        jpg = official / "images" / sparse.names[v]
        write_image(jpg, to_uint8(view["radiance"]))
        atomic_copy(jpg, mvsnet / "images" / f"{v:08d}.jpg")
    ids = [3 * (num_views - v) + 7 for v in range(num_views)]  # reverse name order, not the view ids
    write_text_model(sparse, official / "dslr_calibration_undistorted", image_ids=ids)
    cfg = SparseViewConfig()
    ranges = depth_ranges(sparse, cfg)
    pairs, scores = select_sources(view_selection_scores(sparse, cfg), cfg.num_sources)
    for v in range(num_views):
        write_cam_file(
            mvsnet / "cams_1" / f"{v:08d}_cam.txt",
            sparse.extrinsics[v],
            sparse.intrinsics[v],
            ranges[v, 0],
            depth_max=ranges[v, 1],
        )
    write_pair_file(mvsnet / "pair.txt", pairs, scores)
    scans, num_gt = [], 0
    for k, v in enumerate((0, num_views - 1)):
        points, pose = _scan(scene, K, extrinsics[v], width, height, scan_factor)
        write_ply(official / "dslr_scan_eval" / f"scan{k + 1}.ply", points)
        scans.append((f"scan{k + 1}.ply", pose))
        num_gt += len(points)
    mlp = official / "dslr_scan_eval" / "scan_alignment.mlp"
    write_mlp(mlp, scans)
    return {"official": official, "mvsnet": mvsnet, "mlp": mlp, "num_gt_points": num_gt, "sparse": sparse}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--views", type=int, default=8)
    parser.add_argument("--size", default="320x256", help="W x H of the images")
    args = parser.parse_args(argv)
    width, height = (int(s) for s in args.size.lower().split("x"))
    info = write_eth3d_scene(args.out, args.seed, args.views, width, height)
    sys.stdout.write(f"wrote {info['official']} and {info['mvsnet']} ({info['num_gt_points']} GT points)\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
