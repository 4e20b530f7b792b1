"""Tests for the TEED edge detector (monomvsnet/models/edge.py)."""

import math

import pytest
import torch
from helpers import read_tsv
from torch import nn

from monomvsnet.models.edge import (
    EDGE_INPUT_CONVENTIONS,
    TEED,
    Smish,
    load_teed_weights,
    prepare_edge_input,
    smish,
)


def _smish_math(x: float) -> float:
    return x * math.tanh(math.log(1.0 + 1.0 / (1.0 + math.exp(-x))))


# ---------------------------------------------------------------- structure


def test_state_dict_matches_checkpoint_listing():
    """Key names, order and shapes equal those of the published TEED_model.pth."""
    expected = read_tsv("teed_state_dict.tsv")
    got = {k: list(v.shape) for k, v in TEED().state_dict().items()}
    assert got == expected
    assert list(got) == list(expected)


def test_parameter_count():
    """TEED has exactly 58,910 parameters."""
    assert sum(p.numel() for p in TEED().parameters()) == 58_910


def test_every_conv_has_bias_and_no_norm_or_inplace():
    """Every (transposed) conv has a bias, there are no norm layers, and no module acts in place."""
    for name, module in TEED().named_modules():
        if isinstance(module, (nn.Conv2d, nn.ConvTranspose2d)):
            assert module.bias is not None, name
        assert not isinstance(module, (nn.modules.batchnorm._BatchNorm, nn.GroupNorm, nn.LayerNorm)), name
        assert not getattr(module, "inplace", False), name


# ---------------------------------------------------------------- shapes


@pytest.mark.parametrize("batch", [1, 2])
@pytest.mark.parametrize("size", [(32, 48), (64, 64), (4, 8)])
def test_output_shape(batch, size):
    """The output is B x 1 x H x W for any H, W that are multiples of 4."""
    height, width = size
    out = TEED().eval()(torch.rand(batch, 3, height, width) * 255)
    assert out.shape == (batch, 1, height, width)
    assert torch.isfinite(out).all()


@pytest.mark.parametrize("size", [(30, 48), (32, 50), (33, 33)])
def test_non_multiple_of_four_raises(size):
    """H or W not a multiple of 4 raises a ValueError that names the size."""
    height, width = size
    with pytest.raises(ValueError, match=f"H={height}, W={width}"):
        TEED()(torch.rand(1, 3, height, width))


def test_wrong_channel_count_raises():
    """A non-RGB input raises a ValueError naming the shape."""
    with pytest.raises(ValueError, match=r"\[1, 1, 8, 8\]"):
        TEED()(torch.rand(1, 1, 8, 8))


def test_forward_does_not_modify_input():
    """The forward pass leaves its input untouched (no in-place activation leaks out)."""
    x = torch.rand(1, 3, 16, 16) * 255
    x_copy = x.clone()
    TEED()(x)
    assert torch.equal(x, x_copy)


# ---------------------------------------------------------------- smish


def test_smish_known_values():
    """smish(0) = 0 and smish(x) = x * tanh(ln(1 + sigmoid(x))) at a few points."""
    assert smish(torch.zeros(1)).item() == 0.0
    points = [-5.0, -1.0, -0.3, 0.5, 1.0, 3.0, 20.0]
    got = smish(torch.tensor(points, dtype=torch.float64))
    expected = torch.tensor([_smish_math(x) for x in points], dtype=torch.float64)
    torch.testing.assert_close(got, expected, rtol=1e-12, atol=1e-12)
    # x = 1: 1 * tanh(ln(1 + sigmoid(1))) ~= 0.4434
    assert smish(torch.tensor(1.0)).item() == pytest.approx(math.tanh(math.log(1 + 1 / (1 + math.exp(-1)))))


def test_smish_module_matches_function():
    """The Smish module computes the same values as the smish function."""
    x = torch.randn(2, 3, 4, 5)
    assert torch.equal(Smish()(x), smish(x))


def test_smish_gradcheck():
    """smish has correct analytic gradients (float64 gradcheck)."""
    x = torch.randn(1, 3, 3, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(smish, (x,))


# ---------------------------------------------------------------- DoubleFusion known answer


def test_fused_output_known_answer():
    """With zero weights everywhere except the last biases of the up-blocks and centre-only fusion
    taps, the output is the hand-computed DoubleFusion value Smish(sum_o(a_o + b_o)) at every pixel,
    where a_o = w1_o * smish(c_{o // 8}) + beta1_o and b_o = w2_o * smish(a_o) + beta2_o."""
    model = TEED()
    with torch.no_grad():
        for p in model.parameters():
            p.zero_()
        side_biases = [0.7, -0.4, 1.3]  # constant value of each up-block output
        model.up_block_1.features[2].bias.fill_(side_biases[0])
        model.up_block_2.features[2].bias.fill_(side_biases[1])
        model.up_block_3.features[5].bias.fill_(side_biases[2])
        w1 = [0.1 * (o - 12) for o in range(24)]
        beta1 = [0.05 * ((o % 5) - 2) for o in range(24)]
        w2 = [0.3 - 0.02 * o for o in range(24)]
        beta2 = [0.01 * o for o in range(24)]
        # Centre tap only, so zero padding does not change the border pixels.
        model.block_cat.DWconv1.weight[:, 0, 1, 1] = torch.tensor(w1)
        model.block_cat.DWconv1.bias.copy_(torch.tensor(beta1))
        model.block_cat.DWconv2.weight[:, 0, 1, 1] = torch.tensor(w2)
        model.block_cat.DWconv2.bias.copy_(torch.tensor(beta2))

    total = 0.0
    for o in range(24):
        a = w1[o] * _smish_math(side_biases[o // 8]) + beta1[o]
        b = w2[o] * _smish_math(a) + beta2[o]
        total += a + b
    expected = _smish_math(total)

    out = model(torch.rand(2, 3, 12, 16) * 255)
    torch.testing.assert_close(out, torch.full((2, 1, 12, 16), expected), rtol=1e-5, atol=1e-6)


# ---------------------------------------------------------------- input conventions


def test_prepare_edge_input_rgb255():
    """'rgb255' (the default) keeps RGB order and scales by 255 without mean subtraction."""
    pixel = torch.tensor([0.2, 0.4, 0.6]).view(1, 3, 1, 1)
    expected = torch.tensor([51.0, 102.0, 153.0]).view(1, 3, 1, 1)
    torch.testing.assert_close(prepare_edge_input(pixel, "rgb255"), expected)
    torch.testing.assert_close(prepare_edge_input(pixel), expected)


def test_prepare_edge_input_bgr_mean():
    """'bgr_mean' flips to BGR, scales by 255 and subtracts the BGR mean (103.939, 116.779, 123.68)."""
    pixel = torch.tensor([0.2, 0.4, 0.6]).view(1, 3, 1, 1)
    expected = torch.tensor([153.0 - 103.939, 102.0 - 116.779, 51.0 - 123.68]).view(1, 3, 1, 1)
    torch.testing.assert_close(prepare_edge_input(pixel, "bgr_mean"), expected)


def test_prepare_edge_input_unknown_convention():
    """An unknown convention raises a ValueError listing every valid one."""
    assert EDGE_INPUT_CONVENTIONS == ("rgb255", "bgr_mean")
    with pytest.raises(ValueError) as info:
        prepare_edge_input(torch.rand(1, 3, 4, 4), "bgr")
    for name in EDGE_INPUT_CONVENTIONS:
        assert name in str(info.value)


def test_prepare_edge_input_rejects_integer_images():
    """uint8 images are rejected rather than silently wrapping around when scaled by 255."""
    with pytest.raises(ValueError, match="floating point"):
        prepare_edge_input(torch.zeros(1, 3, 4, 4, dtype=torch.uint8))


# ---------------------------------------------------------------- weight loading


def test_load_weights_round_trip(tmp_path):
    """A saved state dict loaded into a fresh model gives identical outputs."""
    source = TEED().eval()
    path = tmp_path / "teed.pth"
    torch.save(source.state_dict(), path)
    target = TEED().eval()
    load_teed_weights(target, path)
    x = torch.rand(1, 3, 16, 20) * 255
    with torch.no_grad():
        assert torch.equal(source(x), target(x))


def test_load_weights_strips_module_prefix(tmp_path):
    """A DataParallel checkpoint (keys prefixed 'module.') loads the same weights."""
    source = TEED()
    path = tmp_path / "teed_dp.pth"
    torch.save({f"module.{k}": v for k, v in source.state_dict().items()}, path)
    target = TEED()
    load_teed_weights(target, path)
    for key, value in source.state_dict().items():
        assert torch.equal(value, target.state_dict()[key]), key


def test_load_weights_bad_file_raises(tmp_path):
    """A checkpoint with a missing, an unexpected and a mis-shaped key raises a ValueError naming the
    offending keys and the file."""
    state = TEED().state_dict()
    del state["block_1.conv1.bias"]
    state["extra.weight"] = torch.zeros(1)
    state["side_1.conv.weight"] = torch.zeros(32, 16, 3, 3)
    path = tmp_path / "broken_teed.pth"
    torch.save(state, path)
    with pytest.raises(ValueError) as info:
        load_teed_weights(TEED(), path)
    message = str(info.value)
    for text in ("block_1.conv1.bias", "extra.weight", "side_1.conv.weight", "broken_teed.pth"):
        assert text in message


def test_load_weights_unreadable_file_raises(tmp_path):
    """A file that is not a PyTorch checkpoint raises a ValueError naming the file."""
    path = tmp_path / "not_a_checkpoint.pth"
    path.write_bytes(b"definitely not a checkpoint")
    with pytest.raises(ValueError, match="not_a_checkpoint.pth"):
        load_teed_weights(TEED(), path)
