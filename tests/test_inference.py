"""Tests for monomvsnet.inference / test.py on one tiny synthetic scene (rendered once per session).

The scene is rendered at 160x128 in the generic and DTU-test layouts; both loaders resize it to 128x128
(the network needs multiples of 64), so the written cams must carry the rescaled intrinsics. The network
runs with random weights, single-threaded (``compute.threads=1``) so that runs can be compared bit for bit.
"""

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
import torch
from helpers import record_mallopt
from torch.utils.data import default_collate

from monomvsnet import ModelConfig, MonoMVSNet
from monomvsnet.config.io import ConfigError, load_config
from monomvsnet.data.cams import read_cam_file
from monomvsnet.data.io import read_image, read_pfm
from monomvsnet.data.pairs import read_pair_file
from monomvsnet.inference.cli import cli_main
from monomvsnet.inference.config import (
    InferenceConfig,
    build_test_dataset,
    confidence_mode,
    load_inference_config,
)
from monomvsnet.inference.runner import run_inference
from monomvsnet.inference.runtime import build_runner
from monomvsnet.models.checkpoint import save_model_checkpoint
from monomvsnet.models.stage import final_confidence
from monomvsnet.synthetic.scene import build_scene, scene_mesh
from monomvsnet.utils import malloc

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs"
W, H, NUM_VIEWS = 160, 128, 4
OUT_H, OUT_W = 128, 128  # generic: 160 floored to 128 (x scale 0.8); dtu_test: the same rule
COMMON = ["weights.random=true", "num_workers=0", "compute.threads=1"]


@pytest.fixture(scope="module")
def scene(synthetic_scene):
    return synthetic_scene(seed=0, num_views=NUM_VIEWS, width=W, height=H, layouts=("generic", "dtu_test"))


def generic_run(scene: Path, out: Path, *extra: str) -> InferenceConfig:
    overrides = [f"dataset.root={scene / 'generic'}", f"output_dir={out}", *COMMON, *extra]
    return load_inference_config(CONFIGS / "generic_test.yaml", overrides)


@pytest.fixture(scope="module")
def base_run(scene, tmp_path_factory):
    """Single process, batch size 1: the reference output of the other tests."""
    out = tmp_path_factory.mktemp("base")
    cfg = generic_run(scene, out)
    with pytest.MonkeyPatch.context() as mp:
        mallopt_calls = record_mallopt(mp)
        summary = run_inference(cfg)
    assert mallopt_calls == []  # see test_malloc_policy_is_the_entry_points
    return cfg, out, summary


def inference_model(cfg: InferenceConfig) -> MonoMVSNet:
    """The network run_inference builds (its runtime step, over the project's one builder)."""
    return build_runner(cfg)


@pytest.fixture(scope="module")
def model(base_run):
    return inference_model(base_run[0])


def forward_single_threaded(model: MonoMVSNet, sample: dict) -> dict:
    batch = default_collate([sample])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.inference_mode():
            return model(
                batch["images"],
                batch["intrinsics"],
                batch["extrinsics"],
                batch["depth_range"],
                edge_images=batch["edge_images"],
            )
    finally:
        torch.set_num_threads(threads)


def output_files(out: Path) -> dict[str, bytes]:
    """Every file under ``out`` except timing.json, config.yaml and the ownership marker (they name the run
    and its time), by relative path."""
    return {
        str(p.relative_to(out)): p.read_bytes()
        for p in sorted(out.rglob("*"))
        if p.is_file() and p.name not in ("timing.json", "config.yaml", ".monomvsnet.json")
    }


def test_writes_the_fusion_layout_and_pfms_equal_the_model_output(scene, base_run, model):
    """Each reference view gets depth/confidence PFM+PNG, cams and image; PFMs equal the model output."""
    cfg, out, summary = base_run
    folder = out / "generic"
    refs = [ref for ref, _ in read_pair_file(scene / "generic" / "pair.txt")]
    assert (folder / "pair.txt").read_bytes() == (scene / "generic" / "pair.txt").read_bytes()
    for ref in refs:
        name = f"{ref:08d}"
        for rel in ("depth_est/{}.pfm", "depth_est/{}.png", "confidence/{}.pfm", "confidence/{}.png"):
            assert (folder / rel.format(name)).is_file(), rel
        assert read_pfm(folder / "depth_est" / f"{name}.pfm").shape == (OUT_H, OUT_W)
        assert read_image(folder / "images" / f"{name}.jpg").shape == (OUT_H, OUT_W, 3)
        assert cv2.imread(str(folder / "depth_est" / f"{name}.png")).shape == (OUT_H, OUT_W, 3)
    assert summary["views"] == len(refs) and summary["seconds_per_view"] > 0
    assert (out / "timing.json").is_file() and (out / "config.yaml").is_file()

    dataset = build_test_dataset(cfg.dataset)
    for index in (0, len(dataset) - 1):
        sample = dataset[index]
        pred = forward_single_threaded(model, sample)
        name = f"{sample['ref_id']:08d}"
        assert np.array_equal(read_pfm(folder / "depth_est" / f"{name}.pfm"), pred["depth"][0].numpy())
        assert np.array_equal(read_pfm(folder / "confidence" / f"{name}.pfm"), pred["confidence"][0].numpy())
        assert sample["images"].dtype == torch.uint8  # the processed image's pixels, as the network read them
        processed = sample["images"][0].permute(1, 2, 0).numpy()
        ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(processed, cv2.COLOR_RGB2BGR))  # OpenCV quality 95
        assert ok and (folder / "images" / f"{name}.jpg").read_bytes() == jpeg.tobytes()


def test_written_cams_describe_the_processed_resolution(scene, base_run):
    """GT depth processed by the loader, back-projected with the written cams, lies on the scene's mesh;
    with the dataset's own (160x128) K it does not. The written K is the file's, rescaled by 128/160."""
    cfg, out, _ = base_run
    gt_set = build_test_dataset(cfg.dataset)  # the generic loader also reads depths/ (processed GT)
    raycaster = o3d.t.geometry.RaycastingScene()
    raycaster.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(scene_mesh(build_scene(seed=0))))

    def on_surface_fraction(depth: np.ndarray, K: np.ndarray, E: np.ndarray) -> float:
        v, u = np.nonzero(depth > 0)
        z = depth[v, u].astype(np.float64)
        cam = np.linalg.inv(K) @ np.stack([u * z, v * z, z])
        world = (E[:3, :3].T @ (cam - E[:3, 3:])).T.astype(np.float32)
        return float((raycaster.compute_distance(o3d.core.Tensor(world)).numpy() < 0.5).mean())  # mm

    for index in range(len(gt_set)):
        sample = gt_set[index]
        name = f"{sample['ref_id']:08d}_cam.txt"
        written = read_cam_file(out / "generic" / "cams" / name)
        original = read_cam_file(scene / "generic" / "cams" / name)
        expected_K = original.intrinsic * np.array([[OUT_W / W], [OUT_H / H], [1.0]])
        assert np.allclose(written.intrinsic, expected_K, rtol=1e-6)
        assert np.allclose(written.extrinsic, original.extrinsic, atol=1e-4)
        gt = sample["depth_gt"][-1].numpy()
        assert gt.shape == (OUT_H, OUT_W)
        assert on_surface_fraction(gt, written.intrinsic, written.extrinsic) > 0.95
        assert on_surface_fraction(gt, original.intrinsic, original.extrinsic) < 0.8


def test_batch_of_three_writes_the_same_views_as_batch_of_one(scene, base_run, tmp_path):
    """B=3 (one full and one partial batch) writes identical cams/images/pairs, and depth PFMs equal to B=1
    up to floating-point reordering (batched kernels round differently; with random weights a few
    near-tied WTA pixels may flip)."""
    _, base_out, _ = base_run
    cfg = generic_run(scene, tmp_path, "batch_size=3")
    run_inference(cfg)
    a, b = output_files(base_out), output_files(tmp_path)
    assert a.keys() == b.keys()
    for rel in a:
        if rel.endswith((".txt", ".jpg")):
            assert a[rel] == b[rel], rel
    for rel in (r for r in a if r.startswith("generic/depth_est/") and r.endswith(".pfm")):
        d1, d3 = read_pfm(base_out / rel), read_pfm(tmp_path / rel)
        close = np.abs(d1 - d3) <= 1e-4 * np.abs(d1)
        assert close.mean() > 0.97, rel
        c1, c3 = (
            read_pfm(base_out / rel.replace("depth_est", "confidence")),
            read_pfm(tmp_path / rel.replace("depth_est", "confidence")),
        )
        assert np.abs(c1 - c3)[close].max() < 1e-3


@pytest.mark.slow
def test_torchrun_two_processes_give_the_single_process_files(scene, base_run, tmp_path):
    """``torchrun --nproc_per_node=2 test.py`` (gloo, CPU) splits the views; the files are byte-identical."""
    _, base_out, _ = base_run
    out = tmp_path / "dist"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "test.py"]
    cmd += ["--config", "configs/generic_test.yaml", f"dataset.root={scene / 'generic'}", f"output_dir={out}"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd + COMMON, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert output_files(out) == output_files(base_out)
    timing = (out / "timing.json").read_text()
    assert '"world_size": 2' in timing and f'"views": {NUM_VIEWS}' in timing


def test_product_confidence_on_the_dtu_test_layout(scene, model, tmp_path):
    """confidence=product writes c1*c2*c3*c4, each stage bilinearly upsampled (cv2 INTER_LINEAR agrees)."""
    overrides = [f"dataset.root={scene / 'dtu_test'}", "dataset.scans=[scan1]", f"output_dir={tmp_path}"]
    cfg = load_inference_config(CONFIGS / "dtu_test.yaml", overrides + COMMON + ["confidence=product"])
    run_inference(cfg)
    sample = build_test_dataset(cfg.dataset)[0]
    pred = forward_single_threaded(model, sample)
    written = read_pfm(tmp_path / "scan1" / "confidence" / f"{sample['ref_id']:08d}.pfm")
    assert written.shape == (OUT_H, OUT_W)
    assert np.array_equal(written, final_confidence(pred, "product")[0].numpy())
    with_cv2 = np.ones((OUT_H, OUT_W), np.float32)
    for stage in pred["stages"]:
        with_cv2 *= cv2.resize(stage["confidence"][0].numpy(), (OUT_W, OUT_H), interpolation=cv2.INTER_LINEAR)
    assert np.allclose(written, with_cv2, atol=1e-6)
    assert not np.allclose(written, pred["confidence"][0].numpy())
    assert (tmp_path / "scan1" / "pair.txt").read_bytes() == (scene / "dtu_test/scan1/pair.txt").read_bytes()


def test_confidence_modes_and_the_lighthouse_exception():
    """'final' is the stage-4 map; scenes in confidence_final_scenes use it even in 'product' mode."""
    g = torch.Generator().manual_seed(0)
    stages = [{"confidence": torch.rand(2, 8 // f, 12 // f, generator=g)} for f in (8, 4, 2, 1)]
    out = {"confidence": stages[-1]["confidence"], "stages": stages}
    assert torch.equal(final_confidence(out, "final"), stages[-1]["confidence"])
    product = final_confidence(out, "product")
    assert product.shape == (2, 8, 12) and torch.all(product <= stages[-1]["confidence"] + 1e-7)
    cfg = load_config(InferenceConfig, CONFIGS / "tnt_intermediate.yaml")
    assert confidence_mode(cfg, "Lighthouse") == "final" and confidence_mode(cfg, "Family") == "product"


@pytest.mark.parametrize(
    "name, expected",
    [
        ("dtu_test.yaml", {"name": "dtu_test", "num_views": 5, "ndepths": (8, 8, 4, 4), "norm": "imagenet"}),
        (
            "tnt_intermediate.yaml",
            {"name": "tanks", "num_views": 21, "ndepths": (8, 8, 4, 4), "norm": "none"},
        ),
        ("tnt_advanced.yaml", {"name": "tanks", "num_views": 21, "ndepths": (16, 8, 4, 4), "norm": "none"}),
        (
            "generic_test.yaml",
            {"name": "generic", "num_views": 5, "ndepths": (8, 8, 4, 4), "norm": "imagenet"},
        ),
        (
            "blendedmvs_val.yaml",
            {"name": "blendedmvs", "num_views": 9, "ndepths": (8, 8, 4, 4), "norm": "none"},
        ),
        ("eth3d_test.yaml", {"name": "eth3d", "num_views": 7, "ndepths": (8, 8, 4, 4), "norm": "none"}),
    ],
)
def test_presets_load_and_require_root_and_output(name, expected):
    """Each preset loads with the documented settings; dataset.root and output_dir are required."""
    with pytest.raises(ConfigError, match=r"dataset\.root.*output_dir|output_dir.*dataset\.root"):
        load_inference_config(CONFIGS / name, ["weights.random=true"])
    cfg = load_inference_config(CONFIGS / name, ["dataset.root=/x", "output_dir=/y", "weights.random=true"])
    assert (cfg.dataset.name, cfg.loader_config().num_views) == (expected["name"], expected["num_views"])
    model = ModelConfig(**{**ModelConfig().to_dict(), **cfg.model})  # over the released config
    assert model.ndepths == expected["ndepths"] and model.input_norm == expected["norm"]
    assert cfg.model["ndepths"] == expected["ndepths"]  # the preset sets it


def test_missing_weights_and_unknown_keys_are_config_errors():
    """No checkpoint and no weights.random, both at once, or an unknown key: ConfigError naming the fix."""
    base = ["dataset.root=/x", "output_dir=/y"]
    with pytest.raises(ConfigError, match="weights.random=true"):
        load_inference_config(CONFIGS / "generic_test.yaml", base)
    with pytest.raises(ConfigError, match="exclude"):
        load_inference_config(
            CONFIGS / "generic_test.yaml", base + ["weights.random=true", "weights.checkpoint=a.ckpt"]
        )
    with pytest.raises(ConfigError, match="dataset.bogus"):
        load_inference_config(
            CONFIGS / "generic_test.yaml", base + ["weights.random=true", "dataset.bogus=1"]
        )


def test_unwritable_output_dir_fails_before_data_or_weights_are_read(tmp_path):
    """An output_dir that cannot be created is reported first (the dataset root does not even exist)."""
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    overrides = ["dataset.root=/does/not/exist", f"output_dir={blocker / 'out'}", "weights.random=true"]
    cfg = load_inference_config(CONFIGS / "generic_test.yaml", overrides)
    with pytest.raises(ConfigError, match="output_dir=.*not a writable folder"):
        run_inference(cfg)


LIGHT = ModelConfig(use_mono_feature=False, mono_sampling=False, return_mono_depth=False)  # no DA-V2, no TEED


def test_checkpoint_for_another_stage_configuration_names_keys_and_config_fields(tmp_path):
    """An authors'-style checkpoint (no config) of other group_channels fails naming reg keys and model.*."""
    torch.manual_seed(0)
    other = MonoMVSNet(ModelConfig(**{**LIGHT.to_dict(), "group_channels": (8, 8, 8, 8)}))
    path = tmp_path / "other.ckpt"
    torch.save({"model": other.state_dict(), "epoch": 1}, path)
    cfg = load_config(
        InferenceConfig, None, ["dataset.root=/x", "output_dir=/y", f"weights.checkpoint={path}"]
    )
    cfg.model = LIGHT.to_dict()
    with pytest.raises(ConfigError, match=r"(?s)shape mismatches.*reg\.2.*model\.group_channels"):
        inference_model(cfg)


def test_our_checkpoint_config_is_kept_unless_the_run_sets_a_field(tmp_path):
    """Our checkpoints rebuild their stored model config; a model.* field set by the run overrides it."""
    torch.manual_seed(0)
    stored = ModelConfig(**{**LIGHT.to_dict(), "group_channels": (8, 8, 8, 8)})
    path = tmp_path / "ours.ckpt"
    save_model_checkpoint(MonoMVSNet(stored), path)
    cfg = load_config(
        InferenceConfig, None, ["dataset.root=/x", "output_dir=/y", f"weights.checkpoint={path}"]
    )
    cfg.model = {"ndepths": (16, 8, 4, 4)}
    model = inference_model(cfg)
    assert model.config.group_channels == (8, 8, 8, 8) and model.config.ndepths == (16, 8, 4, 4)
    assert model.mono is None
    cfg.model = {"group_channels": (8, 8, 4, 4)}
    with pytest.raises(ConfigError, match="model.group_channels"):
        inference_model(cfg)


def test_checkpoint_without_backbones_needs_their_weight_files(model, tmp_path):
    """A checkpoint without 'mono.*' keys asks for weights.mono; with the file it loads both parts."""
    state = model.state_dict()
    path = tmp_path / "no_mono.ckpt"
    torch.save({"model": {k: v for k, v in state.items() if not k.startswith("mono.")}}, path)
    torch.save(model.mono.state_dict(), tmp_path / "depth_anything_v2_vits.pth")
    cfg = load_config(
        InferenceConfig, None, ["dataset.root=/x", "output_dir=/y", f"weights.checkpoint={path}"]
    )
    with pytest.raises(ConfigError, match="no 'mono.\\*' weights: set weights.mono="):
        inference_model(cfg)
    cfg.weights.mono = str(tmp_path / "depth_anything_v2_vits.pth")
    cfg.seed = 1  # other random weights: everything must come from the two files
    loaded = inference_model(cfg)
    for key, value in loaded.state_dict().items():
        assert torch.equal(value, state[key]), key


def test_cli_reports_a_mismatching_checkpoint_with_the_config_hint(scene, tmp_path):
    """``python test.py`` exits with status 2 and prints the mismatching keys and the model.* hint."""
    torch.manual_seed(0)
    path = tmp_path / "other.ckpt"
    torch.save(
        {
            "model": MonoMVSNet(
                ModelConfig(**{**LIGHT.to_dict(), "group_channels": (8, 8, 8, 8)})
            ).state_dict()
        },
        path,
    )
    cmd = [
        sys.executable,
        "test.py",
        "--config",
        "configs/generic_test.yaml",
        f"dataset.root={scene / 'generic'}",
    ]
    cmd += [f"output_dir={tmp_path / 'out'}", f"weights.checkpoint={path}", "model.use_mono_feature=false"]
    cmd += ["model.mono_sampling=false", "model.return_mono_depth=false", "num_workers=0"]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2
    assert "shape mismatches" in proc.stderr and "model.group_channels" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_malloc_policy_is_the_entry_points(base_run, tmp_path, monkeypatch):
    """run_inference leaves glibc's malloc settings alone (base_run checks it on a whole run); the CLI
    entry (test.py, monomvsnet-test) fixes the mmap threshold and asks for huge pages, even before it
    reads its arguments (so before any model is built)."""
    calls = record_mallopt(monkeypatch)
    monkeypatch.setattr(malloc, "huge_pages", lambda: calls.append("huge_pages") or True)
    assert cli_main(["--config", str(tmp_path / "missing.yaml")]) == 2
    # M_MMAP_THRESHOLD (monomvsnet.utils.malloc.fixed_mmap_threshold), then monomvsnet.utils.malloc.huge_pages
    assert calls == [(-3, 16 << 20), "huge_pages"]
