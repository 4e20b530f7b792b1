"""One cascade stage: group-wise correlation cost volume, regularisation and depth readout."""

from __future__ import annotations

from collections.abc import Iterable

import torch
import torch.nn as nn
import torch.nn.functional as F

from .execution import PLAIN, ExecutionPolicy


def group_correlation(
    ref: torch.Tensor, warped: torch.Tensor, groups: int, in_place: bool = False
) -> torch.Tensor:
    """Mean over each group's channels of ``ref * warped``.

    Args:
        ref: ``[B, C, H, W]`` reference feature.
        warped: ``[B, C, D, H, W]`` warped source feature.
        groups: G, contiguous channel blocks.
        in_place: overwrite ``warped`` with the product (a temporary of the caller's; same values).

    Returns:
        ``[B, G, D, H, W]``.
    """
    B, C, D, H, W = warped.shape
    warped = warped.view(B, groups, C // groups, D, H, W)
    ref = ref.view(B, groups, C // groups, 1, H, W)
    prod = warped.mul_(ref) if in_place else warped * ref
    return prod.mean(dim=2)


def fused_cost_volume(
    ref: torch.Tensor,
    src: torch.Tensor | Iterable[torch.Tensor],
    src_P_ref: torch.Tensor,
    hypotheses: torch.Tensor,
    groups: int,
    temperature: float,
    policy: ExecutionPolicy = PLAIN,
) -> torch.Tensor:
    """Visibility-weighted average over sources of the group-wise correlation.

    Each source's weight is ``softmax_D(sum_g corr_g / T) / sqrt(C)`` per pixel, and the fused
    volume is ``sum_n w_n corr_n / (1e-8 + sum_n w_n)``. Sources are accumulated one at a time so
    that only one warped volume exists at once (memory scales with one source, not V - 1).

    Args:
        ref: ``[B, C, H, W]``.
        src: ``[B, S, C, H, W]`` source features, or an iterable of S ``[B, C, H, W]`` (a generator
            without autograd: each is made when asked for).
        src_P_ref: ``[B, S, 4, 4]`` relative projections.
        hypotheses: ``[B, D, H, W]`` depths.
        groups: G.
        temperature: T of the weighting softmax.
        policy: how it runs. ``lean``: :func:`_fused_cost_volume_in_place`. ``recompute``: each source's
            warp, correlation and weight are recomputed in the backward instead of stored, from
            ``recompute_min_elements`` elements of its warped volume (the largest activations of a
            stage; no BatchNorm, no randomness, a grid without gradient: the same values and gradients).

    Returns:
        ``[B, G, D, H, W]`` fused correlation volume.
    """
    sources = src if not isinstance(src, torch.Tensor) else [src[:, n] for n in range(src.shape[1])]
    if policy.lean:
        return _fused_cost_volume_in_place(ref, sources, src_P_ref, hypotheses, groups, temperature, policy)
    B, C, H, W = ref.shape
    size, min_size = B * C * hypotheses.shape[1] * H * W, policy.settings.recompute_min_elements
    weight_sum: torch.Tensor | float = 1e-8
    fused: torch.Tensor | float = 0.0
    for n, src_n in enumerate(sources):
        args = (ref, src_n, src_P_ref[:, n], hypotheses, groups, temperature, policy)
        weighted, weight = policy.call(_weighted_source_cost, *args, size=size, min_size=min_size)
        weight_sum = weight_sum + weight
        fused = fused + weighted
        del weighted, weight
    return fused / weight_sum.unsqueeze(1)


def _fused_cost_volume_in_place(
    ref: torch.Tensor,
    sources: Iterable[torch.Tensor],
    src_P_ref: torch.Tensor,
    hypotheses: torch.Tensor,
    groups: int,
    temperature: float,
    policy: ExecutionPolicy,
) -> torch.Tensor:
    """:func:`fused_cost_volume` without autograd: the products and sums go in place into the warped
    volume and the running sum, and each source's volume is freed once added (the same float operations
    in the same order: the same values)."""
    weight_sum: torch.Tensor | float = 1e-8
    fused: torch.Tensor | float = 0.0
    C = ref.shape[1]
    for n, src_n in enumerate(sources):
        warped = policy.warp(src_n, src_P_ref[:, n], hypotheses)
        del src_n  # streamed sources (models/per_source.py) are freed before the next one is made
        corr = group_correlation(ref, warped, groups, in_place=True)
        del warped
        weight = _visibility_weight(corr, temperature, C)
        weight_sum = weight_sum + weight
        if n > 0:
            fused.add_(corr.mul_(weight.unsqueeze(1)))
        else:
            fused = fused + weight.unsqueeze(1) * corr
        del corr, weight
    return fused.div_(weight_sum.unsqueeze(1))


def _visibility_weight(corr: torch.Tensor, temperature: float, channels: int) -> torch.Tensor:
    """``softmax_D(sum_g corr_g / T) / sqrt(C)``: ``[B, D, H, W]`` of a ``[B, G, D, H, W]`` correlation."""
    return torch.softmax(corr.sum(dim=1) / temperature, dim=1) / channels**0.5


def _weighted_source_cost(
    ref: torch.Tensor,
    src: torch.Tensor,
    src_P_ref: torch.Tensor,
    hypotheses: torch.Tensor,
    groups: int,
    temperature: float,
    policy: ExecutionPolicy,
) -> tuple[torch.Tensor, torch.Tensor]:
    """One source's ``(w * corr, w)`` of :func:`fused_cost_volume`."""
    corr = group_correlation(ref, policy.warp(src, src_P_ref, hypotheses), groups)
    weight = _visibility_weight(corr, temperature, ref.shape[1])
    return weight.unsqueeze(1) * corr, weight


def depth_readout(prob: torch.Tensor, hypotheses: torch.Tensor) -> dict[str, torch.Tensor]:
    """Winner-take-all depth, expectation depth and confidence of a probability volume.

    Args:
        prob: ``[B, D, H, W]`` softmax over D.
        hypotheses: ``[B, D, H, W]`` depths.

    Returns:
        ``depth`` (WTA, exactly one of the hypotheses), ``depth_expectation`` (sum P d) and
        ``confidence`` (max P, detached), each ``[B, H, W]``.
    """
    conf, index = prob.detach().max(dim=1, keepdim=True)
    return {
        "depth": hypotheses.gather(1, index).squeeze(1),
        "depth_expectation": (prob * hypotheses).sum(dim=1),
        "confidence": conf.squeeze(1),
    }


def next_inverse_range(depth: torch.Tensor, hypotheses: torch.Tensor, ratio: float):
    """Per-pixel inverse bounds for the next stage: ``1/depth +- ratio * (1/h_2 - 1/h_1)``.

    Returns ``(inv_near, inv_far)``, each ``[B, H, W]`` and detached. The spacing is read from
    hypotheses 1 and 2, as in the reference (a mono-replaced candidate changes it there).
    """
    with torch.no_grad():
        spacing = 1.0 / hypotheses[:, 2] - 1.0 / hypotheses[:, 1]
        inv = 1.0 / depth
        return inv + ratio * spacing, inv - ratio * spacing


def run_stage(
    regularizer: nn.Module,
    ref: torch.Tensor,
    src: torch.Tensor | Iterable[torch.Tensor],
    src_P_ref: torch.Tensor,
    hypotheses: torch.Tensor,
    groups: int,
    temperature: float,
    policy: ExecutionPolicy = PLAIN,
) -> dict[str, torch.Tensor]:
    """Cost volume -> regulariser -> softmax -> depth for one stage, run as ``policy`` says.

    Returns the keys of :func:`depth_readout` plus ``hypotheses`` and ``prob_volume``
    (``[B, D, H, W]``).
    """
    volume = fused_cost_volume(ref, src, src_P_ref, hypotheses, groups, temperature, policy)
    prob = torch.softmax(regularizer(volume, policy), dim=1)
    out = depth_readout(prob, hypotheses)
    out.update(hypotheses=hypotheses, prob_volume=prob)
    return out


def final_confidence(out: dict, mode: str) -> torch.Tensor:
    """[B, H, W] confidence: the stage-4 map ("final") or the product of all four, upsampled ("product")."""
    if mode == "final":
        return out["confidence"].float()
    if "confidence_product" in out:  # an exported graph computes it (monomvsnet.export)
        return out["confidence_product"].float()
    H, W = out["confidence"].shape[-2:]
    product = None
    for stage in out["stages"]:
        c = stage["confidence"].float()
        if c.shape[-2:] != (H, W):
            c = F.interpolate(c.unsqueeze(1), size=(H, W), mode="bilinear", align_corners=False).squeeze(1)
        product = c if product is None else product * c
    return product
