"""Tests for monomvsnet.eval.tanks: the offline evaluator on a synthetic training scene with a known
misalignment, and the submission packager on fake folders."""

import base64
import hashlib
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
from tanks_helpers import (
    GT_TRANS,
    REC_FROM_COLMAP,
    RESIDUAL,
    SCENE,
    apply,
    cloud,
    make_gt_scene,
    reconstruction,
    rotation,
    similarity,
)

from monomvsnet.eval.tanks.cli import main
from monomvsnet.eval.tanks.evaluate import (
    evaluate_scene,
    precision_recall,
    read_crop_volume,
    read_trajectory,
    write_trajectory,
)
from monomvsnet.eval.tanks.submission import SubmissionError, package_submission, split_scenes

TAU = 0.01  # metres, the toolbox's tau for Barn (SCENE)


@pytest.fixture(scope="module")
def gt_scene(tmp_path_factory):
    """GT = 100k points sampled on a sphere on a ground slab (metres), with the toolbox's side files."""
    return make_gt_scene(tmp_path_factory.mktemp("tnt") / SCENE)


def test_trajectory_and_crop_volume_round_trip(gt_scene, tmp_path):
    """write_trajectory/read_trajectory and write_crop_volume/read_crop_volume give back what was written."""
    root, _, poses = gt_scene
    entries = read_trajectory(root / f"{SCENE}_COLMAP_SfM.log")
    assert [m for m, _ in entries][:2] == [[0, 0, 0], [1, 1, 0]]
    assert np.allclose(np.stack([p for _, p in entries]), np.stack(poses), atol=1e-11)
    volume = read_crop_volume(root / f"{SCENE}.json")
    inside = volume.crop_point_cloud(cloud(np.array([[0.0, 0.0, 0.1], [0.0, 0.0, 0.7], [0.6, 0.0, 0.1]])))
    assert np.allclose(np.asarray(inside.points), [[0.0, 0.0, 0.1]])
    (tmp_path / "bad.log").write_text("0 0 0\n1 0 0 0\n")
    with pytest.raises(ValueError, match="5 lines per camera"):
        read_trajectory(tmp_path / "bad.log")


def test_fscore_near_one_after_alignment_and_refinement(gt_scene, tmp_path):
    """A copy of the GT in another similarity frame, misaligned by 0.5 deg / 1 tau and with 0.1 tau noise,
    scores F > 0.95 after the trajectory alignment and ICP; without ICP it scores lower."""
    root, gt_points, poses = gt_scene
    ply, log = reconstruction(tmp_path, gt_points, poses, noise=0.1 * TAU)
    result = evaluate_scene(ply, root, SCENE, log=log, out_dir=tmp_path / "eval")
    assert result["tau"] == TAU
    assert result["precision"] > 0.95 and result["recall"] > 0.95 and result["fscore"] > 0.95
    # The camera alignment alone recovers the frame change exactly, not the residual misalignment.
    init = np.array(result["initial_alignment"])
    assert np.allclose(init, GT_TRANS @ np.linalg.inv(REC_FROM_COLMAP), atol=1e-6)
    gt, rec = o3d.io.read_point_cloud(str(root / f"{SCENE}.ply")), o3d.io.read_point_cloud(str(ply))
    unrefined = precision_recall(rec, gt, init, read_crop_volume(root / f"{SCENE}.json"), TAU)
    assert unrefined["fscore"] < result["fscore"] - 0.05
    for name in ("precision.ply", "recall.ply", "precision.txt", "recall.txt", "json"):
        assert (tmp_path / "eval" / f"{SCENE}.{name}").is_file()


def test_converged_icp_recovers_a_larger_misalignment(gt_scene, tmp_path):
    """With icp_criteria='converged' a 1.5 deg / 2 tau residual is undone (F ~ 1, alignment exact to 1 mm);
    the toolbox's effective stopping rule stops early and scores lower; unrefined, F is below 0.75."""
    root, gt_points, poses = gt_scene
    residual = similarity(1.0, rotation([0.3, 1, 0.2], 1.5), [0.02, -0.015, 0.01])
    ply, log = reconstruction(tmp_path, gt_points, poses, noise=0.1 * TAU, residual=residual)
    converged = evaluate_scene(ply, root, SCENE, log=log, icp_criteria="converged")
    toolbox = evaluate_scene(ply, root, SCENE, log=log)
    assert converged["fscore"] > 0.99 and toolbox["fscore"] < converged["fscore"] - 0.03
    init = np.array(converged["initial_alignment"])
    found = np.array(converged["alignment"]) @ np.linalg.inv(init)
    assert np.abs(found @ residual - np.eye(4)).max() < 1e-3
    gt, rec = o3d.io.read_point_cloud(str(root / f"{SCENE}.ply")), o3d.io.read_point_cloud(str(ply))
    assert precision_recall(rec, gt, init, read_crop_volume(root / f"{SCENE}.json"), TAU)["fscore"] < 0.75


def test_fscore_drops_for_a_noisier_cloud(gt_scene, tmp_path):
    """The same cloud with 2 tau of noise loses precision and F-score (recall stays high: GT is covered)."""
    root, gt_points, poses = gt_scene
    ply, log = reconstruction(tmp_path, gt_points, poses, noise=0.1 * TAU)
    good = evaluate_scene(ply, root, SCENE, log=log)
    (tmp_path / "noisy").mkdir()
    ply, log = reconstruction(tmp_path / "noisy", gt_points, poses, noise=2.0 * TAU)
    noisy = evaluate_scene(ply, root, SCENE, log=log)
    assert noisy["fscore"] < good["fscore"] - 0.2 and noisy["precision"] < 0.7


def test_reconstruction_in_the_reference_frame_needs_no_log(gt_scene, tmp_path):
    """Without --log the reconstruction is taken in the COLMAP frame: _trans.txt is the initial alignment."""
    root, gt_points, _ = gt_scene
    ply = tmp_path / "colmap_frame.ply"
    o3d.io.write_point_cloud(str(ply), cloud(apply(np.linalg.inv(GT_TRANS), apply(RESIDUAL, gt_points))))
    assert main(["evaluate", "--ply", str(ply), "--gt-dir", str(root), "--scene", SCENE]) == 0
    assert evaluate_scene(ply, root, SCENE)["fscore"] > 0.95


def test_evaluator_names_missing_files(gt_scene, tmp_path):
    """A GT folder without the scene's files, or a scene without a tau, is an error naming them."""
    root, _, _ = gt_scene
    with pytest.raises(FileNotFoundError, match="Barn.json"):
        evaluate_scene(root / f"{SCENE}.ply", tmp_path, SCENE)
    with pytest.raises(ValueError, match="no tau"):
        evaluate_scene(root / f"{SCENE}.ply", root, "Family")
    assert (
        main(["evaluate", "--ply", str(root / f"{SCENE}.ply"), "--gt-dir", str(tmp_path), "--scene", SCENE])
        == 2
    )


def fake_results(folder: Path, scenes, nested_logs: Path | None = None) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for i, scene in enumerate(scenes):
        o3d.io.write_point_cloud(
            str(folder / f"{scene}.ply"), cloud(np.random.default_rng(i).normal(size=(10, 3)))
        )
        log_dir = folder if nested_logs is None else nested_logs / scene
        log_dir.mkdir(parents=True, exist_ok=True)
        write_trajectory(log_dir / f"{scene}.log", [np.eye(4)] * 3)


def test_package_lists_every_missing_or_broken_file(tmp_path):
    """Missing PLYs/logs and an unreadable log are all reported at once, and nothing is written."""
    scenes = split_scenes("intermediate")
    assert scenes == ["Family", "Horse", "Playground", "Francis", "Train", "Lighthouse", "M60", "Panther"]
    fake_results(tmp_path / "fused", scenes)
    (tmp_path / "fused" / "Horse.ply").unlink()
    (tmp_path / "fused" / "M60.log").unlink()
    (tmp_path / "fused" / "Train.log").write_text("not a log\n")
    with pytest.raises(SubmissionError) as err:
        package_submission(tmp_path / "fused", "intermediate", tmp_path / "submission")
    message = str(err.value)
    assert "Horse.ply" in message and "M60.log" in message and "Train.log" in message
    assert "Family" not in message and not (tmp_path / "submission").exists()
    assert (
        main(
            [
                "package",
                "--input",
                str(tmp_path / "fused"),
                "--split",
                "intermediate",
                "--out",
                str(tmp_path / "s"),
            ]
        )
        == 2
    )


def test_package_writes_the_leaderboard_folder(tmp_path):
    """Every advanced scene's PLY and log (logs from a nested data folder) land in --out, with the md5 file
    of upload_t2_results.py (all 14 scenes, empty digests for the other group)."""
    scenes = split_scenes("advanced")
    fake_results(tmp_path / "fused", scenes, nested_logs=tmp_path / "data")
    args = [
        "package",
        "--input",
        str(tmp_path / "fused"),
        "--split",
        "advanced",
        "--out",
        str(tmp_path / "sub"),
    ]
    assert main(args + ["--logs", str(tmp_path / "data")]) == 0
    out = tmp_path / "sub"
    for scene in scenes:
        assert (out / f"{scene}.ply").read_bytes() == (tmp_path / "fused" / f"{scene}.ply").read_bytes()
        assert (out / f"{scene}.log").read_bytes() == (
            tmp_path / "data" / scene / f"{scene}.log"
        ).read_bytes()
    md5 = dict(line.split("###") for line in (out / "md5_check.txt").read_text().splitlines())
    assert len(md5) == 28 and md5["Family.ply"] == ""
    expected = base64.b64encode(hashlib.md5((out / "Temple.ply").read_bytes()).digest()).decode()
    assert md5["Temple.ply"] == expected
