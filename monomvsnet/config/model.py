"""Typed configuration of the network.

Every constant that the authors' code hard-codes is a named field here, with the released
configuration as the default. The training, data and fusion configs live beside the modules
that use them; this file holds the model's, which everything else depends on.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

MONO_ENCODERS = ("vits", "vitb", "vitl")
INPUT_NORMS = ("imagenet", "none")
MONO_FEATURE_VIEWS = ("reference", "all")
CVPE_CAMERA_MODES = ("inverse", "legacy")
EDGE_INPUTS = ("rgb255", "bgr_mean")

# Image H and W must be multiples of this: stage 1 runs at 1/8 and its cost regulariser halves that 3 times.
SIZE_MULTIPLE = 64

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class ModelConfig:
    """Configuration of :class:`monomvsnet.MonoMVSNet`.

    The defaults reproduce the released DTU/BlendedMVS model (27,677,943 parameters).
    """

    # Number of depth hypotheses per stage (coarse to fine). The TnT advanced preset uses 16,8,4,4.
    ndepths: tuple[int, ...] = (8, 8, 4, 4)
    # Half-width of the next stage's inverse-depth range, in units of this stage's spacing.
    depth_interval_ratio: tuple[float, ...] = (0.5, 0.5, 0.5, 0.5)
    # Groups of the group-wise correlation per stage (channels per stage are 64, 32, 16, 8).
    group_channels: tuple[int, ...] = (8, 8, 4, 4)
    fpn_base_channels: int = 8
    reg_base_channels: int = 8
    # Temperature of the per-view softmax weighting of the correlation volumes.
    attn_temp: float = 2.0

    # Depth Anything V2 encoder size (paper Table 4).
    mono_encoder: str = "vits"
    # "imagenet": the model normalises [0,1] RGB with ImageNet statistics (DTU checkpoints);
    # "none": the network sees [0,1] RGB (BlendedMVS fine-tuned checkpoint and TnT).
    input_norm: str = "imagenet"
    # What TEED sees: "rgb255" = RGB x 255 without mean (what the released weights were trained
    # with), "bgr_mean" = upstream TEED's BGR minus mean.
    edge_input: str = "rgb255"

    # --- Paper Table 3 ablation switches -----------------------------------------------------
    use_mono_feature: bool = True  # RMF: Depth Anything tokens added to the FPN coarse feature
    use_attention: bool = True  # CA: self/cross linear attention on the source features
    use_cvpe: bool = True  # CVPE: cross-view position encoding added before attention
    mono_sampling: bool = True  # MDDS: replace the nearest candidate by the monocular depth
    edge_guide: bool = True  # EM: restrict that replacement to TEED edge pixels
    # Paper Table 2: Depth Anything on the reference only ("reference") or on every view ("all").
    mono_feature_views: str = "reference"
    # Compute the monocular depth even when neither RMF nor MDDS needs it (the RC loss does).
    return_mono_depth: bool = True

    # --- Constants of the reference implementation ------------------------------------------
    edge_threshold: float = 0.8  # sigmoid(TEED) above this is an edge pixel
    mono_align_top_p: float = 0.8  # fraction of most-confident pixels used for the LSQ alignment
    cvpe_planes: int = 8  # inverse-depth planes of the CVPE warps
    cvpe_layers: int = 4  # number of (self, cross) attention pairs
    cvpe_heads: int = 8

    # --- Training statistics ---------------------------------------------------------------
    # True: in train mode (BatchNorm in training) run the FPN once per view (reference first, then
    # the sources in order, batch B each) and the CVPE camera encoder once per source view and
    # direction, as the authors' per-view loops do, so that BatchNorm batch statistics and running
    # statistics (updated once per call) are the authors'. False: all views in one FPN call and both
    # CVPE directions of all sources in one camera-encoder call (statistics over all of them). Eval
    # mode is the same either way.
    train_bn_per_view: bool = True

    # --- Reference defects, correct behaviour by default ------------------------------------
    # Camera matrix fed to the CVPE camera encoder: "inverse" = inv(E) @ inv(K) (the authors' fix
    # f8a99d6); "legacy" = E @ inv(K scaled by the feature size), what the released checkpoints
    # were most likely trained with.
    cvpe_camera: str = "inverse"
    # The reference maps the stage-1 monocular prior into the depth range of batch element 0
    # for every element; True reproduces that (only matters for batches with different ranges).
    mono_range_from_first_sample: bool = False

    def __post_init__(self) -> None:
        self.ndepths = tuple(int(d) for d in self.ndepths)
        self.depth_interval_ratio = tuple(float(r) for r in self.depth_interval_ratio)
        self.group_channels = tuple(int(g) for g in self.group_channels)
        self.validate()

    @property
    def num_stages(self) -> int:
        return len(self.ndepths)

    @property
    def stage_channels(self) -> tuple[int, ...]:
        """Feature channels per stage, coarse to fine (64, 32, 16, 8 for base 8)."""
        b = self.fpn_base_channels
        return (8 * b, 4 * b, 2 * b, b)

    @property
    def needs_mono(self) -> bool:
        return self.use_mono_feature or self.mono_sampling or self.return_mono_depth

    @property
    def needs_edge(self) -> bool:
        return self.mono_sampling and self.edge_guide

    def validate(self) -> None:
        """Raise ValueError naming the field for any inconsistent value."""
        choices = {
            "mono_encoder": MONO_ENCODERS,
            "input_norm": INPUT_NORMS,
            "mono_feature_views": MONO_FEATURE_VIEWS,
            "cvpe_camera": CVPE_CAMERA_MODES,
            "edge_input": EDGE_INPUTS,
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"model.{name}={getattr(self, name)!r}; expected one of {allowed}")
        if len(self.ndepths) != 4:
            raise ValueError(f"model.ndepths={self.ndepths}: the network has exactly 4 stages")
        for name in ("depth_interval_ratio", "group_channels"):
            if len(getattr(self, name)) != self.num_stages:
                raise ValueError(
                    f"model.{name}={getattr(self, name)} must have one entry per stage "
                    f"({self.num_stages}, like model.ndepths)"
                )
        if any(d < 3 for d in self.ndepths):
            # The next stage's range is derived from the spacing of hypotheses 1 and 2.
            raise ValueError(f"model.ndepths={self.ndepths}: every stage needs at least 3 hypotheses")
        for s, (g, c) in enumerate(zip(self.group_channels, self.stage_channels)):
            if g < 1 or c % g:
                raise ValueError(
                    f"model.group_channels[{s}]={g} must divide the stage's {c} feature channels"
                )
        if self.fpn_base_channels != 8:
            raise ValueError(
                "model.fpn_base_channels must be 8: the CVPE transformer and vit_down are built for "
                "64-channel stage-1 features"
            )
        if self.reg_base_channels != 8:
            raise ValueError("model.reg_base_channels must be 8 (the regulariser's prob_conv is 8 -> 1)")
        if not 0.0 < self.mono_align_top_p <= 1.0:
            raise ValueError(f"model.mono_align_top_p={self.mono_align_top_p} must be in (0, 1]")
        if self.use_cvpe and not self.use_attention:
            raise ValueError("model.use_cvpe=true needs model.use_attention=true (CVPE feeds the attention)")
        if self.cvpe_planes < 2:
            raise ValueError(f"model.cvpe_planes={self.cvpe_planes} must be >= 2")

    def to_dict(self) -> dict[str, Any]:
        return {
            f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v)
            for f in dataclasses.fields(self)
        }

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> ModelConfig:
        """Build from a plain dict; unknown keys are an error naming them.

        The keys of :data:`RUNTIME_KEYS`, which earlier versions stored here (and so in checkpoints), are
        dropped: they say how the network runs, not what it computes, and live in ``compute`` now.
        """
        values = {k: v for k, v in values.items() if k not in RUNTIME_KEYS}
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"unknown model config key(s) {unknown}; known keys: {sorted(known)}")
        return cls(**values)


# Former ModelConfig fields, now ComputeSection's (how the network runs): dropped from stored configs.
RUNTIME_KEYS = ("fast_kernels", "fpn_decode_chunk")
