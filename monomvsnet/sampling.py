"""Depth-hypothesis sampling: uniform in inverse depth, guided by the monocular depth.

Hypothesis volumes are ``[B, D, H, W]`` depths; index 0 is always the farthest hypothesis and
index ``D - 1`` the nearest. All functions are pure and carry no parameters.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .utils.ops import argmin_dim1


def inverse_hypotheses(inv_far: torch.Tensor, inv_near: torch.Tensor, num: int) -> torch.Tensor:
    """``num`` values uniform in inverse depth from ``inv_far`` to ``inv_near``.

    Args:
        inv_far: ``[B, H, W]`` (or broadcastable ``[B, 1, 1]``) inverse of the far bound.
        inv_near: same shape, inverse of the near bound.
        num: number of hypotheses D.

    Returns:
        ``[B, D, H, W]`` inverse depths, index 0 = ``inv_far``, index D-1 = ``inv_near``.
    """
    t = torch.arange(num, device=inv_far.device, dtype=inv_far.dtype) / (num - 1)
    t = t.view(1, num, 1, 1)
    return inv_far.unsqueeze(1) + (inv_near - inv_far).unsqueeze(1) * t


def replace_nearest(inv_hyp: torch.Tensor, inv_mono: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Replace, at valid pixels, the hypothesis nearest (in inverse depth) to ``inv_mono``.

    Exactly one hypothesis per valid pixel is overwritten by ``inv_mono``; on an exact tie the
    lower index (the farther hypothesis) is replaced, as ``argmin`` does.

    Args:
        inv_hyp: ``[B, D, H, W]`` inverse-depth hypotheses.
        inv_mono: ``[B, H, W]`` inverse monocular depth.
        valid: ``[B, H, W]`` bool, where to replace.

    Returns:
        ``[B, D, H, W]`` new inverse hypotheses.
    """
    nearest = argmin_dim1((inv_hyp - inv_mono.unsqueeze(1)).abs(), keepdim=True)  # B,1,H,W
    index = torch.arange(inv_hyp.shape[1], device=inv_hyp.device).view(1, -1, 1, 1)
    hit = (index == nearest) & valid.unsqueeze(1)
    return torch.where(hit, inv_mono.unsqueeze(1).to(inv_hyp.dtype), inv_hyp)


def edge_mask(edge_prob: torch.Tensor, size: tuple[int, int], threshold: float) -> torch.Tensor:
    """Edge pixels at a stage resolution: ``bilinear(edge_prob, AC=True) > threshold``.

    Args:
        edge_prob: ``[B, 1, H, W]`` sigmoid edge probability at full resolution.
        size: ``(h, w)`` target size.
        threshold: strict threshold.

    Returns:
        ``[B, h, w]`` bool.
    """
    resized = F.interpolate(edge_prob, size=size, mode="bilinear", align_corners=True)
    return resized[:, 0] > threshold


def _insert_mono(
    inv_hyp: torch.Tensor,
    inv_mono: torch.Tensor,
    inv_far: torch.Tensor,
    inv_near: torch.Tensor,
    edges: torch.Tensor | None,
) -> torch.Tensor:
    """Shared tail of both stages: mask by edges, check the range, replace the nearest."""
    if edges is not None:
        inv_mono = inv_mono * edges.to(inv_mono.dtype)
    # NaN compares False everywhere, so a NaN prior replaces nothing.
    valid = (inv_mono != 0) & (inv_mono >= inv_far) & (inv_mono <= inv_near)
    return replace_nearest(inv_hyp, inv_mono, valid)


def initial_hypotheses(
    depth_range: torch.Tensor,
    num: int,
    size: tuple[int, int],
    mono: torch.Tensor | None = None,
    edge_prob: torch.Tensor | None = None,
    edge_threshold: float = 0.8,
    mono_range_from_first_sample: bool = False,
) -> torch.Tensor:
    """Stage-1 hypotheses: uniform inverse depth over the range, optionally mono-guided.

    The monocular prior ``m`` (1 = nearest) is mapped linearly into inverse depth,
    ``q = 1/d_max + (1/d_min - 1/d_max) m``, at full resolution, then resized to the stage size.

    Args:
        depth_range: ``[B, 2]`` (d_min, d_max) per sample.
        num: D, number of hypotheses.
        size: ``(h, w)`` of the stage.
        mono: ``[B, 1, H, W]`` normalised monocular map in [0, 1], or None for plain sampling.
        edge_prob: ``[B, 1, H, W]`` edge probability; None replaces at every in-range pixel.
        edge_threshold: edge threshold.
        mono_range_from_first_sample: use sample 0's range for every sample's prior (reference).

    Returns:
        ``[B, D, h, w]`` depth hypotheses.
    """
    B = depth_range.shape[0]
    h, w = size
    inv_far = (1.0 / depth_range[:, 1]).view(B, 1, 1).expand(B, h, w)
    inv_near = (1.0 / depth_range[:, 0]).view(B, 1, 1).expand(B, h, w)
    inv_hyp = inverse_hypotheses(inv_far, inv_near, num)
    if mono is not None:
        prior_range = depth_range[:1].expand(B, 2) if mono_range_from_first_sample else depth_range
        far = (1.0 / prior_range[:, 1]).view(B, 1, 1, 1)
        near = (1.0 / prior_range[:, 0]).view(B, 1, 1, 1)
        q = far + (near - far) * mono
        q = F.interpolate(q, size=size, mode="bilinear", align_corners=True)[:, 0]
        edges = None if edge_prob is None else edge_mask(edge_prob, size, edge_threshold)
        inv_hyp = _insert_mono(inv_hyp, q, inv_far, inv_near, edges)
    return 1.0 / inv_hyp


def align_mono(
    mono: torch.Tensor, inv_depth: torch.Tensor, confidence: torch.Tensor, top_p: float
) -> torch.Tensor:
    """Least-squares scale/shift of the monocular map to an inverse depth, on confident pixels.

    Solves ``min_{a,b} sum_{c in C} (inv_depth[c] - (a m[c] + b))^2`` per sample, where ``C`` are
    the ``floor(top_p * h * w)`` pixels of highest confidence, and returns ``a m + b`` everywhere.
    The 2x2 normal equations are solved in float64 (the reference calls ``torch.linalg.lstsq``;
    the solution is the same). A sample whose selected ``m`` is constant gets ``a = 0``,
    ``b = mean(inv_depth)`` (the minimum-norm-in-``a`` answer) instead of a singular solve.

    Args:
        mono: ``[B, h, w]`` monocular map at this resolution.
        inv_depth: ``[B, h, w]`` target inverse depth (1 / previous WTA depth).
        confidence: ``[B, h, w]`` previous-stage confidence.
        top_p: fraction of pixels kept.

    Returns:
        ``[B, h, w]`` aligned inverse monocular depth.
    """
    B, h, w = mono.shape
    k = max(int(h * w * top_p), 1)
    idx = torch.topk(confidence.reshape(B, -1), k, dim=1, sorted=False).indices
    m = mono.reshape(B, -1).gather(1, idx).double()
    y = inv_depth.reshape(B, -1).gather(1, idx).double()
    m_mean, y_mean = m.mean(1), y.mean(1)
    var = ((m - m_mean[:, None]) ** 2).mean(1)
    cov = ((m - m_mean[:, None]) * (y - y_mean[:, None])).mean(1)
    a = torch.where(var > 0, cov / torch.where(var > 0, var, torch.ones_like(var)), torch.zeros_like(var))
    b = y_mean - a * m_mean
    return (a.view(B, 1, 1) * mono.double() + b.view(B, 1, 1)).to(mono.dtype)


def refined_hypotheses(
    depth: torch.Tensor,
    inv_near: torch.Tensor,
    inv_far: torch.Tensor,
    num: int,
    mono: torch.Tensor | None = None,
    confidence: torch.Tensor | None = None,
    edge_prob: torch.Tensor | None = None,
    edge_threshold: float = 0.8,
    top_p: float = 0.8,
) -> torch.Tensor:
    """Hypotheses of a finer stage, built at the previous resolution and upsampled by 2.

    The ``num`` values are uniform in inverse depth between the previous stage's per-pixel bounds;
    with a monocular map, the map is aligned to ``1 / depth`` (:func:`align_mono`), and at edge
    pixels where the aligned value lies inside the pixel's range it replaces the nearest
    hypothesis. The inverse volume is then upsampled (trilinear, align_corners=True, which is
    bilinear per plane) and inverted, so replaced values are blended with their neighbours.

    Args:
        depth: ``[B, h, w]`` previous WTA depth.
        inv_near: ``[B, h, w]`` near (larger) inverse bound.
        inv_far: ``[B, h, w]`` far (smaller) inverse bound.
        num: D of the new stage.
        mono: ``[B, 1, H, W]`` full-resolution normalised monocular map, or None.
        confidence: ``[B, h, w]`` previous confidence (needed with ``mono``).
        edge_prob: ``[B, 1, H, W]`` edge probability; None replaces at every in-range pixel.
        edge_threshold: edge threshold.
        top_p: alignment pixel fraction.

    Returns:
        ``[B, D, 2h, 2w]`` depth hypotheses.
    """
    B, h, w = depth.shape
    inv_hyp = inverse_hypotheses(inv_far, inv_near, num)
    if mono is not None:
        if confidence is None:
            raise ValueError("refined_hypotheses: mono guidance needs the previous confidence")
        m = F.interpolate(mono, size=(h, w), mode="bilinear", align_corners=False)[:, 0]
        q = align_mono(m, 1.0 / depth, confidence, top_p)
        edges = None if edge_prob is None else edge_mask(edge_prob, (h, w), edge_threshold)
        inv_hyp = _insert_mono(inv_hyp, q, inv_far, inv_near, edges)
    inv_hyp = F.interpolate(
        inv_hyp.unsqueeze(1), size=(num, 2 * h, 2 * w), mode="trilinear", align_corners=True
    )
    return 1.0 / inv_hyp[:, 0]
