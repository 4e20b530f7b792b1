"""Four-level feature pyramid (FPN4) shared by all views, and the monocular-feature adapter."""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..utils.tracing import running_sum
from .execution import PLAIN, ExecutionPolicy
from .kernels import batch_norm, use_onednn


class ConvBnReLU(nn.Module):
    """Conv2d (no bias) -> BatchNorm2d -> ReLU; attribute names match the released checkpoint."""

    def __init__(self, cin: int, cout: int, kernel: int = 3, stride: int = 1) -> None:
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, kernel, stride=stride, padding=kernel // 2, bias=False)
        self.bn = nn.BatchNorm2d(cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(batch_norm(self.bn, self.conv(x)), inplace=True)


def _down_block(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(ConvBnReLU(cin, cout, 5, stride=2), ConvBnReLU(cout, cout), ConvBnReLU(cout, cout))


def _up2(x: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=True)


class FPN4(nn.Module):
    """Encoder 1 -> 1/2 -> 1/4 -> 1/8 and a top-down decoder with outputs of 64/32/16/8 channels.

    The forward is split in two so that the monocular feature can be added to the coarsest
    encoder map of chosen views between :meth:`encode` and :meth:`decode`. Both take the call's execution
    policy (:mod:`monomvsnet.models.execution`; the default is the plain path). With ``fast_kernels``, on
    the CPU in float32, the maps between them are channels-last (:mod:`monomvsnet.models.kernels`); the
    decoded features are returned in the standard layout either way.
    """

    def __init__(self, base: int = 8) -> None:
        super().__init__()
        self.conv0 = nn.Sequential(ConvBnReLU(3, base), ConvBnReLU(base, base))
        self.conv1 = _down_block(base, 2 * base)
        self.conv2 = _down_block(2 * base, 4 * base)
        self.conv3 = _down_block(4 * base, 8 * base)
        width = 8 * base
        self.inner1 = nn.Conv2d(4 * base, width, 1)
        self.inner2 = nn.Conv2d(2 * base, width, 1)
        self.inner3 = nn.Conv2d(base, width, 1)
        self.out1 = nn.Conv2d(width, 8 * base, 1, bias=False)
        self.out2 = nn.Conv2d(width, 4 * base, 3, padding=1, bias=False)
        self.out3 = nn.Conv2d(width, 2 * base, 3, padding=1, bias=False)
        self.out4 = nn.Conv2d(width, base, 3, padding=1, bias=False)

    def encode(self, images: torch.Tensor, policy: ExecutionPolicy = PLAIN) -> list[torch.Tensor]:
        """Encoder maps ``[conv0 (1/1), conv1 (1/2), conv2 (1/4), conv3 (1/8)]`` of ``[N, 3, H, W]``."""
        if policy.fast_kernels and use_onednn(images, self.conv0[0].conv.weight):
            images = images.contiguous(memory_format=torch.channels_last)
        c0 = self.conv0(images)
        c1 = self.conv1(c0)
        c2 = self.conv2(c1)
        return [c0, c1, c2, self.conv3(c2)]

    def decode(
        self, enc: list[torch.Tensor], policy: ExecutionPolicy = PLAIN, levels: int = 4
    ) -> list[torch.Tensor]:
        """Stage features coarse to fine: ``[N,64,H/8,W/8], [N,32,H/4,W/4], [N,16,H/2,W/2], [N,8,H,W]``.

        Args:
            enc: the maps of :meth:`encode`.
            levels: only the first this many of them (1 to 4; the streamed sources of a stage need no
                finer ones): the same values, without the work of the finer levels.
            policy: its ``fpn_chunk`` decodes the two finest levels this many images at a time (0 = all
                at once). They hold 64-channel maps at 1/2 and full resolution, the largest tensors of
                the network; chunking bounds the peak memory by ``chunk`` images instead of N. The coarse
                levels (1/16 of that memory) run on all N at once, as unchunked: convolutions over few
                pixels can round differently for another batch size, and so the chunked features equal
                the unchunked ones bit for bit. (Automatic: one image at a time without autograd from
                ``RuntimeSettings.chunk_min_pixels`` on.)
        """
        chunk = policy.fpn_chunk
        c0, c1, c2, t3 = enc
        if _is_channels_last(c0):  # the monocular feature's sum may have left the coarsest map standard
            t3 = t3.contiguous(memory_format=torch.channels_last)
        if levels == 1:
            return [self.out1(t3).contiguous()]
        t2 = _lateral_add(self.inner1, c2, t3, policy)
        coarse = [self.out1(t3).contiguous(), self.out2(t2).contiguous()]
        if levels == 2:
            return coarse
        finest = levels == 4
        n = c0.shape[0]
        if 0 < chunk < n:
            parts = [
                self._decode_fine(c0[i : i + chunk], c1[i : i + chunk], t2[i : i + chunk], policy, finest)
                for i in range(0, n, chunk)
            ]
            return coarse + [torch.cat(level).contiguous() for level in zip(*parts)]
        return coarse + [f.contiguous() for f in self._decode_fine(c0, c1, t2, policy, finest)]

    def _decode_fine(
        self,
        c0: torch.Tensor,
        c1: torch.Tensor,
        t2: torch.Tensor,
        policy: ExecutionPolicy,
        finest: bool = True,
    ) -> list[torch.Tensor]:
        """The two finest levels (the 1/2-resolution one alone unless ``finest``); with ``policy.recompute``
        and large maps, recomputed in the backward.

        Their 64-channel maps at 1/2 and full resolution are the largest activations of a training step.
        This part has no BatchNorm and no randomness, so the recomputation gives the same maps and the
        same gradients, bit for bit; only the inputs are kept. From ``recompute_min_pixels``
        full-resolution pixels per call (images x height x width; training calls the FPN once per view).
        """
        n, _, h, w = c0.shape
        size, min_size = n * h * w, policy.settings.recompute_min_pixels
        args = (c0, c1, t2, policy, finest)
        return policy.call(self._decode_fine_levels, *args, size=size, min_size=min_size)

    def _decode_fine_levels(
        self,
        c0: torch.Tensor,
        c1: torch.Tensor,
        t2: torch.Tensor,
        policy: ExecutionPolicy,
        finest: bool = True,
    ) -> list[torch.Tensor]:
        t1 = _lateral_add(self.inner2, c1, t2, policy)
        out3 = _conv3x3_rows(self.out3, t1, policy)
        if not finest:
            return [out3]
        if policy.export:
            return [out3, _lateral_conv3x3(self.inner3, self.out4, c0, t1)]
        t0 = _lateral_add(self.inner3, c0, t1, policy)
        del t1
        return [out3, _conv3x3_rows(self.out4, t0, policy)]


def _band_rows(channels: int, x: torch.Tensor, band_bytes: int) -> int:
    """Rows per band so that a ``channels``-channel band of ``x``'s batch and width is ``band_bytes``."""
    row = channels * x.shape[0] * x.shape[-1] * x.element_size()
    # At least 16 rows: convolutions over very few pixels can round differently.
    return max(16, -(-band_bytes // row))


def _lateral_add(
    inner: nn.Conv2d, fine: torch.Tensor, coarse: torch.Tensor, policy: ExecutionPolicy
) -> torch.Tensor:
    """``inner(fine) + up2(coarse)``, the top-down step, without a third map of the output's size.

    The 64-channel maps of this path are the largest tensors of the network. The sum goes in place onto
    the lateral output. With ``policy.banded`` (lean, not exported) the lateral 1x1 conv runs in row
    bands (of ``band_bytes``) added in place onto the upsampled map, so only one full-size map exists (a
    1x1 conv is per pixel and float addition commutes: the same values).
    """
    if not policy.banded:
        return inner(fine).add_(_up2(coarse))
    out = _up2(coarse)
    rows = _band_rows(inner.out_channels, fine, policy.settings.band_bytes)
    for r in range(0, fine.shape[-2], rows):
        out[:, :, r : r + rows].add_(inner(fine[:, :, r : r + rows]))
    return out


def _lateral_conv3x3(
    inner: nn.Conv2d, out: nn.Conv2d, fine: torch.Tensor, coarse: torch.Tensor
) -> torch.Tensor:
    """``out(inner(fine) + up2(coarse))`` for a 1x1 ``inner`` and a bias-free 3x3 ``out``, as exported.

    An exported graph has no in-place bands, and ONNX Runtime held the lateral map, the upsampled map
    and their sum at full resolution. Here ``inner``'s weight is folded into ``out`` (one 3x3 convolution
    of the narrow ``fine`` map) and ``out(up2(coarse + b))``, with ``inner``'s bias ``b``, is taken tap by
    tap: upsampling acts on each channel alone and keeps constants (its weights sum to 1), so it commutes
    with ``out``'s channel mix and the bias can ride on the coarse side, and ``out(up2(c)) = sum over its
    9 taps of shift(up2(W_tap c))``, with the zero-filled shift as ``out``'s padding. So no 64-channel
    full-resolution map exists (ONNX Runtime held it and its blocked copy, 234 MiB each at 1152x832), only
    8-channel ones: the same values to float rounding (convolutions are linear).

    The terms are summed by :func:`running_sum`, so ONNX Runtime adds them one by one instead of holding
    all nine shifted maps (9 x 29 MiB at 1152x832).
    """
    weight = out.weight  # O,M,3,3
    folded = torch.einsum("omyx,mc->ocyx", weight, inner.weight[:, :, 0, 0])  # O,C,3,3
    O = weight.shape[0]
    H, W = fine.shape[-2:]
    tap_weight = weight.permute(2, 3, 0, 1).reshape(9 * O, -1)  # row (3 dy + dx) O + o
    taps = F.conv2d(coarse, tap_weight[:, :, None, None], tap_weight @ inner.bias)

    def terms():
        yield F.conv2d(fine, folded, padding=1)
        for k in range(9):
            dy, dx = divmod(k, 3)
            up = F.pad(_up2(taps[:, k * O : (k + 1) * O]), (1, 1, 1, 1))
            yield up[:, :, dy : dy + H, dx : dx + W]

    return running_sum(terms())


def _conv3x3_rows(conv: nn.Conv2d, x: torch.Tensor, policy: ExecutionPolicy) -> torch.Tensor:
    """``conv(x)`` for a 3x3, stride-1, padding-1 conv; with ``policy.banded`` in row bands.

    The convolution reorders a standard-layout input into a blocked copy; on a full-resolution
    64-channel map that copy is as large as the map. Each band of output rows is convolved from its
    input rows plus one halo row on each side (with the conv's own zero padding at the image border;
    the output rows of the halo are dropped): the same values.
    """
    H = x.shape[-2]
    rows = _band_rows(x.shape[1], x, policy.settings.band_bytes)
    if not policy.banded or H <= rows:
        return conv(x)
    layout = torch.channels_last if _is_channels_last(x) else torch.contiguous_format
    out = torch.empty(
        x.shape[0], conv.out_channels, H, x.shape[-1], dtype=x.dtype, device=x.device, memory_format=layout
    )
    for r in range(0, H, rows):
        r1 = min(r + rows, H)
        a = max(r - 1, 0)
        band = conv(x[:, :, a : min(r1 + 1, H)])
        out[:, :, r:r1] = band[:, :, r - a : r - a + r1 - r]
    return out


def _is_channels_last(x: torch.Tensor) -> bool:
    return x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous()


def vit_down(cin: int, cout: int = 64) -> nn.Sequential:
    """Adapter from monocular tokens to the FPN's coarsest width: 3 x (conv3x3, BN, SiLU)."""
    layers: list[nn.Module] = []
    for a, b in ((cin, 256), (256, 128), (128, cout)):
        layers += [nn.Conv2d(a, b, 3, padding=1), nn.BatchNorm2d(b), nn.SiLU()]
    return nn.Sequential(*layers)
