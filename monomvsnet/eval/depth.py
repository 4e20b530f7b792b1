"""Depth-map metrics of the paper's Table 3: MAE and the ratios of pixels with error above 2, 4 and 8 mm.

    python -m monomvsnet.eval.depth --pred OUT_DIR/scan1/depth_est --gt GT_DIR [--gt-name "{vid:08d}.pfm"]

As the reference's training metrics (reference facts 2.3): per image, over the pixels with GT depth
> 0 (and the optional mask), ``mae`` = mean |d - d_gt|, ``e2``/``e4``/``e8`` = percentage of those
pixels with |d - d_gt| > 2 / 4 / 8 mm; the dataset numbers are means over images.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import cv2
import numpy as np

from ..atomic import atomic_write_json
from ..data.io import read_pfm
from ..errors import run_cli

logger = logging.getLogger(__name__)

THRESHOLDS_MM = (2.0, 4.0, 8.0)


def depth_metrics(
    pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None, thresholds: tuple = THRESHOLDS_MM
) -> dict:
    """Metrics of one depth map.

    Args:
        pred: [H, W] predicted depth.
        gt: [H, W] GT depth, 0 where unknown.
        mask: [H, W] bool, further restricts the evaluated pixels.
        thresholds: error thresholds (mm), strict ">".

    Returns:
        ``mae`` and ``e{t:g}`` (percent) per threshold, ``num_pixels``; NaN metrics without valid pixels.
    """
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"prediction {pred.shape} and GT {gt.shape} differ in size")
    valid = gt > 0
    if mask is not None:
        valid &= np.asarray(mask, bool)
    err = np.abs(pred[valid] - gt[valid])
    out = {"mae": float(err.mean()) if err.size else float("nan"), "num_pixels": int(err.size)}
    for t in thresholds:
        out[f"e{t:g}"] = float(100.0 * (err > t).mean()) if err.size else float("nan")
    return out


def mean_metrics(per_image: list[dict]) -> dict:
    """Mean over images of every metric (images without valid pixels are left out)."""
    used = [m for m in per_image if m["num_pixels"] > 0]
    keys = [k for k in (used[0] if used else {}) if k != "num_pixels"]
    out = {k: float(np.mean([m[k] for m in used])) for k in keys}
    out["num_images"] = len(used)
    return out


def evaluate_folder(
    pred_dir: Path, gt_dir: Path, gt_name: str = "{vid:08d}.pfm", resize: bool = False
) -> dict:
    """Metrics of every ``pred_dir/{vid:08d}.pfm`` against ``gt_dir/{gt_name}``.

    With ``resize``, a prediction of another size is nearest-resized to the GT size first.
    """
    preds = sorted(pred_dir.glob("*.pfm"))
    if not preds:
        raise FileNotFoundError(f"no .pfm depth maps in {pred_dir}")
    per_image = {}
    for path in preds:
        vid = int(path.stem)
        gt_path = gt_dir / gt_name.format(vid=vid)
        if not gt_path.is_file():
            raise FileNotFoundError(f"GT depth of view {vid} not found: {gt_path}")
        pred, gt = read_pfm(path), read_pfm(gt_path)
        if pred.shape != gt.shape and resize:
            pred = cv2.resize(pred, (gt.shape[1], gt.shape[0]), interpolation=cv2.INTER_NEAREST)
        per_image[vid] = depth_metrics(pred, gt)
    return {"images": per_image, "mean": mean_metrics(list(per_image.values()))}


def main(argv: list[str] | None = None) -> int:
    """``python -m monomvsnet.eval.depth``: the exit status (2 with ``error: ...`` for a user error)."""
    return run_cli(_main, argv, prog="monomvsnet.eval.depth")


def _main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pred", required=True, help="folder of predicted {vid:08d}.pfm depth maps")
    parser.add_argument("--gt", required=True, help="folder of GT depth maps (PFM, 0 = unknown)")
    parser.add_argument("--gt-name", default="{vid:08d}.pfm", help="GT file name of view vid")
    parser.add_argument("--resize", action="store_true", help="nearest-resize predictions to the GT size")
    parser.add_argument("--json", help="write the per-image and mean metrics here")
    args = parser.parse_args(argv)
    result = evaluate_folder(Path(args.pred), Path(args.gt), args.gt_name, args.resize)
    if args.json:
        atomic_write_json(args.json, result)  # a metric that is NaN (no valid pixel) is written as null
    mean = result["mean"]
    sys.stdout.write(
        f"images {mean['num_images']}  MAE {mean['mae']:.3f} mm  "
        + "  ".join(f"{k} {v:.2f} %" for k, v in mean.items() if k.startswith("e"))
        + "\n"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
