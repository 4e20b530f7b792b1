"""``python -m monomvsnet.synthetic``: render the synthetic scene to a folder."""

from __future__ import annotations

import argparse
import inspect
import logging

from ..utils.errors import run_cli
from .dataset_folders import LAYOUTS, check_layouts, check_lights, check_size, render_scene

DESCRIPTION = (
    "Synthetic DTU-scale multi-view-stereo scene, ray cast with Open3D on the CPU, deterministic per seed."
)


def _parse_size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(s) for s in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be WxH, e.g. 320x256, got {text!r}") from None
    return width, height


def main(argv: list[str] | None = None) -> int:
    """Command line, see the module docstring: the exit status (2 with ``error: ...`` for a user error)."""
    return run_cli(_main, argv, prog="monomvsnet.synthetic")


def _main(argv: list[str]) -> None:
    defaults = {name: p.default for name, p in inspect.signature(render_scene).parameters.items()}
    parser = argparse.ArgumentParser(description=DESCRIPTION)
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--seed", type=int, default=defaults["seed"])
    parser.add_argument("--views", type=int, default=defaults["num_views"])
    default_size = "{}x{}".format(defaults["width"], defaults["height"])
    size_help = f"image size WxH, both divisible by 4 (by 64 for the network), default {default_size}"
    parser.add_argument(
        "--size", type=_parse_size, default=(defaults["width"], defaults["height"]), help=size_help
    )
    parser.add_argument(
        "--layouts",
        default=",".join(defaults["layouts"]),
        help=f"comma-separated layouts to write, from {','.join(LAYOUTS)} (default: all)",
    )
    parser.add_argument(
        "--lights", type=int, default=defaults["lights"], help="DTU-training lights 0..N-1 to write (1..7)"
    )
    parser.add_argument(
        "--gt-voxel",
        type=float,
        default=defaults["gt_voxel_mm"],
        help="GT cloud voxel, mm (default 0.4 * 640 / W)",
    )
    args = parser.parse_args(argv)
    try:
        layouts = check_layouts([name.strip() for name in args.layouts.split(",") if name.strip()])
        check_lights(args.lights)
        check_size(args.views, *args.size)
        if args.gt_voxel is not None and not args.gt_voxel > 0:
            raise ValueError(f"--gt-voxel must be > 0, got {args.gt_voxel}")
    except ValueError as exc:
        parser.error(str(exc))
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    width, height = args.size
    render_scene(
        args.out,
        seed=args.seed,
        num_views=args.views,
        width=width,
        height=height,
        layouts=layouts,
        lights=args.lights,
        gt_voxel_mm=args.gt_voxel,
    )
