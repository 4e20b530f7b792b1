"""The command line of the exporter: ``monomvsnet-export`` / ``python -m monomvsnet.export``."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from ..config.model import RUNTIME_KEYS
from ..models.monomvsnet import MonoMVSNet
from ..utils.atomic import ensure_writable_dir
from ..utils.errors import UserError, run_cli
from .exporter import check_export_shape, check_exporter_torch, export_onnx

logger = logging.getLogger("monomvsnet.export")  # also under python -m


def check_output_file(out: Path) -> None:
    """Before the export: ``out`` is a file name (not a folder) in a folder where a file can be written."""
    if out.is_dir():
        raise UserError(f"--out {out}: is a folder; give the .onnx file's name")
    try:
        ensure_writable_dir(out.parent)
    except OSError as exc:
        raise UserError(f"--out {out}: cannot write in {out.parent} ({exc.strerror or exc})") from None


def _build_model(args: argparse.Namespace, overrides: list[str]) -> MonoMVSNet:
    """The network the arguments name, loaded as ``test.py`` loads it (errors are ConfigErrors): the
    ``model.KEY=VALUE`` overrides set over the checkpoint's stored config, or the released one."""
    from ..config.io import ConfigError, parse_overrides
    from ..models.checkpoint import load_model

    model_fields = parse_overrides(overrides)
    unknown = sorted(set(model_fields) - {"model"})
    if unknown:
        raise ConfigError(f"unknown override(s) {unknown}: only model.KEY=VALUE is accepted here")
    return load_model(
        args.checkpoint,
        mono=args.mono_weights,
        edge=args.edge_weights,
        # compute.* settings of earlier versions (model.fast_kernels, ...) change nothing in an export.
        model={k: v for k, v in (model_fields.get("model") or {}).items() if k not in RUNTIME_KEYS},
        random=args.checkpoint is None,
        seed=args.seed,
    )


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
    parser.add_argument(
        "--standard-ops",
        action="store_true",
        help="ONNX's own operators only (default: Depth Anything V2's attention as ONNX Runtime's "
        "com.microsoft.MultiHeadAttention, faster and without the score matrix in memory)",
    )
    parser.add_argument("overrides", nargs="*", help="model.KEY=VALUE, e.g. model.cvpe_camera=legacy")
    args = parser.parse_args(argv)
    # Our progress lines; the exporter's own INFO lines (one per pass and initializer) would drown them.
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("monomvsnet").setLevel(logging.INFO)
    check_export_shape(args.views, args.height, args.width)  # before the weights are read
    check_exporter_torch()
    try:
        import onnx  # noqa: F401
        import onnxscript  # noqa: F401
    except ImportError as exc:
        raise UserError(
            f'exporting needs the onnx extra ({exc.name} missing): pip install "monomvsnet[onnx]"'
        ) from None
    check_output_file(Path(args.out))
    model = _build_model(args, args.overrides)
    meta = export_onnx(model, args.out, args.views, args.height, args.width, args.standard_ops)
    logger.info("wrote %s and %s (%s)", args.out, Path(args.out).with_suffix(".json"), meta["size_rule"])


def cli_main(argv: list[str] | None = None, prog: str = "monomvsnet-export") -> int:
    """:func:`main` under the CLI error contract (:func:`monomvsnet.utils.errors.run_cli`): the exit
    status."""
    return run_cli(main, argv, prog=prog)
