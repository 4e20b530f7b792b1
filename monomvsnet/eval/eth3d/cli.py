"""``python -m monomvsnet.eval.eth3d``: see :mod:`monomvsnet.eval.eth3d`."""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from ...utils.atomic import atomic_write_json
from ...utils.errors import UserError, run_cli
from .evaluate import DEFAULT_TOLERANCES, ETH3DEvalConfig, evaluate, format_table

logger = logging.getLogger(__name__)

DESCRIPTION = (
    "ETH3D multi-view evaluation (accuracy, completeness, F1 per tolerance), a re-implementation of the "
    "official ETH3DMultiViewEvaluation; the option names of the official program are accepted too."
)


def _tolerances(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise UserError(f"--tolerances: expected comma-separated numbers, got {text!r}") from None
    return values


def main(argv: list[str] | None = None) -> int:
    """``python -m monomvsnet.eval.eth3d``: the exit status (2 with ``error: ...`` for a user error)."""
    return run_cli(_main, argv, prog="monomvsnet.eval.eth3d")


def _main(argv: list[str]) -> int:
    defaults = ETH3DEvalConfig()
    parser = argparse.ArgumentParser(prog="python -m monomvsnet.eval.eth3d", description=DESCRIPTION)
    parser.add_argument(
        "--reconstruction", "--reconstruction_ply_path", required=True, help="PLY, float32 x y z, metres"
    )
    parser.add_argument(
        "--gt", "--ground_truth_mlp_path", required=True, help="dslr_scan_eval/scan_alignment.mlp"
    )
    parser.add_argument(
        "--tolerances",
        default=",".join(f"{t:g}" for t in DEFAULT_TOLERANCES),
        help="comma-separated, metres (default: %(default)s)",
    )
    parser.add_argument("--voxel-size", "--voxel_size", type=float, default=defaults.voxel_size)
    parser.add_argument(
        "--beam-start-radius", "--beam_start_radius_meters", type=float, default=defaults.beam_start_radius
    )
    parser.add_argument(
        "--beam-divergence-halfangle-deg",
        "--beam_divergence_halfangle_deg",
        type=float,
        default=defaults.beam_divergence_halfangle_deg,
    )
    parser.add_argument("--json", default=None, help="write the results as JSON here")
    parser.add_argument("--workers", type=int, default=-1, help="KD-tree threads (default: all cores)")
    parser.add_argument("--chunk", type=int, default=defaults.chunk, help="points per processing chunk")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    cfg = ETH3DEvalConfig(
        tolerances=_tolerances(args.tolerances),
        voxel_size=args.voxel_size,
        beam_start_radius=args.beam_start_radius,
        beam_divergence_halfangle_deg=args.beam_divergence_halfangle_deg,
        chunk=args.chunk,
        workers=args.workers,
    )
    start = time.perf_counter()
    result = evaluate(args.reconstruction, args.gt, cfg)
    result["seconds"] = round(time.perf_counter() - start, 3)
    sys.stdout.write(format_table(result) + "\n")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(args.json, result, indent=1)
        logger.info("wrote %s", args.json)
    return 0
