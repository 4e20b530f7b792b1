"""Memory per source view at inference: the per-source path's outputs and its live tensor bytes.

Without autograd, at the sizes where the FPN decodes one image at a time (``fpn_decode_chunk`` 1, the
automatic choice from 256x256 pixels), the forward keeps each view's features apart and releases each
source's FPN maps once its enhanced maps exist (``MonoMVSNet._per_source``). The memory claims are checked
by counting live tensor bytes (:class:`monomvsnet.utils.live_memory.LiveTensorBytes`), not by timing or RSS.
"""

import pytest
import torch
from test_model import make_inputs

from monomvsnet import ModelConfig, MonoMVSNet
from monomvsnet.utils.live_memory import LiveTensorBytes

H, W = 128, 192


def feature_bytes_per_view(cfg: ModelConfig, H: int, W: int) -> int:
    """float32 bytes of one view's features at all stages (what the cost volumes of later stages read)."""
    scales = [2 ** (cfg.num_stages - 1 - s) for s in range(cfg.num_stages)]
    return sum(4 * c * (H // k) * (W // k) for c, k in zip(cfg.stage_channels, scales))


@pytest.fixture(scope="module")
def models(one_torch_thread):
    """The per-source path (chunk 1) and the batched path (all images at once) with the same weights and
    non-trivial BatchNorm statistics."""
    torch.manual_seed(0)
    per_source = MonoMVSNet(ModelConfig(fpn_decode_chunk=1)).eval()
    for m in per_source.modules():
        if isinstance(m, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
            m.running_mean.uniform_(-0.1, 0.1)
            m.running_var.uniform_(0.5, 1.5)
    batched = MonoMVSNet(ModelConfig(fpn_decode_chunk=1000)).eval()
    batched.load_state_dict(per_source.state_dict())
    return per_source, batched


@pytest.mark.parametrize("B", [1, 2])
def test_per_source_path_equals_the_batched_path_bit_for_bit(models, B):
    """The per-source path (features per view, CVPE and pathway per source) gives every output of the
    batched path exactly (torch.equal), for one sample and for a batch of two."""
    per_source, batched = models
    inputs = make_inputs(B, 4, H, W, seed=4)
    with torch.no_grad():
        assert per_source._per_source(inputs[0]) and not batched._per_source(inputs[0])
        a, b = per_source(*inputs), batched(*inputs)
    for key in ("depth", "confidence", "depth_expectation", "mono_depth", "edge"):
        assert torch.equal(a[key], b[key]), key
    for s, (x, y) in enumerate(zip(a["stages"], b["stages"])):
        assert torch.equal(x["prob_volume"], y["prob_volume"]), s
        assert torch.equal(x["hypotheses"], y["hypotheses"]), s


def _peaks(model: MonoMVSNet, V: int) -> tuple[int, int]:
    """(peak of the whole forward, peak inside the source enhancer) in live tensor bytes, inputs excluded."""
    inputs = make_inputs(1, V, H, W, seed=1)
    enhancer = model.transformer
    inner = {"peak": 0}

    def watch(method):
        def watched(*args):
            meter.reset_window()
            out = method(*args)
            inner["peak"] = max(inner["peak"], meter.window_peak)
            return out

        return watched

    # The batched path calls forward, the per-source path enhance_per_source.
    names = [n for n in ("forward", "enhance_per_source") if hasattr(enhancer, n)]
    for name in names:
        setattr(enhancer, name, watch(getattr(enhancer, name)))
    try:
        with torch.no_grad(), LiveTensorBytes() as meter:
            model(*inputs)
    finally:
        for name in names:
            delattr(enhancer, name)  # back to the class's methods
    return meter.peak, inner["peak"]


def test_each_extra_source_adds_about_its_features_to_the_peak(models):
    """From 3 to 12 views each extra source view raises the peak of live tensor bytes by at most 1.1x the
    bytes of its features at all stages (what later stages read; the peak is in the FPN step there), and
    from 6 to 12 views the peak inside the source enhancer (CVPE, batched attention, pathway) by at most
    1.6x (the attention holds about six stage-1-sized maps per source besides the finer features). The
    batched path adds 2.3x to 3.5x the features to the peak and 2.9x inside the enhancer."""
    per_source, _ = models
    feat = feature_bytes_per_view(per_source.config, H, W)
    (total3, _), (_, enh6), (total12, enh12) = (_peaks(per_source, V) for V in (3, 6, 12))
    assert (total12 - total3) / 9 <= 1.1 * feat, (total12 - total3) / 9 / feat
    assert (enh12 - enh6) / 6 <= 1.6 * feat, (enh12 - enh6) / 6 / feat
