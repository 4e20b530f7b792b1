"""Depth-map fusion: geometrically consistent reference depths lifted into one coloured cloud per scan.

A separate stage after inference, re-runnable on its outputs (``python fusion.py --config
configs/fusion_dtu.yaml --input OUT_DIR [KEY=VALUE ...]``). Input: the scan folders ``OUT_DIR/{scan}`` that
test.py writes (:mod:`monomvsnet.outputs`: per view the final depth and its confidence at the processed
resolution, E (world-to-camera) and K of that resolution, the reference image for the point colours),
and per scan ``OUT_DIR/{scan}/pair.txt`` or ``{pair_dir}/{scan}/{pair_name}``.

Output: ``{output}/{ply_name}`` per scan (binary PLY, float32 xyz + uint8 rgb, vertices in pair-file
order of the references and row-major within a view) and, with ``save_masks``,
``{output}/{scan}/mask/{id:08d}_{photo,geo,final}.png``. A scan where no point survives gets a
warning naming it and no PLY.

Re-running (other thresholds) replaces the PLYs: every file is written to a temporary next to it and
renamed into place (:mod:`monomvsnet.atomic`), so a PLY is always the complete result of one run, and a
failing or killed run leaves the earlier PLY as it was. A scan where no point survives must not keep an
earlier run's PLY (it would pass for this run's result): that file is deleted, with a warning naming it,
only once the whole run has succeeded. Out-of-range settings (``dynamic.conf=5``) are rejected when the
config is loaded, before any file is touched. Temporaries of the PLYs and masks that a killed run left
are removed when the next run of the same scan starts.

Per reference view and source (the consistency check of the authors' fusion scripts): back-project each
reference pixel with its depth, project into the source (:func:`geometry.plane_sweep_grid`), sample the
source depth there (bilinear, zeros outside, as :func:`geometry.sample_at_pixels`), lift that sample and
project it back into the reference: reprojected depth ``d'`` = its z, ``dist`` = pixel distance to the
start pixel, ``rel = |d' - D_ref| / D_ref``. A :class:`ConsistencyRule` holds strict thresholds per
level l; a source passes level l if ``dist < dist_l`` and ``rel < rel_l``; the pixel is geometrically
consistent if for some l at least ``min_count_l`` sources pass; the fused depth averages the reference
depth with the ``d'`` of the sources passing the last (loosest) level; the final mask is that and
``confidence > conf``. ``dynamic`` (DTU, as the authors' ``test_dtu_dypcd.py``): levels i = s..e-1 with
``dist_i = i dist_base`` and ``rel_i = log10(max(i, 1.05)) rel_base`` (law "log"; TnT's law "linear":
``i rel_base``), ``min_count_i = i``, and the fused depth replaced by the own depth where ``confidence >
conf_override``. The reference also accepts ``count_last >= e``; that is implied by ``count_last >= e -
1`` and left out. ``normal`` (``test_dtu_pcd.py``): one level, ``dist < 0.25``, ``rel < 0.001``, at
least 2.

Implementation: all depth maps and cameras of a scan are read once; for each reference all sources
(``source_chunk`` at a time) go through one batched torch pass, on the GPU when there is one.
Camera matrices are combined in float64, per-pixel work runs in the depth maps' float32. Only pixels
with depth > 0 that pass the photometric test are checked (all pixels with depth > 0 when masks are
saved), which gives the same points. Per source and pixel the kernel keeps one number, the first level
it passes (:class:`LevelIndex`: arithmetic or a table lookup instead of L comparisons); per pixel, packed
integer fields count the sources at or below every level and test all the ``min_count`` at once
(:class:`LevelCounter`). ``scripts/benchmark_fusion.py`` times it (figures in the README).

Known, intended deviations from the reference (NumPy + cv2.remap):
* cv2.remap (OpenCV 4.x) rounds the sub-pixel position to 1/32 pixel before the bilinear weights;
  ``grid_sample(align_corners=True)`` does not, so sampled depths differ by up to 1/64 pixel times the
  depth gradient. Both sample bilinearly with zeros outside the image (cv2's BORDER_CONSTANT).
* Per-pixel float32 (the reference: float32 cameras, float64 pixel maths): the masks equal a float64
  evaluation except where a value lies within float32 rounding of a threshold (about 1e-4 of pixels).
* A reprojected z of exactly 0 is not replaced by 1e-5 before the division: inf/NaN fail every
  threshold, as the guarded huge coordinates do in the reference.
* Colours are decoded with OpenCV (the reference uses PIL); JPEG decoders may differ by a grey level.
* NaN depths are read as 0 (invalid). An infinite or negative depth, a NaN or infinite confidence, a
  camera file that is no camera or a truncated image is an MVSFormatError naming the file
  (:func:`~monomvsnet.data.io.check_depth_values`, :func:`~monomvsnet.data.io.read_cam_file`).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import os
import re
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from .atomic import ensure_writable_dir, remove_stale_temporaries
from .config_io import ConfigError, check_required, load_config, merge, parse_overrides
from .data.io import imwrite_atomic, read_pair_file
from .errors import UserError, run_cli
from .eval.pointcloud import write_ply
from .geometry import (
    backproject,
    pixel_grid,
    plane_sweep_grid,
    projection_matrix,
    relative_projection,
)
from .malloc import keep_freed_memory
from .outputs import (
    PAIR_NAME,
    ScanOutputs,
    is_scan_dir,
    read_cam,
    read_confidence,
    read_depth,
    read_view_image,
)
from .resources import preset_path

logger = logging.getLogger(__name__)


class FusionError(UserError, RuntimeError):
    """A fusion input or output problem; the message names the scan and the file."""


def _check_unit(name: str, value: float) -> None:
    """A confidence threshold: a number in [0, 1] (NaN is refused too)."""
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"{name}={value} must be in [0, 1] (confidences are probabilities)")


def _check_positive(name: str, value: float) -> None:
    if not value > 0.0 or not math.isfinite(value):
        raise ValueError(f"{name}={value} must be a finite number > 0")


@dataclass
class DynamicFusionConfig:
    """D2HC-style dynamic consistency (defaults = the authors' DTU values, ``test_dtu_dypcd.py``)."""

    conf: float = 0.55  # photometric mask: confidence > conf
    # Where confidence > conf_override the fused depth is the reference's own depth; null disables (TnT).
    conf_override: float | None = 0.75
    # "log": rel_i = log10(max(i, 1.05)) * rel_base (DTU); "linear": rel_i = i * rel_base (TnT).
    threshold_law: str = "log"
    dist_base: float = 0.5  # dist_i = i * dist_base (pixels)
    rel_base: float = 0.001
    level_start: int = 1  # s: first level i
    fusion_view: int = 11  # e: levels i = s .. e-1

    def __post_init__(self) -> None:
        _check_unit("conf", self.conf)
        if self.conf_override is not None:
            _check_unit("conf_override", self.conf_override)
        _check_positive("dist_base", self.dist_base)
        _check_positive("rel_base", self.rel_base)
        if not 1 <= self.level_start < self.fusion_view:
            raise ValueError(
                f"need 1 <= level_start < fusion_view, got level_start={self.level_start}, "
                f"fusion_view={self.fusion_view}"
            )


@dataclass
class NormalFusionConfig:
    """Fixed-threshold consistency (the authors' ``test_dtu_pcd.py``; the ablation of MonoMVSNet (ICCV 2025),
    Table 3)."""

    conf: float = 0.6
    dist: float = 0.25  # pixels, strict
    rel: float = 0.001  # relative depth difference, strict
    min_views: int = 2  # consistent sources needed (0: no geometric check)

    def __post_init__(self) -> None:
        _check_unit("conf", self.conf)
        _check_positive("dist", self.dist)
        _check_positive("rel", self.rel)
        if self.min_views < 0:
            raise ValueError(f"min_views={self.min_views} must be >= 0")


@dataclass
class FusionConfig:
    """The fusion stage. ``scenes`` maps a scan name to overrides of the method's section (TnT table)."""

    input: str = "???"  # the inference output folder (OUT_DIR)
    output: str | None = None  # where PLYs (and masks) go; null = input
    scans: list[str] = field(default_factory=list)  # empty = every folder of input with depth_est/
    method: str = "dynamic"  # "dynamic" or "normal"
    dynamic: DynamicFusionConfig = field(default_factory=DynamicFusionConfig)
    normal: NormalFusionConfig = field(default_factory=NormalFusionConfig)
    scenes: dict = field(default_factory=dict)
    pair_dir: str | None = None  # read {pair_dir}/{scan}/{pair_name}; null = {input}/{scan}/{pair_name}
    pair_name: str = PAIR_NAME
    # Keys: scan (the folder name) and scan_number (its digits, for DTU's mvsnet001_l3.ply).
    ply_name: str = "mvsnet{scan_number:03d}_l3.ply"
    save_masks: bool = False
    device: str = "auto"  # "auto" (cuda if available), "cpu", "cuda", "cuda:1", ...
    source_chunk: int = 10  # sources per batched pass (memory: about 80 bytes x H x W per source)

    def __post_init__(self) -> None:
        """Value checks; the sections check their own (a ConfigError naming the key when loaded)."""
        if self.method not in RULES:
            raise ValueError(f"method={self.method!r}; expected one of {sorted(RULES)}")
        if self.source_chunk < 1:
            raise ValueError(f"source_chunk={self.source_chunk} must be >= 1")
        if not self.ply_name:
            raise ValueError("ply_name must not be empty")


@dataclass(frozen=True)
class ConsistencyRule:
    """Strict per-level thresholds (nondecreasing, so the level masks are nested).

    Attributes:
        dist: per level, reprojection distance bound (pixels).
        rel: per level, relative depth difference bound.
        min_count: per level, sources needed; a pixel is consistent if any level has enough.
        conf: photometric threshold, confidence > conf.
        conf_override: where confidence > this, the fused depth is the reference depth (None: never).
    """

    dist: tuple[float, ...]
    rel: tuple[float, ...]
    min_count: tuple[int, ...]
    conf: float
    conf_override: float | None = None

    def __post_init__(self) -> None:
        n = len(self.dist)
        if n == 0 or len(self.rel) != n or len(self.min_count) != n:
            raise ValueError(f"ConsistencyRule: need >= 1 level and equal lengths, got {self}")
        for name in ("dist", "rel"):
            v = getattr(self, name)
            if any(b < a for a, b in zip(v, v[1:])):
                raise ValueError(f"ConsistencyRule: {name} thresholds must be nondecreasing, got {v}")


def dynamic_rule(cfg: DynamicFusionConfig) -> ConsistencyRule:
    """Levels i = s .. e-1: dist < i dist_base, rel < law(i) rel_base, at least i sources."""
    levels = range(cfg.level_start, cfg.fusion_view)
    if cfg.level_start < 1 or not levels:
        raise ConfigError(
            f"dynamic: need 1 <= level_start < fusion_view, got {cfg.level_start}, {cfg.fusion_view}"
        )
    laws: dict[str, Callable[[int], float]] = {"log": lambda i: math.log10(max(i, 1.05)), "linear": float}
    if cfg.threshold_law not in laws:
        raise ConfigError(f"dynamic.threshold_law={cfg.threshold_law!r}; expected one of {sorted(laws)}")
    law = laws[cfg.threshold_law]
    return ConsistencyRule(
        dist=tuple(i * cfg.dist_base for i in levels),
        rel=tuple(law(i) * cfg.rel_base for i in levels),
        min_count=tuple(levels),
        conf=cfg.conf,
        conf_override=cfg.conf_override,
    )


def normal_rule(cfg: NormalFusionConfig) -> ConsistencyRule:
    """One level: dist < dist, rel < rel, at least min_views sources; no confidence override."""
    return ConsistencyRule((cfg.dist,), (cfg.rel,), (cfg.min_views,), cfg.conf, None)


RULES: dict[str, Callable] = {"dynamic": dynamic_rule, "normal": normal_rule}


def rule_for_scan(cfg: FusionConfig, scan: str) -> ConsistencyRule:
    """The method's section with ``scenes[scan]`` merged in (type-checked), as a rule."""
    section = getattr(cfg, cfg.method)
    overrides = cfg.scenes.get(scan)
    if overrides is not None:
        if not isinstance(overrides, dict):
            raise ConfigError(f"scenes.{scan}: expected a mapping of {cfg.method} keys, got {overrides!r}")
        section = merge(section, overrides, f"scenes.{scan}")
    return RULES[cfg.method](section)


def load_fusion_config(
    path: str | os.PathLike | None, overrides: list[str] | None = None, input_dir: str | None = None
) -> FusionConfig:
    """Defaults, then the YAML, then ``input=`` (from ``--input``) and the dotted overrides; checked.

    ``path`` is a YAML file or a shipped preset (``fusion_dtu``, ``configs/fusion_dtu.yaml``: see
    :func:`monomvsnet.resources.preset_path`).
    """
    cfg = load_config(FusionConfig, preset_path(path) if path is not None else None)
    if input_dir is not None:
        cfg = dataclasses.replace(cfg, input=os.fspath(input_dir))
    if overrides:
        cfg = merge(cfg, parse_overrides(list(overrides)))
    check_required(cfg)
    for scan in cfg.scenes:
        rule_for_scan(cfg, scan)
    return cfg


# ----------------------------------------------------------------------------------------------------
# The batched kernel


def reproject_sources(
    ref_depth: torch.Tensor,
    src_depths: torch.Tensor,
    src_P_ref: torch.Tensor,
    ref_P_src: torch.Tensor,
    pixels: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Reference depth checked against S source depth maps (the module docstring's consistency check).

    Args:
        ref_depth: [H, W] reference depth.
        src_depths: [S, Hs, Ws] source depths.
        src_P_ref: [S, 4, 4] ``P_src @ P_ref^-1`` (same dtype as the depths).
        ref_P_src: [S, 4, 4] ``P_ref @ P_src^-1``.
        pixels: [K] row-major indices of the reference pixels to check; None = all H*W.

    Returns:
        ``depth`` [S, K]: reprojected depth d' (z in the reference camera of the lifted source sample);
        ``dist`` [S, K]: pixel distance between the reprojected and the start pixel (inf or NaN where
        d' = 0; both fail every threshold downstream).
    """
    S, Hs, Ws = src_depths.shape
    H, W = ref_depth.shape
    # grid_sample's coordinates n = 2 u / (Ws - 1) - 1 are an affine map N of the pixel (u, v): folded
    # into the projection (N @ src_P_ref gives n directly) and undone on the way back (ref_P_src @ N^-1).
    norm = torch.eye(4, dtype=torch.float64, device=src_P_ref.device)
    norm[0, 0], norm[1, 1], norm[0, 2], norm[1, 2] = 2 / (Ws - 1), 2 / (Hs - 1), -1.0, -1.0
    to_src = (norm @ src_P_ref.double()).to(src_P_ref.dtype)
    to_ref = (ref_P_src.double() @ torch.inverse(norm)).to(ref_P_src.dtype)
    nuv = plane_sweep_grid(to_src, ref_depth.expand(S, 1, H, W))  # S,1,H,W,2
    # plane_sweep_grid's result is a channel-last view of a channel-first tensor: this is free.
    nuv = nuv.permute(0, 4, 1, 2, 3).reshape(S, 2, H * W)
    grid = pixel_grid(H, W, ref_depth.device, ref_depth.dtype)[:2]  # 2,HW
    if pixels is not None and len(pixels) == H * W:
        pixels = None  # every pixel is checked: the selection would only copy
    if pixels is not None:
        # A 2-D index_select is about 3x faster than one along the last dim of a 3-D tensor.
        nuv = nuv.reshape(S * 2, H * W).index_select(1, pixels).view(S, 2, -1)
        grid = grid.index_select(1, pixels)
    K = nuv.shape[2]
    # Bilinear, zeros outside, pixel centres at the integer coordinates (geometry.sample_at_pixels). The
    # channel-first grid passed as a transposed view is read in place, faster than a channel-last copy.
    sampled = F.grid_sample(
        src_depths.unsqueeze(1), nuv.transpose(1, 2)[:, None], "bilinear", "zeros", align_corners=True
    )  # S,1,1,K
    R, t = to_ref[:, :3, :3], to_ref[:, :3, 3:]
    # (n_u d, n_v d, d) of each source sample, mapped into the reference: R (n_u, n_v, 1) d + t.
    pts = torch.bmm(R[:, :, :2], nuv).add_(R[:, :, 2:])  # S,3,K (baddbmm would first copy the bias)
    pts = torch.addcmul(t.expand_as(pts), pts, sampled.view(S, 1, K), out=pts)
    z = pts[:, 2]
    # Per coordinate: [S, K] rows with a contiguous inner dim stay on the vectorised path.
    dx, dy = pts[:, 0].div_(z).sub_(grid[0]), pts[:, 1].div_(z).sub_(grid[1])
    return z, torch.hypot(dx, dy)


class LevelIndex:
    """For nondecreasing thresholds t_0..t_{L-1}: the first level l with ``v < t_l`` (L if none; NaN -> L).

    Equal to ``searchsorted(t, v, right=True)`` for v >= 0, without its branchy binary search, as a float
    tensor of small integers. With a power-of-two bin width w, ``q = floor(v / w)`` is exact. When the
    thresholds are consecutive multiples ``(k0 + l) w`` (the distance law) the level is ``q - k0 + 1``
    clamped to [0, L]: plain arithmetic. When they are multiples of w in any other way, a table gives the
    number of thresholds <= the bin start. Otherwise w is below the smallest gap, at most one threshold
    lies in a bin, and a comparison with it (a second table) adds one.
    """

    def __init__(self, thresholds: tuple[float, ...], device: torch.device, dtype: torch.dtype) -> None:
        thr = torch.tensor(thresholds, dtype=dtype).double()
        levels = thr.tolist()
        gaps = [b - a for a, b in zip([0.0] + levels, levels) if b > a]
        self.searchsorted = len(set(levels)) != len(levels) or not gaps or levels[0] < 0
        self.thr, self.levels = thr.to(device, dtype), len(levels)
        if self.searchsorted:
            return
        powers = [2.0**e for e in range(6, -40, -1) if all((x / 2.0**e).is_integer() for x in levels)]
        exact = bool(powers) and levels[-1] / powers[0] < 4096
        width = powers[0] if exact else 2.0 ** math.floor(math.log2(min(gaps)) - 1)
        self.inv_width = 1.0 / width
        k0 = levels[0] / width
        consecutive = exact and levels == [(k0 + i) * width for i in range(len(levels))]
        self.offset = k0 - 1.0 if consecutive else None
        bins = int(levels[-1] / width) + 2
        if consecutive:
            return
        if bins > 1 << 16:
            self.searchsorted = True
            return
        starts = torch.arange(bins, dtype=torch.float64) * width
        base = torch.searchsorted(thr, starts, right=True)  # thresholds <= the bin start
        self.table = base.to(device, dtype)
        self.cap = float(bins - 1)
        self.in_bin = None
        if not exact:  # the threshold inside each bin (NaN: none; v >= NaN is False)
            self.in_bin = torch.cat([thr, thr.new_tensor([float("nan")])])[base].to(device, dtype)

    def __call__(self, v: torch.Tensor) -> torch.Tensor:
        """[...] float -> [...] float of v's dtype holding the levels (values below 0 count as 0)."""
        if self.searchsorted:
            level = torch.searchsorted(self.thr, v.nan_to_num(float("inf")), right=True, out_int32=True)
            return level.to(v.dtype)
        q = torch.mul(v, self.inv_width).floor_()  # exact: a power-of-two scale
        if self.offset is not None:
            return q.sub_(self.offset).clamp_(0.0, self.levels).nan_to_num_(self.levels)
        q = q.clamp_(0.0, self.cap).nan_to_num_(self.cap).int().view(-1)  # NaN and inf -> the last bin
        level = self.table.index_select(0, q).view(v.shape)
        if self.in_bin is not None:
            level += self.in_bin.index_select(0, q).view(v.shape).le_(v)  # float 1.0 where v >= it
        return level


class LevelCounter:
    """Counts, per pixel, the sources whose first passing level is <= l, for every level l, and tests the
    rule's ``count_l >= min_count_l`` for all l at once.

    Each source adds ``sum_{l >= first} 2^(b l)`` (a table lookup): the fields of b bits of the per-pixel
    sum are the counts. With ``2^(b-1) > S`` (S = all sources), adding ``2^(b-1) - min_count_l`` to
    field l sets its top bit exactly when ``count_l >= min_count_l`` and never carries into the next
    field. Levels are split over as many int64 words as needed (63 // b levels each).
    """

    def __init__(self, min_count: tuple[int, ...], num_sources: int, num_pixels: int, device) -> None:
        L = len(min_count)
        self.bits = max(num_sources, 1).bit_length() + 1
        self.per_word = 63 // self.bits
        half = 1 << (self.bits - 1)
        words = range(0, L, self.per_word)
        tables, adders, tops = [], [], []
        for w0 in words:
            lv = range(w0, min(w0 + self.per_word, L))
            tables.append(
                [sum(1 << (self.bits * (l - w0)) for l in lv if l >= first) for first in range(L + 1)]
            )
            # A level needing more sources than there are never passes: its field gets no adder.
            adders.append(
                sum(
                    (half - max(min_count[l], 0) if min_count[l] <= num_sources else 0)
                    << (self.bits * (l - w0))
                    for l in lv
                )
            )
            tops.append(sum(half << (self.bits * (l - w0)) for l in lv))
        self.tables = torch.tensor(tables, dtype=torch.int64, device=device)  # words, L+1
        self.adders, self.tops = adders, tops
        self.sums = torch.zeros(len(tables), num_pixels, dtype=torch.int64, device=device)
        self.last_shift = self.bits * ((L - 1) - (len(tables) - 1) * self.per_word)

    def add(self, first: torch.Tensor) -> None:
        """first: [S, K] int32 first passing level of each source (L = none)."""
        for word, table in enumerate(self.tables):
            self.sums[word] += table.index_select(0, first.view(-1)).view(first.shape).sum(0)

    def consistent(self) -> torch.Tensor:
        """[K] bool: some level l has count_l >= min_count_l."""
        out = torch.zeros(self.sums.shape[1], dtype=torch.bool, device=self.sums.device)
        for word, (adder, top) in enumerate(zip(self.adders, self.tops)):
            out |= torch.add(self.sums[word], adder).bitwise_and_(top) != 0
        return out

    def last_count(self) -> torch.Tensor:
        """[K] int64: sources passing the last level."""
        return (self.sums[-1] >> self.last_shift) & ((1 << self.bits) - 1)


def fuse_view(
    ref_depth: torch.Tensor,
    ref_conf: torch.Tensor,
    ref_P: torch.Tensor,
    src_depths: torch.Tensor,
    src_P: torch.Tensor,
    rule: ConsistencyRule,
    source_chunk: int = 10,
    all_pixels: bool = False,
) -> dict[str, torch.Tensor]:
    """Consistency masks and fused depth of one reference view.

    Only pixels with depth > 0 can be consistent, and only those that also pass the photometric test
    are checked unless ``all_pixels`` (the points are the same; ``geo`` then covers every pixel).

    Args:
        ref_depth: [H, W] float32 depth.
        ref_conf: [H, W] its confidence.
        ref_P: [4, 4] float64 projection (:func:`geometry.projection_matrix`).
        src_depths: [S, Hs, Ws] float32 source depths (S may be 0), on any device.
        src_P: [S, 4, 4] float64 source projections.
        rule: thresholds.
        source_chunk: sources per batched pass.
        all_pixels: check every pixel with depth > 0, not only the photometrically valid ones.

    Returns:
        ``depth`` [H, W] float64 fused depth (the own depth where not checked), bool [H, W] masks
        ``photo``, ``geo``, ``final``.
    """
    H, W = ref_depth.shape
    device, dtype, L = ref_depth.device, ref_depth.dtype, len(rule.dist)
    photo = ref_conf > rule.conf
    checked = (ref_depth > 0) & (photo | all_pixels)
    pixels = checked.view(-1).nonzero().squeeze(1)  # K
    ref = ref_depth.reshape(-1)[pixels]
    dist_level, rel_level = LevelIndex(rule.dist, device, dtype), LevelIndex(rule.rel, device, dtype)
    S = src_depths.shape[0] if len(pixels) else 0
    counter = LevelCounter(rule.min_count, S, len(pixels), device)
    depth_sum = torch.zeros(len(pixels), dtype=dtype, device=device)
    for start in range(0, S, source_chunk):
        P = src_P[start : start + source_chunk].to(device)
        depth, dist = reproject_sources(
            ref_depth,
            src_depths[start : start + source_chunk].to(device, dtype),
            relative_projection(P, ref_P).to(dtype),
            relative_projection(ref_P.expand_as(P), P).to(dtype),
            pixels,
        )
        rel = torch.sub(depth, ref).abs_().div_(ref)
        # Both bounds are nondecreasing, so a source passes level l iff l >= its first passing level.
        first = torch.maximum(dist_level(dist), rel_level(rel))  # S,K float levels 0..L
        counter.add(first.int())
        # first - L clamped at -1 is -1 where the last level passes (first < L), else 0; d' is finite there.
        depth_sum -= depth.nan_to_num_(0.0, 0.0, 0.0).mul_(first.sub_(L).clamp_(min=-1.0)).sum(0)
    geo = torch.zeros(H * W, dtype=torch.bool, device=device)
    geo[pixels] = counter.consistent()
    fused = ref_depth.reshape(-1).to(torch.float64, copy=True)
    fused[pixels] = (depth_sum.double() + ref.double()) / (counter.last_count().double() + 1.0)
    fused = fused.view(H, W)
    if rule.conf_override is not None:
        fused = torch.where(ref_conf > rule.conf_override, ref_depth.double(), fused)
    geo = geo.view(H, W)
    return {"depth": fused, "photo": photo, "geo": geo, "final": photo & geo}


# ----------------------------------------------------------------------------------------------------
# Scans


@dataclass
class ScanResult:
    """What fusing one scan produced."""

    scan: str
    num_points: int
    ply: Path | None  # None when no point survived
    seconds: float
    num_views: int
    # No point survived and an earlier run's PLY of this scan exists: it is deleted once the run has
    # succeeded (it must not pass for this run's result); this names it.
    stale_ply: Path | None = None


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def find_scans(input_dir: Path) -> list[str]:
    """Sorted names of the scan folders of ``input_dir`` (:func:`monomvsnet.outputs.is_scan_dir`)."""
    if not input_dir.is_dir():
        raise FusionError(f"input folder not found: {input_dir}")
    scans = sorted(p.name for p in input_dir.iterdir() if is_scan_dir(p))
    if not scans:
        raise FusionError(f"no scan folder with a depth_est/ folder under {input_dir}")
    return scans


def check_writable(folder: Path) -> None:
    """Create ``folder`` if needed and prove that a file can be written there."""
    try:
        ensure_writable_dir(folder)
    except OSError as exc:
        raise FusionError(f"output folder {folder} is not writable: {exc}") from exc


def ply_name_for(template: str, scan: str) -> str:
    digits = re.findall(r"\d+", scan)
    try:
        return template.format(scan=scan, scan_number=int("".join(digits)) if digits else None)
    except (TypeError, ValueError, KeyError) as exc:
        raise FusionError(
            f"scan {scan}: ply_name {template!r} cannot be filled (scan_number needs digits in the scan "
            f"name; use e.g. ply_name='{{scan}}.ply'): {exc}"
        ) from exc


def _check_inputs(scan: str, pair_path: Path, pairs: list, scan_dir: ScanOutputs) -> None:
    """Fail before any work if a file that the pair list needs is missing (name the first one)."""
    refs = [r for r, _ in pairs]
    needed = {
        (v, kind, f"reference view {v}") for v in refs for kind in ("depth", "confidence", "cam", "image")
    }
    for ref, srcs in pairs:
        needed |= {(s, kind, f"source of reference view {ref}") for s in srcs for kind in ("depth", "cam")}
    missing = sorted((v, kind, why) for v, kind, why in needed if not scan_dir.path(kind, v).is_file())
    if missing:
        v, kind, why = missing[0]
        raise FusionError(
            f"scan {scan}: {kind} of view {v} ({why} in {pair_path}) not found: "
            f"{scan_dir.path(kind, v)}"
            + (f" (and {len(missing) - 1} more missing files)" if len(missing) > 1 else "")
        )


def _write_mask(path: Path, mask: np.ndarray) -> None:
    try:
        imwrite_atomic(path, mask.astype(np.uint8) * 255)
    except (OSError, ValueError) as exc:
        raise FusionError(f"could not write {path}: {exc}") from exc


def fuse_scan(cfg: FusionConfig, scan: str, device: torch.device | None = None) -> ScanResult:
    """Fuse one scan of ``cfg.input`` into ``{output}/{ply_name}`` (see the module docstring).

    The PLY is replaced atomically. If no point survives, an earlier PLY of the scan is deleted (with a
    warning naming it) after the fusion has succeeded; a failure leaves it as it was.

    It leaves the process-wide settings to the caller: on CPU a process that fuses many views may want
    to call :func:`monomvsnet.malloc.keep_freed_memory` once (``fusion.py`` does), which keeps the large
    per-view temporaries for reuse, and to start with ``OMP_WAIT_POLICY=PASSIVE`` (see
    :mod:`monomvsnet.fuse_cli`).
    """
    result = _fuse_scan(cfg, scan, device)
    remove_stale_plys([result])
    return result


def remove_stale_plys(results: list[ScanResult]) -> None:
    """Delete the earlier runs' PLYs of the scans where this run found no point (warning per file)."""
    for r in results:
        if r.stale_ply is not None and r.stale_ply.is_file():
            r.stale_ply.unlink()
            logger.warning(
                "scan %s: removed %s, the PLY of an earlier run (this run fused no point, so it must not "
                "pass for this run's result)",
                r.scan,
                r.stale_ply,
            )


def _fuse_scan(cfg: FusionConfig, scan: str, device: torch.device | None = None) -> ScanResult:
    """Fuse one scan; an earlier PLY that this run cannot replace is reported, not deleted."""
    start = time.perf_counter()
    device = device or resolve_device(cfg.device)
    scan_dir = ScanOutputs(Path(cfg.input) / scan)
    out_dir = Path(cfg.output or cfg.input)
    pair_path = (Path(cfg.pair_dir) if cfg.pair_dir else Path(cfg.input)) / scan / cfg.pair_name
    if not pair_path.is_file():
        raise FusionError(f"scan {scan}: pair file not found: {pair_path}")
    pairs = read_pair_file(pair_path)
    _check_inputs(scan, pair_path, pairs, scan_dir)
    rule = rule_for_scan(cfg, scan)
    ply_path = out_dir / ply_name_for(cfg.ply_name, scan)
    check_writable(out_dir)
    # This scan's outputs only: a fusion of another scan may be writing into the same folder now.
    remove_stale_temporaries(ply_path.parent, targets=[ply_path.name])
    if cfg.save_masks:
        check_writable(out_dir / scan / "mask")
        remove_stale_temporaries(out_dir / scan / "mask")

    # Every depth map and camera of the scan is read once (the reference re-reads them per pair).
    views = sorted({v for r, s in pairs for v in (r, *s)})
    row = {v: k for k, v in enumerate(views)}
    depth_list = [read_depth(scan_dir, v) for v in views]
    shapes = {d.shape for d in depth_list}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise FusionError(f"scan {scan}: depth maps must be single-channel and of one size, found {shapes}")
    depths = torch.from_numpy(np.stack(depth_list))  # V,H,W on the CPU; sources move per batch
    del depth_list
    cams = [read_cam(scan_dir, v) for v in views]
    K = torch.tensor(np.stack([c.intrinsic for c in cams]), dtype=torch.float64)
    E = torch.tensor(np.stack([c.extrinsic for c in cams]), dtype=torch.float64)
    P = projection_matrix(K, E)
    H, W = depths.shape[1:]

    xyz_parts, rgb_parts = [], []
    # "with": the bar is closed before an error propagates, so the error line is the last one.
    with tqdm(pairs, desc=f"fusion {scan}", unit="view") as bar:
        for ref, srcs in bar:
            conf = read_confidence(scan_dir, ref)
            image = read_view_image(scan_dir, ref)
            if conf.shape != (H, W) or image.shape[:2] != (H, W):
                raise FusionError(
                    f"scan {scan} view {ref}: confidence {conf.shape} / image {image.shape[:2]} do not match "
                    f"the depth size {(H, W)} ({scan_dir.confidence(ref)}, {scan_dir.image(ref)})"
                )
            r = row[ref]
            idx = torch.tensor([row[s] for s in srcs], dtype=torch.long)
            with torch.no_grad():
                out = fuse_view(
                    depths[r].to(device),
                    torch.from_numpy(conf).to(device),
                    P[r].to(device),
                    depths[idx],
                    P[idx],
                    rule,
                    cfg.source_chunk,
                    all_pixels=cfg.save_masks,
                )
                final = out["final"]
                pts = backproject(out["depth"][None], K[r : r + 1].to(device), E[r : r + 1].to(device))[0]
                xyz_parts.append(pts[final].float().cpu().numpy())
            final_np = final.cpu().numpy()
            rgb_parts.append(image[final_np])
            if cfg.save_masks:
                for name in ("photo", "geo", "final"):
                    _write_mask(out_dir / scan / "mask" / f"{ref:08d}_{name}.png", out[name].cpu().numpy())

    xyz = np.concatenate(xyz_parts) if xyz_parts else np.zeros((0, 3), np.float32)
    rgb = np.concatenate(rgb_parts) if rgb_parts else np.zeros((0, 3), np.uint8)
    seconds = time.perf_counter() - start
    if len(xyz) == 0:
        stale = ply_path if ply_path.is_file() else None
        logger.warning(
            "scan %s: no point survived fusion (method %s, %d views); no PLY written%s",
            scan,
            cfg.method,
            len(pairs),
            f" (the earlier {ply_path} is removed when the run has succeeded)" if stale else "",
        )
        return ScanResult(scan, 0, None, seconds, len(pairs), stale_ply=stale)
    write_ply(ply_path, xyz, rgb)
    logger.info("scan %s: %d points -> %s (%.1f s)", scan, len(xyz), ply_path, seconds)
    return ScanResult(scan, len(xyz), ply_path, seconds, len(pairs))


def run_fusion(cfg: FusionConfig) -> list[ScanResult]:
    """Fuse every scan of ``cfg.scans`` (default: all scan folders of ``cfg.input``).

    Earlier PLYs of scans without surviving points are deleted only after every scan has succeeded.

    Process-wide settings are the caller's, as for :func:`fuse_scan`.
    """
    check_required(cfg)
    scans = list(cfg.scans) or find_scans(Path(cfg.input))
    for scan in scans:
        if not (Path(cfg.input) / scan).is_dir():
            raise FusionError(f"scan folder not found: {Path(cfg.input) / scan}")
    check_writable(Path(cfg.output or cfg.input))
    device = resolve_device(cfg.device)
    results = [_fuse_scan(cfg, scan, device) for scan in scans]
    remove_stale_plys(results)
    return results


# ----------------------------------------------------------------------------------------------------
# Command line


def main(argv: list[str] | None = None) -> int:
    """``fusion.py`` / ``monomvsnet-fuse``: fuse, print one line per scan (errors are raised)."""
    parser = argparse.ArgumentParser(
        description="Fuse the depth maps written by test.py into one point cloud per scan."
    )
    parser.add_argument(
        "--config", help="YAML file or shipped preset, e.g. fusion_dtu or configs/fusion_dtu.yaml"
    )
    parser.add_argument("--input", help="the inference output folder (sets input=...)")
    parser.add_argument("overrides", nargs="*", help="KEY=VALUE config overrides")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    results = run_fusion(load_fusion_config(args.config, args.overrides, args.input))
    for r in results:
        where = r.ply if r.ply is not None else "no PLY (no point survived)"
        sys.stdout.write(
            f"{r.scan}: {r.num_points} points, {r.num_views} views, {r.seconds:.1f} s -> {where}\n"
        )
    return 0


def cli_main(argv: list[str] | None = None, prog: str = "monomvsnet-fuse") -> int:
    """:func:`main` under the CLI error contract (:func:`monomvsnet.errors.run_cli`): the exit status.

    Start it from :mod:`monomvsnet.fuse_cli` (the console script) or ``fusion.py``, which set
    ``OMP_WAIT_POLICY=PASSIVE`` before torch is imported. It sets glibc's malloc policy for fusion for
    the whole process first (:func:`monomvsnet.malloc.keep_freed_memory`).
    """
    keep_freed_memory()
    return run_cli(main, argv, prog=prog)
