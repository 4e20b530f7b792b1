"""Export MonoMVSNet to ONNX: ``monomvsnet-export`` / ``python -m monomvsnet.export``.

    monomvsnet-export --checkpoint /path/to/model.ckpt --views 5 --height 512 --width 640 --out model.onnx
    monomvsnet-export --checkpoint /path/to/dtu_best.ckpt \\
        --mono-weights /path/to/depth_anything_v2_vits.pth --edge-weights /path/to/TEED_model.pth \\
        model.cvpe_camera=legacy --views 10 --out model10.onnx

writes ``model.onnx`` and ``model.json`` (the sidecar: :func:`sidecar`). The graph (batch 1):

    inputs   images       [1, V, 3, H, W] float32  RGB in [0, 1], view 0 = reference (normalised inside)
             intrinsics   [1, V, 3, 3]   float32  K of the H x W images
             extrinsics   [1, V, 4, 4]   float32  world-to-camera (OpenCV: x right, y down, z forward)
             depth_range  [1, 2]         float32  (d_min, d_max) of the reference, 0 < d_min < d_max
    outputs  depth        [1, H, W]      final (stage-4) winner-take-all depth, unit of the translations
             confidence   [1, H, W]      its probability (inference's confidence "final")
             confidence_product [1, H, W]  product of the four stage confidences ("product")
             mono_depth   [1, H, W]      min-max normalised relative inverse depth (1 = nearest)

V, H and W are fixed per export (see :func:`export_onnx` for why); the sidecar names them.
``test.py ... runtime=onnxruntime onnx_model=model.onnx`` runs the exported model
(:mod:`monomvsnet.onnx_runner`). Needs the ``onnx`` extra: ``pip install "monomvsnet[onnx]"``.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import logging
from pathlib import Path

import torch
import torch.nn as nn

from .config.model import SIZE_MULTIPLE, ModelConfig
from .models.monomvsnet import MonoMVSNet
from .models.stage import final_confidence
from .utils.atomic import atomic_write_bytes, atomic_write_json
from .utils.errors import UserError, run_cli

logger = logging.getLogger("monomvsnet.export")  # also under python -m

OPSET = 18
SIDECAR_FORMAT = "monomvsnet-onnx/1"
INPUT_NAMES = ("images", "intrinsics", "extrinsics", "depth_range")
MAX_VIEWS = 16  # the cost volume loops over the sources: the graph grows with V


class ExportedNetwork(nn.Module):
    """The network with the exported graph's inputs and outputs (module docstring): one tuple out."""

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


def example_inputs(views: int, height: int, width: int) -> tuple[torch.Tensor, ...]:
    """Plausible inputs of the given shape to trace with (cameras on a line, DTU-like depth range)."""
    g = torch.Generator().manual_seed(0)
    images = torch.rand(1, views, 3, height, width, generator=g)
    f = 1.2 * width
    K = torch.tensor([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    E = torch.eye(4).repeat(1, views, 1, 1)
    E[0, :, 0, 3] = -20.0 * torch.arange(views, dtype=torch.float32)
    return images, K.expand(1, views, 3, 3).clone(), E, torch.tensor([[425.0, 933.8]])


def export_onnx(model: MonoMVSNet, path: str | Path, views: int, height: int, width: int) -> dict:
    """Export ``model`` (eval mode) for ``views`` images of ``height`` x ``width``; write the sidecar.

    Uses ``torch.onnx.export(dynamo=True)`` (``torch.export`` + onnxscript), opset :data:`OPSET`.
    The graph is traced under ``torch.no_grad()``, so it is the lean inference path that
    ``test.py`` runs (one FPN image at a time above 256x256 pixels), but with whole-map convolutions
    instead of row bands and a stacked CVPE input (``torch.compiler.is_exporting()``; the same values):
    partial writes would be scatters over the whole tensor in ONNX.
    ``torch.inverse`` is translated by :mod:`monomvsnet.onnx_ops`; every other operator exports as
    it is. The size is fixed: the Depth Anything branch derives Python integers from it (the
    14-pixel patch grid, the bicubic resize of its position table), and the top-k of the monocular
    alignment keeps ``floor(0.8 h w)`` pixels.

    Returns:
        the sidecar (also written next to ``path`` as ``.json``).
    """
    import onnx

    from .onnx_ops import TRANSLATIONS

    check_export_shape(views, height, width)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    wrapper = ExportedNetwork(model.eval()).eval()
    table = {getattr(torch.ops.aten, name.split("::")[1]).default: fn for name, fn in TRANSLATIONS.items()}
    with torch.no_grad():
        program = torch.onnx.export(
            wrapper,
            example_inputs(views, height, width),
            dynamo=True,
            opset_version=OPSET,
            input_names=list(INPUT_NAMES),
            output_names=wrapper.output_names(),
            custom_translation_table=table,
            verbose=False,
        )
    proto = program.model_proto
    onnx.checker.check_model(proto)
    atomic_write_bytes(path, proto.SerializeToString())  # no truncated model after a crash
    meta = sidecar(model.config, views, height, width, wrapper.output_names())
    atomic_write_json(path.with_suffix(".json"), meta)
    return meta


def _version(package: str) -> str | None:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return None


def sidecar(config: ModelConfig, views: int, height: int, width: int, outputs: list[str]) -> dict:
    """What a user of ``model.onnx`` needs besides the graph (read back by :mod:`monomvsnet.onnx_runner`)."""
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
            "torch": torch.__version__,
            "onnxscript": _version("onnxscript"),
            "onnx": _version("onnx"),
        },
    }


# ------------------------------------------------------------------------------------------ command line


def _build_model(args: argparse.Namespace, overrides: list[str]) -> MonoMVSNet:
    """The network the arguments name, loaded as ``test.py`` loads it (errors are ConfigErrors)."""
    from .config.io import ConfigError, parse_overrides
    from .config.sections import WeightsSection
    from .models.checkpoint import build_model

    model_fields = parse_overrides(overrides)
    unknown = sorted(set(model_fields) - {"model"})
    if unknown:
        raise ConfigError(f"unknown override(s) {unknown}: only model.KEY=VALUE is accepted here")
    explicit = dict(model_fields.get("model") or {})
    try:
        model_cfg = ModelConfig.from_dict(explicit)
    except (TypeError, ValueError) as exc:
        raise ConfigError(str(exc)) from None
    weights = WeightsSection(
        checkpoint=args.checkpoint,
        mono=args.mono_weights,
        edge=args.edge_weights,
        random=args.checkpoint is None,
    )
    return build_model(model_cfg, weights, seed=args.seed, model_keys=set(explicit)).eval()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="monomvsnet-export", description="Export a MonoMVSNet checkpoint to ONNX (+ a JSON sidecar)."
    )
    parser.add_argument("--checkpoint", help="ours or the authors' dtu_best.ckpt (default: random weights)")
    parser.add_argument("--mono-weights", help="depth_anything_v2_vits.pth, if the checkpoint lacks it")
    parser.add_argument("--edge-weights", help="TEED_model.pth, if the checkpoint lacks it")
    parser.add_argument("--views", type=int, default=5, help="V, reference + sources (fixed per export)")
    parser.add_argument("--height", type=int, default=512, help="H, a multiple of 64 (fixed per export)")
    parser.add_argument("--width", type=int, default=640, help="W, a multiple of 64 (fixed per export)")
    parser.add_argument("--seed", type=int, default=0, help="seed of random weights")
    parser.add_argument("--out", default="model.onnx", help="the .onnx file; the sidecar goes beside it")
    parser.add_argument("overrides", nargs="*", help="model.KEY=VALUE, e.g. model.cvpe_camera=legacy")
    args = parser.parse_args(argv)
    # Our progress lines; the exporter's own INFO lines (one per pass and initializer) would drown them.
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("monomvsnet").setLevel(logging.INFO)
    check_export_shape(args.views, args.height, args.width)  # before the weights are read
    try:
        import onnx  # noqa: F401
        import onnxscript  # noqa: F401
    except ImportError as exc:
        raise UserError(
            f'exporting needs the onnx extra ({exc.name} missing): pip install "monomvsnet[onnx]"'
        ) from None
    model = _build_model(args, args.overrides)
    meta = export_onnx(model, args.out, args.views, args.height, args.width)
    logger.info("wrote %s and %s (%s)", args.out, Path(args.out).with_suffix(".json"), meta["size_rule"])


def cli_main(argv: list[str] | None = None, prog: str = "monomvsnet-export") -> int:
    """:func:`main` under the CLI error contract (:func:`monomvsnet.errors.run_cli`): the exit status."""
    return run_cli(main, argv, prog=prog)


if __name__ == "__main__":
    raise SystemExit(cli_main())
