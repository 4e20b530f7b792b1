"""Tests of the COLMAP conversion (monomvsnet.sfm.colmap) and the photos-to-point-cloud driver
(monomvsnet.sfm.reconstruct), on the project's synthetic scene (320x256, 16 views, exact GT cameras).

Whole-file cost on 2 cores: one render (~5 s), one pycolmap SfM run (~10 s) and a few small model
conversions.
"""

from pathlib import Path

import cv2
import numpy as np
import plyfile
import pytest
from scipy.spatial.transform import Rotation

from monomvsnet import synthetic
from monomvsnet.config.sections import WeightsSection
from monomvsnet.data.cams import CAM_NUM_DEPTH, read_cam_file
from monomvsnet.data.generic import GenericConfig, GenericDataset
from monomvsnet.data.io import read_pfm
from monomvsnet.data.pairs import read_pair_file
from monomvsnet.sfm import colmap
from monomvsnet.sfm.colmap import ConvertConfig, convert_model
from monomvsnet.sfm.colmap_model import ColmapError, SparseScene
from monomvsnet.sfm.reconstruct import main, reconstruct
from monomvsnet.sfm.steps import ReconstructConfig, ReconstructError, list_images

pycolmap = pytest.importorskip(
    "pycolmap", minversion="4.0", reason="pycolmap >= 4.0 is not installed (pip install 'pycolmap>=4')"
)

W, H, V = 320, 256, 16  # 320x256 gives ~1250 SfM points and registers all views in ~5 s (640x512: ~35 s)


# ----------------------------------------------------------------------------------------------------
# Fixtures and helpers


@pytest.fixture(scope="module")
def gt_dir(synthetic_scene) -> Path:
    return synthetic_scene(seed=0, num_views=V, width=W, height=H, layouts=("generic",)) / "generic"


def _gt_view(gt_dir: Path, vid: int):
    cam = read_cam_file(gt_dir / "cams" / f"{vid:08d}_cam.txt")
    return read_pfm(gt_dir / "depths" / f"{vid:08d}.pfm"), cam.intrinsic, cam.extrinsic


def _centre(E: np.ndarray) -> np.ndarray:
    return -E[:3, :3].T @ E[:3, 3]


def _visible(points: np.ndarray, depth: np.ndarray, K: np.ndarray, E: np.ndarray) -> np.ndarray:
    """Mask of the world points that view (depth, K, E) sees: inside, in front, GT depth within 1 %."""
    x = points @ E[:3, :3].T + E[:3, 3]
    z = x[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.rint(K[0, 0] * x[:, 0] / z + K[0, 2])
        v = np.rint(K[1, 1] * x[:, 1] / z + K[1, 2])
    inside = (z > 0) & (u >= 0) & (u < depth.shape[1]) & (v >= 0) & (v < depth.shape[0])
    d = np.zeros_like(z)
    d[inside] = depth[v[inside].astype(int), u[inside].astype(int)]
    return inside & (np.abs(d - z) < 0.01 * z)


def _overlap(gt_dir: Path, ref: int, src: int) -> float:
    """Fraction of the reference's GT surface pixels (every 4th) that the source view also sees."""
    depth, K, E = _gt_view(gt_dir, ref)
    sub = np.zeros_like(depth)
    sub[::4, ::4] = depth[::4, ::4]
    points = synthetic.backproject(sub, K, E)
    return float(_visible(points, *_gt_view(gt_dir, src)).mean())


def _similarity(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares s, R, t with dst ~ s R src + t (Umeyama) for [N, 3] point sets."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    X, Y = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(Y.T @ X / len(X))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (X**2).sum(1).mean())
    return s, R, mu_d - s * R @ mu_s


def _num(x) -> str:
    return repr(float(x))  # shortest exact text of the float64 (numpy 2 scalars repr as "np.float64(...)")


def _write_text_model(
    gt_dir: Path, out: Path, *, views=None, model: str = "PINHOLE", k: float = 0.0, stride: int = 16
) -> dict[str, int]:
    """Write the GT cameras as a COLMAP text model (cameras.txt, images.txt, points3D.txt) by hand.

    Image ids are shuffled and non-contiguous (5, 8, 11, ... in a random order of the names) so that
    only a mapping by name recovers the views. Points3D are GT depth samples (every ``stride``-th pixel
    of each view) with the tracks of the views that see them. COLMAP conventions: pixel centres at +0.5,
    quaternion (w, x, y, z) of cam_from_world. ``k`` is the SIMPLE_RADIAL distortion term (the 2-D
    observations stay those of the pinhole: only the cameras and tracks matter to the conversion).

    Returns:
        {image name: image id}.
    """
    views = list(range(V)) if views is None else list(views)
    rng = np.random.default_rng(0)
    ids = {f"{vid:08d}.png": 5 + 3 * int(k) for vid, k in zip(views, rng.permutation(len(views)))}
    cams = {vid: _gt_view(gt_dir, vid) for vid in views}
    points, tracks = [], []
    for vid in views:
        depth, K, E = cams[vid]
        sub = np.zeros_like(depth)
        sub[::stride, ::stride] = depth[::stride, ::stride]
        X = synthetic.backproject(sub, K, E)
        seen = np.stack([_visible(X, *cams[j]) | (j == vid) for j in views], 1)  # N,V
        points.append(X)
        tracks += [[views[k] for k in np.flatnonzero(row)] for row in seen]
    points = np.concatenate(points)
    obs: dict[int, list] = {vid: [] for vid in views}  # vid -> [(u, v, point id)]
    point_lines = []
    for pid, (X, track) in enumerate(zip(points, tracks), start=1):
        elems = []
        for vid in track:
            _, K, E = cams[vid]
            x = E[:3, :3] @ X + E[:3, 3]
            uv = (K @ x)[:2] / x[2] + 0.5
            elems.append(f"{ids[f'{vid:08d}.png']} {len(obs[vid])}")
            obs[vid].append((uv[0], uv[1], pid))
        point_lines.append(f"{pid} {_num(X[0])} {_num(X[1])} {_num(X[2])} 128 128 128 0.5 " + " ".join(elems))
    cam_lines, image_lines = [], []
    for vid in views:
        _, K, E = cams[vid]
        name = f"{vid:08d}.png"
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5
        params = {
            "PINHOLE": [fx, fy, cx, cy],
            "SIMPLE_PINHOLE": [fx, cx, cy],
            "SIMPLE_RADIAL": [fx, cx, cy, k],
        }
        cam_lines.append(f"{ids[name]} {model} {W} {H} " + " ".join(_num(p) for p in params[model]))
        qx, qy, qz, qw = Rotation.from_matrix(E[:3, :3]).as_quat()
        pose = " ".join(_num(x) for x in (qw, qx, qy, qz, *E[:3, 3]))
        image_lines.append(f"{ids[name]} {pose} {ids[name]} {name}")
        image_lines.append(" ".join(f"{_num(u)} {_num(v)} {p}" for u, v, p in obs[vid]))
    out.mkdir(parents=True, exist_ok=True)
    (out / "cameras.txt").write_text("\n".join(cam_lines) + "\n")
    (out / "images.txt").write_text("\n".join(image_lines) + "\n")
    (out / "points3D.txt").write_text("\n".join(point_lines) + "\n")
    return ids


def _depth_coverage(gt_dir: Path, cam_path: Path, vid: int, scale: float = 1.0) -> float:
    """Fraction of view ``vid``'s GT depths inside the (scaled) depth range of a converted cam file."""
    depth = read_pfm(gt_dir / "depths" / f"{vid:08d}.pfm")
    d = depth[depth > 0]
    cam = read_cam_file(cam_path)
    return float(((d >= scale * cam.depth_min) & (d <= scale * cam.depth_max)).mean())


# ----------------------------------------------------------------------------------------------------
# Known-answer unit tests


def _two_view_scene(theta_deg: float, depths=(1.0, 2.0, 3.0)) -> SparseScene:
    """Two cameras looking down +z at points on the z axis; the centres subtend ``theta_deg`` at (0,0,2)."""
    half = np.tan(np.radians(theta_deg / 2)) * 2.0
    Es = np.stack([np.eye(4), np.eye(4)])
    Es[0, 0, 3], Es[1, 0, 3] = half, -half  # centres at x = -half and x = +half
    K = np.array([[100.0, 0, 49.5], [0, 100.0, 49.5], [0, 0, 1]])
    points = np.array([[0.0, 0.0, z] for z in depths])
    return SparseScene(
        names=["a.png", "b.png"],
        intrinsics=np.stack([K, K]),
        extrinsics=Es,
        sizes=np.array([[100, 100], [100, 100]]),
        points=points,
        obs_point=np.array([0, 0, 1, 1, 2, 2]),
        obs_view=np.array([0, 1, 0, 1, 0, 1]),
    )


@pytest.mark.parametrize("theta", [2.0, 5.0, 12.0])
def test_view_selection_score_known_angle(theta):
    """The score of a pair is the MVSNet G(theta) summed over shared points (sigma 1 below theta0=5, 10
    above), symmetric, with a zero diagonal."""
    scene = _two_view_scene(theta, depths=(2.0,))
    scene.obs_point, scene.obs_view = np.array([0, 0]), np.array([0, 1])
    scores = colmap.view_selection_scores(scene, ConvertConfig())
    sigma = 1.0 if theta <= 5.0 else 10.0
    expected = np.exp(-((theta - 5.0) ** 2) / (2 * sigma**2))
    np.testing.assert_allclose(scores, [[0.0, expected], [expected, 0.0]], rtol=1e-9)


def test_select_sources_order_and_positive_only():
    """Sources are sorted by score (ties: lower id first), zero-score views and the reference are left out."""
    scores = np.array([[0, 3, 3, 0], [3, 0, 1, 0], [3, 1, 0, 5], [0, 0, 5, 0]], dtype=float)
    pairs, pair_scores = colmap.select_sources(scores, num_sources=2)
    assert pairs == [(0, [1, 2]), (1, [0, 2]), (2, [3, 0]), (3, [2])]
    assert pair_scores[2] == [5.0, 3.0]


def test_depth_range_percentiles_and_margins():
    """depth_min/max are the configured percentiles of the observed depths, widened by the margins."""
    scene = _two_view_scene(10.0, depths=np.linspace(1.0, 3.0, 101))
    scene.obs_point = np.repeat(np.arange(101), 2)
    scene.obs_view = np.tile([0, 1], 101)
    cfg = ConvertConfig(depth_percentiles=(10.0, 90.0), near_margin=0.1, far_margin=0.2, min_view_points=1)
    ranges = colmap.depth_ranges(scene, cfg)
    np.testing.assert_allclose(ranges, [[0.9 * 1.2, 1.2 * 2.8]] * 2, rtol=1e-12)


# ----------------------------------------------------------------------------------------------------
# GT cameras written as a COLMAP model


@pytest.mark.parametrize("model", ["PINHOLE", "SIMPLE_PINHOLE"])
def test_text_model_gives_back_gt_cams(gt_dir, tmp_path, model):
    """A hand-written COLMAP text model of the GT cameras (shuffled, non-contiguous image ids) converts back
    to the GT cam files: views mapped by name, K within 1e-6 after the half-pixel shift, E exact (float64),
    depth ranges holding >= 99 % of the GT depths, and the generic loader reads the scene."""
    _write_text_model(gt_dir, tmp_path / "sparse", model=model)
    out = tmp_path / "mvs"
    summary = convert_model(tmp_path / "sparse", out, image_dir=gt_dir / "images")
    assert summary["num_views"] == V and not summary["undistorted"]
    names = (out / "image_names.txt").read_text().split()
    assert names == [t for vid in range(V) for t in (str(vid), f"{vid:08d}.png")]
    for vid in range(V):
        _, K, E = _gt_view(gt_dir, vid)
        cam = read_cam_file(out / "cams" / f"{vid:08d}_cam.txt")
        np.testing.assert_allclose(cam.intrinsic, K, atol=1e-6, rtol=0)
        np.testing.assert_allclose(cam.extrinsic[:3, :3], E[:3, :3], atol=1e-12, rtol=0)
        np.testing.assert_array_equal(cam.extrinsic[:3, 3], E[:3, 3])
        assert cam.num_depth == CAM_NUM_DEPTH
        assert cam.depth_interval == pytest.approx((cam.depth_max - cam.depth_min) / (CAM_NUM_DEPTH - 1))
        assert _depth_coverage(gt_dir, out / "cams" / f"{vid:08d}_cam.txt", vid) >= 0.99
        assert (out / "images" / f"{vid:08d}.png").read_bytes() == (
            gt_dir / "images" / f"{vid:08d}.png"
        ).read_bytes()
    gt_pairs = dict(read_pair_file(gt_dir / "pair.txt"))
    for ref, srcs in read_pair_file(out / "pair.txt"):
        assert len(srcs) == 10
        assert srcs[0] in gt_pairs[ref][:3]
    sample = GenericDataset(GenericConfig(root=str(out), num_views=3))[0]
    assert tuple(sample["images"].shape[-2:]) == (H, W)


def test_binary_model_and_workspace_layout(gt_dir, tmp_path):
    """A binary model in a COLMAP workspace (sparse/0 + images/) converts to the same cams as its text form,
    and the workspace's images/ is used when no image folder is given."""
    _write_text_model(gt_dir, tmp_path / "txt")
    workspace = tmp_path / "ws"
    (workspace / "sparse" / "0").mkdir(parents=True)
    pycolmap.Reconstruction(tmp_path / "txt").write_binary(workspace / "sparse" / "0")
    (workspace / "images").symlink_to(gt_dir / "images")
    summary = convert_model(workspace, tmp_path / "out_bin")
    assert summary["images"] and summary["num_views"] == V
    convert_model(tmp_path / "txt", tmp_path / "out_txt")
    assert not (tmp_path / "out_txt" / "images").exists()
    for vid in range(V):
        a = read_cam_file(tmp_path / "out_bin" / "cams" / f"{vid:08d}_cam.txt")
        b = read_cam_file(tmp_path / "out_txt" / "cams" / f"{vid:08d}_cam.txt")
        np.testing.assert_array_equal(a.extrinsic, b.extrinsic)
        np.testing.assert_array_equal(a.intrinsic, b.intrinsic)


def test_distorted_model_refused_without_images(gt_dir, tmp_path):
    """A SIMPLE_RADIAL model (k != 0) without images is refused, naming the camera model and how to
    undistort; the CLI returns exit status 2."""
    _write_text_model(gt_dir, tmp_path / "sparse", views=range(4), model="SIMPLE_RADIAL", k=0.05)
    with pytest.raises(ColmapError, match=r"distorted cameras \(camera \d+: SIMPLE_RADIAL.*[Uu]ndistort"):
        convert_model(tmp_path / "sparse", tmp_path / "out")
    assert colmap.main([str(tmp_path / "sparse"), str(tmp_path / "out2")]) == 2


def test_zero_distortion_model_is_a_pinhole(gt_dir, tmp_path):
    """A SIMPLE_RADIAL model with k = 0 is a pinhole: it converts directly to the GT cameras."""
    _write_text_model(gt_dir, tmp_path / "sparse", views=range(4), model="SIMPLE_RADIAL", k=0.0)
    assert not convert_model(tmp_path / "sparse", tmp_path / "out")["undistorted"]
    for vid in range(4):
        _, K, E = _gt_view(gt_dir, vid)
        cam = read_cam_file(tmp_path / "out" / "cams" / f"{vid:08d}_cam.txt")
        np.testing.assert_allclose(cam.intrinsic, K, atol=1e-6, rtol=0)
        np.testing.assert_allclose(cam.extrinsic, E, atol=1e-12, rtol=0)


def test_distorted_model_undistorted_with_images(gt_dir, tmp_path):
    """With its images, a distorted model (SIMPLE_RADIAL, k = 0.05) is undistorted with pycolmap and
    converted: the poses stay the GT poses, the focal length stays, every written image has its camera's
    size (the conversion checks it) and the temporary undistortion workspace is removed."""
    views = range(6)
    _write_text_model(gt_dir, tmp_path / "sparse", views=views, model="SIMPLE_RADIAL", k=0.05)
    summary = convert_model(tmp_path / "sparse", tmp_path / "out", image_dir=gt_dir / "images")
    assert summary["undistorted"] and summary["num_views"] == len(views)
    assert not list((tmp_path / "out").glob(".undistort-*"))
    for vid in views:
        _, K, E = _gt_view(gt_dir, vid)
        cam = read_cam_file(tmp_path / "out" / "cams" / f"{vid:08d}_cam.txt")
        np.testing.assert_allclose(cam.extrinsic, E, atol=1e-12, rtol=0)
        np.testing.assert_allclose(np.diag(cam.intrinsic)[:2], np.diag(K)[:2], rtol=1e-9)
        assert (tmp_path / "out" / "images" / f"{vid:08d}.png").is_file()


def test_fewer_than_two_registered_images(gt_dir, tmp_path):
    """A model with a single registered image gives a clear message instead of an empty scene."""
    _write_text_model(gt_dir, tmp_path / "sparse", views=[3])
    with pytest.raises(ColmapError, match=r"1 registered image\(s\); MVS needs at least 2"):
        convert_model(tmp_path / "sparse", tmp_path / "out")


def test_missing_model_and_wrong_images(gt_dir, tmp_path):
    """A folder without a model, and images whose size does not match the cameras, give clear messages."""
    with pytest.raises(ColmapError, match="no COLMAP sparse model"):
        convert_model(tmp_path, tmp_path / "out")
    _write_text_model(gt_dir, tmp_path / "sparse", views=range(3))
    small = tmp_path / "small"
    small.mkdir()
    for vid in range(3):
        img = cv2.imread(str(gt_dir / "images" / f"{vid:08d}.png"))
        cv2.imwrite(str(small / f"{vid:08d}.png"), img[::2, ::2])
    with pytest.raises(ColmapError, match=r"is 160x128 but its camera is 320x256"):
        convert_model(tmp_path / "sparse", tmp_path / "out", image_dir=small)


# ----------------------------------------------------------------------------------------------------
# Photos -> SfM -> MVS scene (-> point cloud)


def test_list_images_errors(tmp_path):
    """An empty folder, a folder without image files, and undecodable images each give a clear message."""
    with pytest.raises(ReconstructError, match="is empty"):
        list_images(tmp_path)
    (tmp_path / "notes.txt").write_text("hello")
    (tmp_path / "photo.heic").write_bytes(b"\0" * 64)
    with pytest.raises(ReconstructError, match=r"no images in .*\.heic.*convert"):
        list_images(tmp_path)
    (tmp_path / "a.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(ReconstructError, match=r"1 of 1 image\(s\) .* cannot be decoded .*a\.jpg"):
        list_images(tmp_path)
    with pytest.raises(ReconstructError, match="does not exist"):
        list_images(tmp_path / "missing")


@pytest.fixture(scope="module")
def sfm_run(gt_dir, tmp_path_factory):
    """reconstruct() on the synthetic images up to the converted MVS scene (shared by the SfM tests)."""
    out = tmp_path_factory.mktemp("reconstruct")
    cfg = ReconstructConfig(camera_model="SIMPLE_PINHOLE", single_camera=True, until="scene")
    return out, reconstruct(gt_dir / "images", out, cfg)


def _sfm_alignment(gt_dir: Path, out: Path):
    """Converted cams of the SfM run, and the similarity that maps their centres onto the GT centres."""
    names = (out / "scene" / "image_names.txt").read_text().split()[1::2]
    gt_vids = [int(Path(n).stem) for n in names]
    cams = [read_cam_file(out / "scene" / "cams" / f"{v:08d}_cam.txt") for v in range(len(names))]
    C_est = np.stack([_centre(c.extrinsic) for c in cams])
    C_gt = np.stack([_centre(_gt_view(gt_dir, v)[2]) for v in gt_vids])
    return gt_vids, cams, C_gt, C_est, _similarity(C_est, C_gt)


@pytest.mark.slow
def test_sfm_registers_all_and_matches_gt(gt_dir, sfm_run):
    """pycolmap SfM registers all 16 views; after a similarity alignment the converted cameras are within
    0.5 degree and 1 % of the scene size (largest camera distance from the rig centroid) of the GT, and
    the principal point is the GT one (COLMAP keeps it at the image centre: the half-pixel shift)."""
    out, summary = sfm_run
    assert len(summary["registered"]) == V and not summary["not_registered"]
    gt_vids, cams, C_gt, C_est, (s, R, t) = _sfm_alignment(gt_dir, out)
    assert sorted(gt_vids) == list(range(V))
    size = np.linalg.norm(C_gt - C_gt.mean(0), axis=1).max()
    centre_err = np.linalg.norm(s * C_est @ R.T + t - C_gt, axis=1).max() / size
    rot_err = max(
        np.degrees(
            Rotation.from_matrix(_gt_view(gt_dir, v)[2][:3, :3] @ (cam.extrinsic[:3, :3] @ R.T).T).magnitude()
        )
        for v, cam in zip(gt_vids, cams)
    )
    assert centre_err < 0.01, centre_err
    assert rot_err < 0.5, rot_err
    K_gt = _gt_view(gt_dir, 0)[1]
    for cam in cams:
        np.testing.assert_allclose(cam.intrinsic[:2, 2], K_gt[:2, 2], atol=1e-9)
        assert cam.intrinsic[0, 0] == pytest.approx(K_gt[0, 0], rel=0.02)


@pytest.mark.slow
def test_sfm_depth_ranges_and_sources(gt_dir, sfm_run):
    """Each converted depth range (in GT units via the alignment scale) holds >= 99 % of that view's GT
    depths, and every selected source sees at least 30 % of its reference's surface (the first one 60 %)."""
    out, _ = sfm_run
    gt_vids, _, _, _, (s, _, _) = _sfm_alignment(gt_dir, out)
    for v, gv in enumerate(gt_vids):
        assert _depth_coverage(gt_dir, out / "scene" / "cams" / f"{v:08d}_cam.txt", gv, scale=s) >= 0.99
    for ref, srcs in read_pair_file(out / "scene" / "pair.txt"):
        assert len(srcs) >= 4
        overlaps = [_overlap(gt_dir, gt_vids[ref], gt_vids[src]) for src in srcs]
        assert min(overlaps) >= 0.3, (ref, srcs, overlaps)
        assert overlaps[0] >= 0.6, (ref, srcs, overlaps)


@pytest.mark.slow
def test_reconstruct_end_to_end_writes_ply(gt_dir, tmp_path):
    """reconstruct() on 8 of the views (every other one, both camera arcs) runs SfM, undistortion,
    conversion, MonoMVSNet and fusion on the CPU and writes a non-empty PLY. The network has random weights
    (no trained checkpoint here), so fusion runs with every check off: this proves the stages fit together,
    not the depth. Inference runs at 128x128 (the loader fits 320x256 under 160x128, then floors
    to multiples of 64) to keep the test short."""
    images = tmp_path / "photos"
    images.mkdir()
    for vid in range(0, V, 2):
        (images / f"view_{vid:02d}.png").symlink_to(gt_dir / "images" / f"{vid:08d}.png")
    cfg = ReconstructConfig(
        camera_model="SIMPLE_PINHOLE",
        single_camera=True,
        weights=WeightsSection(random=True),
        inference_overrides=[
            "dataset.num_views=3",
            "dataset.max_w=192",
            "dataset.max_h=128",
            "num_workers=0",
        ],
        fusion_overrides=["scenes={}", "method=normal", "normal.conf=0", "normal.min_views=0"],
    )
    summary = reconstruct(images, tmp_path / "out", cfg)
    assert len(summary["registered"]) == V // 2 and summary["num_views"] == V // 2
    ply = plyfile.PlyData.read(str(tmp_path / "out" / "points.ply"))
    assert ply["vertex"].count == summary["num_points"] > 0
    depth_files = sorted((tmp_path / "out" / "depth" / "scene" / "depth_est").glob("*.pfm"))
    assert len(depth_files) == V // 2 and read_pfm(depth_files[0]).shape == (128, 128)
    assert (tmp_path / "out" / "summary.json").is_file()


@pytest.mark.slow
def test_reconstruct_cli_messages(gt_dir, tmp_path, capsys):
    """The CLI exits with status 2 and one `error:` line for: an empty folder, a single image, no weights
    for the MVS steps, an output folder of an earlier run, an unknown camera model, and photos SfM cannot
    register (noise)."""

    def run(*args) -> str:
        capsys.readouterr()
        assert main([str(a) for a in args]) == 2
        err = capsys.readouterr().err
        assert err.startswith("monomvsnet-reconstruct: error: ") and err.count("\n") == 1, err
        return err

    empty = tmp_path / "empty"
    empty.mkdir()
    assert "is empty" in run(empty, tmp_path / "o1", "--until", "scene")
    single = tmp_path / "single"
    single.mkdir()
    (single / "a.png").symlink_to(gt_dir / "images" / "00000000.png")
    assert "only 1 image" in run(single, tmp_path / "o2", "--until", "scene")
    assert "needs weights: pass --checkpoint" in run(gt_dir / "images", tmp_path / "o3")
    (tmp_path / "o4" / "scene").mkdir(parents=True)
    assert "--overwrite" in run(gt_dir / "images", tmp_path / "o4", "--until", "scene")
    assert "unknown camera model 'FISH'" in run(
        gt_dir / "images", tmp_path / "o6", "--camera-model", "FISH", "--until", "sfm"
    )
    noise = tmp_path / "noise"
    noise.mkdir()
    rng = np.random.default_rng(0)
    for k in range(2):
        cv2.imwrite(str(noise / f"{k}.png"), rng.integers(0, 256, (H, W, 3), dtype=np.uint8))
    assert "SfM could not build a model" in run(noise, tmp_path / "o5", "--until", "sfm")
