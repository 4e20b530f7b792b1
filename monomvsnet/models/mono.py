"""Monocular branch: Depth Anything V2 (DINOv2 encoder + DPT head) and the MonoMVSNet prior.

Behaves as the monocular branch of the authors' released code (GitHub JianfeiJ/MonoMVSNet). Module names
match the official ``depth_anything_v2_{vits,vitb,vitl}.pth`` checkpoints (``pretrained.*``,
``depth_head.*``). The network itself is unchanged; what MonoMVSNet needs on top (returning the last
block's tokens, resizing and min-max normalisation) lives in :func:`mono_prior`.

Every resize here is bilinear with ``align_corners=True`` and an explicit output size, except the
x2 upsampling at the end of each fusion block, which passes ``scale_factor=2`` as the reference does
(identical result with align_corners=True).
"""

import logging
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from .dinov2 import PATCH_SIZE, DinoVisionTransformer
from .weights import check_and_load_state_dict, read_state_dict

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class EncoderConfig:
    """Size of one published Depth Anything V2 model."""

    embed_dim: int
    depth: int
    num_heads: int
    # 0-based blocks whose outputs feed the DPT head; the last one also gives MonoMVSNet's tokens.
    intermediate_blocks: tuple[int, int, int, int]
    features: int
    out_channels: tuple[int, int, int, int]


ENCODERS: dict[str, EncoderConfig] = {
    "vits": EncoderConfig(384, 12, 6, (2, 5, 8, 11), 64, (48, 96, 192, 384)),
    "vitb": EncoderConfig(768, 12, 12, (2, 5, 8, 11), 128, (96, 192, 384, 768)),
    "vitl": EncoderConfig(1024, 24, 16, (4, 11, 17, 23), 256, (256, 512, 1024, 1024)),
}


class ResidualConvUnit(nn.Module):
    """``x + conv2(relu(conv1(relu(x))))`` with 3x3 convolutions (no batch norm)."""

    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Refine ``[B, F, h, w]`` features, same shape out."""
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class FeatureFusionBlock(nn.Module):
    """DPT fusion block: add the refined skip, refine, upsample, 1x1 projection."""

    def __init__(self, features: int) -> None:
        super().__init__()
        # Registration order follows the official checkpoints so state_dict() lists keys alike.
        self.out_conv = nn.Conv2d(features, features, 1)
        # The coarsest block gets no skip input, so its resConfUnit1 is unused; it still exists
        # because the official checkpoints contain its weights.
        self.resConfUnit1 = ResidualConvUnit(features)
        self.resConfUnit2 = ResidualConvUnit(features)

    def forward(
        self, x: torch.Tensor, skip: torch.Tensor | None = None, size: tuple[int, int] | None = None
    ) -> torch.Tensor:
        """Fuse the coarser path with an optional skip map and upsample.

        Args:
            x: Path from the coarser level ``[B, F, h, w]``.
            skip: Lateral features at the same size ``[B, F, h, w]``, or None.
            size: Output size; None doubles the resolution.

        Returns:
            ``[B, F, *size]`` (or ``[B, F, 2h, 2w]``).
        """
        if skip is not None:
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        if size is None:
            x = F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=True)
        else:
            x = F.interpolate(x, size=size, mode="bilinear", align_corners=True)
        return self.out_conv(x)


class Scratch(nn.Module):
    """The DPT "scratch" part: lateral 3x3 convs, four fusion blocks and the output convolutions."""

    def __init__(self, in_channels: tuple[int, ...], features: int) -> None:
        super().__init__()
        self.layer1_rn = nn.Conv2d(in_channels[0], features, 3, padding=1, bias=False)
        self.layer2_rn = nn.Conv2d(in_channels[1], features, 3, padding=1, bias=False)
        self.layer3_rn = nn.Conv2d(in_channels[2], features, 3, padding=1, bias=False)
        self.layer4_rn = nn.Conv2d(in_channels[3], features, 3, padding=1, bias=False)
        self.refinenet1 = FeatureFusionBlock(features)
        self.refinenet2 = FeatureFusionBlock(features)
        self.refinenet3 = FeatureFusionBlock(features)
        self.refinenet4 = FeatureFusionBlock(features)
        self.output_conv1 = nn.Conv2d(features, features // 2, 3, padding=1)
        # The trailing Identity keeps the published indices (0 conv, 2 conv) of this Sequential.
        self.output_conv2 = nn.Sequential(
            nn.Conv2d(features // 2, 32, 3, padding=1),
            nn.ReLU(inplace=True),  # a full-resolution 32-channel map: no second copy
            nn.Conv2d(32, 1, 1),
            nn.ReLU(),
            nn.Identity(),
        )


class DPTHead(nn.Module):
    """Dense prediction head of Depth Anything V2 (no class-token readout, no batch norm).

    Args:
        in_channels: Token width C of the encoder.
        features: Width F of the fusion path.
        out_channels: Widths of the four projected token maps.
    """

    def __init__(self, in_channels: int, features: int, out_channels: tuple[int, int, int, int]) -> None:
        super().__init__()
        self.projects = nn.ModuleList(nn.Conv2d(in_channels, c, 1) for c in out_channels)
        # Token maps at 1/14 are brought to 4x, 2x, 1x and 1/2x the patch grid.
        self.resize_layers = nn.ModuleList(
            [
                nn.ConvTranspose2d(out_channels[0], out_channels[0], 4, stride=4),
                nn.ConvTranspose2d(out_channels[1], out_channels[1], 2, stride=2),
                nn.Identity(),
                nn.Conv2d(out_channels[3], out_channels[3], 3, stride=2, padding=1),
            ]
        )
        self.scratch = Scratch(out_channels, features)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        """Default conv initialisation, except a non-negative final 1x1 conv.

        The head ends in ReLU(conv(ReLU(.))); with signed random weights the whole map is often
        clipped to zero, which would make random-weight runs (tests, smoke runs) degenerate.
        Non-negative weights on non-negative inputs keep the untrained output positive and varying.
        Loaded checkpoints overwrite all of this.
        """
        last = self.scratch.output_conv2[2]
        with torch.no_grad():
            last.weight.abs_()
            last.bias.zero_()

    def forward(self, tokens: list[torch.Tensor], h_p: int, w_p: int) -> torch.Tensor:
        """Predict a dense map from four token sets.

        Args:
            tokens: Four normalised patch-token tensors ``[B, h_p*w_p, C]`` (shallow to deep).
            h_p: Patch rows.
            w_p: Patch columns.

        Returns:
            Non-negative map ``[B, 1, 14*h_p, 14*w_p]``.
        """
        maps = []
        for x, project, resize in zip(tokens, self.projects, self.resize_layers):
            x = x.transpose(1, 2).reshape(x.shape[0], x.shape[-1], h_p, w_p)  # B,C,h_p,w_p
            maps.append(resize(project(x)))
        s = self.scratch
        l1, l2, l3, l4 = (
            s.layer1_rn(maps[0]),
            s.layer2_rn(maps[1]),
            s.layer3_rn(maps[2]),
            s.layer4_rn(maps[3]),
        )
        path = s.refinenet4(l4, size=l3.shape[-2:])
        path = s.refinenet3(path, l3, size=l2.shape[-2:])
        path = s.refinenet2(path, l2, size=l1.shape[-2:])
        path = s.refinenet1(path, l1)  # B,F,8h_p,8w_p
        out = s.output_conv1(path)
        out = F.interpolate(
            out, size=(h_p * PATCH_SIZE, w_p * PATCH_SIZE), mode="bilinear", align_corners=True
        )
        return s.output_conv2(out)


class DepthAnythingV2(nn.Module):
    """Depth Anything V2: relative inverse depth plus the deepest taken encoder tokens.

    Construct with random weights, then call :func:`load_depth_anything_weights`.

    Args:
        encoder: One of ``"vits"``, ``"vitb"``, ``"vitl"`` (see :data:`ENCODERS`).
    """

    def __init__(self, encoder: str = "vits") -> None:
        super().__init__()
        if encoder not in ENCODERS:
            raise ValueError(f"unknown encoder {encoder!r}; choose one of {sorted(ENCODERS)}")
        cfg = ENCODERS[encoder]
        self.encoder = encoder
        self.intermediate_blocks = list(cfg.intermediate_blocks)
        self.pretrained = DinoVisionTransformer(cfg.embed_dim, cfg.depth, cfg.num_heads)
        self.depth_head = DPTHead(cfg.embed_dim, cfg.features, cfg.out_channels)

    @property
    def embed_dim(self) -> int:
        """Channel count C of the returned tokens."""
        return self.pretrained.embed_dim

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Predict relative inverse depth.

        Args:
            x: Images ``[B, 3, H', W']`` with H', W' multiples of 14 (normalised as the caller's
                data pipeline provides).

        Returns:
            depth: Relative inverse depth ``[B, H', W']``, >= 0, larger = nearer.
            tokens: Final-norm'd patch tokens of the last taken block ``[B, C, H'/14, W'/14]``.
        """
        h_p, w_p = x.shape[-2] // PATCH_SIZE, x.shape[-1] // PATCH_SIZE
        tokens = self.pretrained.get_intermediate_layers(x, self.intermediate_blocks)
        depth = F.relu(self.depth_head(tokens, h_p, w_p)).squeeze(1)
        last = tokens[-1]
        last = last.transpose(1, 2).reshape(last.shape[0], last.shape[-1], h_p, w_p)  # B,C,h_p,w_p
        return depth, last


def normalize_min_max(x: torch.Tensor) -> torch.Tensor:
    """Min-max normalise each batch element over all its values to [0, 1].

    An element that is constant up to rounding (``max - min <= 8 * eps * max|x|``, eps the machine
    epsilon of the dtype) maps to 0 everywhere. The reference divides by ``max - min`` without a
    guard: exactly constant maps give NaN there, and a constant map that went through a bilinear
    resize (which is only constant up to an ulp) would be blown up into rounding noise.

    Args:
        x: Floating-point ``[B, ...]``.

    Returns:
        ``(x - min) / (max - min)`` per element, same shape as ``x``.
    """
    flat = x.flatten(1)
    lo = flat.min(dim=1, keepdim=True).values
    hi = flat.max(dim=1, keepdim=True).values
    span = hi - lo
    tol = 8 * torch.finfo(x.dtype).eps * torch.maximum(lo.abs(), hi.abs())
    constant = span <= tol
    # Where constant, the numerator is forced to 0 and the divisor to 1, giving the documented zeros.
    out = torch.where(constant, 0.0, flat - lo) / torch.where(constant, 1.0, span)
    return out.view_as(x)


@torch.no_grad()
def mono_prior(model: DepthAnythingV2, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """MonoMVSNet's monocular prior of the reference image (as the authors' released code computes it).

    The image is resized to the largest multiple of 14 not above its size (no resize to 518),
    passed through Depth Anything V2, and the depth is resized back and min-max normalised per
    image. Everything runs without gradient on the device of ``image`` (the model must live there
    too). Unlike the authors' code, an image whose depth map is constant (up to rounding, see
    :func:`normalize_min_max`) gets a map of zeros rather than NaN.

    Args:
        model: Depth Anything V2 (its train/eval mode is left as is; it has no dropout or BN).
        image: Reference images ``[B, 3, H, W]``, H and W >= 14, normalised as the data pipeline
            provides (ImageNet statistics for DTU).

    Returns:
        mono: Normalised relative inverse depth ``[B, 1, H, W]`` in [0, 1] (1 = nearest pixel).
        tokens: Last taken block's tokens resized to ``[B, C, H//8, W//8]`` (input of ``vit_down``).
    """
    h, w = image.shape[-2:]
    if h < PATCH_SIZE or w < PATCH_SIZE:
        raise ValueError(f"image {h}x{w} is smaller than one {PATCH_SIZE}x{PATCH_SIZE} patch")
    size14 = (PATCH_SIZE * (h // PATCH_SIZE), PATCH_SIZE * (w // PATCH_SIZE))
    x = F.interpolate(image, size=size14, mode="bilinear", align_corners=True)
    depth, tokens = model(x)
    depth = F.interpolate(depth.unsqueeze(1), size=(h, w), mode="bilinear", align_corners=True)
    tokens = F.interpolate(tokens, size=(h // 8, w // 8), mode="bilinear", align_corners=True)
    return normalize_min_max(depth), tokens


def load_depth_anything_weights(model: DepthAnythingV2, path: str | Path) -> None:
    """Load an official Depth Anything V2 checkpoint strictly into ``model``.

    Accepts a raw state dict or one nested under ``"model"``/``"state_dict"``; a ``module.``
    prefix is stripped.

    Args:
        model: Instance of the matching size, filled in place.
        path: e.g. ``depth_anything_v2_vits.pth``.

    Raises:
        ValueError: if the file is not a checkpoint, or if keys are missing, unexpected or of the
            wrong shape (all three groups are listed, with the file name).
    """
    state = read_state_dict(path, prefixes_to_strip=("module.",))
    check_and_load_state_dict(model, state, source=str(path))
    logger.info("Loaded Depth Anything V2 (%s) weights from %s", model.encoder, path)
