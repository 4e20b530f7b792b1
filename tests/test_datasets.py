"""Tests for the MVS loaders of monomvsnet.data on one small synthetic scene (rendered once per session).

The renderer writes the generic, DTU-test and DTU-training layouts; the BlendedMVS and Tanks and Temples
layouts are built here from the generic one.
"""

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from monomvsnet import ModelConfig, MonoMVSNet
from monomvsnet.data.augment import (
    JitterParams,
    adjust_hue,
    apply_color_jitter,
    motion_blur,
    motion_blur_kernel,
)
from monomvsnet.data.cams import read_cam_file, write_cam_file
from monomvsnet.data.dtu import crop_raw_to_image, dtu_test_size
from monomvsnet.data.io import MVSFormatError, read_image, read_pfm, write_image
from monomvsnet.data.registry import DATASETS, build_dataset
from monomvsnet.data.sizes import fit_size, nearest_resize
from monomvsnet.data.tanks import center_crop_to_multiple
from monomvsnet.data.views import read_scan_list
from monomvsnet.training.losses import LossConfig, MonoMVSLoss
from monomvsnet.utils.pixels import unit_images

W, H, NUM_VIEWS = 320, 256, 6  # multiples of 64: the DTU-training and BlendedMVS loaders do not resize
TNT_W, TNT_H = 1920, 1080


@pytest.fixture(scope="module")
def scene(tmp_path_factory, synthetic_scene):
    """The rendered scene (a copy, beside which this fixture writes) plus BlendedMVS (scan "bmvs1") and TnT
    (Family: crop, Panther: resize) layouts."""
    root = tmp_path_factory.mktemp("synthetic")
    layouts = ("generic", "dtu_test", "dtu_training")
    rendered = synthetic_scene(seed=0, num_views=NUM_VIEWS, width=W, height=H, layouts=layouts)
    shutil.copytree(rendered, root, dirs_exist_ok=True)
    info = json.loads((root / "scene.json").read_text())
    gen = root / "generic"
    bmvs = root / "blendedmvs" / "bmvs1"
    for sub in ("blended_images", "rendered_depth_maps", "cams"):
        (bmvs / sub).mkdir(parents=True)
    family = root / "tnt" / "intermediate" / "Family"
    (family / "images").mkdir(parents=True)
    (family / "cams_1").mkdir()
    for vid in range(NUM_VIEWS):
        name = f"{vid:08d}"
        image = read_image(gen / "images" / f"{name}.png")
        write_image(bmvs / "blended_images" / f"{name}.jpg", image)
        shutil.copy(gen / "depths" / f"{name}.pfm", bmvs / "rendered_depth_maps" / f"{name}.pfm")
        shutil.copy(gen / "cams" / f"{name}_cam.txt", bmvs / "cams" / f"{name}_cam.txt")
        big = cv2.resize(image, (TNT_W, TNT_H), interpolation=cv2.INTER_LINEAR)
        write_image(family / "images" / f"{name}.jpg", big)
        cam = read_cam_file(gen / "cams" / f"{name}_cam.txt")
        K = cam.intrinsic * np.array([[TNT_W / W], [TNT_H / H], [1.0]])
        write_cam_file(
            family / "cams_1" / f"{name}_cam.txt", cam.extrinsic, K, cam.depth_min, None, None, 900.0
        )
    shutil.copy(gen / "pair.txt", bmvs / "cams" / "pair.txt")
    shutil.copy(gen / "pair.txt", family / "new_pair.txt")
    shutil.copytree(family, family.parent / "Panther")
    return root, info


def make(scene, name, **cfg):
    root = scene[0]
    base = {
        "dtu_train": {"root": root / "dtu_training", "scans": ["scan1"], "num_views": 3},
        "dtu_test": {"root": root / "dtu_test", "scans": ["scan1"], "num_views": 3},
        "blendedmvs": {"root": root / "blendedmvs", "scans": ["bmvs1"], "num_views": 3},
        "tanks": {"root": root / "tnt", "scans": ["Family"], "num_views": 3},
        "generic": {"root": root / "generic", "num_views": 3},
    }[name]
    return build_dataset(name, **{**base, **cfg})


def reprojection_agreement(depth_ref, K_ref, E_ref, depth_src, K_src, E_src, rel_tol=0.01):
    """Fraction of co-visible reference GT pixels that, back-projected and projected into the source,
    land on a source GT depth equal to their projected depth z (within rel_tol). Co-visible: inside
    the source, on source GT and not occluded there (source GT not nearer than z by more than rel_tol).
    Returns 0 when fewer than 20 % of the reference GT pixels are co-visible.
    """
    depth_ref, depth_src = np.asarray(depth_ref, np.float64), np.asarray(depth_src, np.float64)
    v, u = np.nonzero(depth_ref > 0)
    d = depth_ref[v, u]
    cam = np.linalg.inv(np.asarray(K_ref, np.float64)) @ np.stack([u, v, np.ones_like(u)]) * d
    world = np.linalg.inv(np.asarray(E_ref, np.float64)) @ np.vstack([cam, np.ones_like(d)])
    src = (np.asarray(E_src, np.float64) @ world)[:3]
    pix = np.asarray(K_src, np.float64) @ src
    us, vs = np.rint(pix[0] / pix[2]).astype(int), np.rint(pix[1] / pix[2]).astype(int)
    h, w = depth_src.shape
    inside = (src[2] > 0) & (us >= 0) & (us < w) & (vs >= 0) & (vs < h)
    z, d_src = src[2][inside], depth_src[vs[inside], us[inside]]
    covisible = (d_src > 0) & (d_src > z * (1 - rel_tol))
    if covisible.sum() < 0.2 * len(d):
        return 0.0
    return float((np.abs(z - d_src) < rel_tol * d_src)[covisible].mean())


def assert_same_sample(a, b):
    assert a.keys() == b.keys() and (a["scan"], a["ref_id"]) == (b["scan"], b["ref_id"])
    tensors = [{k: v for k, v in x.items() if k not in ("scan", "ref_id")} for x in (a, b)]
    torch.testing.assert_close(*tensors, rtol=0, atol=0)


def assert_sample_format(s, num_views, height, width, with_gt):
    # uint8 pixels where nothing augments them, float32 in [0, 1] where train-mode augmentation did.
    assert s["images"].shape == (num_views, 3, height, width) and s["images"].dtype in (
        torch.uint8,
        torch.float32,
    )
    images = unit_images(s["images"])
    assert 0.0 <= float(images.min()) and float(images.max()) <= 1.0
    assert s["edge_images"].shape == (3, height, width) and s["edge_images"].dtype == torch.uint8
    assert s["intrinsics"].shape == (num_views, 3, 3) and s["extrinsics"].shape == (num_views, 4, 4)
    assert s["depth_range"].shape == (2,) and 0 < s["depth_range"][0] < s["depth_range"][1]
    assert s["view_ids"].dtype == torch.int64 and int(s["view_ids"][0]) == s["ref_id"]
    assert isinstance(s["scan"], str)
    assert ("depth_gt" in s) == ("mask" in s) == with_gt
    if with_gt:
        for key in ("depth_gt", "mask"):
            assert [tuple(m.shape) for m in s[key]] == [(height // f, width // f) for f in (8, 4, 2, 1)]
            for m, f in zip(s[key], (8, 4, 2, 1)):
                torch.testing.assert_close(m, s[key][-1][::f, ::f], rtol=0, atol=0)
        assert set(torch.unique(s["mask"][-1]).tolist()) <= {0.0, 1.0}


# --------------------------------------------------------------------------------------------------
# Format, registry, collation


@pytest.mark.parametrize(
    "name, size, with_gt",
    [
        ("dtu_train", (H, W), True),
        ("dtu_test", (H, W), False),
        ("blendedmvs", (H, W), True),
        ("tanks", (1024, 1920), False),
        ("generic", (H, W), True),
    ],
)
def test_sample_format_and_collate(scene, name, size, with_gt):
    """Every loader returns the documented sample; the default collate batches it."""
    ds = make(scene, name)
    assert_sample_format(ds[1], 3, *size, with_gt)
    batch = next(iter(DataLoader(ds, batch_size=2)))
    assert batch["images"].shape == (2, 3, 3, *size) and batch["depth_range"].shape == (2, 2)
    assert batch["scan"] == [ds[0]["scan"], ds[1]["scan"]]


def test_registry_and_config_errors(scene):
    """The registry lists the six loaders; unknown names, fields and modes are ValueErrors naming them."""
    assert set(DATASETS) == {"dtu_train", "dtu_test", "blendedmvs", "tanks", "eth3d", "generic"}
    with pytest.raises(ValueError, match="unknown dataset 'dtu'"):
        build_dataset("dtu", root="x", scans=["scan1"])
    with pytest.raises(ValueError, match="num_view"):
        make(scene, "dtu_test", num_view=3)
    with pytest.raises(ValueError, match="mode"):
        make(scene, "dtu_test", mode="train")


def test_batch_feeds_model_and_loss(scene):
    """A collated batch goes into MonoMVSNet.forward and MonoMVSLoss unchanged."""
    batch = next(iter(DataLoader(make(scene, "generic", max_w=256, max_h=128), batch_size=2)))
    model = MonoMVSNet(ModelConfig(ndepths=(8, 8, 4, 4))).eval()
    with torch.no_grad():
        images, K, E, depth_range = (batch[k] for k in ("images", "intrinsics", "extrinsics", "depth_range"))
        out = model(images, K, E, depth_range, edge_images=batch["edge_images"])
    assert out["depth"].shape == (2, 128, 128)
    assert torch.isfinite(MonoMVSLoss(LossConfig())(out, batch)["total"])


# --------------------------------------------------------------------------------------------------
# DTU training


def test_dtu_train_known_answers(scene):
    """Val mode: range [d_min, d_min + 192 interval 1.06], K = 4 x file K, GT = the image-grid depth
    (downsample-by-2 + centre crop of the raw map), mask = depth_visual > 10, images = the light's PNG."""
    root, info = scene
    ds = make(scene, "dtu_train", mode="val")
    assert len(ds) == NUM_VIEWS * 7
    s = ds[3 * 7 + 5]  # view 3, light 5
    assert s["ref_id"] == 3 and s["view_ids"].tolist() == [3, *info["pairs"][3][:2]]
    d_min, interval = info["depth_ranges"][3][:2]
    torch.testing.assert_close(s["depth_range"], torch.tensor([d_min, d_min + 192 * interval * 1.06]))
    torch.testing.assert_close(s["intrinsics"][0], torch.tensor(info["intrinsics"], dtype=torch.float32))
    gt = read_pfm(root / "generic/depths/00000003.pfm")
    np.testing.assert_array_equal(s["depth_gt"][-1].numpy(), gt)
    np.testing.assert_array_equal(s["mask"][-1].numpy(), (gt > 0).astype(np.float32))
    png = read_image(root / "dtu_training/Rectified/scan1_train/rect_004_5_r5000.png")
    assert s["images"].dtype == torch.uint8  # val mode augments nothing: the file's pixels
    np.testing.assert_array_equal(s["images"][0].permute(1, 2, 0).numpy(), png)
    torch.testing.assert_close(s["edge_images"], s["images"][0], rtol=0, atol=0)


def test_dtu_train_scale_and_reprojection(scene):
    """Train mode scales translations, GT and range by one s in [0.8, 1.25]; the reference GT
    back-projected with its K/E lands on each source's raw GT processed the same way, at full
    resolution and at stage 2 (K / 4 with the 1/4 GT map); the file's 1/4 K (unscaled) does not."""
    root, info = scene
    train, val = make(scene, "dtu_train", mode="train"), make(scene, "dtu_train", mode="val")
    s, v = train[10], val[10]
    scale = float(s["depth_range"][0] / v["depth_range"][0])
    assert 0.8 <= scale <= 1.25
    torch.testing.assert_close(s["depth_range"], v["depth_range"] * scale)
    torch.testing.assert_close(s["depth_gt"][-1], v["depth_gt"][-1] * scale)
    E0 = torch.tensor(info["extrinsics"][s["ref_id"]], dtype=torch.float32)
    torch.testing.assert_close(s["extrinsics"][0][:3, 3], E0[:3, 3] * scale)
    K, E = s["intrinsics"].numpy(), s["extrinsics"].numpy()
    for i, src in enumerate(s["view_ids"][1:].tolist(), start=1):
        raw = read_pfm(root / f"dtu_training/Depths_raw/scan1/depth_map_{src:04d}.pfm") * scale
        src_gt = crop_raw_to_image(raw, H, W, "raw")
        assert reprojection_agreement(s["depth_gt"][-1], K[0], E[0], src_gt, K[i], E[i]) > 0.9
        K4 = K.copy()
        K4[:, :2] /= 4
        assert reprojection_agreement(s["depth_gt"][1], K4[0], E[0], src_gt[::4, ::4], K4[i], E[i]) > 0.9
        file_K = read_cam_file(root / f"dtu_training/Cameras/train/{src:08d}_cam.txt").intrinsic
        assert reprojection_agreement(s["depth_gt"][-1], K[0], E[0], src_gt, file_K, E[i]) < 0.5


# --------------------------------------------------------------------------------------------------
# DTU test, generic


def test_dtu_test_size_rule_and_range(scene):
    """1600x1200 -> 1152x832 (also under 1152x864); a smaller image keeps its 64-multiple size; K rows
    scale separately; range d_min .. d_min + 191 interval 1.06; sources padded by the first."""
    assert dtu_test_size(1600, 1200, 1152, 832) == (1152, 832)
    assert dtu_test_size(1600, 1200, 1152, 864) == (1152, 832)
    assert dtu_test_size(W, H, 1152, 832) == (W, H)
    _, info = scene
    s = make(scene, "dtu_test", max_w=256, max_h=192)[2]
    assert s["images"].shape[-2:] == (192, 256)
    expected = np.array(info["intrinsics"]) * np.array([[256 / W], [192 / H], [1]])
    np.testing.assert_allclose(s["intrinsics"][1].numpy(), expected, rtol=1e-6)
    d_min, interval = info["depth_ranges"][2][:2]
    torch.testing.assert_close(s["depth_range"], torch.tensor([d_min, d_min + 191 * interval * 1.06]))
    padded = make(scene, "dtu_test", num_views=8)[0]
    srcs = info["pairs"][0]
    assert padded["view_ids"].tolist() == [0, *srcs, srcs[0], srcs[0]]


def test_generic_resize_keeps_geometry(scene):
    """Resized under 256x192 (one scale 0.75, then 64-multiples: 192x192), K rows are scaled by 0.6 and
    0.75, and the resized GT of the reference reprojects onto the resized GT of its sources."""
    _, info = scene
    assert fit_size(TNT_W, TNT_H, 1216, 896) == (1216, 640) and fit_size(1000, 750, None, None) == (960, 704)
    ds = make(scene, "generic", max_w=256, max_h=192)
    s = ds[0]
    assert_sample_format(s, 3, 192, 192, True)
    expected = np.array(info["intrinsics"]) * np.array([[192 / W], [192 / H], [1]])
    np.testing.assert_allclose(s["intrinsics"][0].numpy(), expected, rtol=1e-6)
    torch.testing.assert_close(s["depth_range"], torch.tensor(info["depth_ranges"][0][::3]))
    K, E = s["intrinsics"].numpy(), s["extrinsics"].numpy()
    for i, src in enumerate(s["view_ids"][1:].tolist(), start=1):
        src_gt = ds[src]["depth_gt"][-1]
        assert reprojection_agreement(s["depth_gt"][-1], K[0], E[0], src_gt, K[i], E[i]) > 0.9
    assert nearest_resize(np.arange(16.0).reshape(4, 4), 2, 2).tolist() == [[0, 2], [8, 10]]


# --------------------------------------------------------------------------------------------------
# BlendedMVS, Tanks and Temples


def test_blendedmvs_normalisation_and_mask(scene):
    """f = 100 / d_min of view 0 whatever sample is read first; range = f * file (d_min, d_max) of the
    reference; GT = PFM * f; mask = d_min <= GT <= d_max; translations * f; train adds one scale s."""
    root, info = scene
    f = 100.0 / info["depth_ranges"][0][0]
    late, early = make(scene, "blendedmvs", mode="val"), make(scene, "blendedmvs", mode="val")
    s = late[4]  # the first sample this dataset reads has reference 4, the other's has reference 0
    early[0]
    assert_same_sample(s, early[4])
    d_min, d_max = info["depth_ranges"][4][0] * f, info["depth_ranges"][4][3] * f
    torch.testing.assert_close(s["depth_range"], torch.tensor([d_min, d_max]))
    depth = read_pfm(root / "generic/depths/00000004.pfm") * np.float32(f)
    np.testing.assert_allclose(s["depth_gt"][-1].numpy(), depth, rtol=1e-6)
    np.testing.assert_array_equal(
        s["mask"][-1].numpy(), ((depth >= d_min) & (depth <= d_max)).astype(np.float32)
    )
    E4 = torch.tensor(info["extrinsics"][4], dtype=torch.float32)
    torch.testing.assert_close(s["extrinsics"][0][:3, 3], E4[:3, 3] * f)
    t = make(scene, "blendedmvs", mode="train")[4]
    scale = float(t["depth_range"][0] / s["depth_range"][0])
    assert 0.8 <= scale <= 1.25
    torch.testing.assert_close(t["depth_gt"][-1], s["depth_gt"][-1] * scale)
    torch.testing.assert_close(t["edge_images"], s["edge_images"])
    with pytest.raises(ValueError, match="no samples"):  # every view has 5 sources: all skipped
        make(scene, "blendedmvs", num_views=7)


def test_tanks_crop_and_resize_rules(scene):
    """Family: rows 28..1051 of 1920x1080, c_y - 28; Panther: 1216x640, K rows x 1216/1920 and 640/1080;
    range = the file's d_min, d_max; too few sources is an error unless padding is asked for."""
    root, info = scene
    family = make(scene, "tanks")[1]
    cam = read_cam_file(root / "tnt/intermediate/Family/cams_1/00000001_cam.txt", depth_line="min_max")
    expected = cam.intrinsic.copy()
    expected[1, 2] -= 28
    np.testing.assert_allclose(family["intrinsics"][0].numpy(), expected, rtol=1e-6)
    image = read_image(root / "tnt/intermediate/Family/images/00000001.jpg")
    np.testing.assert_array_equal(family["images"][0].permute(1, 2, 0).numpy(), image[28:1052])
    torch.testing.assert_close(family["depth_range"], torch.tensor([cam.depth_min, 900.0]))
    panther = make(scene, "tanks", scans=["Panther"])[1]
    assert panther["images"].shape[-2:] == (640, 1216)
    scaled = cam.intrinsic * np.array([[1216 / TNT_W], [640 / TNT_H], [1]])
    np.testing.assert_allclose(panther["intrinsics"][0].numpy(), scaled, rtol=1e-6)
    crop, K = center_crop_to_multiple(np.zeros((300, 200, 3)), np.eye(3))
    assert crop.shape == (256, 192, 3) and (K[0, 2], K[1, 2]) == (-4, -22)
    with pytest.raises(ValueError, match=r"new_pair\.txt: scan Family view 0 has 5 source views.*needs 6"):
        make(scene, "tanks", num_views=7)
    assert make(scene, "tanks", num_views=7, pad_sources=True)[0]["images"].shape[0] == 7


# --------------------------------------------------------------------------------------------------
# Randomness and augmentation


@pytest.mark.parametrize(
    "name, cfg", [("dtu_train", {}), ("blendedmvs", {}), ("generic", {"augment": "dtu"})]
)
def test_train_randomness_is_reproducible(scene, name, cfg):
    """Train samples depend only on (seed, epoch, index): equal for equal seeds whatever the global RNG
    state, different across seeds and epochs; the global NumPy/torch RNGs are not consumed."""
    a, b, c = (
        make(scene, name, mode="train", seed=seed, scale_range=(0.8, 1.25), **cfg) for seed in (0, 0, 1)
    )
    np.random.seed(123)
    state, torch_state = np.random.get_state()[1].copy(), torch.get_rng_state()
    sa = a[2]
    np.testing.assert_array_equal(np.random.get_state()[1], state)
    assert torch.equal(torch.get_rng_state(), torch_state)
    np.random.seed(7)
    assert_same_sample(sa, b[2])
    assert not torch.equal(sa["images"], c[2]["images"])
    a.set_epoch(1)
    assert not torch.equal(sa["images"], a[2]["images"])
    assert sa["images"].dtype == torch.float32 and sa["edge_images"].dtype == torch.uint8
    assert not torch.equal(sa["images"][0], unit_images(sa["edge_images"]))


def test_augmentations_known_answers():
    """On uint8 RGB: identity factors and gamma 1 give img / 255; brightness 0.5 halves (rounded); a
    hue turn of 1/3 maps red to green; gamma is x ** g; motion-blur kernels sum to 1 along their
    direction and kernel size 1 is the identity."""
    img = np.random.default_rng(0).integers(0, 256, (8, 9, 3), dtype=np.uint8)
    out = apply_color_jitter(img, JitterParams((3, 0, 2, 1), (1.0, 1.0, 1.0, 0.0), 1.0))
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, img / 255.0, atol=1e-7)
    dark = apply_color_jitter(img, JitterParams((0, 1, 2, 3), (0.5, 1.0, 1.0, 0.0), 1.0))
    np.testing.assert_allclose(dark, np.rint(img * 0.5) / 255.0, atol=1e-7)
    red = np.zeros((2, 2, 3), np.uint8)
    red[..., 0] = 255
    assert np.abs(adjust_hue(red, 1 / 3).astype(int) - [0, 255, 0]).max() <= 8
    gamma = apply_color_jitter(img, JitterParams((0, 1, 2, 3), (1, 1, 1, 0), 1.1))
    np.testing.assert_allclose(gamma, (img / 255.0) ** 1.1, atol=1e-6)
    k = motion_blur_kernel("diag_up", 3)
    assert k.sum() == pytest.approx(1.0) and k[2, 0] > 0 and k[0, 0] == 0
    flt = img / np.float32(255)
    np.testing.assert_array_equal(motion_blur(flt, np.random.default_rng(0), max_kernel_size=1), flt)


# --------------------------------------------------------------------------------------------------
# Malformed inputs


@pytest.fixture()
def copies(scene, tmp_path):
    """Writable copies of the DTU layouts and of the BlendedMVS scan."""
    root = scene[0]
    for sub in ("dtu_training", "dtu_test", "blendedmvs"):
        shutil.copytree(root / sub, tmp_path / sub)
    return tmp_path


def test_missing_files_name_the_file(copies):
    """A missing image, camera or depth map read while loading is a FileNotFoundError naming it."""
    with pytest.raises(FileNotFoundError, match="scan2"):
        build_dataset("dtu_train", root=copies / "dtu_training", scans=["scan2"])
    test = build_dataset("dtu_test", root=copies / "dtu_test", scans=["scan1"], num_views=3)
    (copies / "dtu_test/scan1/images/00000000.jpg").unlink()
    with pytest.raises(FileNotFoundError, match=r"00000000\.jpg"):
        test[0]
    train = build_dataset("dtu_train", root=copies / "dtu_training", scans=["scan1"], num_views=3, mode="val")
    (copies / "dtu_training/Cameras/train/00000000_cam.txt").unlink()
    with pytest.raises(FileNotFoundError, match=r"00000000_cam\.txt"):
        train[0]
    (copies / "dtu_training/Depths_raw/scan1/depth_map_0001.pfm").unlink()
    with pytest.raises(FileNotFoundError, match=r"depth_map_0001\.pfm"):
        train[7]


def test_malformed_files_name_the_file(copies):
    """A cam file with a wrong value count and a truncated PFM are MVSFormatErrors naming the file; a
    pair.txt naming a view without files fails at construction, naming pair.txt and the view."""
    cam = copies / "dtu_test/scan1/cams/00000001_cam.txt"
    lines = cam.read_text().split("\n")
    lines[2] += " 7.0"
    cam.write_text("\n".join(lines))
    test = build_dataset("dtu_test", root=copies / "dtu_test", scans=["scan1"], num_views=3)
    with pytest.raises(MVSFormatError, match=r"00000001_cam\.txt line 3: expected 4 numbers"):
        test[1]
    pfm = copies / "blendedmvs/bmvs1/rendered_depth_maps/00000002.pfm"
    pfm.write_bytes(pfm.read_bytes()[:-100])
    bmvs = build_dataset("blendedmvs", root=copies / "blendedmvs", scans=["bmvs1"], num_views=3, mode="val")
    with pytest.raises(MVSFormatError, match=r"00000002\.pfm: expected \d+ bytes"):
        bmvs[2]
    pair = copies / "dtu_training/Cameras/pair.txt"
    pair.write_text(pair.read_text().replace(f"{NUM_VIEWS}\n", f"{NUM_VIEWS + 1}\n", 1) + "9\n1 0 1.0\n")
    with pytest.raises(MVSFormatError, match=r"pair\.txt: view 9 .*does not exist"):
        build_dataset("dtu_train", root=copies / "dtu_training", scans=["scan1"])


def test_mismatched_image_sizes_are_errors(copies):
    """Loaders that do not resize each view refuse a source whose size differs from the reference's."""
    path = copies / "dtu_training/Rectified/scan1_train"
    src = read_image(path / "rect_001_3_r5000.png")
    write_image(path / "rect_001_3_r5000.png", src[:128])
    train = build_dataset("dtu_train", root=copies / "dtu_training", scans=["scan1"], num_views=6, mode="val")
    with pytest.raises(ValueError, match=r"rect_001_3_r5000\.png: image is 320x128.*is 320x256"):
        train[1 * 7 + 3]
    jpg = copies / "blendedmvs/bmvs1/blended_images/00000000.jpg"
    write_image(jpg, read_image(jpg)[:, :192])
    bmvs = build_dataset("blendedmvs", root=copies / "blendedmvs", scans=["bmvs1"], num_views=6, mode="val")
    with pytest.raises(ValueError, match=r"00000000\.jpg: image is 192x256"):
        bmvs[1]


def test_scan_lists_and_view_counts(copies):
    """Empty scan lists and list files are errors; a list file works like a list; too many views for
    the DTU training pair file names the scan, the view and the counts."""
    root = copies / "dtu_training"
    with pytest.raises(ValueError, match="empty scan list"):
        build_dataset("dtu_train", root=root, scans=[])
    (copies / "empty.txt").write_text("\n# nothing\n")
    with pytest.raises(ValueError, match=r"empty\.txt: the scan list file is empty"):
        build_dataset("dtu_train", root=root, scans=str(copies / "empty.txt"))
    (copies / "list.txt").write_text("scan1\n")
    assert len(build_dataset("dtu_train", root=root, scans=str(copies / "list.txt"))) == NUM_VIEWS * 7
    with pytest.raises(
        ValueError, match=r"scan \(all scans\) view 0 has 5 source views, num_views=7 needs 6"
    ):
        build_dataset("dtu_train", root=root, scans=["scan1"], num_views=7)


def test_shipped_split_lists():
    """The split lists of datasets/ parse with the counts of the reference (DTU 79/18/22, disjoint;
    BlendedMVS val 7; TnT 8 + 6 scenes)."""
    lists = Path(__file__).resolve().parents[1] / "datasets"
    dtu = {name: read_scan_list(lists / f"dtu/{name}.txt") for name in ("train", "val", "test")}
    assert [len(dtu[n]) for n in ("train", "val", "test")] == [79, 18, 22]
    assert len(set().union(*dtu.values())) == 119 and all(s.startswith("scan") for s in dtu["test"])
    assert len(read_scan_list(lists / "blendedmvs/val.txt")) == 7
    assert len(read_scan_list(lists / "tnt/intermediate.txt")) == 8
    assert "Courtroom" in read_scan_list(lists / "tnt/advanced.txt")
