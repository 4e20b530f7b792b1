"""The per-stage cost regulariser: a small 3-D UNet that never downsamples the depth axis.

Its convolutions go through :func:`monomvsnet.models.kernels.conv3d` (oneDNN on the CPU with the execution
policy's ``fast_kernels``); without autograd (``lean``) the skip sums go in place.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .execution import PLAIN, ExecutionPolicy
from .kernels import batch_norm, conv3d


class ConvBnReLU3D(nn.Module):
    """Conv3d (no bias) -> BatchNorm3d -> ReLU; names match the released checkpoint."""

    def __init__(self, cin: int, cout: int, kernel, stride=1, padding=0) -> None:
        super().__init__()
        self.conv = nn.Conv3d(cin, cout, kernel, stride=stride, padding=padding, bias=False)
        self.bn = nn.BatchNorm3d(cout)

    def forward(self, x: torch.Tensor, policy: ExecutionPolicy = PLAIN) -> torch.Tensor:
        y = conv3d(self.conv, x, policy.fast_kernels, policy.lean)
        return F.relu(batch_norm(self.bn, y, policy.fast_kernels), inplace=True)


class UpBnReLU3D(nn.Sequential):
    """ConvTranspose3d (1, 3, 3) that doubles H and W exactly and keeps D -> BatchNorm3d -> ReLU.

    A Sequential, so that the parameter names are the released checkpoint's (``conv7.0.weight``, ...).
    """

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__(
            nn.ConvTranspose3d(
                cin,
                cout,
                (1, 3, 3),
                stride=(1, 2, 2),
                padding=(0, 1, 1),
                output_padding=(0, 1, 1),
                bias=False,
            ),
            nn.BatchNorm3d(cout),
            nn.ReLU(inplace=True),
        )

    def forward(self, x: torch.Tensor, policy: ExecutionPolicy = PLAIN) -> torch.Tensor:
        y = conv3d(self[0], x, policy.fast_kernels, policy.lean)
        return self[2](batch_norm(self[1], y, policy.fast_kernels))


def _skip(skip: torch.Tensor, up: torch.Tensor, in_place: bool) -> torch.Tensor:
    """``skip + up``; ``in_place`` (without autograd) into ``up``: no third full-size map at stage 4."""
    return up.add_(skip) if in_place else up + skip


class CostRegularizer(nn.Module):
    """``[B, G, D, H, W]`` correlation volume -> ``[B, D, H, W]`` cost (logits over depth).

    Spatial strides are (1, 2, 2) and depth is mixed only by the full 3x3x3 convs, so H and W
    must be divisible by 8. The reference calls this ``reg2d``. ``policy``: how it runs (module
    docstring; the default is the plain path).
    """

    def __init__(self, in_channels: int, base: int = 8) -> None:
        super().__init__()
        flat, flat_pad, down = (1, 3, 3), (0, 1, 1), (1, 2, 2)
        self.conv0 = ConvBnReLU3D(in_channels, base, flat, padding=flat_pad)
        self.conv1 = ConvBnReLU3D(base, 2 * base, flat, stride=down, padding=flat_pad)
        self.conv2 = ConvBnReLU3D(2 * base, 2 * base, 3, padding=1)
        self.conv3 = ConvBnReLU3D(2 * base, 4 * base, flat, stride=down, padding=flat_pad)
        self.conv4 = ConvBnReLU3D(4 * base, 4 * base, 3, padding=1)
        self.conv5 = ConvBnReLU3D(4 * base, 8 * base, flat, stride=down, padding=flat_pad)
        self.conv6 = ConvBnReLU3D(8 * base, 8 * base, 3, padding=1)
        self.conv7 = UpBnReLU3D(8 * base, 4 * base)
        self.conv9 = UpBnReLU3D(4 * base, 2 * base)
        self.conv11 = UpBnReLU3D(2 * base, base)
        self.prob_conv = nn.Conv3d(base, 1, 1, bias=False)

    def forward(self, x: torch.Tensor, policy: ExecutionPolicy = PLAIN) -> torch.Tensor:
        p = policy
        c0 = self.conv0(x, p)
        c2 = self.conv2(self.conv1(c0, p), p)
        c4 = self.conv4(self.conv3(c2, p), p)
        x = _skip(c4, self.conv7(self.conv6(self.conv5(c4, p), p), p), p.lean)
        x = _skip(c2, self.conv9(x, p), p.lean)
        x = _skip(c0, self.conv11(x, p), p.lean)
        # prob_conv is a 1x1x1 conv to one channel: a weighted channel sum, which tensordot computes
        # without the slow CPU conv3d path (same maths; the module stays for the checkpoint).
        return torch.tensordot(self.prob_conv.weight.flatten().to(x.dtype), x, dims=([0], [1]))
