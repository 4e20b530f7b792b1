"""The Tanks and Temples GT scene of test_tanks, shared with test_readme_commands: GT files of a training
scene with a known misalignment, and reconstructions of it. A module of its own because it needs open3d,
which the other helpers (helpers.py) do not import."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import open3d as o3d

from monomvsnet.eval.tanks.evaluate import write_crop_volume, write_trajectory

SCENE = "Barn"


def rotation(axis, degrees: float) -> np.ndarray:
    return o3d.geometry.get_rotation_matrix_from_axis_angle(np.asarray(axis, float) * np.deg2rad(degrees))


def similarity(scale: float, R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = scale * R, t
    return T


def apply(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


def cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))


# _trans.txt maps the reference COLMAP frame to the GT frame; the reconstruction is in a third frame.
GT_TRANS = similarity(2.0, rotation([0, 0, 1], 30), [1.0, 2.0, 0.5])  # COLMAP -> GT
REC_FROM_COLMAP = similarity(0.5, rotation([1, 0, 0], 20), [-0.3, 0.1, 0.7])
# Misalignment left after the camera-based alignment: 0.5 degrees and about 1 tau of translation.
RESIDUAL = similarity(1.0, rotation([0.3, 1, 0.2], 0.5), [0.01, -0.005, 0.005])


def make_gt_scene(root: Path):
    """The GT files of training scene SCENE under ``root`` (created); returns (root, gt_points, poses)."""
    root.mkdir(parents=True)
    sphere = o3d.geometry.TriangleMesh.create_sphere(0.2, 40).translate([0.05, -0.05, 0.2])
    ground = o3d.geometry.TriangleMesh.create_box(1.0, 1.0, 0.02).translate([-0.5, -0.5, -0.02])
    o3d.utility.random.seed(0)
    gt_points = np.asarray((sphere + ground).sample_points_uniformly(100_000).points)
    o3d.io.write_point_cloud(str(root / f"{SCENE}.ply"), cloud(gt_points))
    write_crop_volume(
        root / f"{SCENE}.json",
        [[-0.45, -0.45, 0], [0.45, -0.45, 0], [0.45, 0.45, 0], [-0.45, 0.45, 0]],
        -0.1,
        0.6,
    )
    np.savetxt(root / f"{SCENE}_trans.txt", GT_TRANS)
    # Reference trajectory (camera-to-world, COLMAP frame): 24 cameras on a tilted ring around the object.
    angles = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    centres_gt = np.stack([1.5 * np.cos(angles), 1.5 * np.sin(angles), 0.6 + 0.2 * np.sin(3 * angles)], 1)
    centres_colmap = apply(np.linalg.inv(GT_TRANS), centres_gt)
    poses = [
        np.block([[rotation([0, 0, 1], np.rad2deg(a)), c[:, None]], [np.zeros((1, 3)), 1]])
        for a, c in zip(angles, centres_colmap)
    ]
    write_trajectory(root / f"{SCENE}_COLMAP_SfM.log", poses)
    return root, gt_points, poses


def reconstruction(
    tmp_path: Path, gt_points: np.ndarray, poses, noise: float, residual: np.ndarray = RESIDUAL
) -> tuple[Path, Path]:
    """GT points moved by ``residual`` plus Gaussian noise (sigma ``noise`` m), in the reconstruction frame,
    and the reconstruction's .log (the reference cameras in that frame)."""
    rng = np.random.default_rng(0)
    in_gt = apply(residual, gt_points) + rng.normal(0, noise, gt_points.shape)
    rec = apply(REC_FROM_COLMAP @ np.linalg.inv(GT_TRANS), in_gt)
    ply, log = tmp_path / "rec.ply", tmp_path / "rec.log"
    o3d.io.write_point_cloud(str(ply), cloud(rec))
    write_trajectory(log, [REC_FROM_COLMAP @ p for p in poses])  # centres move with the frame
    return ply, log
