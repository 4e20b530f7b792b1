"""CPU kernel choices: the same maths as the plain PyTorch call, on faster oneDNN paths.

The execution policy's ``fast_kernels`` (:mod:`monomvsnet.models.execution`; ``compute.fast_kernels`` of a
run config, default True) turns these on; False keeps PyTorch's own dispatch. The policy has them off
under autocast and while tracing (ONNX export, torch.compile: the plain, portable ops); here they apply
to float32 CPU tensors, and other devices and dtypes take the plain call.

- 3-D convolutions (the cost regularisers). PyTorch sends a batch-1 3-D convolution with a 3x3x3
  kernel to a slow reference kernel (its dispatch heuristic, written for 2-D maps, counts only
  N*C*D*H elements), 6-9x slower than oneDNN's. The (1, 3, 3) convolutions and transposed
  convolutions act on each depth slice alone, so they run as 2-D convolutions over the ``B*D``
  slices of a channels-last volume (a view, no copy); the 3x3x3 ones call oneDNN directly.
- 2-D maps in channels-last memory (the FPN): oneDNN convolves them without first reordering the
  whole input into its blocked layout, about 2x faster on the full-resolution maps.
- Training. The backward of a batch-1 3x3x3 convolution meets the same heuristic (PyTorch's
  ``convolution_backward`` picks its backend by the same element count), so it computes both
  gradients with the spatial axes reversed, (D, H, W) -> (W, H, D): the same convolution, whose count
  now includes W, which oneDNN serves (5-7x faster). BatchNorm's CPU backward on a channels-last
  map with fewer than 16 channels (the 8-channel maps at full resolution) is 2-5x slower than on
  the standard layout, so training normalises those maps in the standard layout (and hands them
  on channels-last).

The summation order differs from the plain call, by about 1e-6 relative.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F


def _cpu_float32(x: torch.Tensor) -> bool:
    return x.device.type == "cpu" and x.dtype == torch.float32


def use_onednn(x: torch.Tensor, weight: torch.Tensor) -> bool:
    """oneDNN serves float32 CPU tensors (the callers ask only with the policy's ``fast_kernels`` on)."""
    return _cpu_float32(x) and weight.dtype == torch.float32 and torch.backends.mkldnn.is_available()


_REVERSED = (0, 1, 4, 3, 2)  # [B, C, D, H, W] -> [B, C, W, H, D]
_convolution_backward = torch.ops.aten.convolution_backward  # a name of its own, for tests to watch


class _OneDNNConv3d(torch.autograd.Function):
    """oneDNN's 3-D convolution, with a backward that oneDNN serves too (module docstring)."""

    @staticmethod
    def forward(ctx, x, weight, stride, padding, dilation, groups):
        ctx.save_for_backward(x, weight)
        ctx.conv_args = (stride, padding, dilation, groups)
        return torch.ops.aten.mkldnn_convolution(x, weight, None, padding, stride, dilation, groups)

    @staticmethod
    def backward(ctx, grad):
        x, weight = ctx.saved_tensors
        stride, padding, dilation, groups = ctx.conv_args
        need = [ctx.needs_input_grad[0], ctx.needs_input_grad[1], False]
        r = _REVERSED
        grad_x, grad_w, _ = _convolution_backward(
            grad.permute(r), x.permute(r), weight.permute(r), None,
            stride[::-1], padding[::-1], dilation[::-1], False, [0, 0, 0], groups, need,
        )  # fmt: skip
        grad_x = grad_x.permute(r) if grad_x is not None else None
        grad_w = grad_w.permute(r) if grad_w is not None else None
        return grad_x, grad_w, None, None, None, None


def batch_norm(bn: nn.modules.batchnorm._BatchNorm, x: torch.Tensor, fast: bool = True) -> torch.Tensor:
    """``bn(x)`` in ``x``'s memory layout. In training, a channels-last map of fewer than 16 channels is
    normalised in the standard layout (the faster CPU backward, module docstring) and returned
    channels-last. Same maths; eval mode is the module's own call."""
    layout = {4: torch.channels_last, 5: torch.channels_last_3d}.get(x.dim())
    narrow_channels_last = (
        layout is not None
        and x.shape[1] < 16
        and not x.is_contiguous()
        and x.is_contiguous(memory_format=layout)
    )
    if fast and bn.training and x.requires_grad and narrow_channels_last and _cpu_float32(x):
        return bn(x.contiguous()).contiguous(memory_format=layout)
    return bn(x)


def conv3d(
    conv: nn.Conv3d | nn.ConvTranspose3d, x: torch.Tensor, fast: bool = True, lean: bool = False
) -> torch.Tensor:
    """``conv(x)`` for the bias-free 3-D (transposed) convolutions of :class:`CostRegularizer`.

    Args:
        conv: the module (its weight is used; its kernel is (1, k, k) or k x k x k).
        x: ``[B, C, D, H, W]``.
        fast: take the oneDNN path of the module docstring where it applies (CPU, float32).
        lean: the call runs without autograd (the execution policy's ``lean``), so no backward is prepared.

    Returns:
        ``[B, C', D, H', W']``, channels-last in memory on the fast path.
    """
    if not (fast and use_onednn(x, conv.weight)):
        return conv(x)
    if conv.kernel_size[0] == 1 and conv.stride[0] == 1 and conv.padding[0] == 0:
        B, C, D, H, W = x.shape
        slices = x.contiguous(memory_format=torch.channels_last_3d).permute(0, 2, 1, 3, 4)
        slices = slices.reshape(B * D, C, H, W)  # B*D,C,H,W channels-last: a view of the volume
        w2 = conv.weight[:, :, 0]
        if isinstance(conv, nn.ConvTranspose3d):
            out_pad = conv.output_padding[1:]
            y = F.conv_transpose2d(slices, w2, None, conv.stride[1:], conv.padding[1:], out_pad)
        else:
            y = F.conv2d(slices, w2, None, conv.stride[1:], conv.padding[1:])
        return y.view(B, D, *y.shape[1:]).permute(0, 2, 1, 3, 4)
    if isinstance(conv, nn.ConvTranspose3d):
        return conv(x)
    pad, stride, dil = list(conv.padding), list(conv.stride), list(conv.dilation)
    # Batch >= 2: PyTorch's own backward already takes oneDNN (measured slower through the reversal).
    if x.shape[0] == 1 and not lean and (x.requires_grad or conv.weight.requires_grad):
        return _OneDNNConv3d.apply(x, conv.weight, stride, pad, dil, conv.groups)
    return torch.ops.aten.mkldnn_convolution(x, conv.weight, None, pad, stride, dil, conv.groups)
