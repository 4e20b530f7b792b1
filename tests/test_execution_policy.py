"""Every execution policy computes the plain path's numbers (:mod:`monomvsnet.models.execution`).

The plain path is ``ExecutionPolicy()``: autograd on, nothing in place, nothing recomputed, all images in
one FPN call, PyTorch's own kernels. Lean (no autograd), chunked FPN decoding, the per-source path and
recomputation (with every threshold forced to 0) give its outputs and gradients bit for bit; the fast CPU
kernels and the export forms give them to float rounding (another summation order; the same linear maps
regrouped). The policy that the forward decides by itself is checked against the settings and grad mode.
"""

from dataclasses import replace

import pytest
import torch

from monomvsnet import ModelConfig, MonoMVSNet
from monomvsnet.config.sections import ComputeSection
from monomvsnet.models.execution import PLAIN, ExecutionPolicy, RuntimeSettings, decide

# Eval at the size where the per-source path is checked bit for bit (its attention runs per item, and
# at very few pixels small matrix products round differently per batch size); training steps smaller.
EVAL_SIZE, TRAIN_SIZE = (128, 192), (64, 128)
ZERO = RuntimeSettings(recompute_min_pixels=0, recompute_min_elements=0, recompute_min_token_elements=0)
DEFAULTS = RuntimeSettings()
KEYS = ("depth", "confidence", "depth_expectation", "mono_depth", "edge")


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see conftest.one_torch_thread


def _inputs(B: int, size: tuple[int, int], V: int = 3, seed: int = 0):
    """Random images and fronto-parallel cameras on a line along x."""
    H, W = size
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(B, V, 3, H, W, generator=g)
    K = torch.tensor([[0.9 * W, 0, (W - 1) / 2], [0, 0.9 * W, (H - 1) / 2], [0, 0, 1.0]]).expand(B, V, 3, 3)
    E = torch.eye(4).expand(B, V, 4, 4).clone()
    E[:, :, 0, 3] = -40.0 * torch.arange(V, dtype=torch.float32)
    return images, K.clone(), E, torch.tensor([425.0, 933.8]).expand(B, 2).clone()


@pytest.fixture(scope="module")
def model():
    """Random weights with non-trivial BatchNorm statistics (eval mode)."""
    torch.manual_seed(0)
    net = MonoMVSNet(ModelConfig()).eval()
    for m in net.modules():
        if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d, torch.nn.BatchNorm3d)):
            m.running_mean.uniform_(-0.1, 0.1)
            m.running_var.uniform_(0.5, 1.5)
    return net


@pytest.fixture(scope="module")
def plain_eval(model):
    """The plain path's eval outputs (autograd on, so that nothing runs lean)."""
    inputs = _inputs(1, EVAL_SIZE)
    with torch.enable_grad():
        out = model(*inputs, policy=PLAIN)
    assert out["stages"][0]["prob_volume"].requires_grad  # the autograd path really ran
    return inputs, out


def _assert_equal(a: dict, b: dict) -> None:
    for key in KEYS:
        assert torch.equal(a[key], b[key]), key
    for s, (x, y) in enumerate(zip(a["stages"], b["stages"])):
        assert torch.equal(x["prob_volume"], y["prob_volume"]), s
        assert torch.equal(x["hypotheses"], y["hypotheses"]), s


def _assert_close(a: dict, b: dict, atol: float) -> None:
    """Probability volumes to ``atol``; the WTA depth the same hypothesis for all but near-tie pixels
    (random weights give near-uniform probabilities, so rounding can flip an arg-max)."""
    for s, (x, y) in enumerate(zip(a["stages"], b["stages"])):
        torch.testing.assert_close(x["prob_volume"], y["prob_volume"], rtol=0, atol=atol, msg=f"stage {s}")
    assert torch.isclose(a["depth"], b["depth"], rtol=1e-5).float().mean() >= 0.99


LEAN = ExecutionPolicy(lean=True)
EXACT = {
    "lean": LEAN,
    "lean, FPN one image at a time": replace(LEAN, fpn_chunk=1),
    "lean, per source": replace(LEAN, fpn_chunk=1, per_source=True),
    "lean, per source, streamed": replace(LEAN, fpn_chunk=1, per_source=True, stream=True),
}


@pytest.mark.parametrize("name", EXACT)
def test_lean_policies_give_the_plain_outputs_bit_for_bit(model, plain_eval, name):
    """Without autograd: in-place sums, row bands, FPN chunks of one image, the per-source CVPE path, the
    streamed sources (features made again per stage); every output equals the plain path's (torch.equal)."""
    inputs, plain = plain_eval
    with torch.no_grad():
        _assert_equal(model(*inputs, policy=EXACT[name]), plain)


def test_decided_policy_without_autograd_is_lean_and_exact(model, plain_eval):
    """The forward's own choice without autograd (fast kernels off): lean, and the plain outputs bit for
    bit; with autograd it recomputes and is not lean."""
    inputs, plain = plain_eval
    model.runtime = RuntimeSettings(fast_kernels=False)
    try:
        with torch.no_grad():
            decided = model.execution_policy(inputs[0])
            out = model(*inputs)
        assert decided.lean and not decided.recompute and not decided.export and decided.fpn_chunk == 0
        _assert_equal(out, plain)
        with torch.enable_grad():
            decided = model.execution_policy(inputs[0])
        assert decided.recompute and not decided.lean and not decided.fast_kernels
    finally:
        model.runtime = RuntimeSettings()


def test_recompute_with_autograd_gives_the_plain_outputs_bit_for_bit(model, plain_eval):
    """Eval with autograd and every recomputation threshold at 0 (all three regions recomputed): the plain
    outputs bit for bit."""
    inputs, plain = plain_eval
    with torch.enable_grad():
        out = model(*inputs, policy=ExecutionPolicy(recompute=True, settings=ZERO))
    _assert_equal(out, plain)


def test_fast_kernels_give_the_plain_outputs_to_rounding(model, plain_eval):
    """The oneDNN kernels and the channels-last FPN (lean, as inference runs them): another summation
    order, so the probability volumes agree to 1e-4 (about 1e-6 relative in the convolutions)."""
    inputs, plain = plain_eval
    with torch.no_grad():
        out = model(*inputs, policy=ExecutionPolicy(lean=True, fast_kernels=True))
    _assert_close(out, plain, atol=1e-4)
    assert not torch.equal(out["stages"][-1]["prob_volume"], plain["stages"][-1]["prob_volume"])


def test_export_forms_give_the_plain_outputs_to_rounding(model, plain_eval):
    """The operator forms of an exported graph, run eagerly (the folded finest FPN level, one CVPE encoder
    call per volume, gathered warps of wide maps, the attention as matrix products): the plain outputs to
    float rounding."""
    inputs, plain = plain_eval
    with torch.no_grad():
        out = model(*inputs, policy=ExecutionPolicy(lean=True, export=True))
    _assert_close(out, plain, atol=1e-5)


def _train_step(policy: ExecutionPolicy | None, runtime: RuntimeSettings = DEFAULTS):
    """One train-mode forward and backward from the same weights: loss, gradients, BatchNorm statistics."""
    torch.manual_seed(0)
    net = MonoMVSNet(ModelConfig()).train()
    net.runtime = runtime
    out = net(*_inputs(2, TRAIN_SIZE, seed=1), policy=policy)
    loss = sum(s["prob_volume"].clamp_min(1e-6).log().mean() for s in out["stages"])
    loss = loss + out["depth_expectation"].mean()
    loss.backward()
    grads = [p.grad for p in net.parameters() if p.requires_grad]
    stats = [b for name, b in net.named_buffers() if "running" in name]
    return loss.detach(), grads, stats


@pytest.fixture(scope="module")
def plain_step():
    return _train_step(PLAIN)


def _same(a, b) -> bool:
    return all((x is None and y is None) or torch.equal(x, y) for x, y in zip(a, b))


TRAINING = {
    "recompute, thresholds at 0": (ExecutionPolicy(recompute=True, settings=ZERO), DEFAULTS),
    "decided, fast kernels off, thresholds at 0": (None, replace(ZERO, fast_kernels=False)),
}


@pytest.mark.parametrize("name", TRAINING)
def test_training_policies_give_the_plain_gradients_bit_for_bit(plain_step, name):
    """A train-mode step (batch 2, BatchNorm per view): the same loss, the same gradient of every
    parameter and the same BatchNorm running statistics as the plain path, bit for bit."""
    loss, grads, stats = _train_step(*TRAINING[name])
    assert torch.equal(loss, plain_step[0])
    assert len(grads) > 100 and _same(grads, plain_step[1])
    assert _same(stats, plain_step[2])


def _close_grads(grads, plain, rtol: float) -> bool:
    return all(
        b is None or float((a - b).norm()) <= rtol * float(b.norm()) + 1e-9 for a, b in zip(grads, plain)
    )


def test_chunked_fpn_with_autograd_gives_the_plain_step_and_gradients_to_rounding(plain_step):
    """A train-mode step with the FPN decoder's finest levels one image at a time (and recomputed): the same
    loss and BatchNorm statistics bit for bit (the features are), the parameter gradients to rounding (a
    weight's gradient is summed over the chunks instead of over the whole batch at once)."""
    loss, grads, stats = _train_step(ExecutionPolicy(recompute=True, fpn_chunk=1, settings=ZERO))
    assert torch.equal(loss, plain_step[0]) and _same(stats, plain_step[2])
    assert _close_grads(grads, plain_step[1], 1e-5)


def test_fast_kernels_give_the_plain_gradients_to_rounding(plain_step):
    """The fast kernels in a train-mode step: the loss agrees to 1e-5 and the gradients to rounding, all of
    them together within 1e-2 of their norm and each within 5e-2 of its own. The tolerance is wide
    because random weights give near-uniform probabilities, whose log-loss gradient amplifies the
    kernels' 1e-6 rounding; a kernel that computed something else would change them by their own size.
    Gradients that are zero in exact arithmetic (the biases before a BatchNorm: 1e-9 of rounding) are
    left out of the per-parameter check."""
    loss, grads, _ = _train_step(None)
    torch.testing.assert_close(loss, plain_step[0], rtol=1e-5, atol=0)
    pairs = [(a, b) for a, b in zip(grads, plain_step[1]) if b is not None]
    diff = sum(float((a - b).square().sum()) for a, b in pairs) ** 0.5
    assert diff <= 1e-2 * sum(float(b.square().sum()) for _, b in pairs) ** 0.5
    assert all(float((a - b).norm()) <= 5e-2 * float(b.norm()) for a, b in pairs if float(b.norm()) > 1e-6)


def test_decide_reads_the_settings_and_the_state_once():
    """decide(): lean exactly without autograd, recomputation exactly with it, the automatic FPN chunk of
    one image without autograd from chunk_min_pixels on, the per-source path only then (CPU, eval), the
    streamed sources only on it and only when asked for, and the fast kernels off under CPU autocast."""
    small, big = torch.zeros(1, 2, 3, 64, 64), torch.zeros(1, 2, 3, 256, 256)
    settings = RuntimeSettings()
    with torch.no_grad():
        assert decide(settings, small, False) == ExecutionPolicy(lean=True, fast_kernels=True)
        assert decide(settings, big, False) == ExecutionPolicy(
            lean=True, fast_kernels=True, fpn_chunk=1, per_source=True
        )
        assert not decide(settings, big, True).per_source  # train mode
        assert not decide(settings, big, False).stream  # opt-in
        streamed = replace(settings, stream_sources=True)
        assert decide(streamed, big, False).stream
        assert not decide(streamed, big, True).stream  # train mode: no per-source path to stream
        assert not decide(streamed, small, False).stream  # the FPN decodes all images at once
        assert decide(replace(settings, fpn_decode_chunk=2), big, False).fpn_chunk == 2
    assert decide(settings, big, False) == ExecutionPolicy(recompute=True, fast_kernels=True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert not decide(settings, small, False).fast_kernels


def test_runtime_settings_come_from_the_compute_section():
    """set_runtime takes fast_kernels, fpn_decode_chunk and stream_sources from a ComputeSection; the
    thresholds keep their defaults."""
    net = MonoMVSNet(ModelConfig(use_mono_feature=False, mono_sampling=False, return_mono_depth=False))
    assert net.set_runtime(ComputeSection(fast_kernels=False, fpn_decode_chunk=3)) is net
    assert net.runtime == RuntimeSettings(fast_kernels=False, fpn_decode_chunk=3)
    net.set_runtime(ComputeSection(stream_sources=True))
    assert net.runtime == RuntimeSettings(stream_sources=True)
