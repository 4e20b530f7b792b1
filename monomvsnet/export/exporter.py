"""The exporter: the network with the graph's inputs and outputs (:mod:`monomvsnet.export`), its export
with ``torch.onnx`` and the JSON sidecar beside ``model.onnx``."""

from __future__ import annotations

import importlib.metadata
from pathlib import Path

import torch
import torch.nn as nn

from ..config.model import SIZE_MULTIPLE, ModelConfig
from ..models.monomvsnet import MonoMVSNet
from ..models.stage import final_confidence
from ..utils.atomic import atomic_write_bytes, atomic_write_json
from ..utils.errors import UserError
from ..utils.tracing import has_export_flag

OPSET = 18
SIDECAR_FORMAT = "monomvsnet-onnx/1"
INPUT_NAMES = ("images", "intrinsics", "extrinsics", "depth_range")
MAX_VIEWS = 16  # the cost volume loops over the sources: the graph grows with V


class ExportedNetwork(nn.Module):
    """The network with the exported graph's inputs and outputs (:mod:`monomvsnet.export`): one tuple out."""

    def __init__(self, model: MonoMVSNet) -> None:
        super().__init__()
        self.model = model

    def output_names(self) -> list[str]:
        names = ["depth", "confidence", "confidence_product"]
        return names + (["mono_depth"] if self.model.mono is not None else [])

    def forward(self, images, intrinsics, extrinsics, depth_range) -> tuple[torch.Tensor, ...]:
        out = self.model(images, intrinsics, extrinsics, depth_range)
        result = (out["depth"], out["confidence"], final_confidence(out, "product"))
        return result + ((out["mono_depth"],) if out["mono_depth"] is not None else ())


def check_export_shape(views: int, height: int, width: int) -> None:
    """Raise UserError (one line) for a view count or size the exported graph cannot have."""
    if not 2 <= views <= MAX_VIEWS:
        raise UserError(f"--views {views}: need a reference and at least one source, at most {MAX_VIEWS}")
    m = SIZE_MULTIPLE
    if height < m or width < m or height % m or width % m:
        raise UserError(
            f"--height {height} --width {width}: H and W must be positive multiples of {m} "
            f"(e.g. {max(height // m, 1) * m}x{max(width // m, 1) * m}, height x width)"
        )


def check_exporter_torch() -> None:
    """Raise UserError (one line) on a torch whose exporter would trace the eager paths: the graph's
    export branches need ``torch.compiler.is_exporting`` (torch 2.7)."""
    if not has_export_flag():
        raise UserError(
            "the ONNX export needs torch >= 2.7 (torch.compiler.is_exporting); "
            f"this is torch {torch.__version__}"
        )


def example_inputs(views: int, height: int, width: int) -> tuple[torch.Tensor, ...]:
    """Plausible inputs of the given shape to trace with (cameras on a line, DTU-like depth range)."""
    g = torch.Generator().manual_seed(0)
    images = torch.rand(1, views, 3, height, width, generator=g)
    f = 1.2 * width
    K = torch.tensor([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    E = torch.eye(4).repeat(1, views, 1, 1)
    E[0, :, 0, 3] = -20.0 * torch.arange(views, dtype=torch.float32)
    return images, K.expand(1, views, 3, 3).clone(), E, torch.tensor([[425.0, 933.8]])


def export_onnx(
    model: MonoMVSNet, path: str | Path, views: int, height: int, width: int, standard_ops: bool = False
) -> dict:
    """Export ``model`` (eval mode) for ``views`` images of ``height`` x ``width``; write the sidecar.

    Uses ``torch.onnx.export(dynamo=True)`` (``torch.export`` + onnxscript), opset :data:`OPSET`.
    The graph is traced under ``torch.no_grad()``, so it is the lean inference path that
    ``test.py`` runs (one FPN image at a time above 256x256 pixels), but with whole-map convolutions
    instead of row bands and one CVPE camera-encoder call per warped volume instead of a buffer
    (the execution policy's ``export``, decided from ``utils.tracing.is_exporting()``; the same values to
    float rounding): partial writes would be
    scatters over the whole tensor in ONNX.
    ``torch.inverse`` is translated by :mod:`.onnx_ops`, and Depth Anything V2's attention into ONNX
    Runtime's contrib ``com.microsoft.MultiHeadAttention`` (``standard_ops=True``: ONNX's own
    operators only, for other runtimes; slower in ONNX Runtime, with the whole score matrix in memory);
    every other operator exports as it is. The size is fixed: the Depth Anything branch derives Python
    integers from it (the 14-pixel patch grid, the bicubic resize of its position table), and the
    top-k of the monocular alignment keeps ``floor(0.8 h w)`` pixels.

    Returns:
        the sidecar (also written next to ``path`` as ``.json``).
    """
    import onnx

    check_export_shape(views, height, width)
    check_exporter_torch()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    wrapper = ExportedNetwork(model.eval()).eval()
    proto = onnx_proto(
        wrapper, example_inputs(views, height, width), standard_ops, list(INPUT_NAMES), wrapper.output_names()
    )
    onnx.checker.check_model(proto)
    atomic_write_bytes(path, proto.SerializeToString())  # no truncated model after a crash
    meta = sidecar(model.config, views, height, width, wrapper.output_names(), standard_ops)
    atomic_write_json(path.with_suffix(".json"), meta)
    return meta


def onnx_proto(
    module: nn.Module,
    inputs: tuple[torch.Tensor, ...],
    standard_ops: bool = False,
    input_names: list[str] | None = None,
    output_names: list[str] | None = None,
):
    """The ``onnx.ModelProto`` of ``module`` (eval mode) traced on ``inputs`` under ``no_grad``, as
    :func:`export_onnx` exports the network: the dynamo exporter, opset :data:`OPSET`, the operator
    translations of :func:`translation_table`."""
    with torch.no_grad():
        program = torch.onnx.export(
            module.eval(),
            inputs,
            dynamo=True,
            opset_version=OPSET,
            input_names=input_names,
            output_names=output_names,
            custom_translation_table=translation_table(standard_ops),
            verbose=False,
        )
    return program.model_proto


def translation_table(standard_ops: bool = False) -> dict:
    """``torch.onnx.export(custom_translation_table=...)``: the ATen operators :mod:`.onnx_ops`
    translates (``standard_ops``: into ONNX's own operators only)."""
    from .onnx_ops import STANDARD_TRANSLATIONS, TRANSLATIONS

    translations = STANDARD_TRANSLATIONS if standard_ops else TRANSLATIONS
    return {getattr(torch.ops.aten, name.split("::")[1]).default: fn for name, fn in translations.items()}


def _version(package: str) -> str | None:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def sidecar(
    config: ModelConfig, views: int, height: int, width: int, outputs: list[str], standard_ops: bool = False
) -> dict:
    """What a user of ``model.onnx`` needs besides the graph (read back by :mod:`.runtime`)."""
    norm = "imagenet mean/std, applied inside the graph" if config.input_norm == "imagenet" else "none"
    return {
        "format": SIDECAR_FORMAT,
        "views": views,
        "height": height,
        "width": width,
        "size_rule": f"fixed: exactly {height}x{width} (H x W); resize or crop to it and scale K alike",
        "batch": 1,
        "inputs": {
            "images": f"[1, {views}, 3, {height}, {width}] float32 RGB in [0, 1], view 0 = reference",
            "intrinsics": f"[1, {views}, 3, 3] float32, K of the {height}x{width} images",
            "extrinsics": f"[1, {views}, 4, 4] float32 world-to-camera (OpenCV axes)",
            "depth_range": "[1, 2] float32 (d_min, d_max) of the reference view, 0 < d_min < d_max",
        },
        "outputs": outputs,
        "input_normalisation": norm,
        "pixel_convention": "pixel (u, v) has its centre at integer coordinates (COLMAP: at +0.5)",
        "depth_range_convention": "depth = camera z in the unit of the extrinsics' translation; "
        "stage-1 hypotheses uniform in inverse depth from 1/d_max to 1/d_min",
        "model_config": config.to_dict(),
        "exporter": {
            "name": "torch.onnx.export(dynamo=True)",
            "opset": OPSET,
            "operators": f"ONNX opset {OPSET}"
            + ("" if standard_ops else " and ONNX Runtime's contrib com.microsoft.MultiHeadAttention"),
            "torch": torch.__version__,
            "onnxscript": _version("onnxscript"),
            "onnx": _version("onnx"),
        },
    }
