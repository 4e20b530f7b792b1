"""A folder of photos -> point cloud: pycolmap SfM, conversion to an MVSNet scene, MonoMVSNet, fusion.

``monomvsnet-reconstruct IMAGES_DIR OUT_DIR --checkpoint CKPT [--mono-weights PTH --edge-weights PTH]``
or :func:`reconstruct`. The steps, each logged with its time:

1. check the images (JPEG, PNG, TIFF, BMP, WebP; every one must decode, else a list of the bad files);
2. SIFT feature extraction (pycolmap; on the CPU with the CPU wheel);
3. matching: exhaustive (any photo set) or sequential (video frames, photos in capture order);
4. incremental mapping; the largest model is kept, images it did not register are listed;
5. undistortion to PINHOLE cameras (``pycolmap.undistort_images``);
6. conversion to a generic MVSNet scene (:mod:`monomvsnet.sfm.colmap`: view ids by name, half-pixel shift,
   percentile depth ranges, MVSNet view selection);
7. MonoMVSNet depth maps (:func:`monomvsnet.inference.runner.run_inference` with the generic-scene preset
   ``configs/generic_test.yaml``; ``--inference-config`` and ``--infer KEY=VALUE`` change it);
8. depth-map fusion to a PLY (:func:`monomvsnet.fusion.scan.fuse_scan` with ``configs/fusion_tnt.yaml``,
   whose base setting is the one meant for scenes outside its table; ``--fusion-config`` and
   ``--fuse KEY=VALUE`` change it).

``--until sfm|scene|depth`` stops after step 4, 6 or 7 (no weights are needed before step 7).
``--random-weights`` runs the untrained network (a smoke test of the pipeline: its depth is meaningless).

Outputs under OUT_DIR::

    sfm/database.db, sfm/sparse/<k>/   COLMAP database and models (binary)
    dense/                             COLMAP undistorted workspace (images/, sparse/)
    scene/                             MVSNet scene: images/, cams/, pair.txt, image_names.txt
    depth/                             inference output (depth/scene/{depth_est,confidence,cams,images})
    points.ply                         the fused point cloud
    summary.json                       what was registered, counts and timings (written last)

An OUT_DIR holding outputs of an earlier run is refused unless ``--overwrite``. With it, the earlier
outputs are moved to ``OUT_DIR/.previous-run/`` at the start and deleted only when the new run has
succeeded; a run that fails puts them back (its own partial outputs are deleted), and after a kill the
next start does the same (or, if the killed run had finished, deletes the moved-aside copy). Other files
in OUT_DIR are left alone. Every file is written atomically (:mod:`monomvsnet.utils.atomic`).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import sys
from dataclasses import asdict
from pathlib import Path

from ..config.io import ConfigError
from ..config.resources import preset_path, shipped_preset
from ..config.sections import WeightsSection
from ..utils.atomic import atomic_write_json, remove_dir
from ..utils.errors import run_cli
from ..utils.process import setup_inference_process
from ..utils.run_dir import mark_folder
from .colmap import convert_model
from .colmap_model import import_pycolmap, undistort_model
from .previous_run import OUTPUT_PARTS, check_out_dir, prepare_out_dir, restore_previous
from .steps import MATCHERS, STOPS, ReconstructConfig, ReconstructError, Step, list_images, run_sfm

logger = logging.getLogger(__name__)

SCENE = "scene"  # the scene folder name, which inference and fusion use as the scan name


def _preset(given: str | None, name: str, flag: str) -> str:
    """The YAML preset to use: ``given`` (a file or a shipped preset's name), else the shipped ``NAME``."""
    try:
        return str(preset_path(given) if given is not None else shipped_preset(name))
    except ConfigError as exc:
        raise ConfigError(f"{flag}: {exc}") from None


def inference_config(scene_dir: Path, depth_dir: Path, cfg: ReconstructConfig):
    """Step 7's inference config (every override checked, nothing run).

    The preset and the ``--infer`` overrides, then the scene, the output folder and the weights given to
    this command (a weight the command does not give keeps the preset's or override's).
    """
    from ..inference.config import load_inference_config

    preset = _preset(cfg.inference_config, "generic_test.yaml", "--inference-config")
    try:
        icfg = load_inference_config(preset, cfg.inference_overrides, check=False)
        given = {k: v for k, v in dataclasses.asdict(cfg.weights).items() if v and k != "random"}
        icfg = dataclasses.replace(
            icfg,
            weights=dataclasses.replace(icfg.weights, random=cfg.weights.random, **given),
            dataset=icfg.dataset.replace(name="generic", root=str(scene_dir), scans=None),
            output_dir=str(depth_dir),
        )
        icfg.validate()
    except ConfigError as exc:
        raise ConfigError(f"--infer / --inference-config: {exc}", exc.key) from exc
    return icfg


def fusion_config(depth_dir: Path, out_dir: Path, cfg: ReconstructConfig):
    """Step 8's fusion config (every override checked, nothing run)."""
    from ..fusion.config import load_fusion_config

    preset = _preset(cfg.fusion_config, "fusion_tnt.yaml", "--fusion-config")
    try:
        fcfg = load_fusion_config(preset, cfg.fusion_overrides, input_dir=str(depth_dir))
    except ConfigError as exc:
        raise ConfigError(f"--fuse / --fusion-config: {exc}", exc.key) from exc
    return dataclasses.replace(fcfg, output=str(out_dir), ply_name="points.ply")


def run_depth(scene_dir: Path, depth_dir: Path, cfg: ReconstructConfig) -> dict:
    """Step 7: MonoMVSNet depth maps of every view of ``scene_dir`` into ``depth_dir/<scene name>/``.

    Returns:
        The inference timing summary.
    """
    from ..inference.runner import run_inference

    return run_inference(inference_config(scene_dir, depth_dir, cfg))


def run_fusion_step(depth_dir: Path, out_dir: Path, scan: str, cfg: ReconstructConfig):
    """Step 8: fuse ``depth_dir/<scan>`` into ``out_dir/points.ply``; returns fusion's ScanResult."""
    from ..fusion.config import FusionError
    from ..fusion.scan import fuse_scan

    fcfg = fusion_config(depth_dir, out_dir, cfg)
    try:
        return fuse_scan(fcfg, scan)
    except FusionError as exc:
        raise ReconstructError(f"fusion failed: {exc}") from exc


def reconstruct(image_dir: str | os.PathLike, out_dir: str | os.PathLike, cfg: ReconstructConfig) -> dict:
    """Run the steps of the module docstring up to ``cfg.until``.

    Returns:
        The summary also written to ``OUT_DIR/summary.json``: images, registered / not_registered names,
        num_sparse_points, num_views, depth_ranges, ply and num_points (with until="ply"), step seconds.

    With ``cfg.overwrite`` the earlier outputs are replaced only if this run succeeds (module docstring).

    Raises:
        ReconstructError, ColmapError: with what went wrong and what to try.
    """
    image_dir, out_dir = Path(image_dir), Path(out_dir)
    w = cfg.weights
    if cfg.until in ("depth", "ply") and not (w.checkpoint or w.random):
        raise ReconstructError(
            "MonoMVSNet needs weights: pass --checkpoint (or stop earlier with --until sfm or --until scene)"
        )
    # Every weight file, --infer / --fuse override and preset is checked before SfM, which takes minutes.
    for flag, path in (
        ("--checkpoint", w.checkpoint),
        ("--mono-weights", w.mono),
        ("--edge-weights", w.edge),
    ):
        if path and cfg.until in ("depth", "ply") and not Path(path).is_file():
            raise ReconstructError(f"{flag} {path}: file not found")
    if cfg.until in ("depth", "ply"):
        inference_config(out_dir / SCENE, out_dir / "depth", cfg)
    if cfg.until == "ply":
        fusion_config(out_dir / "depth", out_dir, cfg)
    check_out_dir(out_dir, image_dir)
    with Step(1, f"checking the images in {image_dir}"):
        names = list_images(image_dir)
    previous = prepare_out_dir(out_dir, cfg.overwrite)
    try:
        summary = _run_steps(image_dir, out_dir, names, cfg)
        mark_folder(out_dir, "reconstruct", OUTPUT_PARTS)
    except BaseException:
        if previous is not None:
            restore_previous(out_dir)
        raise
    if previous is not None:
        remove_dir(previous)
    return summary


def _run_steps(image_dir: Path, out_dir: Path, names: list[str], cfg: ReconstructConfig) -> dict:
    """Steps 2-8 of the module docstring into ``out_dir``; ``summary.json`` last."""
    summary: dict = {"images": len(names), "config": asdict(cfg)}

    model_dir, sfm = run_sfm(image_dir, names, out_dir / "sfm", cfg)
    summary.update(sfm)
    logger.info(
        "SfM registered %d of %d images, %d sparse points, mean reprojection error %.2f px",
        len(sfm["registered"]),
        len(names),
        sfm["num_sparse_points"],
        sfm["mean_reprojection_error_px"],
    )
    if cfg.until != "sfm":
        with Step(5, "undistortion") as t:
            dense_model, dense_images = undistort_model(
                model_dir, image_dir, out_dir / "dense", cfg.max_image_size
            )
        summary["undistortion_s"] = t.seconds
        with Step(6, "conversion to an MVSNet scene") as t:
            scene = convert_model(dense_model, out_dir / SCENE, dense_images, cfg.convert)
        summary.update(
            conversion_s=t.seconds, num_views=scene["num_views"], depth_ranges=scene["depth_ranges"]
        )
    if cfg.until in ("depth", "ply"):
        with Step(7, f"MonoMVSNet depth maps ({summary['num_views']} views)") as t:
            timing = run_depth(out_dir / SCENE, out_dir / "depth", cfg)
        summary.update(inference_s=t.seconds, seconds_per_view=timing.get("seconds_per_view"))
    if cfg.until == "ply":
        with Step(8, "fusion") as t:
            fused = run_fusion_step(out_dir / "depth", out_dir, SCENE, cfg)
        summary.update(fusion_s=t.seconds, num_points=int(fused.num_points))
        summary["ply"] = str(fused.ply) if fused.ply is not None else None
        if fused.ply is None:
            logger.warning("no point passed the fusion's consistency checks: no PLY written")
    atomic_write_json(out_dir / "summary.json", summary, default=str)
    return summary


def main(argv: list[str] | None = None) -> int:
    """Console script ``monomvsnet-reconstruct``: the exit status (2 with ``error: ...`` for a user error).

    One malloc policy for the whole process, inference's
    (:func:`monomvsnet.utils.malloc.fixed_mmap_threshold`): it keeps the peak memory lower than fusion's
    ``keep_freed_memory``. With it, PyTorch's large tensors go on transparent huge pages
    (:func:`monomvsnet.utils.malloc.huge_pages`, before any model is built): under the fixed threshold
    the fusion's per-view temporaries are fresh memory, and on huge pages the dynamic fusion of a
    1152x832 view with 10 sources took 0.15-0.17 s instead of 0.36-0.39 s (inference: as test.py).
    """
    setup_inference_process()
    return run_cli(_main, argv, prog="monomvsnet-reconstruct")


def _main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("images", type=Path, help="folder of photos (JPEG, PNG, ...)")
    parser.add_argument("out", type=Path, help="output folder")
    parser.add_argument("--checkpoint", help="MonoMVSNet checkpoint (needed from step 7 on)")
    parser.add_argument("--mono-weights", help="Depth Anything V2 ViT-S weights (depth_anything_v2_vits.pth)")
    parser.add_argument("--edge-weights", help="TEED weights (TEED_model.pth)")
    parser.add_argument("--random-weights", action="store_true", help="untrained network (smoke test only)")
    parser.add_argument(
        "--inference-config", help="inference YAML file or shipped preset name (default generic_test)"
    )
    parser.add_argument(
        "--infer", action="append", default=[], metavar="KEY=VALUE", help="inference override"
    )
    parser.add_argument("--fusion-config", help="fusion YAML or preset name (default fusion_tnt)")
    parser.add_argument("--fuse", action="append", default=[], metavar="KEY=VALUE", help="fusion override")
    parser.add_argument(
        "--until", choices=STOPS, default=ReconstructConfig.until, help="last output to produce"
    )
    parser.add_argument("--matcher", choices=MATCHERS, default=ReconstructConfig.matcher)
    parser.add_argument("--camera-model", default=ReconstructConfig.camera_model, help="COLMAP camera model")
    parser.add_argument("--single-camera", action="store_true", help="all photos from one camera and zoom")
    parser.add_argument(
        "--max-image-size",
        type=int,
        default=ReconstructConfig.max_image_size,
        help="longest side of the MVS images (0: keep the full size)",
    )
    parser.add_argument("--seed", type=int, default=ReconstructConfig.seed)
    parser.add_argument("--overwrite", action="store_true", help="replace earlier outputs in OUT")
    parser.add_argument("--verbose", action="store_true", help="show COLMAP's own log")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    cfg = ReconstructConfig(
        camera_model=args.camera_model,
        single_camera=args.single_camera,
        matcher=args.matcher,
        max_image_size=args.max_image_size,
        seed=args.seed,
        until=args.until,
        overwrite=args.overwrite,
        weights=WeightsSection(args.checkpoint, args.mono_weights, args.edge_weights, args.random_weights),
        inference_config=args.inference_config,
        inference_overrides=args.infer,
        fusion_config=args.fusion_config,
        fusion_overrides=args.fuse,
    )
    if not args.verbose:
        import_pycolmap().logging.minloglevel = 2  # errors only: COLMAP logs every image and match
    s = reconstruct(args.images, args.out, cfg)
    lines = [
        f"registered {len(s['registered'])} of {s['images']} images, {s['num_sparse_points']} sparse points",
    ]
    if s["not_registered"]:
        lines.append(f"not registered: {', '.join(s['not_registered'])}")
    if "num_views" in s:
        lines.append(f"MVS scene: {args.out / 'scene'} ({s['num_views']} views)")
    if "num_points" in s:
        lines.append(f"point cloud: {s['ply'] or 'none written'} ({s['num_points']} points)")
    logger.info("summary:\n  %s", "\n  ".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
