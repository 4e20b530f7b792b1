"""Tests of the Depth Anything V2 re-implementation and the MonoMVSNet monocular prior."""

import copy
import math
import re

import pytest
import torch
import torch.nn.functional as F
from helpers import read_tsv

from monomvsnet.models.dinov2 import Attention, Block, interpolate_pos_embed
from monomvsnet.models.mono import (
    DepthAnythingV2,
    load_depth_anything_weights,
    mono_prior,
    normalize_min_max,
)
from monomvsnet.models.weights import check_and_load_state_dict, read_state_dict


def _count(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def _layout(keys) -> set[str]:
    return {re.sub(r"blocks\.\d+\.", "blocks.N.", k) for k in keys}


@pytest.fixture(scope="module")
def _vits_template() -> DepthAnythingV2:
    torch.manual_seed(0)
    return DepthAnythingV2("vits").eval()


@pytest.fixture
def vits(_vits_template) -> DepthAnythingV2:
    # A copy is much cheaper than a fresh random init, and tests may modify their model.
    return copy.deepcopy(_vits_template)


# --------------------------------------------------------------------------- structure


def test_state_dict_matches_official_vits_checkpoint(vits):
    """state_dict() keys (in order) and shapes equal the official depth_anything_v2_vits.pth listing."""
    expected = read_tsv("depth_anything_v2_vits_state_dict.tsv")
    got = {k: list(v.shape) for k, v in vits.state_dict().items()}
    assert list(got) == list(expected)
    assert got == expected


def test_parameter_counts_vits(vits):
    """ViT-S model has 24,785,089 parameters: DINOv2 22,056,576 + DPT head 2,728,513 (the official
    ``depth_anything_v2_vits.pth``)."""
    assert _count(vits.pretrained) == 22_056_576
    assert _count(vits.depth_head) == 2_728_513
    assert _count(vits) == 24_785_089


@pytest.mark.parametrize(
    "encoder, n_blocks, dim, n_params", [("vitb", 12, 768, 97_470_785), ("vitl", 24, 1024, 335_315_649)]
)
def test_larger_encoders_share_the_key_layout(vits, encoder, n_blocks, dim, n_params):
    """ViT-B/L build, with the ViT-S key set modulo the block count and the published sizes (97.5M/335.3M)."""
    with torch.device("meta"):  # no memory or init time for the big models
        model = DepthAnythingV2(encoder)
    keys = model.state_dict().keys()
    assert _layout(keys) == _layout(vits.state_dict().keys())
    assert len(model.pretrained.blocks) == n_blocks
    assert model.state_dict()["pretrained.pos_embed"].shape == (1, 1370, dim)
    assert model.intermediate_blocks[-1] == n_blocks - 1
    assert _count(model) == n_params


def test_unknown_encoder_is_rejected():
    """An encoder name outside vits/vitb/vitl raises ValueError."""
    with pytest.raises(ValueError, match="vitg"):
        DepthAnythingV2("vitg")


# --------------------------------------------------------------------------- position embedding


def _cubic_matrix(n_out: int, n_in: int, src_per_dst: float) -> torch.Tensor:
    """Cubic-convolution (A = -0.75) resampling matrix, taps clamped to the border, half-pixel centres."""
    a = -0.75
    mat = torch.zeros(n_out, n_in, dtype=torch.float64)
    for i in range(n_out):
        s = (i + 0.5) * src_per_dst - 0.5
        f = math.floor(s)
        for k in range(-1, 3):
            x = abs(s - (f + k))
            if x <= 1:
                w = (a + 2) * x**3 - (a + 3) * x**2 + 1
            elif x < 2:
                w = a * x**3 - 5 * a * x**2 + 8 * a * x - 4 * a
            else:
                w = 0.0
            mat[i, min(max(f + k, 0), n_in - 1)] += w
    return mat


def _random_table(dim: int = 8) -> torch.Tensor:
    return torch.randn(1, 1 + 37 * 37, dim)


def test_pos_embed_equals_interpolate_with_offset_scale_factor():
    """The patch table is resized by F.interpolate(bicubic, AC=False, sf=((h_p+.1)/37, (w_p+.1)/37))."""
    table = _random_table()
    out = interpolate_pos_embed(table, 36, 45)
    grid = table[:, 1:].reshape(1, 37, 37, -1).permute(0, 3, 1, 2)
    direct = F.interpolate(grid, scale_factor=(36.1 / 37, 45.1 / 37), mode="bicubic", align_corners=False)
    assert out.shape == (1, 1 + 36 * 45, 8)
    assert torch.equal(out[:, 0], table[:, 0])
    assert torch.equal(out[:, 1:], direct.permute(0, 2, 3, 1).reshape(1, 36 * 45, -1))


def test_pos_embed_known_answer_source_coordinates():
    """Output row i samples source row (i+0.5)*37/(h_p+0.1)-0.5 with the A=-0.75 cubic kernel."""
    table = _random_table(dim=3)
    h_p, w_p = 18, 22
    rows = _cubic_matrix(h_p, 37, 37 / (h_p + 0.1))
    cols = _cubic_matrix(w_p, 37, 37 / (w_p + 0.1))
    grid = table[0, 1:].reshape(37, 37, 3).double()
    expected = torch.einsum("ir,rcd,jc->ijd", rows, grid, cols).reshape(h_p * w_p, 3)
    torch.testing.assert_close(
        interpolate_pos_embed(table, h_p, w_p)[0, 1:].double(), expected, atol=1e-5, rtol=0
    )


def test_pos_embed_differs_from_size_based_resize():
    """Passing size=(h_p, w_p) instead of the offset scale factor gives clearly different values."""
    table = _random_table()
    out = interpolate_pos_embed(table, 36, 45)[:, 1:]
    grid = table[:, 1:].reshape(1, 37, 37, -1).permute(0, 3, 1, 2)
    by_size = F.interpolate(grid, size=(36, 45), mode="bicubic", align_corners=False)
    assert (out - by_size.permute(0, 2, 3, 1).reshape(1, 36 * 45, -1)).abs().max() > 0.2


def test_pos_embed_identity_only_on_native_grid():
    """37x37 returns the table unchanged; 37x45 still resamples the rows (sf 37.1/37 is not 1)."""
    table = _random_table()
    assert interpolate_pos_embed(table, 37, 37) is table
    rows_kept = interpolate_pos_embed(table, 37, 45)[0, 1:].reshape(37, 45, -1)
    grid = table[0, 1:].reshape(37, 37, -1)
    assert (rows_kept[:, 0] - grid[:, 0]).abs().max() > 1e-3


# --------------------------------------------------------------------------- attention and blocks


def test_attention_matches_explicit_softmax_per_head():
    """Attention = proj(concat_h softmax(q_h k_h^T * 0.125) v_h), qkv rows ordered (q|k|v) x head x 64."""
    dim, heads = 128, 2
    attn = Attention(dim, heads)
    torch.nn.init.normal_(attn.qkv.bias)
    x = torch.randn(2, 7, dim)
    w, b = attn.qkv.weight, attn.qkv.bias
    outs = []
    for h in range(heads):
        rows = [torch.arange(which * dim + h * 64, which * dim + (h + 1) * 64) for which in range(3)]
        q, k, v = (x @ w[r].T + b[r] for r in rows)
        outs.append(torch.softmax((q * 0.125) @ k.transpose(1, 2), dim=-1) @ v)
    expected = attn.proj(torch.cat(outs, dim=-1))
    torch.testing.assert_close(attn(x), expected, atol=1e-5, rtol=1e-5)


def test_attention_uniform_when_queries_and_keys_vanish():
    """With q = k = 0, v = x and proj = identity, every token's output is the mean of all tokens."""
    dim = 128
    attn = Attention(dim, 2)
    with torch.no_grad():
        attn.qkv.weight.zero_()
        attn.qkv.bias.zero_()
        attn.qkv.weight[2 * dim :] = torch.eye(dim)
        attn.proj.weight.copy_(torch.eye(dim))
        attn.proj.bias.zero_()
    x = torch.randn(1, 5, dim)
    torch.testing.assert_close(attn(x), x.mean(dim=1, keepdim=True).expand_as(x), atol=1e-6, rtol=0)


def test_block_is_identity_with_zero_layerscale():
    """With both LayerScale gammas at 0 a block leaves the residual stream untouched."""
    block = Block(128, 2)
    with torch.no_grad():
        block.ls1.gamma.zero_()
        block.ls2.gamma.zero_()
    x = torch.randn(2, 6, 128)
    assert torch.equal(block(x), x)


# --------------------------------------------------------------------------- forward


@pytest.mark.parametrize("batch, h, w", [(1, 28, 42), (2, 42, 28), (1, 56, 70)])
def test_forward_shapes(vits, batch, h, w):
    """forward returns depth [B, H', W'] (finite, >= 0) and tokens [B, 384, H'/14, W'/14]."""
    with torch.no_grad():
        depth, tokens = vits(torch.randn(batch, 3, h, w))
    assert depth.shape == (batch, h, w)
    assert tokens.shape == (batch, 384, h // 14, w // 14)
    assert torch.isfinite(depth).all() and torch.isfinite(tokens).all()
    assert (depth >= 0).all() and depth.std() > 0


def test_forward_rejects_sizes_not_multiple_of_14(vits):
    """An input whose side is not a multiple of 14 raises ValueError."""
    with pytest.raises(ValueError, match="multiple of 14"):
        vits(torch.randn(1, 3, 28, 40))


def test_tokens_are_final_normed_last_block_row_major(vits):
    """Tokens = final LayerNorm of the stream after the last block, cls dropped, row-major [C, h_p, w_p]."""
    x = torch.randn(1, 3, 28, 42)
    with torch.no_grad():
        _, tokens = vits(x)
        stream = vits.pretrained.prepare_tokens(x)
        for block in vits.pretrained.blocks:
            stream = block(stream)
        manual = vits.pretrained.norm(stream)[0, 1:]  # N,C
    for r, c in [(0, 0), (0, 2), (1, 1)]:
        torch.testing.assert_close(tokens[0, :, r, c], manual[r * 3 + c])


# --------------------------------------------------------------------------- mono prior


def test_mono_prior_shapes_and_range(vits):
    """mono is [B,1,H,W] in [0,1] with min 0 and max 1 per image; tokens are [B,384,H//8,W//8]."""
    image = torch.randn(2, 3, 60, 75)
    mono, tokens = mono_prior(vits, image)
    assert mono.shape == (2, 1, 60, 75)
    assert tokens.shape == (2, 384, 7, 9)
    assert not mono.requires_grad and not tokens.requires_grad
    flat = mono.flatten(1)
    torch.testing.assert_close(flat.min(dim=1).values, torch.zeros(2))
    torch.testing.assert_close(flat.max(dim=1).values, torch.ones(2))


def test_mono_prior_at_multiple_of_14_is_normalised_model_output(vits):
    """When H, W are multiples of 14 both resizes are identities: mono = minmax(model(image))."""
    image = torch.randn(1, 3, 28, 42)
    mono, _ = mono_prior(vits, image)
    with torch.no_grad():
        depth, _ = vits(image)
    expected = (depth - depth.min()) / (depth.max() - depth.min())
    torch.testing.assert_close(mono[:, 0], expected)


@pytest.mark.parametrize("bias", [0.0, 0.3])
def test_mono_prior_constant_depth_gives_zeros(vits, bias):
    """A constant depth map (zeroed last conv, bias 0 or 0.3) yields mono = 0 everywhere, not NaN."""
    last = vits.depth_head.scratch.output_conv2[2]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(bias)
    mono, _ = mono_prior(vits, torch.randn(2, 3, 30, 44))
    assert torch.equal(mono, torch.zeros_like(mono))


def test_normalize_min_max_is_per_sample():
    """Each batch element is normalised on its own; a constant element becomes zeros."""
    x = torch.stack([torch.full((1, 2, 3), 5.0), torch.arange(6.0).view(1, 2, 3) * 2 + 1])
    out = normalize_min_max(x)
    assert torch.equal(out[0], torch.zeros(1, 2, 3))
    torch.testing.assert_close(out[1], torch.arange(6.0).view(1, 2, 3) / 5)


def test_normalize_min_max_constant_tolerance_is_rounding_sized():
    """Spans of a few ulps count as constant (zeros); a 1e-5 relative span is still normalised to [0, 1]."""
    ulp_noise = torch.tensor([[0.3, 0.3 + 2**-25, 0.3]])
    assert torch.equal(normalize_min_max(ulp_noise), torch.zeros(1, 3))
    small = torch.tensor([[1.0, 1.0 + 1e-5, 1.0]])
    torch.testing.assert_close(normalize_min_max(small), torch.tensor([[0.0, 1.0, 0.0]]))


def test_mono_prior_rejects_tiny_images(vits):
    """Images smaller than one patch raise ValueError."""
    with pytest.raises(ValueError, match="patch"):
        mono_prior(vits, torch.randn(1, 3, 13, 40))


# --------------------------------------------------------------------------- weight loading


def test_load_round_trip_gives_identical_outputs(tmp_path):
    """Weights saved from one random model and loaded into another give bit-identical outputs."""
    torch.manual_seed(1)
    source = DepthAnythingV2("vits").eval()
    torch.manual_seed(2)
    target = DepthAnythingV2("vits").eval()
    path = tmp_path / "depth_anything_v2_vits.pth"
    torch.save(source.state_dict(), path)
    load_depth_anything_weights(target, path)
    x = torch.randn(1, 3, 28, 42)
    with torch.no_grad():
        for a, b in zip(source(x), target(x)):
            assert torch.equal(a, b)


@pytest.mark.parametrize("wrap", ["module_prefix", "model", "state_dict"])
def test_load_accepts_prefixed_and_nested_checkpoints(tmp_path, vits, wrap):
    """A 'module.'-prefixed state dict, or one under 'model' / 'state_dict', loads strictly."""
    state = {k: torch.full_like(v, 0.5) for k, v in vits.state_dict().items()}
    if wrap == "module_prefix":
        obj = {f"module.{k}": v for k, v in state.items()}
    else:
        obj = {wrap: state, "epoch": 3}
    path = tmp_path / "ckpt.pth"
    torch.save(obj, path)
    load_depth_anything_weights(vits, path)
    assert torch.equal(vits.pretrained.norm.weight, torch.full((384,), 0.5))


def test_load_reports_missing_unexpected_and_mismatched_keys(tmp_path, vits):
    """A wrong checkpoint raises ValueError naming the file and all three groups; the model is untouched."""
    state = vits.state_dict()
    before = state["pretrained.norm.bias"].clone()
    bad = {k: torch.ones_like(v) for k, v in state.items()}
    del bad["depth_head.projects.0.bias"]
    bad["depth_head.extra.weight"] = torch.zeros(3)
    bad["pretrained.pos_embed"] = torch.zeros(1, 1025, 384)
    path = tmp_path / "wrong.pth"
    torch.save(bad, path)
    with pytest.raises(ValueError) as info:
        load_depth_anything_weights(vits, path)
    msg = str(info.value)
    assert str(path) in msg
    assert "missing keys (1)" in msg and "depth_head.projects.0.bias" in msg
    assert "unexpected keys (1)" in msg and "depth_head.extra.weight" in msg
    assert (
        "shape mismatches (1)" in msg
        and "pretrained.pos_embed: expected [1, 1370, 384], got [1, 1025, 384]" in msg
    )
    assert torch.equal(vits.pretrained.norm.bias, before)


def test_key_lists_are_truncated(vits):
    """Long key lists are cut to 20 entries plus a count of the rest."""
    with pytest.raises(ValueError) as info:
        check_and_load_state_dict(vits, {"pretrained.cls_token": torch.zeros(1, 1, 384)}, source="tiny")
    msg = str(info.value)
    assert msg.startswith("tiny:")
    assert "missing keys (238)" in msg and "... and 218 more" in msg
    assert "unexpected keys (0): none" in msg


@pytest.mark.parametrize("content", ["text", "list"])
def test_load_rejects_files_that_are_not_checkpoints(tmp_path, vits, content):
    """A text file, or a valid torch file holding no dict of tensors, raises ValueError naming the file."""
    path = tmp_path / "not_a_checkpoint.pth"
    if content == "text":
        path.write_text("this is not a checkpoint\n")
    else:
        torch.save([1, 2, 3], path)
    with pytest.raises(ValueError, match="not_a_checkpoint.pth"):
        load_depth_anything_weights(vits, path)


def test_read_state_dict_strips_prefix_only_when_all_keys_have_it(tmp_path):
    """'module.' is removed when every key carries it and kept when only some do."""
    path = tmp_path / "s.pth"
    torch.save({"module.a": torch.zeros(1), "module.b": torch.ones(1)}, path)
    assert set(read_state_dict(path)) == {"a", "b"}
    torch.save({"module.a": torch.zeros(1), "b": torch.ones(1)}, path)
    assert set(read_state_dict(path)) == {"module.a", "b"}
