"""Tests for depth-hypothesis sampling (monomvsnet/sampling.py) and the stage cost/readout helpers
(monomvsnet/models/stage.py), against known answers of the authors' hypothesis and cost-volume rules.

Many cases use the depth range [1, 2] with D = 5: its inverse hypotheses 0.5, 0.625, 0.75, 0.875, 1
are exact in float32, so ties and replaced values can be checked exactly.
"""

import pytest
import torch

from monomvsnet.geometry import projection_matrix, relative_projection
from monomvsnet.models.stage import depth_readout, fused_cost_volume, group_correlation, next_inverse_range
from monomvsnet.sampling import (
    align_mono,
    edge_mask,
    initial_hypotheses,
    inverse_hypotheses,
    refined_hypotheses,
    replace_nearest,
)

# ---------------------------------------------------------------- uniform inverse sampling


def test_inverse_hypotheses_monotone_exact_ends_uniform():
    """Depth decreases with the index, index 0 = d_max and D-1 = d_min, and 1/d is evenly spaced."""
    d_min = torch.tensor([2.0, 425.0]).view(2, 1, 1).expand(2, 3, 4)
    d_max = torch.tensor([7.0, 933.8]).view(2, 1, 1).expand(2, 3, 4)
    inv = inverse_hypotheses(1.0 / d_max, 1.0 / d_min, 6)
    assert inv.shape == (2, 6, 3, 4)
    depth = 1.0 / inv
    assert torch.all(depth[:, 1:] < depth[:, :-1])
    torch.testing.assert_close(depth[:, 0], d_max, rtol=1e-6, atol=0)
    torch.testing.assert_close(depth[:, -1], d_min, rtol=1e-6, atol=0)
    step = inv[:, 1:] - inv[:, :-1]
    expected = ((1.0 / d_min - 1.0 / d_max) / 5).unsqueeze(1).expand_as(step)
    torch.testing.assert_close(step, expected, rtol=1e-4, atol=0)


def test_dtu_stage1_known_answer():
    """DTU range [425, 933.8], D=8: 933.8, 797.4, 695.8, 617.2, 554.5, 503.4, 460.9, 425.0 everywhere."""
    hyp = initial_hypotheses(torch.tensor([[425.0, 933.8]]), 8, (2, 3))
    assert hyp.shape == (1, 8, 2, 3)
    expected = torch.tensor([933.8, 797.4, 695.8, 617.2, 554.5, 503.4, 460.9, 425.0])
    for v in range(2):
        for u in range(3):
            assert torch.all((hyp[0, :, v, u] - expected).abs() < 0.05 + 1e-3), hyp[0, :, v, u]


def test_initial_hypotheses_per_sample_range_without_mono():
    """Without a prior, each sample of the batch uses its own (d_min, d_max)."""
    hyp = initial_hypotheses(torch.tensor([[1.0, 2.0], [2.0, 4.0]]), 5, (2, 2))
    torch.testing.assert_close(hyp[0, :, 0, 0], 1.0 / torch.tensor([0.5, 0.625, 0.75, 0.875, 1.0]))
    torch.testing.assert_close(hyp[1, :, 1, 1], 2.0 / torch.tensor([0.5, 0.625, 0.75, 0.875, 1.0]))


# ---------------------------------------------------------------- replace_nearest / edge_mask


def test_replace_nearest_one_candidate_lower_index_on_tie():
    """Exactly one candidate (the nearest) is overwritten; on an exact tie the lower index wins."""
    inv_hyp = torch.tensor([0.0, 0.25, 0.5, 0.75, 1.0]).view(1, 5, 1, 1).repeat(1, 1, 1, 3)
    inv_mono = torch.tensor([[[0.375, 0.7, 0.9]]])  # tie 1/2, nearest 3, nearest 4
    valid = torch.tensor([[[True, True, False]]])
    out = replace_nearest(inv_hyp, inv_mono, valid)
    assert out[0, :, 0, 0].tolist() == [0.0, 0.375, 0.5, 0.75, 1.0]
    torch.testing.assert_close(out[0, :, 0, 1], torch.tensor([0.0, 0.25, 0.5, 0.7, 1.0]), rtol=0, atol=0)
    assert torch.equal(out[0, :, 0, 2], inv_hyp[0, :, 0, 2])


def test_edge_mask_strict_threshold_and_point_sampling():
    """AC=True resize of 5x7 -> 3x4 samples pixels (2i, 2j); the threshold is strict (0.8 is no edge)."""
    prob = torch.zeros(1, 1, 5, 7)
    prob[0, 0, 0, 0] = 0.81
    prob[0, 0, 2, 2] = 0.8
    prob[0, 0, 4, 6] = 1.0
    prob[0, 0, 1, 1] = 1.0  # not on the sampled grid
    mask = edge_mask(prob, (3, 4), 0.8)
    expected = torch.zeros(1, 3, 4, dtype=torch.bool)
    expected[0, 0, 0] = True
    expected[0, 2, 3] = True
    assert torch.equal(mask, expected)


# ---------------------------------------------------------------- stage 1 with the monocular prior


def _edges(pixels, B=1, H=5, W=7):
    """Full-resolution edge probability with 1.0 at the given (b, row, col) pixels."""
    prob = torch.zeros(B, 1, H, W)
    for b, r, c in pixels:
        prob[b, 0, r, c] = 1.0
    return prob


def test_initial_hypotheses_mono_replaces_only_edge_pixels():
    """Range [1, 2], D=5, 5x7 -> 3x4: the prior replaces one candidate at edge pixels only.

    m = 0.375 maps to q = 0.5 + 0.5 m = 0.6875, an exact tie between candidates 1 (0.625) and 2
    (0.75), so candidate 1 becomes exactly 1/0.6875; m = 0.9 -> q = 0.95 replaces candidate 4.
    Every other pixel equals plain sampling.
    """
    depth_range = torch.tensor([[1.0, 2.0]])
    mono = torch.full((1, 1, 5, 7), 0.375)
    mono[0, 0, 4, 6] = 0.9
    edge = _edges([(0, 0, 0), (0, 4, 6)])  # stage pixels (0, 0) and (2, 3)
    plain = initial_hypotheses(depth_range, 5, (3, 4))
    got = initial_hypotheses(depth_range, 5, (3, 4), mono, edge, 0.8)
    changed = got != plain  # B,D,h,w
    assert changed.sum(1).tolist() == [[[1, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 1]]]
    assert got[0, 1, 0, 0] == torch.tensor(1.0) / torch.tensor(0.6875)
    assert changed[0, 1, 0, 0]
    assert got[0, 4, 2, 3] == torch.tensor(1.0) / torch.tensor(0.95)
    assert changed[0, 4, 2, 3]
    assert torch.all(got[0, 1:] < got[0, :-1])  # still monotone


def test_initial_hypotheses_mono_without_edges_replaces_everywhere():
    """With no edge map every in-range pixel gets the prior; mono=None is plain sampling."""
    depth_range = torch.tensor([[1.0, 2.0]])
    mono = torch.full((1, 1, 5, 7), 0.375)
    plain = initial_hypotheses(depth_range, 5, (3, 4))
    got = initial_hypotheses(depth_range, 5, (3, 4), mono, None)
    assert torch.all((got != plain).sum(1) == 1)
    assert torch.all(got[0, 1] == torch.tensor(1.0) / torch.tensor(0.6875))


def test_initial_hypotheses_nan_prior_replaces_nothing():
    """A NaN monocular value fails the range test and leaves the uniform hypotheses."""
    mono = torch.full((1, 1, 5, 7), float("nan"))
    got = initial_hypotheses(torch.tensor([[1.0, 2.0]]), 5, (3, 4), mono, None)
    assert torch.equal(got, initial_hypotheses(torch.tensor([[1.0, 2.0]]), 5, (3, 4)))


def test_initial_hypotheses_prior_uses_each_samples_range():
    """Batch of 2, ranges [1, 2] and [2, 4], m = 0.375 everywhere, every pixel an edge.

    Sample 1's prior must be built from its own range: q = 0.25 + 0.25 m = 0.34375, which replaces
    candidate 1 of sample 1 (0.3125 / 0.375 tie). Built from sample 0's range it would be 0.6875,
    outside [0.25, 0.5], and sample 1 would keep its uniform hypotheses.
    """
    depth_range = torch.tensor([[1.0, 2.0], [2.0, 4.0]])
    mono = torch.full((2, 1, 5, 7), 0.375)
    edge = torch.ones(2, 1, 5, 7)
    plain = initial_hypotheses(depth_range, 5, (3, 4))
    got = initial_hypotheses(depth_range, 5, (3, 4), mono, edge)
    assert torch.all((got != plain).sum(1) == 1)
    assert torch.all(got[0, 1] == torch.tensor(1.0) / torch.tensor(0.6875))
    assert torch.all(got[1, 1] == torch.tensor(1.0) / torch.tensor(0.34375))


def test_initial_hypotheses_reference_mode_uses_first_samples_range():
    """mono_range_from_first_sample=True maps every prior with sample 0's range (reference), while
    the validity test still uses each sample's own range.

    Ranges [1, 4] (inverse 0.25..1) and [1, 2] (0.5..1). m = 0.75 -> q = 0.8125 from sample 0's
    range, inside sample 1's range and tied between candidates 2 (0.75) and 3 (0.875): sample 1's
    candidate 2 becomes 0.8125 (its own range would give 0.875, an existing candidate).
    m = 0.1 (bottom-right pixel) -> q = 0.325, outside sample 1's range: only sample 0 is
    replaced there.
    """
    depth_range = torch.tensor([[1.0, 4.0], [1.0, 2.0]])
    mono = torch.full((2, 1, 5, 7), 0.75)
    mono[:, 0, 4, 6] = 0.1
    edge = torch.ones(2, 1, 5, 7)
    plain = initial_hypotheses(depth_range, 5, (3, 4))
    ref = initial_hypotheses(depth_range, 5, (3, 4), mono, edge, mono_range_from_first_sample=True)
    inv1 = 1.0 / ref[1, :, 0, 0]
    torch.testing.assert_close(inv1, torch.tensor([0.5, 0.625, 0.8125, 0.875, 1.0]), rtol=1e-6, atol=0)
    assert torch.equal(ref[1, :, 2, 3], plain[1, :, 2, 3])
    assert (ref[0, :, 2, 3] != plain[0, :, 2, 3]).sum() == 1
    torch.testing.assert_close(1.0 / ref[0, 0, 2, 3], torch.tensor(0.325), rtol=1e-6, atol=0)
    # Default: sample 1's prior is 0.875, which coincides with candidate 3 (replaced by itself).
    own = initial_hypotheses(depth_range, 5, (3, 4), mono, edge)
    torch.testing.assert_close(1.0 / own[1, :, 0, 0], 1.0 / plain[1, :, 0, 0], rtol=1e-6, atol=0)
    assert not torch.allclose(own[1], ref[1])


# ---------------------------------------------------------------- alignment


def test_align_mono_recovers_scale_shift_despite_outliers():
    """80 % most confident pixels follow inv = a m + b exactly, 20 % least confident are wild:
    the fit recovers a, b (1e-5) and returns a m + b everywhere, per sample."""
    B, h, w = 2, 10, 10
    g = torch.Generator().manual_seed(3)
    mono = torch.rand(B, h, w, generator=g)
    a = torch.tensor([2e-3, -5e-4]).view(B, 1, 1)
    b = torch.tensor([5e-4, 3e-3]).view(B, 1, 1)
    inv = a * mono + b
    confidence = torch.rand(B, h, w, generator=g)
    low = confidence.flatten(1).argsort(1)[:, :20]  # the 20 least confident
    wild = inv.flatten(1).clone()
    wild.scatter_(1, low, torch.rand(B, 20, generator=g) * 100 + 50)
    got = align_mono(mono, wild.view(B, h, w), confidence, 0.8)
    torch.testing.assert_close(got, inv, rtol=1e-5, atol=1e-9)
    # Without the confidence selection the outliers would dominate the fit.
    assert not torch.allclose(align_mono(mono, wild.view(B, h, w), confidence, 1.0), inv, rtol=1e-2)


def test_align_mono_constant_mono_gives_mean():
    """A constant m on the selected pixels gives a = 0, b = mean of the target there, everywhere."""
    h, w = 4, 5
    conf = torch.arange(h * w, dtype=torch.float32).view(1, h, w)  # top 16 = indices 4..19
    mono = torch.full((1, h, w), 0.3)
    mono.view(-1)[:4] = torch.tensor([0.0, 0.9, 0.1, 0.5])  # unselected: must not matter
    target = torch.rand(1, h, w) * 1e-3
    got = align_mono(mono, target, conf, 0.8)
    expected = target.view(-1)[4:].double().mean().float()
    torch.testing.assert_close(got, expected.expand(1, h, w), rtol=1e-6, atol=0)


# ---------------------------------------------------------------- stages >= 2


def _bounds(h, w):
    g = torch.Generator().manual_seed(5)
    depth = torch.rand(1, h, w, generator=g) * 300 + 500
    half = torch.rand(1, h, w, generator=g) * 1e-4 + 1e-5
    return depth, 1.0 / depth + half, 1.0 / depth - half


def test_refined_hypotheses_shape_monotone_within_bounds():
    """[B, D, 2h, 2w], depth decreasing with index, inside the per-pixel bounds; the corner pixels
    (exact copies under align_corners=True) equal the uniform inverse values of their low-res pixel."""
    h, w, D = 3, 4, 4
    depth, inv_near, inv_far = _bounds(h, w)
    hyp = refined_hypotheses(depth, inv_near, inv_far, D)
    assert hyp.shape == (1, D, 2 * h, 2 * w)
    assert torch.all(hyp[:, 1:] < hyp[:, :-1])
    inv = 1.0 / hyp
    assert torch.all(inv >= inv_far.min() * (1 - 1e-6)) and torch.all(inv <= inv_near.max() * (1 + 1e-6))
    t = torch.tensor([0.0, 1 / 3, 2 / 3, 1.0]).view(1, D)
    for (r, c), (R, C) in {(0, 0): (0, 0), (0, w - 1): (0, 2 * w - 1), (h - 1, 0): (2 * h - 1, 0)}.items():
        lo, hi = inv_far[:, r, c].view(1, 1), inv_near[:, r, c].view(1, 1)
        torch.testing.assert_close(inv[:, :, R, C], lo + (hi - lo) * t, rtol=1e-6, atol=0)
        assert torch.all(inv[:, :, R, C] >= lo * (1 - 1e-6)) and torch.all(inv[:, :, R, C] <= hi * (1 + 1e-6))
    # Upsampling is bilinear with align_corners=True on INVERSE depth: output row 1 of column 0
    # lies 0.4 of the way from low-res row 0 to row 1 (1 * (h - 1) / (2h - 1) = 0.4).
    low = inv_far[:, :, 0].unsqueeze(1) + (inv_near - inv_far)[:, :, 0].unsqueeze(1) * t.view(1, D, 1)
    torch.testing.assert_close(inv[:, :, 1, 0], 0.6 * low[:, :, 0] + 0.4 * low[:, :, 1], rtol=1e-6, atol=0)


def test_refined_hypotheses_mono_replaces_only_inside_narrow_range():
    """2x2 previous stage, D=4, exact alignment (top_p=1, resized m = 1000 / depth so q = 1 / depth):

    pixel (0,0): range puts q at 1.2 spacings -> candidate 1 replaced by q;
    pixel (0,1): q above the near bound -> unchanged; pixel (1,0): q at 2.9 spacings -> candidate 3;
    pixel (1,1): q in range but not an edge -> unchanged. Read at the 4x4 corners (exact copies).
    """
    depth = torch.tensor([[[500.0, 600.0], [700.0, 800.0]]])
    q = 1.0 / depth
    s = torch.full_like(q, 2e-5)  # inverse spacing of the 4 candidates
    pos = torch.tensor([[[1.2, 3.5], [2.9, 1.6]]])  # q = lo + pos * s
    inv_far = q - pos * s
    inv_near = inv_far + 3 * s
    # Full-resolution 4x4 mono: each 2x2 block is m +- 0.3 in a checkerboard, so only the
    # AC=False x1/2 resize (the block mean) gives back m = 1000 / depth.
    checker = torch.tensor([[0.3, -0.3], [-0.3, 0.3]]).repeat(2, 2)
    mono = (torch.kron(1000.0 / depth[0], torch.ones(2, 2)) + checker).view(1, 1, 4, 4)
    conf = torch.ones(1, 2, 2)
    edge = torch.tensor([[[[1.0, 1.0], [1.0, 0.0]]]])
    plain = refined_hypotheses(depth, inv_near, inv_far, 4)
    got = refined_hypotheses(depth, inv_near, inv_far, 4, mono, conf, edge, 0.8, top_p=1.0)
    corners = {(0, 0): (0, 0), (0, 1): (0, 3), (1, 0): (3, 0), (1, 1): (3, 3)}
    replaced = {(0, 0): 1, (1, 0): 3}
    for (r, c), (R, C) in corners.items():
        if (r, c) in replaced:
            k = replaced[(r, c)]
            diff = (got[0, :, R, C] - plain[0, :, R, C]).abs() > 1e-3
            assert diff.tolist() == [i == k for i in range(4)]
            torch.testing.assert_close(got[0, k, R, C], depth[0, r, c], rtol=1e-5, atol=0)
        else:
            torch.testing.assert_close(got[0, :, R, C], plain[0, :, R, C], rtol=1e-6, atol=0)


def test_refined_hypotheses_mono_needs_confidence():
    """Mono guidance without the previous confidence is a ValueError."""
    depth, inv_near, inv_far = _bounds(2, 2)
    with pytest.raises(ValueError, match="confidence"):
        refined_hypotheses(depth, inv_near, inv_far, 4, torch.rand(1, 1, 4, 4))


def test_next_inverse_range_known_answer():
    """Spacing is read from hypotheses 1 and 2: inverse [0.1, 0.2, 0.4, 0.5] -> spacing 0.2, so
    depth 4 and ratio 0.5 give (near, far) = (0.35, 0.15)."""
    inv = torch.tensor([[0.1, 0.2, 0.4, 0.5], [0.25, 0.5, 1.0, 2.0]]).T.reshape(1, 4, 1, 2)
    depth = torch.tensor([[[4.0, 1.0]]], requires_grad=True)
    near, far = next_inverse_range(depth, 1.0 / inv, 0.5)
    torch.testing.assert_close(near, torch.tensor([[[0.35, 1.25]]]))
    torch.testing.assert_close(far, torch.tensor([[[0.15, 0.75]]]))
    assert not near.requires_grad and not far.requires_grad


# ---------------------------------------------------------------- cost volume


def test_group_correlation_known_answer():
    """Contiguous channel groups, mean over each group's channels of ref * warped, per depth plane."""
    ref = torch.tensor([1.0, 2.0, 3.0, 4.0]).view(1, 4, 1, 1)
    warped = torch.tensor([[5.0, 6.0, 7.0, 8.0], [1.0, 0.0, -1.0, 2.0]]).T.reshape(1, 4, 2, 1, 1)
    corr = group_correlation(ref, warped, 2)
    assert corr.shape == (1, 2, 2, 1, 1)
    # plane 0: (5 + 12) / 2, (21 + 32) / 2; plane 1: (1 + 0) / 2, (-3 + 8) / 2
    assert corr.flatten().tolist() == [8.5, 0.5, 26.5, 2.5]


def test_group_correlation_spatial_and_single_group():
    """G = 1 is the channel mean of the product, pixel by pixel."""
    ref = torch.tensor([[[1.0, 2.0]], [[3.0, -1.0]]]).unsqueeze(0)  # 1,2,1,2
    warped = torch.tensor([[[2.0, 4.0]], [[1.0, 1.0]]]).view(1, 2, 1, 1, 2)
    corr = group_correlation(ref, warped, 1)
    assert corr.flatten().tolist() == [2.5, 3.5]


def _identity_rel(B, S):
    K = torch.tensor([[10.0, 0.0, 2.0], [0.0, 10.0, 1.5], [0.0, 0.0, 1.0]])
    P = projection_matrix(K, torch.eye(4))
    return relative_projection(P, P).expand(B, S, 4, 4)


def test_fused_cost_volume_one_source_is_its_correlation():
    """Identity cameras, one source: the weights cancel and the result is the group correlation of
    ref and src at every plane (up to the 1e-8 in the denominator)."""
    B, C, H, W, D = 1, 8, 4, 5, 3
    ref, src = torch.randn(B, C, H, W), torch.randn(B, 1, C, H, W)
    hyp = torch.tensor([2.0, 3.0, 5.0]).view(1, D, 1, 1).expand(B, D, H, W)
    fused = fused_cost_volume(ref, src, _identity_rel(B, 1), hyp, 2, 2.0)
    expected = (ref * src[:, 0]).view(B, 2, 4, H, W).mean(2)
    for d in range(D):
        torch.testing.assert_close(fused[:, :, d], expected, rtol=1e-5, atol=1e-6)


def test_fused_cost_volume_two_identical_sources_equal_one():
    """Two copies of a source under a general camera give the same volume as that source alone."""
    B, C, H, W, D = 1, 8, 4, 5, 3
    K = torch.tensor([[10.0, 0.0, 2.0], [0.0, 10.0, 1.5], [0.0, 0.0, 1.0]])
    E = torch.eye(4)
    E[:3, 3] = torch.tensor([-0.4, 0.1, 0.05])
    rel = relative_projection(projection_matrix(K, E), projection_matrix(K, torch.eye(4)))[None, None]
    ref, src = torch.randn(B, C, H, W), torch.randn(B, 1, C, H, W)
    hyp = torch.tensor([2.0, 3.0, 5.0]).view(1, D, 1, 1).expand(B, D, H, W)
    one = fused_cost_volume(ref, src, rel, hyp, 4, 2.0)
    two = fused_cost_volume(ref, src.expand(B, 2, C, H, W), rel.expand(B, 2, 4, 4), hyp, 4, 2.0)
    torch.testing.assert_close(two, one, rtol=1e-5, atol=1e-6)


def test_fused_cost_volume_single_plane_averages_sources():
    """With D = 1 every softmax weight is 1/sqrt(C), so the fusion is the plain mean over sources."""
    B, C, H, W = 1, 4, 3, 3
    ref = torch.randn(B, C, H, W)
    src = torch.randn(B, 2, C, H, W)
    hyp = torch.full((B, 1, H, W), 4.0)
    fused = fused_cost_volume(ref, src, _identity_rel(B, 2), hyp, 2, 2.0)
    c0 = (ref * src[:, 0]).view(B, 2, 2, H, W).mean(2)
    c1 = (ref * src[:, 1]).view(B, 2, 2, H, W).mean(2)
    torch.testing.assert_close(fused[:, :, 0], (c0 + c1) / 2, rtol=1e-5, atol=1e-6)


# ---------------------------------------------------------------- readout


def test_depth_readout_known_answer():
    """WTA = hypothesis at argmax P (lower index on ties), expectation = sum P h, confidence = max P."""
    prob = torch.tensor([[0.1, 0.2, 0.6, 0.1], [0.1, 0.4, 0.1, 0.4], [0.7, 0.1, 0.1, 0.1]]).T
    prob = prob.reshape(1, 4, 1, 3).requires_grad_(True)
    hyp = torch.tensor([[8.0, 4.0, 2.0, 1.0], [80.0, 40.0, 20.0, 10.0], [9.0, 7.0, 5.0, 3.0]]).T
    hyp = hyp.reshape(1, 4, 1, 3)
    out = depth_readout(prob, hyp)
    assert out["depth"].tolist() == [[[2.0, 40.0, 9.0]]]
    expected = torch.tensor([[[0.8 + 0.8 + 1.2 + 0.1, 8 + 16 + 2 + 4, 6.3 + 0.7 + 0.5 + 0.3]]])
    torch.testing.assert_close(out["depth_expectation"], expected)
    torch.testing.assert_close(out["confidence"], torch.tensor([[[0.6, 0.4, 0.7]]]))
    assert not out["confidence"].requires_grad and out["depth_expectation"].requires_grad
