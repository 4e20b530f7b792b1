"""Built-in demo: render the synthetic scene and run MonoMVSNet end to end on it.

``python -m monomvsnet.demo --out demo_out``

The scene is rendered at 320x256 (the network needs multiples of 64) with only the ``generic`` and
``dtu_eval`` layouts: about 12 MB and a few seconds on two cores.

Until trained weights can be had (training lands with its own issue), the network runs with
**random weights**: the demo proves that the pipeline runs on real multi-view data and writes its
outputs, not that the depth is good. The summary says so and compares against a naive baseline.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from . import ModelConfig, MonoMVSNet
from .data.io import read_cam_file, read_image, read_pair_file, read_pfm, write_pfm
from .data.synthetic import render_scene

logger = logging.getLogger("monomvsnet.demo")

# The network needs W and H divisible by 64; 320x256 is the smallest size with DTU's 5:4 shape (the
# renderer's own default, 160x128, is not). Only the layouts the demo reads (plus the GT cloud) are written.
SCENE_SIZE = (320, 256)
SCENE_LAYOUTS = ("generic", "dtu_eval")


def load_view_set(scene_dir: Path, ref: int, num_views: int) -> dict[str, torch.Tensor]:
    """Reference ``ref`` and its first ``num_views - 1`` sources of a generic MVSNet scene folder."""
    pairs = dict(read_pair_file(scene_dir / "pair.txt"))
    views = [ref] + pairs[ref][: num_views - 1]
    images, Ks, Es = [], [], []
    for vid in views:
        images.append(read_image(scene_dir / "images" / f"{vid:08d}.png"))
        cam = read_cam_file(scene_dir / "cams" / f"{vid:08d}_cam.txt")
        Ks.append(cam.intrinsic)
        Es.append(cam.extrinsic)
    ref_cam = read_cam_file(scene_dir / "cams" / f"{ref:08d}_cam.txt")
    return {
        "images": torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float().div(255).unsqueeze(0),
        "intrinsics": torch.from_numpy(np.stack(Ks)).float().unsqueeze(0),
        "extrinsics": torch.from_numpy(np.stack(Es)).float().unsqueeze(0),
        "depth_range": torch.tensor([[ref_cam.depth_min, ref_cam.depth_max]], dtype=torch.float32),
        "views": views,
    }


def depth_metrics(pred: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """MAE (mm) and the fractions of valid pixels with error above 2, 4 and 8 mm."""
    valid = gt > 0
    err = np.abs(pred[valid] - gt[valid])
    return {"mae_mm": float(err.mean()), **{f"err>{t}mm": float((err > t).mean()) for t in (2, 4, 8)}}


def colorize(x: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Min-max colour map (viridis, BGR for cv2.imwrite) over the valid pixels."""
    valid = np.isfinite(x) if valid is None else valid
    lo, hi = (float(x[valid].min()), float(x[valid].max())) if valid.any() else (0.0, 1.0)
    scaled = np.clip((x - lo) / (hi - lo + 1e-8), 0, 1)
    return cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)


def run_demo(out: Path, seed: int = 0, num_views: int = 5, scene_views: int = 16) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    logger.info(
        "[1/3] rendering the synthetic scene (seed %d, %d views, %dx%d, layouts %s) into %s",
        seed,
        scene_views,
        *SCENE_SIZE,
        "+".join(SCENE_LAYOUTS),
        out / "scene",
    )
    info = render_scene(
        out / "scene",
        seed=seed,
        num_views=scene_views,
        width=SCENE_SIZE[0],
        height=SCENE_SIZE[1],
        layouts=SCENE_LAYOUTS,
    )
    t_render = time.perf_counter() - t0
    scene_bytes = sum((out / "scene" / rel).stat().st_size for rel in info["files"])
    scene = out / "scene" / "generic"
    batch = load_view_set(scene, ref=0, num_views=num_views)

    logger.warning(
        "[2/3] MonoMVSNet with RANDOM weights (no trained weights are available here): "
        "the depth it predicts is not meaningful, this run shows the pipeline end to end"
    )
    torch.manual_seed(seed)
    model = MonoMVSNet(ModelConfig()).eval()
    t1 = time.perf_counter()
    with torch.inference_mode():
        pred = model(batch["images"], batch["intrinsics"], batch["extrinsics"], batch["depth_range"])
    t_model = time.perf_counter() - t1

    logger.info("[3/3] writing depth/confidence maps and metrics")
    depth = pred["depth"][0].numpy()
    conf = pred["confidence"][0].numpy()
    gt = read_pfm(scene / "depths" / f"{batch['views'][0]:08d}.pfm")
    for name, arr in (("depth_est", depth), ("confidence", conf)):
        (out / name).mkdir(exist_ok=True)
        write_pfm(out / name / "00000000.pfm", arr)
        cv2.imwrite(str(out / name / "00000000.png"), colorize(arr))
    cv2.imwrite(str(out / "mono_depth.png"), colorize(pred["mono_depth"][0].numpy()))
    valid = gt > 0
    baseline = np.full_like(gt, np.median(gt[valid]))
    metrics = {
        "weights": "random (untrained)",
        "views": batch["views"],
        "image_size": list(depth.shape),
        "render_seconds": round(t_render, 2),
        "scene_megabytes": round(scene_bytes / 1e6, 2),
        "forward_seconds": round(t_model, 2),
        "network": depth_metrics(depth, gt),
        "baseline_median_plane": depth_metrics(baseline, gt),
    }
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("demo_out"), help="output folder")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--views", type=int, default=5, help="views per sample (reference + sources)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    m = run_demo(args.out, args.seed, args.views)
    n, b = m["network"], m["baseline_median_plane"]
    summary = (
        f"\nMonoMVSNet demo ({m['weights']} weights), "
        f"{m['image_size'][1]}x{m['image_size'][0]}, views {m['views']}\n"
        f"  render {m['render_seconds']} s ({m['scene_megabytes']} MB), "
        f"network forward {m['forward_seconds']} s (CPU)\n"
        f"  depth MAE {n['mae_mm']:.1f} mm vs {b['mae_mm']:.1f} mm for a fronto-parallel plane "
        "at the median depth\n"
        f"  (untrained weights: no accuracy is expected yet)\n"
        f"  outputs: {args.out}/depth_est, {args.out}/confidence, {args.out}/metrics.json"
    )
    logger.info(summary)


if __name__ == "__main__":
    main()
