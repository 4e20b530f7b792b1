"""Tests for the training objective (monomvsnet/training/losses.py), against known answers of the authors'
DTU loss."""

import math

import pytest
import torch

from monomvsnet.training.losses import (
    LossConfig,
    MonoMVSLoss,
    _random_valid_pixels,
    cross_entropy_loss,
    range_error_ratio,
    relative_consistency_loss,
)


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def _hyp(B, D, H, W, far=900.0, near=400.0):
    inv = torch.linspace(1.0 / far, 1.0 / near, D).view(1, D, 1, 1)
    return (1.0 / inv).expand(B, D, H, W).contiguous()


# ---------------------------------------------------------------- cross-entropy


def test_ce_one_hot_at_gt_bin_is_zero():
    """A one-hot volume at the GT's nearest hypothesis has CE ~ 0 (only the 1e-6 inside the log)."""
    B, D, H, W = 2, 8, 3, 4
    hyp = _hyp(B, D, H, W)
    index = torch.randint(0, D, (B, H, W))
    gt = hyp.gather(1, index.unsqueeze(1)).squeeze(1) * 1.001  # near bin `index`
    prob = torch.nn.functional.one_hot(index, D).permute(0, 3, 1, 2).float()
    loss = cross_entropy_loss(prob, hyp, gt, torch.ones(B, H, W, dtype=torch.bool))
    assert abs(loss.item()) < 1e-5
    # The same volume shifted by one bin is heavily penalised.
    wrong = torch.roll(prob, 1, dims=1)
    assert cross_entropy_loss(wrong, hyp, gt, torch.ones(B, H, W, dtype=torch.bool)) > 10


@pytest.mark.parametrize("D", [4, 8])
def test_ce_uniform_volume_is_log_d(D):
    """A uniform volume over D hypotheses has CE = ln(D) (within 1e-5)."""
    B, H, W = 2, 3, 4
    hyp = _hyp(B, D, H, W)
    prob = torch.full((B, D, H, W), 1.0 / D)
    gt = torch.rand(B, H, W) * 500 + 400
    loss = cross_entropy_loss(prob, hyp, gt, torch.ones(B, H, W, dtype=torch.bool))
    assert abs(loss.item() - math.log(D)) < 1e-5


def test_ce_gt_bin_depth_versus_inverse():
    """Hypotheses (4, 2), GT 2.9: nearest in depth is index 1 (|2-2.9| = 0.9 < 1.1), nearest in
    inverse depth is index 0 (|0.25-0.345| < |0.5-0.345|). Default target = depth."""
    hyp = torch.tensor([4.0, 2.0]).view(1, 2, 1, 1)
    prob = torch.tensor([0.9, 0.1]).view(1, 2, 1, 1)
    gt = torch.full((1, 1, 1), 2.9)
    mask = torch.ones(1, 1, 1, dtype=torch.bool)
    ce_depth = cross_entropy_loss(prob, hyp, gt, mask)
    ce_inverse = cross_entropy_loss(prob, hyp, gt, mask, target="inverse")
    assert ce_depth.item() == pytest.approx(-math.log(0.1 + 1e-6), rel=1e-6)
    assert ce_inverse.item() == pytest.approx(-math.log(0.9 + 1e-6), rel=1e-6)


def test_ce_ignores_masked_out_pixels():
    """Changing probabilities and GT at masked-out pixels leaves the loss unchanged."""
    B, D, H, W = 2, 4, 3, 3
    hyp = _hyp(B, D, H, W)
    prob = torch.softmax(torch.randn(B, D, H, W), 1)
    gt = torch.rand(B, H, W) * 500 + 400
    mask = torch.rand(B, H, W) > 0.4
    mask[:, 0, 0] = True
    base = cross_entropy_loss(prob, hyp, gt, mask)
    prob2 = torch.where(mask.unsqueeze(1), prob, torch.softmax(torch.randn(B, D, H, W), 1))
    gt2 = torch.where(mask, gt, torch.full_like(gt, 1e6))
    torch.testing.assert_close(cross_entropy_loss(prob2, hyp, gt2, mask), base, rtol=0, atol=0)
    # A masked-in pixel does matter.
    prob3 = prob.clone()
    prob3[0, :, 0, 0] = 0.25
    assert cross_entropy_loss(prob3, hyp, gt, mask) != base


def test_ce_per_image_normalisation():
    """An image with 1 valid pixel (CE ln 2) and one with 100 (CE ln 4 each) average to
    (ln 2 + ln 4) / 2, not the pixel-weighted mean."""
    D, H, W = 4, 10, 10
    hyp = _hyp(2, D, H, W)
    gt = hyp[:, 0] * 1.0001  # bin 0 everywhere
    prob = torch.full((2, D, H, W), 0.25)
    prob[0, :, 0, 0] = torch.tensor([0.5, 0.5, 0.0, 0.0])
    mask = torch.zeros(2, H, W, dtype=torch.bool)
    mask[0, 0, 0] = True
    mask[1] = True
    loss = cross_entropy_loss(prob, hyp, gt, mask)
    assert loss.item() == pytest.approx((math.log(2) + math.log(4)) / 2, abs=1e-5)


# ---------------------------------------------------------------- relative consistency


def test_rc_zero_when_ordering_agrees():
    """depth = 1 / (mono + c) (mono larger = nearer) gives RC loss exactly 0."""
    B, H, W = 2, 8, 8
    mono = torch.rand(B, H, W)
    depth = (1.0 / (mono + 0.1)).requires_grad_(True)
    mask = torch.ones(B, H, W, dtype=torch.bool)
    for seed in range(3):
        assert relative_consistency_loss(depth, mono, mask, 16, _gen(seed)).item() == 0.0
    # Reversed ordering (depth increasing with mono) is penalised.
    assert relative_consistency_loss(1.0 / (1.1 - mono), mono, mask, 16, _gen(0)) > 0


@pytest.mark.parametrize("num_pairs", [1, 4])
def test_rc_two_valid_pixels_hand_value(num_pairs):
    """Only two valid pixels (depths 3 and 5) among 9: the only pair is fixed.

    mono says the depth-5 pixel is nearer -> e = 2 whatever the pair order; mono agrees -> 0.
    """
    depth = torch.full((1, 3, 3), 100.0)
    depth[0, 0, 1], depth[0, 2, 2] = 3.0, 5.0
    mask = torch.zeros(1, 3, 3, dtype=torch.bool)
    mask[0, 0, 1] = mask[0, 2, 2] = True
    disagree = torch.rand(1, 3, 3)
    disagree[0, 0, 1], disagree[0, 2, 2] = 0.2, 0.7
    agree = disagree.clone()
    agree[0, 0, 1], agree[0, 2, 2] = 0.7, 0.2
    for seed in range(5):
        assert relative_consistency_loss(depth, disagree, mask, num_pairs, _gen(seed)).item() == 2.0
        assert relative_consistency_loss(depth, agree, mask, num_pairs, _gen(seed)).item() == 0.0


def test_rc_mono_tie_goes_to_else_branch():
    """Equal mono values take the else branch e = d1 - d2 (d1 = the pixel drawn first), so over
    seeds both 0 and |d1 - d2| = 2 occur; which one is read from the loss's own draw."""
    depth = torch.tensor([[3.0, 5.0]])
    mono = torch.tensor([[0.4, 0.4]])
    mask = torch.ones(1, 2, dtype=torch.bool)
    values = set()
    for seed in range(30):
        loss = relative_consistency_loss(depth, mono, mask, 1, _gen(seed)).item()
        first = int(_random_valid_pixels(mask, 2, _gen(seed))[0, 0])  # the draw the loss made
        assert loss == (2.0 if first == 1 else 0.0)  # d1 - d2 = 5 - 3 or 3 - 5
        values.add(loss)
    assert values == {0.0, 2.0}


def _two_images():
    """Within each image the depth order agrees with mono; across the images it does not."""
    depth = torch.tensor([[[1.0, 2.0]], [[10.0, 20.0]]])
    mono = torch.tensor([[[0.9, 0.8]], [[0.99, 0.95]]])
    return depth, mono, torch.ones(2, 1, 2, dtype=torch.bool)


def test_rc_pairs_within_image_by_default():
    """By default pairs never join two images, so the loss is 0 for every seed."""
    depth, mono, mask = _two_images()
    for seed in range(20):
        assert relative_consistency_loss(depth, mono, mask, 2, _gen(seed)).item() == 0.0


def test_rc_across_batch_mixes_images():
    """With across_batch=True (reference) cross-image pairs are drawn and penalised for some seed."""
    depth, mono, mask = _two_images()
    values = [relative_consistency_loss(depth, mono, mask, 2, _gen(s), across_batch=True) for s in range(20)]
    assert max(v.item() for v in values) > 0


def test_rc_few_valid_pixels():
    """5 valid pixels with M = 100 uses the 2 complete pairs; 1 pixel per image gives 0; no valid
    pixel gives 0 with a graph that backward() accepts."""
    depth = torch.arange(1.0, 10.0).view(1, 3, 3).requires_grad_(True)
    mono = torch.arange(9.0).view(1, 3, 3)  # larger mono with larger depth: every pair disagrees
    mask = torch.zeros(1, 3, 3, dtype=torch.bool)
    mask.view(-1)[:5] = True
    loss = relative_consistency_loss(depth, mono, mask, 100, _gen(0))
    assert torch.isfinite(loss) and 1.0 <= loss.item() <= 4.0
    loss.backward()
    assert depth.grad is not None and (depth.grad != 0).sum() == 4  # 4 of the 5 pixels drawn

    for shape in [(1, 3, 3), (2, 1, 1)]:
        d = torch.rand(shape, requires_grad=True)
        empty = relative_consistency_loss(d, torch.rand(shape), torch.zeros(shape, dtype=torch.bool), 8)
        assert empty.item() == 0.0
        empty.backward()
        assert d.grad is not None and torch.all(d.grad == 0)


def test_rc_seed_reproducible_and_gradient_to_depth_only():
    """The same generator seed gives the same loss; the gradient reaches depth, never mono."""
    B, H, W = 2, 6, 6
    depth = (torch.rand(B, H, W) * 100 + 400).requires_grad_(True)
    mono = torch.rand(B, H, W, requires_grad=True)
    mask = torch.rand(B, H, W) > 0.3
    a = relative_consistency_loss(depth, mono, mask, 5, _gen(7))
    b = relative_consistency_loss(depth, mono, mask, 5, _gen(7))
    assert a.item() == b.item() and a.item() > 0
    a.backward()
    assert mono.grad is None
    assert depth.grad is not None and depth.grad.abs().sum() > 0
    assert torch.all(depth.grad[~mask] == 0)


# ---------------------------------------------------------------- range error ratio


def test_range_error_ratio_known_answer():
    """Inverse hypotheses (0.125, 0.25, 0.5), spacing |0.5 - 0.25| = 0.25: GT inverse 0.7 (0.2 from
    0.5) and 0.3 are covered, 1.0 and 0.8 are not; a masked-out pixel does not count -> 2 / 4.
    An empty mask gives NaN."""
    hyp = (1.0 / torch.tensor([0.125, 0.25, 0.5])).view(1, 3, 1, 1).expand(1, 3, 1, 5)
    gt = 1.0 / torch.tensor([[[0.7, 0.3, 1.0, 0.8, 5.0]]])
    mask = torch.tensor([[[True, True, True, True, False]]])
    assert range_error_ratio(hyp, gt, mask).item() == pytest.approx(0.5)
    assert range_error_ratio(hyp, gt, torch.zeros_like(mask)).isnan()


# ---------------------------------------------------------------- full objective


def _fake(B=1, use_mono=True):
    """Uniform probability volumes (CE = ln D per stage) and a stage-4 RC of exactly 2.

    The stage-4 mask holds two pixels (depths 3 and 5, mono ordering reversed), confidence 0, so the
    RC loss has a single, fixed pair.
    """
    ndepths, sizes = (8, 8, 4, 4), [(2, 2), (4, 4), (8, 8), (16, 16)]
    stages, gts, masks = [], [], []
    for D, (h, w) in zip(ndepths, sizes):
        stages.append(
            {
                "prob_volume": torch.full((B, D, h, w), 1.0 / D, requires_grad=True),
                "hypotheses": _hyp(B, D, h, w),
                "confidence": torch.zeros(B, h, w),
                "depth_expectation": torch.full((B, h, w), 7.0, requires_grad=True),
            }
        )
        gts.append(torch.full((B, h, w), 600.0))
        masks.append(torch.ones(B, h, w))
    masks[-1] = torch.zeros(B, 16, 16)
    masks[-1][:, 3, 4] = masks[-1][:, 10, 11] = 1.0
    with torch.no_grad():
        stages[-1]["depth_expectation"][:, 3, 4] = 3.0
        stages[-1]["depth_expectation"][:, 10, 11] = 5.0
    mono = torch.rand(B, 1, 16, 16)
    mono[:, 0, 3, 4], mono[:, 0, 10, 11] = 0.1, 0.9
    pred = {"stages": stages, "mono_depth": mono if use_mono else None}
    return pred, {"depth_gt": gts, "mask": masks}


def test_monomvs_loss_total_and_keys():
    """total = sum of the 4 CE + 0.01 rc, with CE_s = ln D_s and rc = 2; logged keys present;
    gradients reach the probability volumes and the stage-4 expectation."""
    pred, batch = _fake()
    out = MonoMVSLoss(generator=_gen(0))(pred, batch)
    expected_keys = {f"ce_stage{s}" for s in range(1, 5)} | {f"range_err_stage{s}" for s in range(1, 5)}
    assert set(out) == expected_keys | {"rc", "total"}
    for s, D in enumerate((8, 8, 4, 4), start=1):
        assert out[f"ce_stage{s}"].item() == pytest.approx(math.log(D), abs=1e-5)
    assert out["rc"].item() == pytest.approx(2.0)
    expected_total = 2 * math.log(8) + 2 * math.log(4) + 0.01 * 2.0
    assert out["total"].item() == pytest.approx(expected_total, abs=1e-4)
    out["total"].backward()
    assert all(st["prob_volume"].grad is not None for st in pred["stages"])
    assert pred["stages"][-1]["depth_expectation"].grad is not None


def test_monomvs_loss_without_rc():
    """use_rc=False drops the rc term and key; a missing mono map is then fine."""
    pred, batch = _fake(use_mono=False)
    out = MonoMVSLoss(LossConfig(use_rc=False))(pred, batch)
    assert "rc" not in out
    assert out["total"].item() == pytest.approx(2 * math.log(8) + 2 * math.log(4), abs=1e-4)


def test_monomvs_loss_rc_needs_mono():
    """use_rc=True without a monocular map is a ValueError that names the setting."""
    pred, batch = _fake(use_mono=False)
    with pytest.raises(ValueError, match="use_rc"):
        MonoMVSLoss()(pred, batch)


def test_monomvs_loss_stage_weights():
    """stage_weights scale each stage's CE in the total: (2, 0, 1, 1) -> 2 ln 8 + 2 ln 4."""
    pred, batch = _fake()
    out = MonoMVSLoss(LossConfig(stage_weights=(2.0, 0.0, 1.0, 1.0), use_rc=False))(pred, batch)
    assert out["total"].item() == pytest.approx(2 * math.log(8) + 2 * math.log(4), abs=1e-4)


def test_monomvs_loss_rc_mask_is_gt_or_confident():
    """The RC pixels are the stage-4 GT mask OR confidence > 0.3 (strict): confidence exactly 0.3
    keeps the single fixed pair (rc = 2); 0.31 everywhere adds every pixel, as a direct call with
    that mask and the same seed confirms."""
    pred, batch = _fake()
    pred["stages"][-1]["confidence"] = torch.full((1, 16, 16), 0.3)
    assert MonoMVSLoss(generator=_gen(0))(pred, batch)["rc"].item() == pytest.approx(2.0)
    pred["stages"][-1]["confidence"] = torch.full((1, 16, 16), 0.31)
    rc = MonoMVSLoss(generator=_gen(0))(pred, batch)["rc"]
    last = pred["stages"][-1]
    direct = relative_consistency_loss(
        last["depth_expectation"], pred["mono_depth"], torch.ones(1, 16, 16, dtype=torch.bool), 32768, _gen(0)
    )
    assert rc.item() == direct.item()
    assert rc.item() != pytest.approx(2.0)
