"""Run an exported ``model.onnx`` (:mod:`monomvsnet.export`) in ONNX Runtime, as a drop-in for the network:
inference's ``runtime=onnxruntime`` backend, beside the PyTorch network (:mod:`.runtime` picks one).

:class:`OnnxNetwork` takes the tensors the PyTorch network takes and returns the keys of its output that
inference writes (``depth``, ``confidence``, ``confidence_product``, ``mono_depth``), so that
``test.py ... runtime=onnxruntime onnx_model=model.onnx`` writes the same output layout. It needs
``onnxruntime`` (the ``onnx`` extra), imported only when a model is opened.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import torch

from ..config.model import ModelConfig
from ..export.exporter import INPUT_NAMES, SIDECAR_FORMAT
from ..models.monomvsnet import check_depth_range
from ..utils.errors import UserError, is_storage_error, one_line
from ..utils.malloc import release_free_memory
from ..utils.pixels import unit_images

# What the runtime reads from the sidecar (monomvsnet.export.exporter.sidecar writes them all).
SIDECAR_KEYS = ("views", "height", "width", "model_config")


def import_onnxruntime():
    """``onnxruntime``, or a UserError with the install command."""
    try:
        import onnxruntime
    except ImportError:
        raise UserError(
            'runtime=onnxruntime needs onnxruntime, which is not installed: pip install "monomvsnet[onnx]"'
        ) from None
    return onnxruntime


def read_sidecar(model_path: str | Path) -> dict:
    """The sidecar ``model.json`` next to ``model.onnx`` (UserError naming the file when unusable)."""
    path = Path(model_path).with_suffix(".json")
    if not Path(model_path).is_file():
        raise UserError(f"onnx_model={model_path}: no such file (export one with monomvsnet-export)")
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise UserError(f"{path}: cannot read the sidecar written by monomvsnet-export ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != SIDECAR_FORMAT:
        raise UserError(f"{path}: not a {SIDECAR_FORMAT} sidecar")
    missing = [key for key in SIDECAR_KEYS if key not in meta]
    if missing:
        raise UserError(f"{path}: the sidecar lacks {', '.join(missing)} (export the model again)")
    for key in ("views", "height", "width"):
        value = meta[key]
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise UserError(f"{path}: {key}={value!r} in the sidecar is not a positive whole number")
    if not isinstance(meta["model_config"], dict):
        raise UserError(f"{path}: model_config in the sidecar is not a mapping")
    return meta


def check_graph_inputs(model_path: str | Path, meta: dict, inputs: list) -> None:
    """The graph's ``images`` input must have the sidecar's shape [1, views, 3, height, width]: a sidecar
    of another export beside the model is refused (UserError naming both files)."""
    shapes = {i.name: list(i.shape) for i in inputs}
    expected = [1, meta["views"], 3, meta["height"], meta["width"]]
    if "images" not in shapes:
        raise UserError(f"onnx_model={model_path}: the graph has no 'images' input (not a monomvsnet export)")
    if shapes["images"] != expected:
        raise UserError(
            f"onnx_model={model_path}: its images input is {shapes['images']}, but the sidecar "
            f"{Path(model_path).with_suffix('.json')} says {expected}: the two files come from different "
            "exports (export the model again)"
        )


# How the session holds its memory (docs/export.md, "Session settings"; neither changes an output bit).
# The memory pattern is off: planned after the first run, it is one more block beside the arena's.
# The arena shrinks after every run, since its fragmentation otherwise grows run by run; the arena itself
# stays, as a malloc per tensor fragments the heap under the entry points' mmap threshold.
MEMORY_PATTERN = False
RUN_CONFIG = {"memory.enable_memory_arena_shrinkage": "cpu:0"}
# Graph optimisations up to "extended": the "all" level adds the CPU provider's NCHWc layout, whose padding
# of 8-channel maps to the 16-float AVX-512 block doubles the finest stage's full-resolution maps.
GRAPH_OPTIMIZATION = "ORT_ENABLE_EXTENDED"


def session_options(ort, threads: int = 0):
    """The ``SessionOptions`` of :class:`OnnxNetwork`: ``threads`` intra-op threads (0 = ONNX Runtime's
    default), sequential execution, the graph optimisations and memory settings above."""
    options = ort.SessionOptions()
    options.graph_optimization_level = getattr(ort.GraphOptimizationLevel, GRAPH_OPTIMIZATION)
    if threads:
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
    options.enable_mem_pattern = MEMORY_PATTERN
    return options


def run_options(ort):
    """The ``RunOptions`` of every :class:`OnnxNetwork` run (:data:`RUN_CONFIG`)."""
    options = ort.RunOptions()
    for key, value in RUN_CONFIG.items():
        options.add_run_config_entry(key, value)
    return options


class OnnxNetwork:
    """An ONNX Runtime session of an exported MonoMVSNet, called like the PyTorch network.

    Args:
        path: the ``.onnx`` file; its sidecar ``.json`` must lie beside it.
        threads: intra-op threads (0 = ONNX Runtime's default).
        providers: execution providers (default: CPU).
    """

    def __init__(self, path: str | Path, threads: int = 0, providers: list[str] | None = None) -> None:
        ort = import_onnxruntime()
        self.meta = read_sidecar(path)
        try:
            self.config = ModelConfig.from_dict(self.meta["model_config"])
        except (TypeError, ValueError) as exc:
            sidecar = Path(path).with_suffix(".json")
            raise UserError(f"{sidecar}: model_config does not describe a model ({one_line(exc)})") from None
        self.views, self.height, self.width = self.meta["views"], self.meta["height"], self.meta["width"]
        try:
            self.session = ort.InferenceSession(
                os.fspath(path),
                session_options(ort, threads),
                providers=providers or ["CPUExecutionProvider"],
            )
        except Exception as exc:  # onnxruntime's own classes (InvalidProtobuf, Fail, ...)
            if isinstance(exc, OSError) and is_storage_error(exc):
                raise
            raise UserError(
                f"onnx_model={path}: not a readable ONNX model, truncated or of another format "
                f"({type(exc).__name__}: {one_line(exc)[:200]})"
            ) from None
        check_graph_inputs(path, self.meta, self.session.get_inputs())
        release_free_memory()  # the model file and its parse, freed by the load (utils.malloc)
        self.run_options = run_options(ort)
        self.output_names = [o.name for o in self.session.get_outputs()]

    def to(self, device: torch.device | str) -> OnnxNetwork:
        """Kept for the PyTorch network's interface; the session's providers decide the device."""
        return self

    def check_inputs(self, images: torch.Tensor, depth_range: torch.Tensor) -> None:
        """UserError unless the batch fits the export (V, H, W fixed) and the depth range is valid."""
        V, _, H, W = images.shape[1:]
        if (V, H, W) != (self.views, self.height, self.width):
            raise UserError(
                f"the ONNX model was exported for {self.views} views of {self.height}x{self.width}, got "
                f"{V} views of {H}x{W}: set dataset.num_views={self.views} and a dataset size that gives "
                f"{self.height}x{self.width}, or export for this one (monomvsnet-export --views {V} "
                f"--height {H} --width {W})"
            )
        check_depth_range(depth_range)

    def __call__(
        self,
        images: torch.Tensor,
        intrinsics: torch.Tensor,
        extrinsics: torch.Tensor,
        depth_range: torch.Tensor,
        edge_images: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """The network's inputs (any batch size: one session run per sample) -> ``[B, H, W]`` outputs.

        The graph feeds the edge network the reference image itself; ``edge_images`` is accepted only
        when it is that image (as the test loaders give it).
        """
        if edge_images is not None and not torch.equal(edge_images, images[:, 0]):
            raise ValueError("the exported graph feeds TEED images[:, 0]; edge_images differs from it")
        self.check_inputs(images, depth_range)
        images = unit_images(images)  # the graph takes floats in [0, 1]
        feeds = [t.detach().float().cpu().numpy() for t in (images, intrinsics, extrinsics, depth_range)]
        runs = [
            self.session.run(
                None,
                {n: np.ascontiguousarray(x[b : b + 1]) for n, x in zip(INPUT_NAMES, feeds)},
                self.run_options,
            )
            for b in range(images.shape[0])
        ]
        return {
            name: torch.from_numpy(np.concatenate([r[i] for r in runs]))
            for i, name in enumerate(self.output_names)
        }
