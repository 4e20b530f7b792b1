"""How closely an exported model follows the PyTorch network: ``python -m monomvsnet.export.check``.

    python -m monomvsnet.export.check --views 5 --height 256 --width 320 [--checkpoint /path/to/model.ckpt]

exports the network (random weights unless a checkpoint is given), runs ONNX Runtime and PyTorch on the
same view set of the built-in synthetic scene (``--scene synthetic``, rendered at the export size) or
on random images with DTU-like cameras (``--scene random``), and prints the agreement as JSON
(:func:`agreement`).

Untrained weights need one adjustment to be comparable at all. Their cost regularisers output logits
that vary by ~1e-5 across the hypotheses, so every depth probability is 1/D to float32 precision and
the winner-take-all depth is decided by rounding noise: two PyTorch runs with 1 and 2 threads already
disagree there. :func:`sharpen_untrained` rescales the last 1x1x1 convolution of each regulariser (a
single weight vector per stage) so that the logits spread like a trained network's; the network stays
random, and its depth becomes a function of the inputs rather than of the rounding.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from ..config.model import ModelConfig
from ..models.monomvsnet import MonoMVSNet

DEPTH_RTOL = 1e-3  # "depth within 0.1 %"
CONFIDENCE_RTOL = 1e-2  # "confidence within 1 %"


@torch.no_grad()
def sharpen_untrained(model: MonoMVSNet, inputs: tuple[torch.Tensor, ...], spread: float = 2.0) -> None:
    """Scale each regulariser's ``prob_conv`` so its logits have std ``spread`` across D on ``inputs``.

    One forward per stage (stage s's scale changes the hypotheses of stage s + 1). Module docstring: why.
    """
    for reg in model.reg:
        stds: list[float] = []

        def record(module, args, out, stds=stds):
            stds.append(out.float().std(dim=1).mean().item())

        hook = reg.register_forward_hook(record)
        try:
            model(*inputs)
        finally:
            hook.remove()
        reg.prob_conv.weight.mul_(spread / max(stds[0], 1e-30))


def agreement(reference: dict[str, np.ndarray], exported: dict[str, np.ndarray]) -> dict:
    """Share of pixels where the exported outputs match the PyTorch ones, and the largest differences.

    ``depth_within_0.1pct``: |d_onnx - d_torch| <= 0.1 % of d_torch; ``confidence_within_1pct``:
    |c_onnx - c_torch| <= 1 % of c_torch (both the "final" and the "product" confidence).
    """
    out = {}
    for key, rtol in (
        ("depth", DEPTH_RTOL),
        ("confidence", CONFIDENCE_RTOL),
        ("confidence_product", CONFIDENCE_RTOL),
    ):
        a, b = exported[key].astype(np.float64), reference[key].astype(np.float64)
        diff = np.abs(a - b)
        out[f"{key}_within"] = float((diff <= rtol * np.abs(b)).mean())
        out[f"{key}_max_abs_diff"] = float(diff.max())
    if "mono_depth" in exported:
        out["mono_depth_max_abs_diff"] = float(np.abs(exported["mono_depth"] - reference["mono_depth"]).max())
    return out


def torch_outputs(model: MonoMVSNet, inputs: tuple[torch.Tensor, ...]) -> dict[str, np.ndarray]:
    """The PyTorch network's outputs under the names of the exported graph (inference mode)."""
    from ..models.stage import final_confidence

    with torch.inference_mode():
        out = model(*inputs)
        product = final_confidence(out, "product")
    result = {"depth": out["depth"], "confidence": out["confidence"], "confidence_product": product}
    if out["mono_depth"] is not None:
        result["mono_depth"] = out["mono_depth"]
    return {k: v.numpy() for k, v in result.items()}


def scene_inputs(views: int, height: int, width: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """View 0 of the synthetic scene rendered at ``width`` x ``height`` and its best ``views - 1`` sources."""
    from ..data.registry import build_dataset
    from ..synthetic import render_scene

    with tempfile.TemporaryDirectory(prefix="monomvsnet_export_check_") as tmp:
        render_scene(
            tmp, seed=seed, num_views=max(views, 5), width=width, height=height, layouts=("generic",)
        )
        sample = build_dataset("generic", root=str(Path(tmp) / "generic"), num_views=views)[0]
    keys = ("images", "intrinsics", "extrinsics", "depth_range")
    return tuple(torch.as_tensor(sample[k])[None] for k in keys)


def main(argv: list[str] | None = None) -> dict:
    from ..config.sections import WeightsSection
    from ..inference.onnx_network import OnnxNetwork
    from ..models.checkpoint import build_model
    from .exporter import example_inputs, export_onnx

    p = argparse.ArgumentParser(description="Agreement of an ONNX export with the PyTorch network.")
    p.add_argument("--views", type=int, default=5)
    p.add_argument("--height", type=int, default=256)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--checkpoint", help="trained weights (default: random weights, sharpened)")
    p.add_argument("--scene", choices=("synthetic", "random"), default="synthetic")
    p.add_argument("--threads", type=int, default=1, help="threads of both runtimes")
    p.add_argument("--no-sharpen", action="store_true", help="random weights as built (see the docstring)")
    p.add_argument("--out", type=Path, help="keep the .onnx here (default: a temporary folder)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    weights = WeightsSection(checkpoint=args.checkpoint, random=args.checkpoint is None)
    model = build_model(None if args.checkpoint else ModelConfig(), weights).eval()
    if args.scene == "synthetic":
        inputs = scene_inputs(args.views, args.height, args.width)
    else:
        inputs = example_inputs(args.views, args.height, args.width)
    if args.checkpoint is None and not args.no_sharpen:
        sharpen_untrained(model, inputs)
    with tempfile.TemporaryDirectory(prefix="monomvsnet_export_") as tmp:
        path = args.out or Path(tmp) / "model.onnx"
        start = time.perf_counter()
        export_onnx(model, path, args.views, args.height, args.width)
        export_seconds = time.perf_counter() - start
        exported = OnnxNetwork(path, threads=args.threads)(*inputs)
    result = {
        "views": args.views,
        "height": args.height,
        "width": args.width,
        "weights": args.checkpoint or ("random" if args.no_sharpen else "random, sharpened"),
        "scene": args.scene,
        "export_seconds": round(export_seconds, 1),
        **agreement(torch_outputs(model, inputs), {k: v.numpy() for k, v in exported.items()}),
    }
    json.dump(result, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return result


if __name__ == "__main__":
    main()
