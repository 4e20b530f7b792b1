"""Tests of the synthetic scene renderer (monomvsnet.synthetic), on a small 160x128, 16-view render."""

import json
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
import scipy.io
from scipy.spatial import cKDTree

from monomvsnet import synthetic
from monomvsnet.data.cams import CAM_NUM_DEPTH, read_cam_file
from monomvsnet.data.io import read_image, read_pfm
from monomvsnet.data.pairs import read_pair_file

W, H, V, SEED = 160, 128, 16, 0


@pytest.fixture(scope="module")
def scene_dir(synthetic_scene) -> Path:
    return synthetic_scene(seed=SEED, num_views=V, width=W, height=H)


@pytest.fixture(scope="module")
def scene() -> synthetic.Scene:
    return synthetic.make_scene(SEED)


def _view(root: Path, vid: int):
    """GT depth [H, W], K, E of one view, read back through the generic layout's files."""
    cam = read_cam_file(root / "generic" / "cams" / f"{vid:08d}_cam.txt")
    return read_pfm(root / "generic" / "depths" / f"{vid:08d}.pfm"), cam.intrinsic, cam.extrinsic


def _objects(scene: synthetic.Scene, K, E):
    """Per-pixel object index [H, W] (-1 = background) from an independent image-resolution cast."""
    return synthetic.cast_depth(scene.raycaster, K, E, W, H)["object"]


def test_layout_files(scene_dir):
    """Every layout holds the documented files, and scene.json hashes exactly the files on disk."""
    expected = [
        "generic/pair.txt",
        "dtu_test/scan1/pair.txt",
        "dtu_training/Cameras/pair.txt",
        "mesh.ply",
        "dtu_eval/Points/stl/stl001_total.ply",
        "dtu_eval/ObsMask/ObsMask1_10.mat",
        "dtu_eval/ObsMask/Plane1.mat",
    ]
    for vid in range(V):
        expected += [
            f"generic/images/{vid:08d}.png",
            f"generic/cams/{vid:08d}_cam.txt",
            f"generic/depths/{vid:08d}.pfm",
            f"generic/masks/{vid:08d}.png",
            f"dtu_test/scan1/images/{vid:08d}.jpg",
            f"dtu_test/scan1/cams/{vid:08d}_cam.txt",
            f"dtu_training/Cameras/train/{vid:08d}_cam.txt",
            f"dtu_training/Depths_raw/scan1/depth_map_{vid:04d}.pfm",
            f"dtu_training/Depths_raw/scan1/depth_visual_{vid:04d}.png",
        ]
        expected += [
            f"dtu_training/Rectified/scan1_train/rect_{vid + 1:03d}_{light}_r5000.png" for light in range(7)
        ]
    info = json.loads((scene_dir / "scene.json").read_text())
    on_disk = sorted(p.relative_to(scene_dir).as_posix() for p in scene_dir.rglob("*") if p.is_file())
    assert sorted(expected + ["scene.json"]) == on_disk
    assert sorted(info["files"]) == sorted(expected)
    assert (info["width"], info["height"], info["raw_width"], info["raw_height"]) == (W, H, 400, 300)
    assert read_image(scene_dir / "dtu_test/scan1/images/00000000.jpg").shape == (H, W, 3)
    with open(scene_dir / "dtu_test/scan1/images/00000000.jpg", "rb") as f:
        assert f.read(3) == b"\xff\xd8\xff", "dtu_test images are real JPEG files"


def test_cameras_and_depth_ranges(scene_dir):
    """Cam files agree across layouts (training K = K / 4), and each depth range contains the view's GT."""
    for vid in range(V):
        depth, K, E = _view(scene_dir, vid)
        test_cam = read_cam_file(scene_dir / f"dtu_test/scan1/cams/{vid:08d}_cam.txt")
        train_cam = read_cam_file(scene_dir / f"dtu_training/Cameras/train/{vid:08d}_cam.txt")
        np.testing.assert_array_equal(test_cam.intrinsic, K)
        np.testing.assert_array_equal(train_cam.extrinsic, E)
        np.testing.assert_allclose(train_cam.intrinsic[:2], K[:2] / 4, rtol=0, atol=1e-12)
        np.testing.assert_allclose(E[:3, :3] @ E[:3, :3].T, np.eye(3), atol=1e-12)
        cam = read_cam_file(scene_dir / f"generic/cams/{vid:08d}_cam.txt")
        valid = depth[depth > 0]
        assert valid.size > 0.5 * depth.size
        assert cam.depth_min < valid.min() and valid.max() < cam.depth_max
        assert cam.num_depth == CAM_NUM_DEPTH
        assert cam.depth_min + (CAM_NUM_DEPTH - 1) * cam.depth_interval == pytest.approx(cam.depth_max)
        assert 400 < cam.depth_min and cam.depth_max < 1100, "DTU-like depth range (425..935 mm)"


def test_pairs(scene_dir):
    """pair.txt lists 10 distinct other views per view, identical in all layouts, best first."""
    pairs = read_pair_file(scene_dir / "generic/pair.txt", num_views=V)
    assert [ref for ref, _ in pairs] == list(range(V))
    for ref, srcs in pairs:
        assert len(srcs) == 10 and len(set(srcs)) == 10 and ref not in srcs
    for other in ("dtu_test/scan1/pair.txt", "dtu_training/Cameras/pair.txt"):
        assert (scene_dir / other).read_bytes() == (scene_dir / "generic/pair.txt").read_bytes()
    # Views are numbered along the arcs, so the best source of a view is a nearby camera.
    centres = [-E[:3, :3].T @ E[:3, 3] for E in (_view(scene_dir, v)[2] for v in range(V))]
    for ref, srcs in pairs:
        dist = [np.linalg.norm(centres[ref] - centres[s]) for s in range(V) if s != ref]
        assert np.linalg.norm(centres[ref] - centres[srcs[0]]) <= sorted(dist)[2]


def test_backprojected_depth_lies_on_mesh_and_gt_cloud(scene_dir, scene):
    """Back-projected GT depth lies on the mesh within 0.1 mm and on the GT cloud within its voxel; every
    GT point lies on the mesh."""
    mesh_rc = o3d.t.geometry.RaycastingScene()
    mesh_rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(synthetic.scene_mesh(scene.objects)))
    gt = o3d.io.read_point_cloud(str(scene_dir / "dtu_eval/Points/stl/stl001_total.ply"))
    gt = np.asarray(gt.points)
    info = json.loads((scene_dir / "scene.json").read_text())
    assert len(gt) == info["num_gt_points"] > 10000
    tree = cKDTree(gt)
    for vid in (0, 5, 11):
        depth, K, E = _view(scene_dir, vid)
        points = synthetic.backproject(depth, K, E)
        dist = mesh_rc.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()
        assert dist.max() < 0.1, f"view {vid}: {dist.max():.4f} mm off the mesh"
        nn, _ = tree.query(points)
        assert nn.max() <= np.sqrt(3) * info["gt_voxel_mm"]
    assert mesh_rc.compute_distance(o3d.core.Tensor(gt.astype(np.float32))).numpy().max() < 0.01


def test_reprojection_lands_on_source_depth(scene_dir, scene):
    """Reference GT depth reprojected into its sources matches their GT depth (bilinear in 1/depth) within
    0.1% for > 98% of the pixels visible in both; a half-pixel shift of the sampling would fail this."""
    pairs = dict(read_pair_file(scene_dir / "generic/pair.txt"))
    for ref in (0, 9):
        depth, K, E = _view(scene_dir, ref)
        points = synthetic.backproject(depth, K, E)
        for src in pairs[ref][:3]:
            d_src, K_s, E_s = _view(scene_dir, src)
            x = points @ E_s[:3, :3].T + E_s[:3, 3]
            u, v = K_s[0, 0] * x[:, 0] / x[:, 2] + K_s[0, 2], K_s[1, 1] * x[:, 1] / x[:, 2] + K_s[1, 2]
            inside = (u >= 0) & (u <= W - 1.001) & (v >= 0) & (v <= H - 1.001)
            # Visibility from the source camera, independent of the depth maps: the first hit of the ray
            # towards the point is the point itself.
            centre = -E_s[:3, :3].T @ E_s[:3, 3]
            ray = points - centre
            rng = np.linalg.norm(ray, axis=1)
            rays = np.concatenate([np.broadcast_to(centre, ray.shape), ray / rng[:, None]], 1)
            t_hit = scene.raycaster.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
            visible = inside & (np.abs(t_hit - rng) < 0.05)
            u0, v0 = np.floor(u[visible]).astype(int), np.floor(v[visible]).astype(int)
            fu, fv = u[visible] - u0, v[visible] - v0
            corners = np.stack([d_src[v0, u0], d_src[v0, u0 + 1], d_src[v0 + 1, u0], d_src[v0 + 1, u0 + 1]])
            smooth = (corners.min(0) > 0) & (corners.max(0) < 1.01 * corners.min(0))
            inv = 1.0 / np.where(corners > 0, corners, 1.0)
            w = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv])
            d_interp = 1.0 / np.sum(w * inv, 0)
            rel = np.abs(d_interp - x[visible, 2]) / x[visible, 2]
            assert smooth.sum() > 0.3 * depth.size
            assert np.mean(rel[smooth] < 1e-3) > 0.98, f"views {ref}->{src}"


def test_raw_depth_downsample_crop_equals_image_depth(scene_dir, scene):
    """DTU training raw depth, nearest-downsampled by 2 and centre-cropped as the DTU loader does, equals
    the image GT depth exactly, and agrees with an independent image-resolution cast of the image K."""
    for vid in range(V):
        raw = read_pfm(scene_dir / f"dtu_training/Depths_raw/scan1/depth_map_{vid:04d}.pfm")
        visual = cv2.imread(str(scene_dir / f"dtu_training/Depths_raw/scan1/depth_visual_{vid:04d}.png"), 0)
        assert raw.shape == visual.shape == (300, 400)
        depth, K, E = _view(scene_dir, vid)
        mask = cv2.imread(str(scene_dir / f"generic/masks/{vid:08d}.png"), cv2.IMREAD_UNCHANGED)
        for full, image in ((raw, depth), ((visual > 10).astype(np.float32), (mask > 10).astype(np.float32))):
            half = cv2.resize(full, (full.shape[1] // 2, full.shape[0] // 2), interpolation=cv2.INTER_NEAREST)
            top, left = (half.shape[0] - H) // 2, (half.shape[1] - W) // 2
            np.testing.assert_array_equal(half[top : top + H, left : left + W], image)
        direct = synthetic.cast_depth(scene.raycaster, K, E, W, H)["depth"]
        assert np.mean(np.abs(direct - depth) < 1e-3) > 0.999


def test_same_seed_same_bytes_other_seed_differs(scene_dir, tmp_path):
    """Rendering twice with one seed gives byte-identical files; another seed changes the images."""
    again = synthetic.render_scene(tmp_path / "again", seed=SEED, num_views=V, width=W, height=H)
    assert (tmp_path / "again/scene.json").read_bytes() == (scene_dir / "scene.json").read_bytes()
    for rel, digest in again["files"].items():
        assert (tmp_path / "again" / rel).read_bytes() == (scene_dir / rel).read_bytes(), rel
        assert len(digest) == 64
    other = synthetic.render_scene(tmp_path / "other", seed=SEED + 1, num_views=V, width=W, height=H)
    images = [rel for rel in other["files"] if rel.startswith("generic/images/")]
    assert len(images) == V and all(other["files"][rel] != again["files"][rel] for rel in images)


def _flat_patch(image: np.ndarray, size: int = 5) -> np.ndarray:
    """Pixels whose size x size neighbourhood has zero variance in every channel."""
    kernel = np.ones((size, size), np.uint8)
    return np.all(cv2.dilate(image, kernel) == cv2.erode(image, kernel), axis=2)


def test_textureless_region(scene_dir, scene):
    """The uniform box shows 5x5 patches of exactly zero colour variance; the textured box shows none."""
    names = [o.name for o in scene.objects]
    views_with_flat = 0
    for vid in range(V):
        _, K, E = _view(scene_dir, vid)
        obj = _objects(scene, K, E)
        flat = _flat_patch(read_image(scene_dir / f"generic/images/{vid:08d}.png"))
        views_with_flat += flat[obj == names.index("textureless_box")].sum() >= 10
        assert not flat[obj == names.index("box")].any()
        assert not flat[obj == names.index("ground")].any()
    assert views_with_flat >= V - 2


def test_depth_discontinuity(scene_dir, scene):
    """Neighbouring pixels jump by > 30 mm where the textureless box stands in front of farther surfaces."""
    box = [o.name for o in scene.objects].index("textureless_box")
    for vid in range(V):
        depth, K, E = _view(scene_dir, vid)
        obj = _objects(scene, K, E)
        jumps = 0
        for axis in (0, 1):
            a, b = depth, np.roll(depth, -1, axis)
            oa, ob = obj, np.roll(obj, -1, axis)
            both = (a > 0) & (b > 0)
            jumps += np.sum(both & (b - a > 30) & (oa == box)) + np.sum(both & (a - b > 30) & (ob == box))
        assert jumps >= 10, f"view {vid}"


def test_thin_structure(scene_dir, scene):
    """The 3 mm pole is a 1-3 pixel wide, long run of pixels with much farther depth on both sides."""
    pole = [o.name for o in scene.objects].index("pole")
    views_with_pole = 0
    for vid in range(V):
        depth, K, E = _view(scene_dir, vid)
        obj = _objects(scene, K, E)
        rows = np.flatnonzero((obj == pole).any(1))
        if len(rows) < 20:
            continue
        views_with_pole += 1
        widths, isolated = [], 0
        for r in rows:
            cols = np.flatnonzero(obj[r] == pole)
            widths.append(cols[-1] - cols[0] + 1)
            assert len(cols) == widths[-1], f"view {vid}: the pole is one run per row"
            left, right = cols[0] - 1, cols[-1] + 1
            if 0 <= left and right < W:
                near = depth[r, cols].max()
                isolated += all(depth[r, c] == 0 or depth[r, c] > near + 20 for c in (left, right))
        assert max(widths) <= 3, f"view {vid}"
        assert isolated >= 0.5 * len(rows)
    assert views_with_pole >= V - 2


def test_dtu_eval_files(scene_dir):
    """ObsMask/BB/Res and P have DTU's names and shapes; every GT point is observed; P cuts the ground."""
    obs = scipy.io.loadmat(scene_dir / "dtu_eval/ObsMask/ObsMask1_10.mat")
    mask, bb, res = obs["ObsMask"], obs["BB"], obs["Res"]
    assert mask.ndim == 3 and bb.shape == (2, 3) and res.shape == (1, 1)
    np.testing.assert_allclose(bb[1] - bb[0], (np.array(mask.shape) - 1) * res[0, 0])
    gt = np.asarray(o3d.io.read_point_cloud(str(scene_dir / "dtu_eval/Points/stl/stl001_total.ply")).points)
    idx = np.around((gt - bb[:1]) / res).astype(int)
    assert (idx >= 0).all() and (idx < mask.shape).all()
    assert mask[idx[:, 0], idx[:, 1], idx[:, 2]].all()
    plane = scipy.io.loadmat(scene_dir / "dtu_eval/ObsMask/Plane1.mat")["P"]
    assert plane.shape == (4, 1)
    above = (np.concatenate([gt, np.ones((len(gt), 1))], 1) @ plane)[:, 0] > 0
    assert not above[np.abs(gt[:, 2]) < 1e-3].any() and above[gt[:, 2] > 5].all()


def _tree(root: Path) -> list[str]:
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())


# "A few MB": the default render (16 views, 160x128, all layouts, 7 lights) measures 14.95 MB, of which the
# raw DTU-training PFMs are exactly 16 x (4 x 400 x 300 + header) = 7.70 MB; PNG sizes move a little with
# the zlib / libpng build, hence the margin. Total ~ 45 B x V x W x H + 0.34 MB (module docstring).
DEFAULT_BUDGET_MB = 15.5


def test_default_output_is_a_few_mb(tmp_path):
    """The default render (all layouts) stays under DEFAULT_BUDGET_MB, and its raw PFMs are the size the
    DTU crop rule implies."""
    info = synthetic.render_scene(tmp_path, seed=SEED)
    assert (info["num_views"], info["width"], info["height"]) == (16, *synthetic.DEFAULT_SIZE)
    assert info["layouts"] == list(synthetic.LAYOUTS) and info["lights"] == list(range(7))
    assert _tree(tmp_path) == sorted([*info["files"], "scene.json"])
    sizes = {rel: (tmp_path / rel).stat().st_size for rel in _tree(tmp_path)}
    total_mb = sum(sizes.values()) / 1e6
    assert total_mb < DEFAULT_BUDGET_MB, f"default output {total_mb:.2f} MB"
    raw = [size for rel, size in sizes.items() if rel.startswith("dtu_training/Depths_raw/") and "map" in rel]
    raw_w, raw_h = info["raw_width"], info["raw_height"]
    assert len(raw) == 16 and all(4 * raw_w * raw_h < size < 4 * raw_w * raw_h + 64 for size in raw)


def test_layout_subset_writes_only_it_with_the_same_bytes(scene_dir, tmp_path):
    """layouts=("generic",) writes the generic folder and scene.json only, byte-identical to the all-layout
    render; ("dtu_eval",) (no shading) writes the GT cloud, ObsMask, Plane and mesh, also identical."""
    for layouts, prefixes in ((("generic",), ("generic/",)), (("dtu_eval",), ("dtu_eval/", "mesh.ply"))):
        out = tmp_path / layouts[0]
        info = synthetic.render_scene(out, seed=SEED, num_views=V, width=W, height=H, layouts=layouts)
        full = json.loads((scene_dir / "scene.json").read_text())
        expected = sorted(rel for rel in full["files"] if rel.startswith(prefixes))
        assert _tree(out) == sorted(expected + ["scene.json"])
        assert sorted(info["files"]) == expected and info["layouts"] == list(layouts)
        assert all(info["files"][rel] == full["files"][rel] for rel in expected)
        assert info["depth_ranges"] == full["depth_ranges"] and info["pairs"] == full["pairs"]
        assert info["num_gt_points"] == (full["num_gt_points"] if "dtu_eval" in layouts else None)


def test_lights_subset_and_light_3_is_the_generic_image(tmp_path):
    """lights=(0, 3) writes only those training images; light 3 is the generic image, byte for byte."""
    info = synthetic.render_scene(
        tmp_path,
        seed=SEED,
        num_views=3,
        width=W,
        height=H,
        layouts=("generic", "dtu_training"),
        lights=(3, 0),
    )
    rect = sorted(p.name for p in (tmp_path / "dtu_training/Rectified/scan1_train").iterdir())
    assert rect == [f"rect_{vid + 1:03d}_{light}_r5000.png" for vid in range(3) for light in (0, 3)]
    assert info["lights"] == [0, 3]
    for vid in range(3):
        light3 = tmp_path / f"dtu_training/Rectified/scan1_train/rect_{vid + 1:03d}_3_r5000.png"
        assert light3.read_bytes() == (tmp_path / f"generic/images/{vid:08d}.png").read_bytes()
        dark = read_image(tmp_path / f"dtu_training/Rectified/scan1_train/rect_{vid + 1:03d}_0_r5000.png")
        bright = read_image(light3)
        assert dark.mean() < 0.75 * bright.mean()


def test_bad_layouts_and_lights_are_refused(tmp_path):
    """Unknown layout names get an error that lists the valid ones; a bare string and bad lights fail."""
    with pytest.raises(ValueError, match="valid layouts: generic, dtu_test, dtu_training, dtu_eval"):
        synthetic.render_scene(tmp_path, layouts=("generic", "dtu_train"))
    with pytest.raises(ValueError, match="no layout given"):
        synthetic.render_scene(tmp_path, layouts=())
    with pytest.raises(TypeError, match="not the string"):
        synthetic.render_scene(tmp_path, layouts="generic")
    for lights in (0, 8, (7,), ()):
        with pytest.raises(ValueError, match="light"):
            synthetic.render_scene(tmp_path, lights=lights)
    assert not any(tmp_path.iterdir()), "nothing is written before the arguments are checked"


def test_command_line_layouts(tmp_path, capsys):
    """--layouts generic,dtu_eval writes those two folders, mesh.ply and scene.json; bad names exit 2."""
    out = tmp_path / "cli"
    synthetic.main(["--out", str(out), "--views", "3", "--size", "160x128", "--layouts", "generic, dtu_eval"])
    assert sorted(p.name for p in out.iterdir()) == ["dtu_eval", "generic", "mesh.ply", "scene.json"]
    assert json.loads((out / "scene.json").read_text())["layouts"] == ["generic", "dtu_eval"]
    with pytest.raises(SystemExit) as exc:
        synthetic.main(["--out", str(tmp_path / "bad"), "--layouts", "generic,eval"])
    assert exc.value.code == 2
    assert "unknown layout(s) 'eval'; valid layouts: generic, dtu_test" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
