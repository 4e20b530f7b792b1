"""The fast CPU kernels (``compute.fast_kernels``, the execution policy's ``fast_kernels``) compute what
PyTorch's plain calls compute.

oneDNN 3-D convolutions, (1, 3, 3) convolutions folded into 2-D ones over the depth slices, and the
channels-last FPN: forward, backward and BatchNorm statistics agree with the plain path to float
rounding, the slow batch-1 conv3d kernel is really avoided (forward and backward), narrow
channels-last maps are normalised in the standard layout in training, and 20 training steps of the
synthetic config follow the plain path's loss curve.
"""

import pytest
import torch
import torch.nn as nn
from helpers import cpu_run_overrides, make_inputs
from torch.profiler import ProfilerActivity, profile

from monomvsnet import ModelConfig, MonoMVSNet
from monomvsnet.models.execution import ExecutionPolicy, RuntimeSettings, decide
from monomvsnet.models.fpn import FPN4
from monomvsnet.models.kernels import batch_norm, conv3d
from monomvsnet.models.regularizer import CostRegularizer
from monomvsnet.training.run import main as train_main
from monomvsnet.utils.ops import argmin_dim1

LAYERS = {
    "flat conv": nn.Conv3d(8, 16, (1, 3, 3), padding=(0, 1, 1), bias=False),
    "flat strided conv": nn.Conv3d(8, 16, (1, 3, 3), stride=(1, 2, 2), padding=(0, 1, 1), bias=False),
    "3x3x3 conv": nn.Conv3d(8, 16, 3, padding=1, bias=False),
    "flat transposed conv": nn.ConvTranspose3d(
        8, 4, (1, 3, 3), stride=(1, 2, 2), padding=(0, 1, 1), output_padding=(0, 1, 1), bias=False
    ),
}


FAST = ExecutionPolicy(fast_kernels=True)  # with autograd
FAST_LEAN = ExecutionPolicy(lean=True, fast_kernels=True)
PLAIN_LEAN = ExecutionPolicy(lean=True)


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # see conftest.one_torch_thread


def _close(a: torch.Tensor, b: torch.Tensor, rtol: float = 1e-5) -> bool:
    return bool(((a - b).abs() <= rtol * b.abs().max() + 1e-7).all())


@pytest.mark.parametrize("name", LAYERS)
@pytest.mark.parametrize("batch", [1, 2])
def test_conv3d_fast_path_matches_module(name, batch):
    """Each layer kind of the regulariser: output, input gradient and weight gradient as the module's."""
    torch.manual_seed(0)
    layer = LAYERS[name]
    x = torch.randn(batch, 8, 4, 16, 20, requires_grad=True)
    x_plain = x.detach().clone().requires_grad_()
    fast = conv3d(layer, x)
    layer.zero_grad()
    fast.square().sum().backward()
    w_grad = layer.weight.grad.clone()
    layer.zero_grad()
    plain = layer(x_plain)
    plain.square().sum().backward()
    assert fast.shape == plain.shape and _close(fast, plain)
    assert _close(x.grad, x_plain.grad) and _close(w_grad, layer.weight.grad)


def test_conv3d_fast_path_keeps_plain_call_where_it_does_not_apply():
    """float64 (and autocast, other devices) take the module's own call: the result is identical."""
    layer = LAYERS["3x3x3 conv"].double()
    x = torch.randn(1, 8, 4, 16, 20, dtype=torch.float64)
    assert torch.equal(conv3d(layer, x), layer(x))
    layer.float()


def _kernel_names(fn) -> set[str]:
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    return {e.key for e in prof.key_averages()}


def test_fast_regulariser_avoids_the_slow_batch1_conv3d_kernel():
    """Batch 1: PyTorch's own dispatch runs the slow reference conv3d kernel (what the fast path exists
    to avoid); the fast path runs none, and its output equals the plain one to rounding."""
    torch.manual_seed(0)
    net = CostRegularizer(4).eval()
    x = torch.randn(1, 4, 4, 32, 40)
    with torch.inference_mode():
        assert "aten::slow_conv3d_forward" in _kernel_names(lambda: net(x, PLAIN_LEAN))
        names = _kernel_names(lambda: net(x, FAST_LEAN))
        assert not {"aten::slow_conv3d_forward", "aten::slow_conv_transpose3d"} & names
        assert _close(net(x, FAST_LEAN), net(x, PLAIN_LEAN))


def test_training_backward_of_batch1_conv3d_runs_on_onednn(monkeypatch):
    """Training, batch 1: every 3x3x3 gradient of the regulariser is computed by a call that PyTorch
    sends to oneDNN, where the direct call's backend is the slow reference kernel (the reason for
    the reversed axes); at a size oneDNN serves, a layer's gradients equal the module's to rounding."""
    from monomvsnet.models import kernels

    backends = []

    def watched(grad, x, w, bias, stride, padding, dilation, transposed, out_pad, groups, need):
        args = (stride, padding, dilation, transposed, out_pad, groups, None)
        direct = [a[::-1] if isinstance(a, list) else a for a in args[:3]] + list(args[3:])
        un = (0, 1, 4, 3, 2)
        backends.append(
            (
                torch._C._select_conv_backend(x, w, None, *args),
                torch._C._select_conv_backend(x.permute(un), w.permute(un), None, *direct),
            )
        )
        return torch.ops.aten.convolution_backward(
            grad, x, w, bias, stride, padding, dilation, transposed, out_pad, groups, need
        )

    monkeypatch.setattr(kernels, "_convolution_backward", watched)
    torch.manual_seed(0)
    net = CostRegularizer(4).train()
    net(torch.randn(1, 4, 4, 192, 256), FAST).square().mean().backward()
    assert len(backends) == 3  # conv2, conv4, conv6
    assert all(b == (torch._C._ConvBackend.Mkldnn, torch._C._ConvBackend.Slow3d) for b in backends), backends

    layer = nn.Conv3d(16, 16, 3, padding=1, bias=False)
    x = torch.randn(1, 16, 4, 96, 128, requires_grad=True)
    x_plain = x.detach().clone().requires_grad_()
    g = torch.randn(1, 16, 4, 96, 128)
    conv3d(layer, x).backward(g)
    w_grad, layer.weight.grad = layer.weight.grad, None
    layer(x_plain).backward(g)
    assert len(backends) == 4 and backends[-1][0] == torch._C._ConvBackend.Mkldnn
    assert _close(x.grad, x_plain.grad) and _close(w_grad, layer.weight.grad)


@pytest.mark.parametrize("channels", [8, 16])
def test_training_batchnorm_of_narrow_channels_last_maps_matches_module(channels):
    """kernels.batch_norm in training on a channels-last map: output, input gradient, parameter
    gradients and running statistics as the module's own call, and the output channels-last; eval mode
    is the module's own call."""
    torch.manual_seed(0)
    bn, ref = nn.BatchNorm3d(channels), nn.BatchNorm3d(channels)
    with torch.no_grad():
        bn.weight.uniform_(0.5, 1.5), bn.bias.uniform_(-0.5, 0.5)
    ref.load_state_dict(bn.state_dict())
    x = torch.randn(1, channels, 4, 24, 32).contiguous(memory_format=torch.channels_last_3d)
    x = x.requires_grad_()
    x_ref = x.detach().clone().requires_grad_()
    seen = []
    hook = bn.register_forward_pre_hook(lambda _, args: seen.append(args[0].is_contiguous()))
    y, y_ref = batch_norm(bn, x), ref(x_ref)
    hook.remove()
    assert seen == [channels < 16]  # the module normalised the standard layout under 16 channels
    assert y.is_contiguous(memory_format=torch.channels_last_3d)
    g = torch.randn_like(y_ref)
    y.backward(g), y_ref.backward(g)
    assert _close(y, y_ref) and _close(x.grad, x_ref.grad)
    assert _close(bn.weight.grad, ref.weight.grad) and _close(bn.bias.grad, ref.bias.grad)
    assert _close(bn.running_mean, ref.running_mean) and _close(bn.running_var, ref.running_var)
    bn.eval(), ref.eval()
    with torch.no_grad():
        assert torch.equal(batch_norm(bn, x), bn(x))


def test_fast_fpn_matches_plain_in_train_and_eval():
    """Channels-last FPN: standard-layout features equal to rounding, and the same BatchNorm running
    statistics after a train-mode call."""
    torch.manual_seed(0)
    fast, plain = FPN4(), FPN4()
    plain.load_state_dict(fast.state_dict())
    x = torch.rand(2, 3, 64, 96)
    for train in (True, False):
        fast.train(train), plain.train(train)
        a, b = fast.decode(fast.encode(x, FAST), FAST), plain.decode(plain.encode(x))
        assert all(f.is_contiguous() for f in a)
        assert all(_close(f, g, 1e-4) for f, g in zip(a, b))
    for name, buf in fast.state_dict().items():
        if buf.dtype.is_floating_point:
            assert _close(buf, plain.state_dict()[name], 1e-4), name


def test_fast_network_inference_matches_plain():
    """Whole network, eval: probability volumes equal to 1e-4; the WTA depth is the same hypothesis for
    all but a few near-tie pixels (random weights give near-uniform probabilities)."""
    torch.manual_seed(0)
    fast = MonoMVSNet(ModelConfig()).eval()
    plain = MonoMVSNet(ModelConfig()).eval()
    plain.runtime = RuntimeSettings(fast_kernels=False)
    plain.load_state_dict(fast.state_dict())
    inputs = make_inputs(1, 4, 128, 192, seed=3)
    with torch.inference_mode():
        a, b = fast(*inputs), plain(*inputs)
    for s, t in zip(a["stages"], b["stages"]):
        assert torch.allclose(s["prob_volume"], t["prob_volume"], atol=1e-4)
    same = torch.isclose(a["depth"], b["depth"], rtol=1e-5)
    assert same.float().mean() >= 0.995


def _deviation(curve: list[float], ref: list[float]) -> float:
    return max(abs(a - b) / abs(b) for a, b in zip(curve, ref))


@pytest.mark.slow
def test_twenty_training_steps_follow_the_plain_loss_curve(tmp_path, synthetic_scene):
    """The synthetic config's training, 20 steps of batch 2: the fast kernels' loss curve stays as close
    to the plain path's as the plain path's own curve does under a rounding-level change (the learning
    rate times 1 + 1e-7).

    Adam divides by the root of each gradient's second moment, so rounding in near-zero gradients
    becomes lr-sized update differences and two curves drift apart by a few percent within 20 steps
    (measured: fast vs plain at most 2.5 % per step, plain vs the perturbed plain 3.3 %). A kernel that
    computed something else (a wrong padding, a dropped slice) moves the curve far more.
    """
    scene = (
        synthetic_scene(seed=0, num_views=4, width=64, height=64, layouts=("dtu_training",)) / "dtu_training"
    )
    runs = {
        "fast": ["compute.fast_kernels=true"],
        "plain": ["compute.fast_kernels=false"],
        "plain, lr x (1 + 1e-7)": ["compute.fast_kernels=false", "train.lr=1.0000001e-3"],
    }
    curves = {}
    for name, extra in runs.items():
        extra = ["train.max_steps=20", "train.batch_size=2", "data.val=null", "train.seed=0", *extra]
        trainer = train_main(cpu_run_overrides(scene, tmp_path / name.replace(" ", "_"), *extra))
        curves[name] = [r["total"] for r in trainer.history]
    fast, plain, perturbed = curves.values()
    assert len(fast) == len(plain) == 20
    yardstick = _deviation(perturbed, plain)
    assert yardstick > 0  # the perturbation reaches the curve
    assert _deviation(fast, plain) <= max(2 * yardstick, 0.01), curves
    for curve in (fast, plain):  # both trained
        assert sum(curve[-5:]) < 0.9 * sum(curve[:5])


def test_tracing_takes_the_plain_ops(monkeypatch):
    """Under torch.onnx / torch.export / torch.compile the layers trace the portable ops (the oneDNN call
    and the channels-last layout are eager-CPU choices, off in the policy decide() gives): the module's own
    result, bit for bit."""
    torch.manual_seed(0)
    layer = LAYERS["3x3x3 conv"]
    x = torch.randn(1, 8, 4, 16, 20)
    images = torch.rand(1, 2, 3, 64, 64)

    def conv(policy):
        return conv3d(layer, x, policy.fast_kernels, policy.lean)

    with torch.inference_mode():
        eager = decide(RuntimeSettings(), images, training=False)
        assert not torch.equal(conv(eager), layer(x))  # eager: oneDNN, another summation order
        monkeypatch.setattr(torch.onnx, "is_in_onnx_export", lambda: True)
        assert torch.equal(conv(decide(RuntimeSettings(), images, training=False)), layer(x))


def test_export_flag_is_false_on_a_torch_without_it(monkeypatch):
    """torch.compiler.is_exporting came with torch 2.7, above the package's torch floor: without it the
    model's export branches report False (eager paths) instead of failing with AttributeError; with it,
    the flag is torch's own."""
    from monomvsnet.models import execution
    from monomvsnet.utils import tracing

    assert tracing.is_exporting() is False
    monkeypatch.setattr(torch.compiler, "is_exporting", lambda: True)
    assert tracing.is_exporting() is True and execution.tracing() is True
    monkeypatch.delattr(torch.compiler, "is_exporting")
    assert tracing.is_exporting() is False
    net = MonoMVSNet(ModelConfig(use_mono_feature=False, mono_sampling=False, return_mono_depth=False)).eval()
    with torch.no_grad():  # the policy's export check (row bands, in-place sums) runs on such a torch
        images = torch.rand(1, 2, 3, 64, 64)
        assert not net.execution_policy(images).export
        fpn = net.feature
        policy = net.execution_policy(images)
        fpn.decode(fpn.encode(images[:, 0], policy), policy)


@pytest.mark.parametrize("keepdim", [False, True])
def test_argmin_dim1_equals_argmin_with_ties_and_nan(keepdim):
    """utils.ops.argmin_dim1 gives x.argmin(dim=1) exactly: random volumes of 4 and 8 hypotheses, exact ties
    (the first minimum wins), +-inf, and NaN (the first NaN wins over any number, also after a smaller
    value)."""
    g = torch.Generator().manual_seed(0)
    for D in (2, 4, 8):
        x = torch.randn(2, D, 5, 7, generator=g)
        x[0, 1:, 0, 0] = x[0, 0, 0, 0]  # tie across all: index 0
        x[0, 2 % D, 0, 1] = x[0, 1, 0, 1] = -5.0  # tie between 1 and 2 % D
        x[1, :, 1, 1] = float("inf")
        x[1, -1, 1, 2] = float("-inf")
        x[1, D - 1, 2, 2] = float("nan")  # a NaN after the minimum still wins
        x[1, 0, 3, 3] = -9.0
        x[1, 1, 3, 3] = float("nan")
        x[1, D - 1, 3, 3] = float("nan")  # the first NaN
        x[0, :, 4, 4] = float("nan")
        assert torch.equal(argmin_dim1(x, keepdim=keepdim), x.argmin(dim=1, keepdim=keepdim)), D
