"""How the network is computed, never what: the execution policy of one forward call.

The blocks (FPN, CVPE, cost volume, regulariser, warp) are written once, as the paper's computation.
The ways of running them are fields of an :class:`ExecutionPolicy`, which :func:`decide` builds once per
call of :meth:`MonoMVSNet.forward` from the caller's :class:`RuntimeSettings` and torch's state at that
moment (grad mode, export or compile tracing, CPU autocast); the blocks receive it as an argument and
read no global state themselves.

- ``lean`` (without autograd): sums and products go in place and large temporaries are freed as soon as
  they are used; the FPN's full-resolution convolutions run in row bands (not while exporting).
- ``recompute`` (with autograd): the largest activations (the FPN decoder's finest levels, each source's
  cost volume, the CVPE attention layers) are recomputed in the backward instead of stored, from the
  sizes in :class:`RuntimeSettings`.
- ``fpn_chunk``: the FPN decoder's two finest levels run on this many images at a time (0: all).
- ``per_source``: the CPU eval path that keeps each view's features apart (:mod:`.per_source`).
- ``stream``: on the per-source path, each source's features are made again at every stage from its image
  and its enhanced stage-1 map, so that nothing but that map is kept per source (``stream_sources``).
- ``export``: the operator forms that suit an exported graph (ONNX Runtime).
- ``fast_kernels``: the CPU kernel choices of :mod:`.kernels`.

Each gives the plain path's numbers: ``lean``, ``recompute``, ``fpn_chunk``, ``per_source`` and ``stream``
bit for bit (no BatchNorm, no randomness in the recomputed parts; in-place float operations in the same order;
per-image convolutions), ``fast_kernels`` to about 1e-6 relative (another summation order) and the export
forms to float rounding (the same linear maps, regrouped). ``tests/test_execution_policy.py`` checks each.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
from torch.utils.checkpoint import checkpoint

from ..geometry import plane_sweep_warp
from ..utils.tracing import compiler_flag, is_exporting


@dataclass(frozen=True)
class RuntimeSettings:
    """What a caller may choose about how the network runs (``compute.*`` of a run config, for the first
    two); none of it changes a number beyond the tolerances in the module docstring, and none of it is
    stored in a checkpoint."""

    # CPU, float32: the oneDNN kernel choices of models/kernels.py. False: PyTorch's own dispatch.
    fast_kernels: bool = True
    # Images per call of the FPN decoder's two finest levels; 0 = automatic: one at a time without
    # autograd from chunk_min_pixels on (the full-resolution 64-channel maps of all views would otherwise
    # dominate the peak memory), all at once with autograd (training keeps them for the backward anyway).
    fpn_decode_chunk: int = 0
    # Automatic chunking starts at this image size: small images decode at once (their maps are small, and
    # convolutions over very few pixels can round differently for another batch size).
    chunk_min_pixels: int = 256 * 256
    # Recomputation of the FPN decoder's finest levels, from this many full-resolution pixels per call
    # (images x height x width): it saves time and memory on large maps (640x512: 0.84x the time, 0.9x the
    # peak RSS) and costs time on small ones (256x192: 1.07x); docs/performance.md, "Training memory".
    recompute_min_pixels: int = 1 << 17
    # Recomputation of one source's warp, correlation and weight, from this many elements of its warped
    # volume (B x C x D x H x W); docs/performance.md, "Training memory".
    recompute_min_elements: int = 1 << 21
    # Recomputation of the CVPE attention layers, from this many elements of the source tokens (N x L x C).
    recompute_min_token_elements: int = 1 << 18
    # Exported graphs warp maps of at least this many channels by gather_bilinear: in ONNX Runtime (CPU) it
    # takes 0.5-0.6x the time of GridSample on 16- to 64-channel maps, 1.1x on the 8-channel ones.
    gather_min_channels: int = 16
    # Row bands of the lean FPN: above glibc's largest automatic mmap threshold (32 MiB), so that the band
    # temporaries are mapped and unmapped rather than fragmenting the heap.
    band_bytes: int = 48 << 20
    # Stream the sources on the per-source path (CPU, eval, no autograd, the FPN one image at a time): each
    # stage makes each source's features again (its FPN and the pathway from its enhanced stage-1 map) and
    # frees them once its cost is added, so that the peak memory does not grow with the number of views
    # by their features; the same outputs, for about three more FPN encoder passes per source
    # (docs/many-views.md, "Streamed sources"). Elsewhere it has no effect.
    stream_sources: bool = False

    def __post_init__(self) -> None:
        if self.fpn_decode_chunk < 0:
            raise ValueError(f"fpn_decode_chunk={self.fpn_decode_chunk} must be >= 0 (0 = automatic)")

    @classmethod
    def from_compute(cls, compute: Any) -> RuntimeSettings:
        """The settings of a run config's ``compute`` section
        (:class:`~monomvsnet.config.sections.ComputeSection`); the thresholds keep their defaults."""
        return cls(
            fast_kernels=compute.fast_kernels,
            fpn_decode_chunk=compute.fpn_decode_chunk,
            stream_sources=compute.stream_sources,
        )


@dataclass(frozen=True)
class ExecutionPolicy:
    """The ways of running one forward call (module docstring). The defaults are the plain path: autograd
    as it comes, nothing recomputed, nothing in place, PyTorch's own kernels."""

    lean: bool = False  # no autograd: in-place sums, freed temporaries (never with autograd)
    recompute: bool = False  # autograd: recompute the largest activations in the backward
    export: bool = False  # export-friendly operator forms
    fast_kernels: bool = False  # the CPU kernel choices of models/kernels.py
    fpn_chunk: int = 0  # images per call of the FPN decoder's finest levels (0: all)
    per_source: bool = False  # keep each view's features apart (CPU eval, models/per_source.py)
    stream: bool = False  # per_source, each source's features made again per stage (stream_sources)
    settings: RuntimeSettings = field(default_factory=RuntimeSettings)  # the size thresholds

    @property
    def banded(self) -> bool:
        """Row bands for the FPN's full-resolution convolutions: lean, and not exported (an exported graph
        has no views, so band writes would become scatters over the whole map)."""
        return self.lean and not self.export

    def call(self, fn: Callable, *args: Any, size: int, min_size: int):
        """``fn(*args)``, recomputed in the backward instead of stored when recomputing and ``size`` is at
        least ``min_size``: the same values and gradients where ``fn`` has no BatchNorm and no randomness."""
        if self.recompute and size >= min_size:
            return checkpoint(fn, *args, use_reentrant=False)
        return fn(*args)

    def warp(self, src: torch.Tensor, src_P_ref: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
        """:func:`monomvsnet.geometry.plane_sweep_warp` in this call's form (exported or eager)."""
        gather = self.settings.gather_min_channels if self.export else None
        return plane_sweep_warp(src, src_P_ref, depth, export_gather_channels=gather)


PLAIN = ExecutionPolicy()


def _cpu_autocast() -> bool:
    try:
        return torch.is_autocast_enabled("cpu")
    except TypeError:  # torch < 2.4
        return torch.is_autocast_cpu_enabled()


def tracing() -> bool:
    """True under torch.onnx, torch.export or torch.compile: they trace the plain, portable ops."""
    return is_exporting() or compiler_flag("is_compiling") or torch.onnx.is_in_onnx_export()


def decide(settings: RuntimeSettings, images: torch.Tensor, training: bool) -> ExecutionPolicy:
    """The policy of one forward call: the one place that reads torch's grad mode and tracing state.

    Args:
        settings: the caller's runtime settings.
        images: ``[B, V, 3, H, W]`` the call's images (their size and device).
        training: whether the model is in train mode.
    """
    autograd = torch.is_grad_enabled()
    export = is_exporting()
    chunk = settings.fpn_decode_chunk
    if chunk == 0:
        big = images.shape[-2] * images.shape[-1] >= settings.chunk_min_pixels
        chunk = 1 if big and not autograd else 0
    # Per source only on the CPU: there its outputs are checked to equal the batched path's bit for bit
    # (oneDNN and MKL give an image the same values in any batch); cuDNN and cuBLAS may choose other
    # algorithms for another batch size, which has not been checked on a GPU.
    per_source = images.device.type == "cpu" and not autograd and not export and not training and chunk == 1
    return ExecutionPolicy(
        lean=not autograd,
        recompute=autograd and not export,
        export=export,
        fast_kernels=settings.fast_kernels and not tracing() and not _cpu_autocast(),
        fpn_chunk=chunk,
        per_source=per_source,
        stream=per_source and settings.stream_sources,
        settings=settings,
    )
