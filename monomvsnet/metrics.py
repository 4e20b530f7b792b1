"""Depth metrics and summary images of the final (stage-4, full-resolution) prediction.

The trainer logs whatever these return; the names follow the authors' logs (facts §2.3):
``abs_depth_error`` and ``thres{2,4,8}mm_error`` on the winner-take-all depth, in the dataset's depth
unit (millimetres for DTU and the synthetic scene).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

ERROR_THRESHOLDS = (2.0, 4.0, 8.0)


def depth_error_metrics(
    depth: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor, thresholds: Sequence[float] = ERROR_THRESHOLDS
) -> dict[str, torch.Tensor]:
    """Mean absolute error and the fractions of pixels with error above each threshold.

    Each image's value is taken over its own masked pixels, then images with at least one masked
    pixel are averaged (NaN when none has any).

    Args:
        depth: ``[B, H, W]`` predicted depth.
        gt: ``[B, H, W]`` ground truth.
        mask: ``[B, H, W]`` bool, pixels with ground truth.
        thresholds: error thresholds, in the depth unit.

    Returns:
        ``abs_depth_error`` and ``thres{t}mm_error`` (``t`` printed as an integer when it is one).
    """
    mask = mask.bool()
    count = mask.flatten(1).sum(1)
    has_gt = count > 0
    err = (depth.float() - gt.float()).abs() * mask

    def per_image_mean(values: torch.Tensor) -> torch.Tensor:
        per_image = values.flatten(1).sum(1) / count.clamp_min(1)
        return per_image[has_gt].mean()

    out = {"abs_depth_error": per_image_mean(err)}
    for t in thresholds:
        name = f"thres{int(t) if float(t).is_integer() else t}mm_error"
        out[name] = per_image_mean(((err > t) & mask).float())
    return out


def mvs_metrics(pred: dict, batch: dict) -> dict[str, torch.Tensor]:
    """:func:`depth_error_metrics` of ``pred["depth"]`` against the finest GT of ``batch``."""
    return depth_error_metrics(pred["depth"], batch["depth_gt"][-1], batch["mask"][-1] > 0.5)


def _unit(x: torch.Tensor, lo: torch.Tensor | float, hi: torch.Tensor | float) -> torch.Tensor:
    """``[H, W]`` -> ``[1, H, W]`` in [0, 1]: (x - lo) / (hi - lo), clipped."""
    return ((x.float() - lo) / max(float(hi - lo), 1e-12)).clamp(0, 1).unsqueeze(0)


def mvs_visuals(pred: dict, batch: dict, index: int = 0, error_max: float = 20.0) -> dict[str, torch.Tensor]:
    """Summary images of sample ``index``, all at the final stage's (= the input's) resolution.

    Depths are drawn in the sample's depth range (near = dark), the error clipped at ``error_max``
    (white) and zero where there is no GT; the monocular map and the edge probability are in [0, 1].

    Returns:
        ``{name: [C, H, W] float in [0, 1]}`` with ``ref_image`` (C = 3), ``depth_pred``,
        ``depth_gt``, ``depth_error`` (C = 1) and, when the model computed them, ``mono_depth`` and
        ``edge``.
    """
    d_min, d_max = batch["depth_range"][index].float()
    depth = pred["depth"][index].detach()
    out = {
        "ref_image": batch["images"][index, 0].float().clamp(0, 1),
        "depth_pred": _unit(depth, d_min, d_max),
    }
    if "depth_gt" in batch:
        gt, mask = batch["depth_gt"][-1][index], batch["mask"][-1][index] > 0.5
        out["depth_gt"] = _unit(gt, d_min, d_max) * mask
        out["depth_error"] = _unit((depth - gt).abs() * mask, 0.0, error_max)
    for key in ("mono_depth", "edge"):
        if pred.get(key) is not None:
            out[key] = pred[key][index].detach().float().clamp(0, 1).unsqueeze(0)
    return out
