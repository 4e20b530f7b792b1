"""TEED edge detector (Tiny and Efficient Edge Detector), as used by MonoMVSNet.

The network is written here with module names that match the published ``TEED_model.pth``
(58,910 parameters), so that checkpoint loads strictly. Differences from upstream TEED:

* ``forward`` returns only the fused DoubleFusion map (upstream also returns the three side
  outputs). That map has already been through Smish; MonoMVSNet treats it as a logit and
  applies ``sigmoid`` itself, then thresholds it (edge probability > 0.8).
* The input convention is explicit (:func:`prepare_edge_input`). MonoMVSNet feeds raw RGB
  values 0..255 without mean subtraction, unlike upstream TEED (BGR minus the BGR mean); the
  released MonoMVSNet checkpoints were trained with the former, so it is the default.

Shape legend: B batch, C channels, H, W image size. H and W must be multiples of 4.
"""

from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from .weights import check_and_load_state_dict, read_state_dict

# Valid values of the `convention` argument of `prepare_edge_input`.
EDGE_INPUT_CONVENTIONS: tuple[str, ...] = ("rgb255", "bgr_mean")

# Upstream TEED (and its BIPED training data) subtracts this per-channel mean, in BGR order.
_BGR_MEAN = (103.939, 116.779, 123.68)


def smish(x: torch.Tensor) -> torch.Tensor:
    """Smish activation, x * tanh(log(1 + sigmoid(x))).

    Computed literally (log of 1 + sigmoid, not log1p/softplus) to match the reference
    numerics bit for bit in float32.

    Args:
        x: Tensor of any shape.

    Returns:
        Tensor of the same shape as ``x``.
    """
    if x.requires_grad:
        return x * torch.tanh(torch.log(1 + torch.sigmoid(x)))
    # Where no gradient reaches x (the frozen TEED runs without autograd), the same operations in the
    # same order, in place: four fewer full-size temporaries (TEED runs at full resolution); values agree to
    # float32 rounding.
    return torch.sigmoid(x).add_(1).log_().tanh_().mul_(x)


class Smish(nn.Module):
    """Module form of :func:`smish`, needed inside the up-block ``nn.Sequential``s."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return smish(x)


def prepare_edge_input(images: torch.Tensor, convention: str = "rgb255") -> torch.Tensor:
    """Convert RGB images in [0, 1] to the value range TEED expects.

    Args:
        images: [B, 3, H, W] floating-point RGB images with values in [0, 1].
        convention: ``"rgb255"`` (MonoMVSNet reference and default: RGB order, values x255, no
            mean subtraction) or ``"bgr_mean"`` (upstream TEED: channels flipped to BGR, x255,
            minus the BGR mean (103.939, 116.779, 123.68)).

    Returns:
        [B, 3, H, W] float tensor to pass to :class:`TEED`.

    Raises:
        ValueError: if ``convention`` is unknown, ``images`` is not [B, 3, H, W] or is not a
            floating-point tensor (a uint8 tensor times 255 would silently wrap around).
    """
    if convention not in EDGE_INPUT_CONVENTIONS:
        raise ValueError(
            f"unknown edge input convention {convention!r}; valid ones are {EDGE_INPUT_CONVENTIONS}"
        )
    if images.ndim != 4 or images.shape[1] != 3:
        raise ValueError(f"images must be [B, 3, H, W], got {list(images.shape)}")
    if not images.is_floating_point():
        raise ValueError(f"images must be floating point in [0, 1], got dtype {images.dtype}")
    if convention == "rgb255":
        return images * 255.0
    mean = images.new_tensor(_BGR_MEAN).view(1, 3, 1, 1)
    return images.flip(1) * 255.0 - mean


class _ConvBlock(nn.Module):
    """Two 3x3 convolutions; Smish after the first, optionally after the second."""

    def __init__(self, in_channels: int, out_channels: int, stride: int, final_act: bool) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, padding=1)
        self.final_act = final_act

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv2(smish(self.conv1(x)))
        return smish(x) if self.final_act else x


class _SingleConv(nn.Module):
    """A 1x1 convolution without activation (a wrapper only so the key is ``<name>.conv``)."""

    def __init__(self, in_channels: int, out_channels: int, stride: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 1, stride=stride)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv(x)


class _DenseLayer(nn.Module):
    """Smish -> 3x3 conv pad 2 -> Smish -> 3x3 conv pad 0; the two paddings keep the size."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 3, padding=2)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, padding=0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv2(smish(self.conv1(smish(x))))


class _DenseBlock(nn.Module):
    """One dense layer whose output is averaged with a skip connection."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.denselayer1 = _DenseLayer(in_channels, out_channels)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        return 0.5 * (self.denselayer1(x) + skip)


class _UpBlock(nn.Module):
    """Reduce to one channel and upsample back to full resolution.

    Each of the ``up_scale`` steps is [1x1 conv, Smish, transposed conv x2]; the Smish entries
    take the weightless indices of ``features`` so keys read ``features.0``, ``features.2``, ...
    The intermediate steps keep 16 channels; the last one outputs a single channel.
    """

    def __init__(self, in_channels: int, up_scale: int) -> None:
        super().__init__()
        # One step doubles the size with k2 s2 p0; two steps use k4 s2 p1 (also exactly x2 each).
        kernel, pad = (2, 0) if up_scale == 1 else (4, 1)
        layers: list[nn.Module] = []
        for step in range(up_scale):
            out_channels = 1 if step == up_scale - 1 else 16
            layers += [
                nn.Conv2d(in_channels, out_channels, 1),
                Smish(),
                nn.ConvTranspose2d(out_channels, out_channels, kernel, stride=2, padding=pad),
            ]
            in_channels = out_channels
        self.features = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.features(x)


class _DoubleFusion(nn.Module):
    """Fuse the three side maps with two depthwise 3x3 convs and a channel sum."""

    def __init__(self, in_channels: int = 3, mid_channels: int = 24) -> None:
        super().__init__()
        # groups=in_channels: input channel g feeds output channels 8g..8g+7.
        self.DWconv1 = nn.Conv2d(in_channels, mid_channels, 3, padding=1, groups=in_channels)
        self.DWconv2 = nn.Conv2d(mid_channels, mid_channels, 3, padding=1, groups=mid_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a = self.DWconv1(smish(x))  # B,24,H,W
        b = self.DWconv2(smish(a))  # B,24,H,W
        return smish((a + b).sum(dim=1, keepdim=True))  # B,1,H,W


class TEED(nn.Module):
    """TEED edge detector returning the fused edge logit map.

    Construct with random weights, then call :func:`load_teed_weights`.
    """

    def __init__(self) -> None:
        super().__init__()
        self.block_1 = _ConvBlock(3, 16, stride=2, final_act=True)  # H/2
        self.block_2 = _ConvBlock(16, 32, stride=1, final_act=False)  # H/2
        self.dblock_3 = _DenseBlock(32, 48)  # H/4
        self.side_1 = _SingleConv(16, 32, stride=2)
        self.pre_dense_3 = _SingleConv(32, 48, stride=1)
        self.up_block_1 = _UpBlock(16, up_scale=1)
        self.up_block_2 = _UpBlock(32, up_scale=1)
        self.up_block_3 = _UpBlock(48, up_scale=2)
        self.block_cat = _DoubleFusion(3, 24)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Compute the fused edge map.

        Args:
            x: [B, 3, H, W] float image in the convention of :func:`prepare_edge_input`;
                H and W must be multiples of 4.

        Returns:
            [B, 1, H, W] fused DoubleFusion output, already Smish-activated. Apply
            ``torch.sigmoid`` to get edge probabilities.

        Raises:
            ValueError: if ``x`` is not [B, 3, H, W] or H, W are not multiples of 4.
        """
        if x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"TEED input must be [B, 3, H, W], got {list(x.shape)}")
        height, width = x.shape[-2:]
        if height % 4 or width % 4:
            raise ValueError(f"TEED input H and W must be multiples of 4, got H={height}, W={width}")

        block_1 = self.block_1(x)  # B,16,H/2,W/2
        block_2 = self.block_2(block_1)  # B,32,H/2,W/2
        block_2_down = F.max_pool2d(block_2, kernel_size=3, stride=2, padding=1)  # B,32,H/4,W/4
        block_2_add = block_2_down + self.side_1(block_1)
        # The dense skip comes from the pooled map, not from block_2_add (as in the checkpoint's code).
        block_3 = self.dblock_3(block_2_add, self.pre_dense_3(block_2_down))  # B,48,H/4,W/4

        sides = [self.up_block_1(block_1), self.up_block_2(block_2), self.up_block_3(block_3)]
        return self.block_cat(torch.cat(sides, dim=1))  # B,1,H,W


def load_teed_weights(model: TEED, path: str | Path) -> None:
    """Load a TEED checkpoint (e.g. the published ``TEED_model.pth``) strictly into ``model``.

    A ``module.`` prefix left by ``DataParallel`` is stripped.

    Args:
        model: The TEED instance to fill in place.
        path: Path to a ``torch.save``'d state dict.

    Raises:
        FileNotFoundError: if ``path`` does not exist.
        ValueError: if the file is not a readable state dict, keys are missing or unexpected, or
            shapes do not match; the message names the file.
    """
    state = read_state_dict(path, prefixes_to_strip=("module.",))
    check_and_load_state_dict(model, state, source=str(path))
