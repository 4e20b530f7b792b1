"""Depth-map metrics of the paper's Table 3: MAE and the ratios of pixels with error above 2, 4 and 8 mm.

    python -m monomvsnet.eval.depth --pred OUT_DIR/scan1/depth_est --gt GT_DIR [--gt-name "{vid:08d}.pfm"]

As the authors' training metrics, with the trainer's code
(:func:`monomvsnet.eval.metrics.depth_error_stats`): per image, over the pixels with GT depth > 0 (and the
optional mask), ``mae`` = mean |d - d_gt|, ``e2``/``e4``/``e8`` = percentage of those pixels with
|d - d_gt| > 2 / 4 / 8 mm; the dataset numbers are means over images.

Invalid predictions never score well:

* A predicted pixel that is NaN or 0 (no depth) is a hole. It counts as an error above every
  threshold (in ``e2``/``e4``/``e8``); ``mae`` is over the GT pixels with a prediction, and
  ``invalid`` is the percentage of GT pixels that are holes.
* An image with no valid prediction on any GT pixel is *missing*: its metrics are NaN (``null`` in
  the JSON), it is left out of the means, and the mean reports ``num_missing`` (also printed). Images
  without GT pixels are left out too (``num_no_gt``).
* A prediction with infinite or negative depths, or a GT map with NaN, infinite or negative values,
  is an error naming the file (a corrupt file, not a bad prediction).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

from ..data.io import MVSFormatError, check_depth_values, read_pfm
from ..utils.atomic import atomic_write_json
from ..utils.errors import run_cli
from .metrics import depth_error_stats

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
        ``mae``, ``e{t:g}`` (percent) per threshold and ``invalid`` (percent of GT pixels without a
        valid prediction); ``num_pixels`` (GT pixels), ``num_valid`` (those with a valid prediction)
        and ``missing`` (GT but no valid prediction). All metrics are NaN without GT pixels and for a
        missing image (module docstring).
    """
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    if pred.shape != gt.shape:
        raise ValueError(f"prediction {pred.shape} and GT {gt.shape} differ in size")
    valid = gt > 0
    if mask is not None:
        valid &= np.asarray(mask, bool)
    stats = depth_error_stats(
        torch.from_numpy(pred)[None], torch.from_numpy(gt)[None], torch.from_numpy(valid)[None], thresholds
    )
    num_gt, num_valid = int(stats["num_gt"][0]), int(stats["num_valid"][0])
    missing = num_gt > 0 and num_valid == 0
    nan = float("nan")
    out = {"mae": float(stats["abs_error"][0]) if num_valid else nan}
    for t in thresholds:
        out[f"e{t:g}"] = nan if missing or not num_gt else 100.0 * float(stats["above"][t][0])
    out["invalid"] = nan if missing or not num_gt else 100.0 * (num_gt - num_valid) / num_gt
    out.update(num_pixels=num_gt, num_valid=num_valid, missing=missing)
    return out


_COUNTS = ("num_pixels", "num_valid", "missing")


def mean_metrics(per_image: list[dict]) -> dict:
    """Mean over images of every metric, over the images with GT pixels and a valid prediction;
    ``num_images`` counts those, ``num_missing`` the images with GT but no valid prediction and
    ``num_no_gt`` those without GT pixels. Every metric is NaN when no image is left."""
    used = [m for m in per_image if m["num_pixels"] > 0 and not m.get("missing", False)]
    keys = [k for k in (per_image[0] if per_image else {}) if k not in _COUNTS]
    out = {k: float(np.mean([m[k] for m in used])) if used else float("nan") for k in keys}
    out["num_images"] = len(used)
    out["num_missing"] = sum(1 for m in per_image if m.get("missing", False))
    out["num_no_gt"] = sum(1 for m in per_image if m["num_pixels"] == 0)
    return out


def evaluate_folder(
    pred_dir: Path, gt_dir: Path, gt_name: str = "{vid:08d}.pfm", resize: bool = False
) -> dict:
    """Metrics of every ``pred_dir/{vid:08d}.pfm`` against ``gt_dir/{gt_name}``.

    With ``resize``, a prediction of another size is nearest-resized to the GT size first.

    Raises:
        FileNotFoundError: no prediction, or a GT file missing.
        MVSFormatError: a malformed PFM, a prediction with infinite or negative depths or a GT with
            NaN, infinite or negative values (naming the file).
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
        check_depth_values(pred, path, "depth", allow_nan=True)
        check_depth_values(gt, gt_path, "depth")
        if pred.shape != gt.shape and resize:
            pred = cv2.resize(pred, (gt.shape[1], gt.shape[0]), interpolation=cv2.INTER_NEAREST)
        if pred.shape != gt.shape:
            raise MVSFormatError(
                path,
                f"the prediction is {pred.shape[1]}x{pred.shape[0]} but its GT {gt_path} is "
                f"{gt.shape[1]}x{gt.shape[0]} (W x H): pass --resize to nearest-resize predictions to the GT",
            )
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
        + f"  invalid {mean['invalid']:.2f} %\n"
    )
    if mean["num_missing"]:
        sys.stdout.write(
            f"warning: {mean['num_missing']} image(s) have no valid predicted depth on their GT pixels: "
            "reported as missing (null) and left out of the means\n"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
