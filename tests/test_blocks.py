"""Lean re-formulations inside the blocks equal the straightforward computation.

Each block is called with the execution policy that the model's forward decides in that grad mode
(:func:`monomvsnet.models.execution.decide`): ``LEAN`` without autograd, ``AUTOGRAD`` with it.
"""

from dataclasses import replace

import torch
import torch.nn.functional as F

import monomvsnet.models.execution as execution_module
import monomvsnet.models.fpn as fpn_module
import monomvsnet.models.stage as stage_module
from monomvsnet.models.cvpe import CVPETransformer
from monomvsnet.models.execution import ExecutionPolicy, RuntimeSettings
from monomvsnet.models.fpn import FPN4
from monomvsnet.models.regularizer import CostRegularizer

LEAN = ExecutionPolicy(lean=True, fast_kernels=True)
AUTOGRAD = ExecutionPolicy(recompute=True, fast_kernels=True)
DEFAULTS = RuntimeSettings()


def test_regularizer_prob_readout_equals_prob_conv():
    """The tensordot readout equals the 1x1x1 prob_conv module applied to the decoder output."""
    reg = CostRegularizer(4).eval()
    x = torch.randn(2, 4, 4, 16, 24)
    p = LEAN
    with torch.no_grad():
        c0 = reg.conv0(x, p)
        c2 = reg.conv2(reg.conv1(c0, p), p)
        c4 = reg.conv4(reg.conv3(c2, p), p)
        y = c0 + reg.conv11(c2 + reg.conv9(c4 + reg.conv7(reg.conv6(reg.conv5(c4, p), p), p), p), p)
        torch.testing.assert_close(reg(x, p), reg.prob_conv(y).squeeze(1), rtol=1e-5, atol=1e-6)
    assert reg(x, AUTOGRAD).shape == (2, 4, 16, 24)


def test_fpn_in_place_decoder_equals_plain_top_down_path():
    """decode() with in-place sums gives bit-identical features to up2(coarse) + lateral(fine)."""
    fpn = FPN4().eval()
    with torch.no_grad():
        c0, c1, c2, t3 = fpn.encode(torch.rand(3, 3, 64, 96), LEAN)

        def up(t):
            return F.interpolate(t, scale_factor=2.0, mode="bilinear", align_corners=True)

        t2 = up(t3) + fpn.inner1(c2)
        t1 = up(t2) + fpn.inner2(c1)
        t0 = up(t1) + fpn.inner3(c0)
        plain = [fpn.out1(t3), fpn.out2(t2), fpn.out3(t1), fpn.out4(t0)]
        for a, b in zip(fpn.decode([c0, c1, c2, t3], LEAN), plain):
            assert torch.equal(a, b)


def test_smish_in_place_path_matches_literal_formula():
    """Without autograd, smish's in-place chain gives the literal formula's values (float32 rounding)."""
    from monomvsnet.models.edge import smish

    x = torch.randn(10000, generator=torch.Generator().manual_seed(0)) * 20
    literal = x * torch.tanh(torch.log(1 + torch.sigmoid(x)))
    with torch.no_grad():
        fast = smish(x)
    worst = int(((fast - literal).abs() / literal.abs().clamp_min(1e-30)).argmax())
    xw = x[worst : worst + 1]  # the worst element step by step, both ways, for a failure's message
    steps = [torch.sigmoid(xw), 1 + torch.sigmoid(xw), torch.log(1 + torch.sigmoid(xw))]
    in_place = [torch.sigmoid(xw), torch.sigmoid(xw).add_(1), torch.sigmoid(xw).add_(1).log_()]
    detail = (
        f"x={xw.item()!r}: literal steps {[t.item() for t in steps]}, in place {[t.item() for t in in_place]}"
    )
    torch.testing.assert_close(fast, literal, rtol=2e-7, atol=1e-12, msg=lambda m: f"{m}\n{detail}")
    x.requires_grad_(True)
    y = smish(x)
    y.sum().backward()
    torch.testing.assert_close(y.detach(), literal, rtol=2e-7, atol=1e-12)
    assert x.grad is not None


def test_chunked_fpn_decoding_equals_all_at_once():
    """decode(chunk=1 or 2) gives the same features as decoding all images in one batch."""
    fpn = FPN4().eval()
    with torch.no_grad():
        enc = fpn.encode(torch.rand(5, 3, 64, 64), LEAN)
        whole = fpn.decode(enc, LEAN)
        for chunk in (1, 2):
            for a, b in zip(fpn.decode(enc, replace(LEAN, fpn_chunk=chunk)), whole):
                torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_regularizer_runs_under_bf16_autocast():
    """The readout keeps working when autocast hands it lower-precision activations."""
    reg = CostRegularizer(4).eval()
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = reg(torch.randn(1, 4, 4, 16, 16), ExecutionPolicy(lean=True))  # no fast kernels under autocast
    assert out.shape == (1, 4, 16, 16) and torch.isfinite(out.float()).all()


def test_banded_lean_decoder_equals_autograd_decoder():
    """Without autograd the lateral 1x1 convs and the 3x3 output convs run in row bands (small bands
    here, to get many of them, border bands included); chunked decoding of the fine levels: all bit for
    bit equal to the plain decode with autograd."""
    small_bands = RuntimeSettings(band_bytes=1 << 20)
    lean, autograd = replace(LEAN, settings=small_bands), replace(AUTOGRAD, settings=small_bands)
    fpn = FPN4().eval()
    images = torch.rand(3, 3, 128, 192)
    with torch.enable_grad():
        plain = [t.detach() for t in fpn.decode(fpn.encode(images, autograd), autograd)]
    with torch.no_grad():
        enc = fpn.encode(images, lean)
        assert fpn_module._band_rows(64, enc[0], small_bands.band_bytes) < 128 // 2  # really banded
        for chunk in (0, 1, 2):
            for a, b in zip(fpn.decode(enc, replace(lean, fpn_chunk=chunk)), plain):
                assert torch.equal(a, b), chunk


def test_exported_fpn_decoder_equals_eager_decoder():
    """The export branch of the decoder (the finest lateral 1x1 conv folded into out4, its bias through
    out4's zero padding) gives the eager features to float rounding, border pixels included."""
    torch.manual_seed(0)
    fpn = FPN4().eval()
    with torch.no_grad():
        fpn.inner3.bias.normal_()
        enc = fpn.encode(torch.rand(2, 3, 64, 96), LEAN)
        eager = fpn.decode(enc, replace(LEAN, fpn_chunk=1))
        # What decide() gives while exporting: no fast kernels (so standard-layout maps), export forms.
        exported_policy = ExecutionPolicy(lean=True, export=True, fpn_chunk=1)
        exported = fpn.decode([e.contiguous() for e in enc], exported_policy)
    for a, b in zip(eager, exported):
        torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-5)


def test_training_fpn_recomputes_its_finest_levels_with_the_same_gradients(monkeypatch):
    """With autograd and from recompute_min_pixels pixels per call, the FPN decoder's two finest levels are
    recomputed in the backward (torch.utils.checkpoint): its forward stores under a third of the bytes of
    the stored computation (below the threshold: the stored computation), and the features, the gradients
    of the encoder maps and of every parameter are the same bit for bit."""
    torch.manual_seed(0)
    fpn = FPN4().train()
    enc = [e.detach().requires_grad_(True) for e in fpn.encode(torch.rand(2, 3, 64, 96), AUTOGRAD)]

    def run(policy):
        saved = []

        def pack(t):
            saved.append(t.numel() * t.element_size())
            return t

        with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
            feats = fpn.decode(enc, policy)
        loss = sum((f * f).sum() for f in feats)
        grads = torch.autograd.grad(loss, [*enc, *fpn.parameters()], allow_unused=True)
        return sum(saved), feats, grads

    assert 2 * 64 * 96 < DEFAULTS.recompute_min_pixels
    small = run(AUTOGRAD)  # below the threshold: stored
    low = replace(AUTOGRAD, settings=RuntimeSettings(recompute_min_pixels=2 * 64 * 96))
    recomputed = run(low)
    monkeypatch.setattr(FPN4, "_decode_fine", FPN4._decode_fine_levels)
    stored = run(low)
    assert recomputed[0] < stored[0] / 3 and small[0] == stored[0]
    assert all(torch.equal(a, b) for a, b in zip(recomputed[1], stored[1]))
    assert all((a is None and b is None) or torch.equal(a, b) for a, b in zip(recomputed[2], stored[2]))


def _saved_bytes_output_and_grads(forward, inputs, params=(), alive=()):
    """Bytes the forward keeps for the backward, its outputs, and the gradients of a loss touching every
    output with respect to ``inputs`` and ``params``. Kept bytes: the storages of the saved tensors
    (outside recomputed regions), each once, other than those of the tensors that exist anyway (the
    inputs, the parameters, ``alive``)."""
    known = {t.untyped_storage().data_ptr() for t in (*inputs, *params, *alive)}
    saved = []

    def pack(t):
        key = t.untyped_storage().data_ptr()
        if key not in known:
            known.add(key)
            saved.append(t.untyped_storage().nbytes())
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        out = forward(*inputs)
    outs = out if isinstance(out, (tuple, list)) else [out]
    loss = sum((o * o.detach().sin()).sum() for o in outs)
    grads = torch.autograd.grad(loss, [*inputs, *params], allow_unused=True)
    return sum(saved), outs, grads


def _same(a, b):
    return all((x is None and y is None) or torch.equal(x, y) for x, y in zip(a, b))


def test_training_cost_volume_recomputes_each_source_with_the_same_gradients(monkeypatch):
    """With autograd and from recompute_min_elements elements per warped volume, each source's warp,
    correlation and visibility weight are recomputed in the backward: the fused volume keeps under an
    eighth of the bytes of the stored computation, and the volume and the gradients of the reference
    and source features are the same bit for bit. Below the threshold: the stored computation."""
    g = torch.Generator().manual_seed(0)
    B, S, C, D, H, W = 2, 3, 8, 4, 24, 32
    ref = torch.randn(B, C, H, W, generator=g, requires_grad=True)
    src = torch.randn(B, S, C, H, W, generator=g, requires_grad=True)
    P = torch.eye(4).repeat(B, S, 1, 1)
    P[..., 0, 3] = torch.tensor([-3.0, 2.0, 5.0])  # pixels of shift per unit inverse depth
    P[..., :3, :3] += 0.01 * torch.randn(B, S, 3, 3, generator=g)
    hypotheses = torch.linspace(1.0, 4.0, D).view(1, D, 1, 1).expand(B, D, H, W).contiguous()

    policy = AUTOGRAD

    def forward(r, s):
        return stage_module.fused_cost_volume(r, s, P, hypotheses, groups=4, temperature=2.0, policy=policy)

    assert B * C * D * H * W < DEFAULTS.recompute_min_elements
    small = _saved_bytes_output_and_grads(forward, (ref, src), alive=(P, hypotheses))
    policy = replace(AUTOGRAD, settings=RuntimeSettings(recompute_min_elements=B * C * D * H * W))
    recomputed = _saved_bytes_output_and_grads(forward, (ref, src), alive=(P, hypotheses))
    monkeypatch.setattr(execution_module, "checkpoint", lambda f, *args, use_reentrant: f(*args))
    stored = _saved_bytes_output_and_grads(forward, (ref, src), alive=(P, hypotheses))
    assert recomputed[0] < stored[0] / 8 and small[0] == stored[0]
    assert _same(recomputed[1], stored[1]) and _same(recomputed[2], stored[2])
    assert float(recomputed[2][1].abs().sum()) > 0  # the sources do get a gradient through the warp


def test_training_cvpe_attention_recomputes_its_layers_with_the_same_gradients(monkeypatch):
    """With autograd and from recompute_min_token_elements source-token elements, each self/cross
    attention layer is recomputed in the backward: the transformer keeps under a tenth of the bytes of
    the stored computation, and the tokens and the gradients of both token sets and of every parameter
    are the same bit for bit. Below the threshold: the stored computation."""
    torch.manual_seed(0)
    transformer = CVPETransformer(64, 8, cvpe=False).train()
    src = torch.randn(3, 50, 64, requires_grad=True)
    ref = torch.randn(3, 50, 64, requires_grad=True)
    params = list(transformer.parameters())
    policy = AUTOGRAD

    def forward(s, r):
        return transformer(s, r, policy)

    assert src.numel() < DEFAULTS.recompute_min_token_elements
    small = _saved_bytes_output_and_grads(forward, (src, ref), params)
    policy = replace(AUTOGRAD, settings=RuntimeSettings(recompute_min_token_elements=src.numel()))
    recomputed = _saved_bytes_output_and_grads(forward, (src, ref), params)
    monkeypatch.setattr(execution_module, "checkpoint", lambda f, *args, use_reentrant: f(*args))
    stored = _saved_bytes_output_and_grads(forward, (src, ref), params)
    assert recomputed[0] < stored[0] / 10 and small[0] == stored[0]
    assert _same(recomputed[1], stored[1]) and _same(recomputed[2], stored[2])
