"""Tests of depth-map fusion (monomvsnet.fusion, fusion.py): known answers on a fronto-parallel plane, the
batched kernel against an explicit per-level evaluation, and fusion of the synthetic scene's GT depth
evaluated with the DTU protocol."""

import logging
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import plyfile
import pytest
import torch
import torch.nn.functional as F
from helpers import random_views, record_mallopt, write_inputs

from monomvsnet.config.io import ConfigError
from monomvsnet.data.cams import read_cam_file
from monomvsnet.data.io import read_image, read_pfm
from monomvsnet.eval.dtu import evaluate_scan
from monomvsnet.fusion.cli import cli_main
from monomvsnet.fusion.config import (
    DynamicFusionConfig,
    FusionConfig,
    FusionError,
    NormalFusionConfig,
    dynamic_rule,
    load_fusion_config,
    normal_rule,
    rule_for_scan,
)
from monomvsnet.fusion.kernel import LevelCounter, LevelIndex, fuse_view
from monomvsnet.fusion.scan import fuse_scan, run_fusion
from monomvsnet.geometry import projection_matrix

REPO = Path(__file__).resolve().parents[1]
W, H, V = 160, 128, 16


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see conftest.one_torch_thread


# ----------------------------------------------------------------------------------------------------
# Helpers


def plane_views(eps: float, conf: float, width: int = 64, height: int = 48):
    """Reference at the origin, two sources shifted by -/+100 mm in x, fronto-parallel plane at 600 mm.

    With f = 60 the sources see every point 10 px to the left / right. The source depth maps are
    600 (1 + eps), so rel = eps exactly and dist = 10 eps / (1 + eps) px.
    """
    f, depth = 60.0, 600.0
    K = torch.tensor([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], dtype=torch.float64)
    E = torch.eye(4, dtype=torch.float64).repeat(3, 1, 1)
    E[1, 0, 3], E[2, 0, 3] = -100.0, 100.0
    P = projection_matrix(K.expand(3, 3, 3), E)
    ref = torch.full((height, width), depth)
    src = torch.full((2, height, width), depth * (1 + eps))
    return ref, torch.full((height, width), conf), P[0], src, P[1:]


def naive_fuse(ref_depth, conf, ref_P, src, src_P, rule):
    """The authors' consistency check and level rules written out per source and per level, in float64."""
    h, w = ref_depth.shape
    v, u = torch.meshgrid(
        torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij"
    )
    d = ref_depth.double()
    counts = torch.zeros(len(rule.dist), h, w, dtype=torch.int64)
    depth_sum = torch.zeros(h, w, dtype=torch.float64)
    for s in range(len(src)):
        X = torch.stack([u * d, v * d, d, torch.ones_like(d)], -1) @ (src_P[s] @ torch.inverse(ref_P)).T
        xs, ys = X[..., 0] / X[..., 2], X[..., 1] / X[..., 2]
        grid = torch.stack([xs / ((w - 1) / 2) - 1, ys / ((h - 1) / 2) - 1], -1)[None]
        ds = F.grid_sample(src[s][None, None].double(), grid, align_corners=True)[0, 0]
        Y = torch.stack([xs * ds, ys * ds, ds, torch.ones_like(ds)], -1) @ (ref_P @ torch.inverse(src_P[s])).T
        z = Y[..., 2]
        dist = torch.hypot(Y[..., 0] / z - u, Y[..., 1] / z - v)
        rel = (z - d).abs() / d
        for level, (dt, rt) in enumerate(zip(rule.dist, rule.rel)):
            passed = (dist < dt) & (rel < rt)
            counts[level] += passed
        depth_sum += torch.where(passed, z, 0.0)
    geo = torch.zeros(h, w, dtype=torch.bool)
    for level, need in enumerate(rule.min_count):
        geo |= counts[level] >= need
    geo &= d > 0
    fused = (depth_sum + d) / (counts[-1] + 1)
    if rule.conf_override is not None:
        fused = torch.where(conf > rule.conf_override, d, fused)
    photo = conf > rule.conf
    return {"depth": fused, "photo": photo, "geo": geo, "final": photo & geo}


# ----------------------------------------------------------------------------------------------------
# Rules, thresholds and the kernel


def test_dynamic_rule_thresholds():
    """DTU levels i = 1..10: dist < i/2, rel < log10(max(i, 1.05))/1000, i sources; TnT: linear in i."""
    rule = dynamic_rule(DynamicFusionConfig())
    assert rule.dist == tuple(i * 0.5 for i in range(1, 11))
    assert rule.rel[0] == pytest.approx(2.1189e-5, rel=1e-4) and rule.rel[1] == pytest.approx(
        3.0103e-4, rel=1e-4
    )
    assert rule.rel[-1] == pytest.approx(1e-3) and rule.min_count == tuple(range(1, 11))
    tnt = dynamic_rule(
        DynamicFusionConfig(threshold_law="linear", level_start=2, dist_base=0.125, rel_base=1 / 1500)
    )
    assert (
        tnt.min_count == tuple(range(2, 11))
        and tnt.dist[0] == 0.25
        and tnt.rel[-1] == pytest.approx(10 / 1500)
    )
    assert normal_rule(FusionConfig().normal).dist == (0.25,)


@pytest.mark.parametrize("law", ["log", "linear"])
def test_level_index_equals_strict_comparisons(law):
    """LevelIndex gives the first level l with v < t_l, like searchsorted(right=True), at and next to the
    thresholds, for 0, NaN and inf (NaN and inf fail every level)."""
    rule = dynamic_rule(DynamicFusionConfig(threshold_law=law, rel_base=1 / 1300))
    for thresholds in (rule.dist, rule.rel, (0.25,), (0.001,)):
        t = torch.tensor(thresholds)
        special = torch.tensor([0.0, float("nan"), float("inf")])
        near = torch.cat([t, torch.nextafter(t, torch.tensor(0.0)), torch.nextafter(t, torch.tensor(1.0))])
        v = torch.cat([torch.rand(20000) * 1.3 * t[-1], near, special])
        expected = torch.searchsorted(t, v.nan_to_num(float("inf")), right=True)
        assert torch.equal(LevelIndex(thresholds, v.device, v.dtype)(v).long(), expected)


@pytest.mark.parametrize(
    ("method", "eps", "conf", "geo_expected", "depth_expected"),
    [
        # rel 2e-4 passes level 2 (3.01e-4): 2 sources >= 2 -> consistent; conf 0.6 < 0.75: averaged.
        ("dynamic", 2e-4, 0.6, True, 600 * (1 + 2 * (1 + 2e-4)) / 3),
        # conf 0.9 > 0.75: the reference keeps its own depth.
        ("dynamic", 2e-4, 0.9, True, 600.0),
        # rel 5e-4 first passes level 4 (6.02e-4), where 2 sources are too few.
        ("dynamic", 5e-4, 0.9, False, None),
        ("normal", 5e-4, 0.7, True, 600 * (1 + 2 * (1 + 5e-4)) / 3),
        ("normal", 1.5e-3, 0.7, False, None),  # rel >= 0.001
    ],
)
def test_plane_known_answers(method, eps, conf, geo_expected, depth_expected):
    """Fronto-parallel plane, two sources 10 px to each side with depth x (1 + eps): consistency and the
    fused depth follow the threshold tables; columns whose sources fall outside the image never pass."""
    ref, conf_map, ref_P, src, src_P = plane_views(eps, conf)
    rule = rule_for_scan(FusionConfig(method=method), "")
    out = fuse_view(ref, conf_map, ref_P, src, src_P, rule)
    geo = out["geo"]
    assert torch.equal(geo[:, 11:-11], torch.full_like(geo[:, 11:-11], geo_expected))
    assert not geo[:, :9].any() and not geo[:, -9:].any()  # one source samples outside the image
    assert torch.equal(out["final"], out["photo"] & geo) and bool(out["photo"].all()) == (conf > rule.conf)
    if depth_expected is not None:
        assert torch.allclose(
            out["depth"][:, 11:-11], torch.tensor(depth_expected, dtype=torch.float64), atol=1e-3
        )


@pytest.mark.parametrize(
    ("overrides", "num_sources"),
    [
        ([], 6),
        (["method=normal"], 6),
        (["dynamic.threshold_law=linear", "dynamic.conf_override=null", "dynamic.level_start=2"], 6),
        # TnT advanced: 15 levels and 20 sources need two packed counter words.
        (["dynamic.threshold_law=linear", "dynamic.fusion_view=16", "dynamic.dist_base=0.25"], 20),
    ],
    ids=["dtu_dynamic", "dtu_normal", "tnt_linear", "tnt_advanced_15_levels"],
)
def test_batched_kernel_equals_explicit_levels(overrides, num_sources):
    """In float64, the batched kernel (packed per-level counts of first passing levels, source chunks,
    checking only the photometrically valid pixels) equals the per-source, per-level strict comparisons of
    :func:`naive_fuse`."""
    rule = rule_for_scan(load_fusion_config(None, overrides, "unused"), "")
    views = random_views(num_sources)
    expected = naive_fuse(*views, rule)
    assert expected["final"].sum() > 50 and (~expected["final"]).sum() > 50  # a mixed case
    for chunk, all_pixels in ((6, True), (4, False), (1, False)):
        out = fuse_view(*views, rule, source_chunk=chunk, all_pixels=all_pixels)
        assert torch.equal(out["final"], expected["final"]) and torch.equal(out["photo"], expected["photo"])
        if all_pixels:
            assert torch.equal(out["geo"], expected["geo"])
        m = out["final"]
        assert torch.allclose(out["depth"][m], expected["depth"][m], rtol=0, atol=1e-9)


@pytest.mark.parametrize(
    ("num_levels", "num_sources"), [(1, 1), (10, 10), (10, 15), (15, 16), (12, 31), (20, 40)]
)
def test_level_counter_equals_explicit_counts(num_levels, num_sources):
    """LevelCounter's packed fields give, per pixel, the number of sources with first level <= l and the
    rule test count_l >= min_count_l for every l (min counts of 0, of all sources and above), also when the
    sources arrive in several chunks and the levels span several int64 words."""
    g = torch.Generator().manual_seed(num_levels * 100 + num_sources)
    K = 3000
    first = torch.randint(0, num_levels + 1, (num_sources, K), generator=g, dtype=torch.int32)
    counts = torch.stack([(first <= level).sum(0) for level in range(num_levels)])  # L,K
    # Up to S + 1 (never passes); a 0 anywhere makes every pixel consistent.
    high = torch.randint(1, num_sources + 2, (num_levels,), generator=g)
    for min_count in (high, high.clone().index_fill_(0, torch.tensor([num_levels // 2]), 0)):
        counter = LevelCounter(tuple(min_count.tolist()), num_sources, K, first.device)
        for chunk in first.split(7):
            counter.add(chunk)
        expected = (counts >= min_count[:, None]).any(0)
        assert torch.equal(counter.consistent(), expected)
        assert torch.equal(counter.last_count(), counts[-1])
    assert expected.all()


def test_no_sources_and_float32_close_to_float64():
    """Without sources nothing is consistent; in float32 the masks match float64 up to a few pixels."""
    ref, conf, ref_P, src, src_P = random_views()
    rule = rule_for_scan(FusionConfig(), "")
    empty = fuse_view(ref.float(), conf.float(), ref_P, src[:0].float(), src_P[:0], rule)
    assert not empty["geo"].any()
    exact = fuse_view(ref, conf, ref_P, src, src_P, rule, all_pixels=True)["geo"]
    single = fuse_view(ref.float(), conf.float(), ref_P, src.float(), src_P, rule, all_pixels=True)["geo"]
    assert (exact != single).sum() <= 3


# ----------------------------------------------------------------------------------------------------
# Configs


def test_configs_load_and_tnt_scene_table():
    """The four shipped configs load; the TnT table becomes per-scene rules, unknown keys are errors."""
    dtu = load_fusion_config(REPO / "configs" / "fusion_dtu.yaml", [], "in")
    assert rule_for_scan(dtu, "scan1") == dynamic_rule(DynamicFusionConfig())
    normal = load_fusion_config(REPO / "configs" / "fusion_dtu_normal.yaml", [], "in")
    assert rule_for_scan(normal, "scan1") == normal_rule(FusionConfig().normal)
    tnt = load_fusion_config(REPO / "configs" / "fusion_tnt.yaml", [], "in")
    family = rule_for_scan(tnt, "Family")
    assert family.min_count[0] == 2 and family.dist[0] == 2 / 8 and family.rel[0] == 2 / 1500
    assert family.conf == 0.35 and family.conf_override is None and len(family.dist) == 9
    auditorium = rule_for_scan(tnt, "Auditorium")
    assert auditorium.min_count == tuple(range(1, 16)) and auditorium.conf == 0.1
    assert len(tnt.scenes) == 14 and tnt.ply_name == "{scan}.ply"
    eth3d = load_fusion_config(REPO / "configs" / "fusion_eth3d.yaml", [], "in")
    assert eth3d.method == "normal" and eth3d.ply_name == "{scan}.ply"
    assert rule_for_scan(eth3d, "courtyard") == normal_rule(
        NormalFusionConfig(conf=0.6, dist=1.0, rel=0.01, min_views=2)
    )
    with pytest.raises(ConfigError, match="scenes.Family"):
        load_fusion_config(REPO / "configs" / "fusion_tnt.yaml", ["scenes.Family.bogus=1"], "in")
    with pytest.raises(ConfigError, match="input"):
        load_fusion_config(REPO / "configs" / "fusion_dtu.yaml", [])


# ----------------------------------------------------------------------------------------------------
# The synthetic scene, end to end


@pytest.fixture(scope="module")
def scene(synthetic_scene) -> Path:
    # A 0.2 mm GT voxel keeps (nearly) every back-projected GT pixel, so exact depth can score ~0.
    return synthetic_scene(
        seed=0, num_views=V, width=W, height=H, layouts=("generic", "dtu_eval"), gt_voxel_mm=0.2
    )


@pytest.fixture(scope="module")
def noise_results(scene, tmp_path_factory) -> dict:
    results = {}
    for sigma in (0.0, 0.5, 1.0, 2.0):
        out = tmp_path_factory.mktemp(f"fused_{sigma}")
        write_inputs(scene, out, sigma=sigma)
        extra = ["save_masks=true"] if sigma == 0 else []
        with pytest.MonkeyPatch.context() as mp:
            mallopt_calls = record_mallopt(mp)
            (fused,) = run_fusion(load_fusion_config(REPO / "configs" / "fusion_dtu.yaml", extra, str(out)))
        assert mallopt_calls == []  # see test_malloc_policy_is_the_entry_points
        results[sigma] = (fused, evaluate_scan(fused.ply, scene / "dtu_eval", 1, seed=0))
    return results


def test_gt_depth_fusion_scores_near_zero(noise_results):
    """Fusing the exact depth maps (confidence 1) gives accuracy and completeness below 0.15 mm."""
    fused, score = noise_results[0.0]
    assert fused.ply.name == "mvsnet001_l3.ply" and fused.num_points > 100_000
    assert score.acc < 0.15 and score.comp < 0.15, score


def test_depth_noise_worsens_scores_monotonically(noise_results):
    """Depth noise of 0, 0.5, 1 and 2 mm makes accuracy, completeness and the point count worse in order."""
    scores = [noise_results[s][1] for s in (0.0, 0.5, 1.0, 2.0)]
    counts = [noise_results[s][0].num_points for s in (0.0, 0.5, 1.0, 2.0)]
    assert all(a.acc < b.acc and a.comp < b.comp for a, b in zip(scores, scores[1:])), scores
    assert counts == sorted(counts, reverse=True)


def test_ply_format_colours_and_masks(noise_results):
    """Binary little-endian PLY with float32 x/y/z and uint8 red/green/blue; vertices run in pair order, then
    row-major, and carry the reference image's colours; the saved masks satisfy final = photo & geo."""
    fused, _ = noise_results[0.0]
    scan = fused.ply.parent / "scan1"
    ply = plyfile.PlyData.read(str(fused.ply))
    assert not ply.text and ply.byte_order == "<"
    vertex = ply["vertex"].data
    assert vertex.dtype["x"] == np.dtype("<f4") and vertex.dtype["red"] == np.dtype("u1")
    assert len(vertex) == fused.num_points
    masks = {
        n: cv2.imread(str(scan / "mask" / f"00000000_{n}.png"), cv2.IMREAD_GRAYSCALE) > 0
        for n in ("photo", "geo", "final")
    }
    assert np.array_equal(masks["final"], masks["photo"] & masks["geo"]) and masks["final"].sum() > 1000
    colours = read_image(scan / "images" / "00000000.jpg")[masks["final"]]  # view 0 is first in pair.txt
    rgb = np.stack([vertex["red"], vertex["green"], vertex["blue"]], 1)[: len(colours)]
    assert np.array_equal(rgb, colours)
    # Confidence 1 > 0.75 keeps the GT depth: the first vertex is the GT back-projection of its pixel.
    cam = read_cam_file(scan / "cams" / "00000000_cam.txt")
    vy, vx = np.argwhere(masks["final"])[0]
    depth = read_pfm(scan / "depth_est" / "00000000.pfm")[vy, vx]
    ray = np.linalg.inv(cam.intrinsic) @ np.array([vx, vy, 1.0]) * depth
    world = np.linalg.inv(cam.extrinsic) @ np.append(ray, 1.0)
    assert np.allclose([vertex["x"][0], vertex["y"][0], vertex["z"][0]], world[:3], atol=1e-3)


def test_zero_points_warns_and_writes_no_ply(scene, tmp_path, caplog):
    """No surviving point: a warning naming the scan, and no PLY (the stale one of an earlier fusion of the
    scan is removed)."""
    write_inputs(scene, tmp_path, scan="scan7", views=range(V))
    stale = tmp_path / "mvsnet007_l3.ply"
    (earlier,) = run_fusion(load_fusion_config(None, [], str(tmp_path)))
    assert earlier.ply == stale and stale.is_file()
    with caplog.at_level(logging.WARNING, logger="monomvsnet.fusion"):
        (result,) = run_fusion(load_fusion_config(None, ["dynamic.conf=1.0"], str(tmp_path)))
    assert result.num_points == 0 and result.ply is None and not stale.exists()
    assert "scan7" in caplog.text and "no point survived" in caplog.text


# ----------------------------------------------------------------------------------------------------
# Bad inputs


def test_missing_source_depth_names_the_file(scene, tmp_path):
    """A view listed in pair.txt without a depth map: a FusionError naming that file, before any work."""
    root = write_inputs(scene, tmp_path, views=range(V))
    (root / "depth_est" / "00000003.pfm").unlink()
    with pytest.raises(FusionError, match=r"depth of view 3 .*depth_est/00000003\.pfm"):
        run_fusion(load_fusion_config(None, [], str(tmp_path)))


def test_missing_cams_and_pair(scene, tmp_path):
    """Missing camera file or pair file: FusionError naming it."""
    root = write_inputs(scene, tmp_path, views=range(V))
    (root / "cams" / "00000005_cam.txt").unlink()
    with pytest.raises(FusionError, match=r"cams/00000005_cam\.txt"):
        run_fusion(load_fusion_config(None, [], str(tmp_path)))
    with pytest.raises(FusionError, match=r"pair file not found: .*elsewhere/scan1/pair\.txt"):
        run_fusion(load_fusion_config(None, [f"pair_dir={tmp_path / 'elsewhere'}"], str(tmp_path)))


def test_output_folder_not_writable(scene, tmp_path):
    """An output folder that cannot be created or written: FusionError saying so."""
    write_inputs(scene, tmp_path, views=range(V))
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    with pytest.raises(FusionError, match="not writable"):
        run_fusion(load_fusion_config(None, [f"output={blocker / 'out'}"], str(tmp_path)))


def test_cli_reports_errors_with_exit_code(tmp_path):
    """fusion.py exits with status 2 and a one-line error for a missing input folder."""
    proc = subprocess.run(
        [
            sys.executable,
            str(REPO / "fusion.py"),
            "--config",
            str(REPO / "configs" / "fusion_dtu.yaml"),
            "--input",
            str(tmp_path / "missing"),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    assert proc.returncode == 2 and "input folder not found" in proc.stderr


def test_malloc_policy_is_the_entry_points(scene, tmp_path, monkeypatch):
    """fuse_scan and run_fusion leave glibc's malloc settings alone (noise_results checks run_fusion on
    whole runs); fusion.py's entry keeps freed memory for reuse, even before it reads its arguments."""
    calls = record_mallopt(monkeypatch)
    write_inputs(scene, tmp_path)
    assert fuse_scan(load_fusion_config(None, [], str(tmp_path)), "scan1").num_points > 0
    assert calls == []
    assert cli_main(["--input", str(tmp_path / "missing")]) == 2
    assert calls == [(-3, 1 << 30), (-1, 1 << 30)]  # M_MMAP_THRESHOLD, M_TRIM_THRESHOLD
