"""Depth metrics and summary images of the final (stage-4, full-resolution) prediction.

The trainer logs whatever these return; the names follow the authors' training logs:
``abs_depth_error`` and ``thres{2,4,8}mm_error`` on the winner-take-all depth, in the dataset's depth
unit (millimetres for DTU and the synthetic scene).

:func:`depth_error_stats` is the one definition of the depth errors, shared by the trainer
(:func:`depth_error_metrics`), ``python -m monomvsnet.eval.depth`` and the demo. Over an image's GT
pixels, a predicted depth that is NaN, infinite or <= 0 is *invalid* (a hole): it counts as an error
above every threshold (a hole is wrong at any tolerance), and the mean absolute error is taken over the
GT pixels with a valid prediction (the error of a hole has no size). For a network's dense, positive
output nothing changes; a NaN prediction is never a perfect score.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ..utils.pixels import unit_images

ERROR_THRESHOLDS = (2.0, 4.0, 8.0)


def depth_error_stats(
    depth: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor, thresholds: Sequence[float] = ERROR_THRESHOLDS
) -> dict:
    """Per-image depth errors (the rule of the module docstring), in the dtype of ``depth``.

    Args:
        depth: ``[B, H, W]`` predicted depth.
        gt: ``[B, H, W]`` ground truth.
        mask: ``[B, H, W]`` bool, pixels with ground truth.
        thresholds: error thresholds, in the depth unit (strict ">").

    Returns:
        ``num_gt`` and ``num_valid`` (``[B]`` int64: GT pixels, and those with a valid prediction),
        ``abs_error`` (``[B]``: mean |d - d_gt| over the valid ones, NaN where there is none) and
        ``above`` (``{t: [B]}``: fraction of the GT pixels that are invalid or off by more than t, NaN
        where there is no GT pixel).
    """
    mask = mask.bool()
    valid = mask & torch.isfinite(depth) & (depth > 0)
    num_gt = mask.flatten(1).sum(1)
    num_valid = valid.flatten(1).sum(1)
    err = torch.where(valid, (depth - gt).abs(), torch.zeros((), dtype=depth.dtype, device=depth.device))
    nan = torch.full_like(err[:, 0, 0], float("nan"))
    abs_error = torch.where(num_valid > 0, err.flatten(1).sum(1) / num_valid.clamp_min(1), nan)
    hole = mask & ~valid
    above = {}
    for t in thresholds:
        wrong = ((err > t) & valid) | hole
        above[t] = torch.where(num_gt > 0, wrong.to(err.dtype).flatten(1).sum(1) / num_gt.clamp_min(1), nan)
    return {"num_gt": num_gt, "num_valid": num_valid, "abs_error": abs_error, "above": above}


def depth_error_metrics(
    depth: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor, thresholds: Sequence[float] = ERROR_THRESHOLDS
) -> dict[str, torch.Tensor]:
    """Mean absolute error and the fractions of pixels with error above each threshold
    (:func:`depth_error_stats`, float32).

    Each image's value is taken over its own masked pixels, then averaged over the images with at
    least one masked pixel (the absolute error over those with a valid prediction; NaN when none has
    any). A hole counts as an error above every threshold.

    Args:
        depth: ``[B, H, W]`` predicted depth.
        gt: ``[B, H, W]`` ground truth.
        mask: ``[B, H, W]`` bool, pixels with ground truth.
        thresholds: error thresholds, in the depth unit.

    Returns:
        ``abs_depth_error`` and ``thres{t}mm_error`` (``t`` printed as an integer when it is one).
    """
    stats = depth_error_stats(depth.float(), gt.float(), mask, thresholds)
    out = {"abs_depth_error": stats["abs_error"][stats["num_valid"] > 0].mean()}
    has_gt = stats["num_gt"] > 0
    for t in thresholds:
        name = f"thres{int(t) if float(t).is_integer() else t}mm_error"
        out[name] = stats["above"][t][has_gt].mean()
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
        "ref_image": unit_images(batch["images"][index, 0]).float().clamp(0, 1),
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
