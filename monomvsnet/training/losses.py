"""Training objective: per-stage cross-entropy plus the relative-consistency ranking loss."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..utils.ops import argmin_dim1

_CE_EPS = 1e-6  # inside the log and in the per-image pixel count, as in the reference
CE_TARGETS = ("depth", "inverse")


@dataclass
class LossConfig:
    """Configuration of :class:`MonoMVSLoss` (defaults = the paper's DTU loss)."""

    stage_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0)
    # CE target = the hypothesis nearest to GT in "depth" (reference) or in "inverse" depth.
    ce_target: str = "depth"
    use_rc: bool = True  # RCL ablation switch (paper Table 3)
    rc_weight: float = 0.01  # gamma of the relative-consistency term (reference value)
    rc_num_pairs: int = 32768  # M = 512 * 4^3 pairs per image
    # Pixels entering the RC loss: GT mask OR final confidence above this (reference: 0.3).
    rc_confidence_threshold: float = 0.3
    # Reference behaviour: draw pairs from the pixels of the whole batch, so a pair can join two
    # different images. Default: pairs within each image.
    rc_pairs_across_batch: bool = False

    def __post_init__(self) -> None:
        self.stage_weights = tuple(float(w) for w in self.stage_weights)
        if self.ce_target not in CE_TARGETS:
            raise ValueError(f"loss.ce_target={self.ce_target!r}; expected one of {CE_TARGETS}")
        if self.rc_num_pairs < 1:
            raise ValueError(f"loss.rc_num_pairs={self.rc_num_pairs} must be >= 1")
        if self.rc_weight < 0:
            raise ValueError(f"loss.rc_weight={self.rc_weight} must be >= 0")


def nearest_hypothesis_index(
    hypotheses: torch.Tensor, gt_depth: torch.Tensor, target: str = "depth"
) -> torch.Tensor:
    """Index ``[B, H, W]`` of the hypothesis nearest to GT, in depth or in inverse depth.

    Ties go to the lower index (the farther hypothesis), as ``argmin`` does.
    """
    gt = gt_depth.unsqueeze(1)
    if target == "inverse":
        diff = (1.0 / hypotheses - 1.0 / gt.clamp_min(1e-12)).abs()
    else:
        diff = (hypotheses - gt).abs()
    return argmin_dim1(diff)


def cross_entropy_loss(
    prob: torch.Tensor,
    hypotheses: torch.Tensor,
    gt_depth: torch.Tensor,
    mask: torch.Tensor,
    target: str = "depth",
) -> torch.Tensor:
    """Cross-entropy of a probability volume against a one-hot target at the nearest hypothesis.

    ``-log(P_gt + 1e-6)`` summed over each image's masked pixels, divided by its count (+1e-6),
    averaged over the batch.

    Args:
        prob: ``[B, D, H, W]`` probabilities (softmax over D).
        hypotheses: ``[B, D, H, W]`` depths.
        gt_depth: ``[B, H, W]``.
        mask: ``[B, H, W]`` bool, pixels with valid GT.
        target: "depth" or "inverse" (which distance picks the GT bin).

    Returns:
        Scalar loss.
    """
    index = nearest_hypothesis_index(hypotheses, gt_depth, target)
    p_gt = prob.gather(1, index.unsqueeze(1)).squeeze(1)
    ce = -torch.log(p_gt + _CE_EPS) * mask
    per_image = ce.flatten(1).sum(1) / (mask.flatten(1).sum(1) + _CE_EPS)
    return per_image.mean()


def _random_valid_pixels(valid: torch.Tensor, count: int, generator: torch.Generator | None) -> torch.Tensor:
    """Per row, ``count`` distinct valid indices in random order (valid ones first)."""
    device = generator.device if generator is not None else valid.device
    keys = torch.rand(valid.shape, generator=generator, device=device).to(valid.device)
    keys = torch.where(valid, keys, torch.full_like(keys, -1.0))
    return torch.topk(keys, count, dim=1).indices


def relative_consistency_loss(
    depth: torch.Tensor,
    mono: torch.Tensor,
    mask: torch.Tensor,
    num_pairs: int,
    generator: torch.Generator | None = None,
    across_batch: bool = False,
) -> torch.Tensor:
    """Ranking hinge between predicted depth and the monocular map on random pixel pairs.

    ``mono`` is disparity-like (larger = nearer). For a pair (1, 2) with ``m1 < m2`` pixel 2 should
    be nearer, so the error is ``e = d2 - d1``, otherwise ``e = d1 - d2``; the loss is the mean of
    ``max(e, 0)`` over all pairs (pairs whose order agrees count as 0).

    Pairs are drawn without replacement among the valid pixels of each image (up to
    ``num_pairs`` per image; an image with fewer than ``2 num_pairs`` valid pixels uses as many
    pairs as it has). With ``across_batch`` the valid pixels of the whole batch are pooled first,
    as the reference does.

    Args:
        depth: ``[B, H, W]`` predicted (expectation) depth, carries the gradient.
        mono: ``[B, H, W]`` monocular map.
        mask: ``[B, H, W]`` bool, pixels that may be sampled.
        num_pairs: M, pairs per image (per batch with ``across_batch``).
        generator: source of randomness.
        across_batch: pool the batch's pixels (reference behaviour).

    Returns:
        Scalar loss (0 when no pair can be drawn).
    """
    if across_batch:
        depth, mono, mask = depth.reshape(1, -1), mono.reshape(1, -1), mask.reshape(1, -1)
    else:
        depth, mono, mask = depth.flatten(1), mono.flatten(1), mask.flatten(1)
    count = min(2 * num_pairs, mask.shape[1] - mask.shape[1] % 2)
    if count < 2:
        return depth.sum() * 0.0
    idx = _random_valid_pixels(mask, count, generator)
    i1, i2 = idx[:, 0::2], idx[:, 1::2]
    # Pair j of a row is usable when both of its pixels are valid: j < n_valid // 2.
    usable = torch.arange(i1.shape[1], device=depth.device) < (mask.sum(1, keepdim=True) // 2)
    d1, d2 = depth.gather(1, i1), depth.gather(1, i2)
    m1, m2 = mono.gather(1, i1), mono.gather(1, i2)
    e = torch.where(m1 < m2, d2 - d1, d1 - d2)
    n = usable.sum()
    return (torch.relu(e) * usable).sum() / n.clamp_min(1)


def range_error_ratio(hypotheses: torch.Tensor, gt_depth: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Fraction of masked pixels whose GT lies over one spacing (in inverse depth) from every hypothesis.

    The spacing is ``|1/h_2 - 1/h_1|`` per pixel (logged only; NaN when the mask is empty).
    """
    inv = 1.0 / hypotheses
    spacing = (inv[:, 2] - inv[:, 1]).abs()
    inside = ((inv - 1.0 / gt_depth.clamp_min(1e-12).unsqueeze(1)).abs() <= spacing.unsqueeze(1)).any(1)
    return (~inside)[mask].float().mean()


class MonoMVSLoss:
    """``loss(pred, batch) -> dict``; ``"total"`` is the objective, every other key is for logging.

    ``batch["depth_gt"]`` and ``batch["mask"]`` are lists of 4 per-stage maps ``[B, h, w]``
    (coarse to fine), as the loaders return them.
    """

    def __init__(self, config: LossConfig | None = None, generator: torch.Generator | None = None) -> None:
        self.config = config or LossConfig()
        self.generator = generator

    def __call__(self, pred: dict, batch: dict) -> dict[str, torch.Tensor]:
        cfg = self.config
        out: dict[str, torch.Tensor] = {}
        total = 0.0
        for s, stage in enumerate(pred["stages"]):
            gt, mask = batch["depth_gt"][s], batch["mask"][s] > 0.5
            ce = cross_entropy_loss(stage["prob_volume"], stage["hypotheses"], gt, mask, cfg.ce_target)
            out[f"ce_stage{s + 1}"] = ce
            total = total + cfg.stage_weights[s] * ce
            with torch.no_grad():
                out[f"range_err_stage{s + 1}"] = range_error_ratio(stage["hypotheses"], gt, mask)
        if cfg.use_rc and cfg.rc_weight > 0:
            if pred.get("mono_depth") is None:
                raise ValueError("loss.use_rc=true needs the monocular depth (model.return_mono_depth=true)")
            last = pred["stages"][-1]
            rc_mask = (batch["mask"][-1] > 0.5) | (last["confidence"] > cfg.rc_confidence_threshold)
            rc = relative_consistency_loss(
                last["depth_expectation"],
                pred["mono_depth"].detach(),
                rc_mask,
                cfg.rc_num_pairs,
                self.generator,
                cfg.rc_pairs_across_batch,
            )
            out["rc"] = rc
            total = total + cfg.rc_weight * rc
        out["total"] = total
        return out
