"""Fusion settings: :class:`FusionConfig` (``dynamic`` or ``normal`` consistency rule) and its loader."""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field

from ..config.io import ConfigError, check_required, load_config, merge, parse_overrides
from ..config.resources import preset_path
from ..data.outputs import (
    PAIR_NAME,
)
from ..utils.errors import UserError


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
    # Depth maps held at once (4 bytes x H x W each), read again when needed after being dropped; raised
    # to a reference's sources + 1 where that is more. 0 = every view of the scan (nothing read twice).
    cached_depths: int = 32

    def __post_init__(self) -> None:
        """Value checks; the sections check their own (a ConfigError naming the key when loaded)."""
        if self.method not in RULES:
            raise ValueError(f"method={self.method!r}; expected one of {sorted(RULES)}")
        if self.source_chunk < 1:
            raise ValueError(f"source_chunk={self.source_chunk} must be >= 1")
        if self.cached_depths < 0:
            raise ValueError(f"cached_depths={self.cached_depths} must be >= 0 (0: every view)")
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


def rule_for_scan(cfg: FusionConfig, scan: str) -> ConsistencyRule:
    """The method's section with ``scenes[scan]`` merged in (type-checked), as a rule."""
    section = getattr(cfg, cfg.method)
    overrides = cfg.scenes.get(scan)
    if overrides is not None:
        if not isinstance(overrides, dict):
            raise ConfigError(f"scenes.{scan}: expected a mapping of {cfg.method} keys, got {overrides!r}")
        section = merge(section, overrides, f"scenes.{scan}")
    return RULES[cfg.method](section)


RULES: dict[str, Callable] = {"dynamic": dynamic_rule, "normal": normal_rule}


def load_fusion_config(
    path: str | os.PathLike | None, overrides: list[str] | None = None, input_dir: str | None = None
) -> FusionConfig:
    """Defaults, then the YAML, then ``input=`` (from ``--input``) and the dotted overrides; checked.

    ``path`` is a YAML file or a shipped preset (``fusion_dtu``, ``configs/fusion_dtu.yaml``: see
    :func:`monomvsnet.config.resources.preset_path`).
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
