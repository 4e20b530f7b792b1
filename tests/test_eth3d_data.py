"""Tests of the ETH3D loader (monomvsnet.data.eth3d) and the COLMAP text model reader on the synthetic scene
written in both ETH3D layouts (monomvsnet.synthetic.eth3d)."""

import numpy as np
import pytest

from monomvsnet.data.colmap_text import quaternion_to_rotation, read_text_model, rotation_to_quaternion
from monomvsnet.data.eth3d import ETH3DConfig, ETH3DDataset
from monomvsnet.data.ply import write_ply
from monomvsnet.data.registry import build_dataset
from monomvsnet.data.views import read_scan_list
from monomvsnet.eval.eth3d import evaluate, read_mlp, read_xyz_float32
from monomvsnet.sfm.colmap import ColmapError
from monomvsnet.synthetic.eth3d import SCENE, write_eth3d_scene


@pytest.fixture(scope="module")
def eth3d(tmp_path_factory):
    root = tmp_path_factory.mktemp("eth3d")
    return write_eth3d_scene(root, num_views=6, width=192, height=128, scan_factor=1)


def loader(info, layout, **kw):
    folder = info[layout].parent
    return build_dataset("eth3d", root=str(folder), scans=[SCENE], layout=layout, num_views=4, **kw)


def test_quaternion_round_trip():
    """rotation_to_quaternion inverts quaternion_to_rotation (qw >= 0) for random rotations."""
    rng = np.random.default_rng(0)
    for q in rng.normal(size=(20, 4)):
        q = q / np.linalg.norm(q) * np.sign(q[0])
        np.testing.assert_allclose(rotation_to_quaternion(quaternion_to_rotation(q)), q, atol=1e-12)


def test_text_model_reads_the_written_scene(eth3d):
    """The text model read back has the written views in name order (the file lists them reversed, with
    other ids), the same cameras, the sparse points and their tracks."""
    sparse = eth3d["sparse"]
    scene = read_text_model(eth3d["official"] / "dslr_calibration_undistorted")
    assert scene.names == sparse.names
    np.testing.assert_allclose(scene.intrinsics, sparse.intrinsics, atol=1e-9)
    np.testing.assert_allclose(scene.extrinsics, sparse.extrinsics, atol=1e-9)
    np.testing.assert_allclose(scene.points, sparse.points, atol=1e-12)
    np.testing.assert_array_equal(scene.obs_point, sparse.obs_point)
    np.testing.assert_array_equal(scene.obs_view, sparse.obs_view)


def test_both_layouts_give_the_same_samples(eth3d):
    """The official layout (COLMAP text model, pairs and ranges computed) and the preprocessed layout
    (cams_1, pair.txt) of the same scene give the same full view selections, the same float64 cameras and
    depth ranges of every view (within 1e-6 absolute, no relative slack), and the same samples."""
    official, mvsnet = loader(eth3d, "official"), loader(eth3d, "mvsnet")
    a_scene, b_scene = official.scenes[SCENE], mvsnet.scenes[SCENE]
    assert a_scene.pairs == b_scene.pairs and len(a_scene.pairs) == 6
    assert all(len(srcs) == 5 for _, srcs in a_scene.pairs)  # every other view, in score order
    assert sorted(a_scene.intrinsics) == sorted(b_scene.intrinsics) == list(range(6))
    for v in range(6):
        np.testing.assert_allclose(a_scene.intrinsics[v], b_scene.intrinsics[v], atol=1e-6, rtol=0)
        np.testing.assert_allclose(a_scene.extrinsics[v], b_scene.extrinsics[v], atol=1e-6, rtol=0)
        np.testing.assert_allclose(a_scene.ranges[v], b_scene.ranges[v], atol=1e-6, rtol=0)
    assert official.metas == mvsnet.metas and len(official) == 6
    for i in range(len(official)):
        a, b = official[i], mvsnet[i]
        assert a["view_ids"].tolist() == b["view_ids"].tolist()
        for key in ("intrinsics", "extrinsics", "depth_range"):
            np.testing.assert_allclose(a[key].numpy(), b[key].numpy(), atol=1e-6, rtol=0)
        np.testing.assert_array_equal(a["images"].numpy(), b["images"].numpy())
    assert tuple(a["images"].shape) == (4, 3, 128, 192)


def test_size_rule_resizes_to_multiples_of_64(eth3d):
    """max_w x max_h caps the size with one scale, sides floored to multiples of 64, K scaled alike."""
    full = loader(eth3d, "official")[0]
    small = loader(eth3d, "official", max_w=128, max_h=128)[0]
    assert tuple(small["images"].shape[-2:]) == (64, 128)  # 192x128 * 2/3 = 128x85 -> 128x64
    K, k = full["intrinsics"][0].numpy(), small["intrinsics"][0].numpy()
    np.testing.assert_allclose(k[0], K[0] * 128 / 192, rtol=1e-6)
    np.testing.assert_allclose(k[1], K[1] * 64 / 128, rtol=1e-6)


def test_scene_without_calibration_is_a_one_line_error(eth3d, tmp_path):
    """A scene folder without dslr_calibration_undistorted names the missing folder."""
    (tmp_path / "empty_scene").mkdir()
    with pytest.raises(FileNotFoundError, match="dslr_calibration_undistorted"):
        ETH3DDataset(ETH3DConfig(root=str(tmp_path), scans=["empty_scene"]))
    calib = tmp_path / "bad" / "dslr_calibration_undistorted"
    calib.mkdir(parents=True)
    for name in ("images.txt", "points3D.txt"):
        (calib / name).write_text("")
    (calib / "cameras.txt").write_text("1 OPENCV 100 100 50 50 49.5 49.5 0.1 0 0 0\n")
    with pytest.raises(ColmapError, match="cameras.txt line 1: camera 1 is OPENCV") as err:
        ETH3DDataset(ETH3DConfig(root=str(tmp_path), scans=["bad"]))
    assert "\n" not in str(err.value)


def test_split_lists():
    """The shipped split lists hold the 13 training and 12 test scenes of the high-res benchmark."""
    train, test = read_scan_list("datasets/eth3d/train.txt"), read_scan_list("datasets/eth3d/test.txt")
    assert len(train) == 13 and len(test) == 12 and not set(train) & set(test)
    assert {"courtyard", "terrains", "relief_2"} <= set(train) and {"botanical_garden", "terrace_2"} <= set(
        test
    )


def test_renderer_scene_gt_is_in_the_calibration_frame_and_scores_100(eth3d, tmp_path):
    """The synthetic scene's two scans, moved by their .mlp alignments, are in the calibration's world
    frame (each lands, through view 0's / view V-1's extrinsic, on its own scan-frame coordinates, the
    scanner at that camera's centre) and, written as the reconstruction, score 100 % accuracy and
    completeness at every tolerance."""
    scans = read_mlp(eth3d["mlp"])
    assert len(scans) == 2
    sparse, points = eth3d["sparse"], []
    for scan, view in zip(scans, (0, len(sparse.names) - 1)):
        local = read_xyz_float32(scan.path).astype(np.float64)
        world = local @ scan.global_T_scan[:3, :3].T + scan.global_T_scan[:3, 3]
        E = sparse.extrinsics[view]
        np.testing.assert_allclose(world @ E[:3, :3].T + E[:3, 3], local, atol=1e-9)
        points.append(world)
    ply = tmp_path / "gt.ply"
    write_ply(ply, np.concatenate(points).astype(np.float32))
    result = evaluate(ply, eth3d["mlp"])
    assert result["num_points"] == result["num_gt_points"] == eth3d["num_gt_points"] > 10000
    np.testing.assert_allclose(result["accuracy"], 1.0, atol=1e-12)
    np.testing.assert_allclose(result["completeness"], 1.0, atol=1e-12)
