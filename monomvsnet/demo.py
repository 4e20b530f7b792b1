"""Built-in demo, end to end on the synthetic scene, CPU, no downloads.

``python -m monomvsnet.demo --out demo_out``

1. render the synthetic scene (exact ground truth),
2. train MonoMVSNet briefly on it, with **random frozen backbones** (Depth Anything V2 and TEED
   weights cannot be downloaded here, so the monocular prior is untrained noise),
3. infer depth and confidence for every view with the 10 sources of its pair list (``test.py``'s code),
4. fuse them into a point cloud (``fusion.py``'s dynamic fusion),
5. score the cloud with the DTU protocol against the scene's ground truth, next to a naive
   baseline: every view's pixels back-projected onto a fronto-parallel plane at that view's median
   GT depth.

Everything lands in one folder: ``points.ply`` (with its fusion record), ``depth/`` (PFM + PNG maps),
``train/`` (checkpoints, TensorBoard), ``metrics.json`` and ``report/index.html`` (the panels of every
view and the comparison with the baseline, :mod:`monomvsnet.report`). It shows the whole pipeline
working and learning on one small scene; it is not a measure of the method's accuracy on real data.
"""

from __future__ import annotations

import argparse
import inspect
import logging
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from .config.resources import shipped_preset
from .config.sections import DatasetSection
from .data.io import read_pfm
from .data.outputs import ScanOutputs, copy_cams_and_images, write_maps
from .eval.depth import evaluate_folder
from .eval.dtu import evaluate_scan
from .fusion.config import load_fusion_config
from .fusion.scan import fuse_scan
from .inference.config import load_inference_config
from .inference.runner import run_inference
from .synthetic.dataset_folders import render_scene
from .utils.atomic import (
    atomic_write_json,
    recover_interrupted_swap,
    remove_dir,
    replace_dir,
)
from .utils.errors import UserError, run_cli
from .utils.process import setup_inference_process
from .utils.run_dir import check_output_folder, claim_staging, mark_folder, release_lock

logger = logging.getLogger("monomvsnet.demo")

# The training budget (scene size, batch, steps, the rate and its cut) is the fastest setting measured that
# still clearly beats the baseline with both seeds it was measured with (the budgets tried: git history).
SCENE_SIZE = (256, 192)  # W, H: multiples of 64
SCENE_VIEWS = 16  # one training sample per view (the generic loader takes every view as a reference)
# Inference: each view with all 10 sources the scene's pair.txt lists (the DTU test protocol takes 5 views;
# on this scene 11 gave clouds 1.2-1.3x closer to the ground truth than 5, measured with the same weights).
INFER_VIEWS = 11
GT_SCAN = 1  # the renderer writes the DTU-evaluation files as scan 1
BATCH_SIZE = 1
LR = 2e-3  # a single small scene: a higher rate than DTU's 1e-3 fits it within the time budget
DECAY_AT, DECAY_GAMMA = 0.8, 0.2  # the rate drops to 0.2x after 80 % of the steps (the last ones settle)


def decay_epoch(steps: int) -> int:
    """The epoch (of SCENE_VIEWS // BATCH_SIZE steps) after which the rate drops: DECAY_AT of ``steps``."""
    return max(1, round(DECAY_AT * steps / (SCENE_VIEWS // BATCH_SIZE)))


def train_on_scene(scene: Path, run_dir: Path, steps: int, seed: int) -> Path:
    """Train on the scene's generic layout (train mode, DTU-style colour jitter); return the last checkpoint.

    The run is the shipped ``synthetic`` preset with the scene as its data, batch BATCH_SIZE, rate LR cut to
    DECAY_GAMMA x after DECAY_AT of the steps. No validation pass (it would cost as much as the training on
    this scene): the last step is used.
    """
    from .training.checkpoints import list_checkpoints
    from .training.config import check_run_config, load_run_config
    from .training.run import train

    cfg = load_run_config(shipped_preset("synthetic"))
    data = DatasetSection("generic", {"root": str(scene), "num_views": 3, "mode": "train", "augment": "dtu"})
    cfg = replace(
        cfg,
        data=replace(cfg.data, train=data, val=None, num_workers=0),
        train=replace(
            cfg.train,
            max_steps=steps,
            epochs=1000,  # max_steps ends the run
            batch_size=BATCH_SIZE,
            milestones=(decay_epoch(steps),),
            lr_gamma=DECAY_GAMMA,
            lr=LR,
            seed=seed,
        ),
        # A rerun of the demo trains afresh, so the epoch-end checkpoints (about 0.5 s each) would go unused.
        log=replace(cfg.log, run_dir=str(run_dir), overwrite=True, epoch_checkpoints=False),
    )
    check_run_config(cfg)
    train(cfg)
    return list_checkpoints(run_dir)[-1]


def write_plane_baseline(scene: Path, depth_dir: Path, out_dir: Path) -> None:
    """Depth maps of the naive baseline, in the inference output layout, ready for the same fusion.

    Each view's depth is a fronto-parallel plane at its median GT depth, with confidence 1; cams,
    images and pair.txt are those the network's run wrote (``depth_dir``, a scan folder of
    :mod:`monomvsnet.data.outputs`).
    """
    network, baseline = ScanOutputs(depth_dir), ScanOutputs(out_dir)
    baseline.make_dirs()
    views = network.view_ids()
    copy_cams_and_images(network, baseline, views)
    for view in views:
        gt = read_pfm(scene / "depths" / f"{view:08d}.pfm")
        shape = read_pfm(network.depth(view)).shape
        plane = np.full(shape, np.median(gt[gt > 0]), dtype=np.float32)
        write_maps(baseline, view, plane, np.ones(shape, dtype=np.float32))


def depth_errors(depth_dir: Path, scene: Path) -> dict:
    """Mean over views of the depth MAE (mm) and of the share of GT pixels off by more than 4 mm (or
    without a valid prediction), by ``python -m monomvsnet.eval.depth``'s rule; views without a valid
    prediction are counted in ``depth_views_missing`` (and left out of the means)."""
    mean = evaluate_folder(depth_dir, scene / "depths")["mean"]
    return {
        "depth_mae_mm": mean["mae"],
        "depth_err>4mm": mean["e4"] / 100.0,
        "depth_views_missing": mean["num_missing"],
    }


def fusion_config(input_dir: Path, out: Path, ply_name: str):
    """The fusion of one cloud, the network's or the baseline's: the DTU dynamic fusion (the
    ``fusion_dtu`` preset) of the depth maps under ``input_dir``, written to ``out / ply_name``."""
    cfg = load_fusion_config(shipped_preset("fusion_dtu"), input_dir=str(input_dir))
    return replace(cfg, output=str(out), ply_name=ply_name)


def score_cloud(name: str, ply: Path | None, gt_dir: Path, seed: int) -> dict:
    """DTU-protocol acc / comp / overall (mm) of a fused cloud; ``ply`` None (no point survived fusion)
    is an empty cloud: no numbers (None, ``null`` in metrics.json) and ``note`` "empty cloud", never
    the 20 mm cut-off as if it had been measured."""
    if ply is None:
        logger.warning("%s: empty cloud (no point survived fusion), no accuracy or completeness", name)
        return {"acc": None, "comp": None, "overall": None, "points": 0, "note": "empty cloud"}
    r = evaluate_scan(ply, gt_dir, GT_SCAN, seed=seed)
    return {"acc": r.acc, "comp": r.comp, "overall": r.overall, "points": r.num_points}


# What the stages after training cost, in training steps of this scene (inference of all views, fusion,
# scoring): measured on a 2-core CPU machine (inference with 11 views 16-19 steps, fusion and scoring
# under 1).
AFTER_TRAINING_IN_STEPS = {"inference": 18.0, "fusion": 0.3, "evaluation": 0.9}


def _clock(seconds: float) -> str:
    minutes, secs = divmod(int(round(seconds)), 60)
    return f"{minutes}:{secs:02d}"


class _Progress:
    """The demo's stage lines: the stage, the elapsed time and, once training has timed a step, the
    expected remaining time (the stages still to come, in training steps, times the measured step)."""

    def __init__(self) -> None:
        self.start = time.perf_counter()
        self.step_seconds: float | None = None

    def line(self, stage: str) -> str:
        elapsed = time.perf_counter() - self.start
        text = f"elapsed {_clock(elapsed)}"
        if self.step_seconds is not None:
            stages = list(AFTER_TRAINING_IN_STEPS)
            left = sum(AFTER_TRAINING_IN_STEPS[s] for s in stages[stages.index(stage) :])
            text += f", about {_clock(left * self.step_seconds)} left"
        return text


def run_demo(out: Path, seed: int = 0, steps: int = 400) -> dict:
    """Run the five steps of the module docstring into ``out``; return the metrics (also ``metrics.json``).

    The run is built in the sibling folder ``.{out name}.incomplete`` and replaces ``out`` when it has
    succeeded. ``out`` must be new, empty, or the folder of an earlier demo holding no file of the
    user's (:func:`monomvsnet.utils.run_dir.check_output_folder`); anything else is refused untouched.

    It leaves glibc's malloc policy to the caller; :func:`main` fixes the mmap threshold once for the
    whole run (:func:`monomvsnet.utils.malloc.fixed_mmap_threshold`).
    """
    final = out
    recover_interrupted_swap(final)
    check_output_folder(final, "demo", replace=True, option="--out", hint="", error=UserError)
    out, lock = claim_staging(final, "--out", UserError)
    try:
        metrics = _run_demo(out, final, seed, steps)
        mark_folder(out, "demo")
        replace_dir(out, final)
    except BaseException:
        remove_dir(out)
        raise
    finally:
        release_lock(lock)
    return metrics


def _run_demo(out: Path, final: Path, seed: int, steps: int) -> dict:
    """run_demo's work, into the staging folder ``out``; the paths it reports are those under ``final``."""
    start = time.perf_counter()
    timings = {}
    progress = _Progress()

    logger.info("[1/5] rendering the synthetic scene into %s", out / "scene")
    t = time.perf_counter()
    render_scene(
        out / "scene",
        seed=seed,
        num_views=SCENE_VIEWS,
        width=SCENE_SIZE[0],
        height=SCENE_SIZE[1],
        layouts=("generic", "dtu_eval"),
    )
    scene, gt_dir = out / "scene" / "generic", out / "scene" / "dtu_eval"
    timings["render"] = time.perf_counter() - t

    logger.warning(
        "[2/5] training %d steps with RANDOM frozen backbones (Depth Anything V2 and TEED weights "
        "are not available here): the monocular prior is untrained",
        steps,
    )
    after = sum(AFTER_TRAINING_IN_STEPS.values())
    logger.info(
        "[2/5] elapsed %s; the bar shows the training's remaining time, and the stages after it take "
        "about %.0f more steps' time",
        _clock(time.perf_counter() - start),
        after,
    )
    t = time.perf_counter()
    checkpoint = train_on_scene(scene, out / "train", steps, seed)
    timings["train"] = time.perf_counter() - t
    progress.step_seconds = timings["train"] / max(steps, 1)

    logger.info("[3/5] inferring depth for all %d views (%s)", SCENE_VIEWS, progress.line("inference"))
    t = time.perf_counter()
    cfg = load_inference_config(shipped_preset("generic_test"), check=False)
    cfg = replace(
        cfg,
        dataset=cfg.dataset.replace(root=str(scene), num_views=INFER_VIEWS),
        weights=replace(cfg.weights, checkpoint=str(checkpoint)),
        output_dir=str(out / "depth"),
        overwrite=True,  # the demo's own folder: a rerun replaces it
    )
    run_inference(cfg)
    timings["inference"] = time.perf_counter() - t

    logger.info("[4/5] fusing the depth maps (%s)", progress.line("fusion"))
    t = time.perf_counter()
    fused = fuse_scan(fusion_config(out / "depth", out, "points.ply"), scene.name)
    timings["fusion"] = time.perf_counter() - t

    logger.info(
        "[5/5] DTU-protocol evaluation against the rendered ground truth (%s)", progress.line("evaluation")
    )
    t = time.perf_counter()
    write_plane_baseline(scene, out / "depth" / scene.name, out / "baseline" / scene.name)
    baseline_cfg = fusion_config(out / "baseline", out, "baseline_median_plane.ply")
    baseline_ply = fuse_scan(baseline_cfg, scene.name).ply
    results = {
        name: score_cloud(name, ply, gt_dir, seed)
        for name, ply in (("monomvsnet", fused.ply), ("baseline_median_plane", baseline_ply))
    }
    timings["evaluation"] = time.perf_counter() - t
    results["monomvsnet"].update(depth_errors(ScanOutputs(out / "depth" / scene.name).depth_dir, scene))

    metrics = {
        "weights": f"trained {steps} steps on this scene, random frozen Depth Anything V2 / TEED",
        "scene": {"size": list(SCENE_SIZE), "views": SCENE_VIEWS, "seed": seed},
        "point_cloud_mm": results,
        "seconds": {k: round(v, 1) for k, v in timings.items()}
        | {"total": round(time.perf_counter() - start, 1)},
        "outputs": {
            "ply": str(final / fused.ply.relative_to(out)) if fused.ply is not None else None,
            "depth": str(final / "depth" / scene.name),
            "train": str(final / "train"),
            "report": str(final / "report" / "index.html"),
        },
    }
    atomic_write_json(out / "metrics.json", metrics)
    write_demo_report(out)
    return metrics


def write_demo_report(out: Path) -> Path:
    """The report of the demo's folder into ``out/report`` (replacing the report of an earlier run, never
    a folder the report command did not make); its ``index.html``."""
    from .report.cli import REPORT_DIR, write_report
    from .report.inputs import find_run

    logger.info("writing the report (panels of every view) into %s", out / REPORT_DIR)
    return write_report(find_run(out), out / REPORT_DIR, overwrite=True)


def summary(m: dict) -> str:
    net, base = m["point_cloud_mm"]["monomvsnet"], m["point_cloud_mm"]["baseline_median_plane"]

    def row(name: str, r: dict) -> str:
        if r["points"] == 0 or r["acc"] is None:
            return f"    {name:<28}{'empty cloud (no point survived fusion)':>26}  {r['points']}"
        return f"    {name:<28}{r['acc']:8.2f} {r['comp']:8.2f} {r['overall']:8.2f}  {r['points']}"

    def depth_line(r: dict) -> str:
        if r["depth_mae_mm"] is None or r["depth_mae_mm"] != r["depth_mae_mm"]:  # None or NaN
            return "  depth maps: no view has a valid predicted depth"
        missing = r.get("depth_views_missing", 0)
        return (
            f"  depth maps: MAE {r['depth_mae_mm']:.2f} mm, "
            f"{100 * r['depth_err>4mm']:.1f}% of pixels off by > 4 mm or without depth"
            + (f" ({missing} view(s) without any valid depth left out)" if missing else "")
        )

    size = m["scene"]["size"]
    return "\n".join(
        [
            "",
            f"MonoMVSNet demo: synthetic scene {size[0]}x{size[1]}, {m['scene']['views']} views",
            f"  weights: {m['weights']}",
            "  point cloud (DTU protocol, mm)   acc      comp     overall  points",
            row("MonoMVSNet", net),
            row("median-depth planes", base),
            depth_line(net),
            f"  time (s): {m['seconds']}",
            f"  outputs: {m['outputs']['ply']}, {m['outputs']['depth']}, metrics.json",
        ]
        + ([f"  report: {m['outputs']['report']}"] if "report" in m["outputs"] else [])
    )


def main(argv: list[str] | None = None) -> int:
    """``python -m monomvsnet.demo``: the exit status (2 with ``error: ...`` for a user error).

    One malloc policy for the whole process: inference's fixed mmap threshold, which keeps the peak
    memory lower than fusion's :func:`~monomvsnet.utils.malloc.keep_freed_memory` (the fusion of this small
    scene hardly depends on it).
    """
    setup_inference_process(huge_pages=False)  # it trains too: no huge pages
    return run_cli(_main, argv, prog="monomvsnet.demo")


def _main(argv: list[str]) -> None:
    defaults = inspect.signature(run_demo).parameters
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("demo_out"), help="output folder")
    parser.add_argument("--seed", type=int, default=defaults["seed"].default)
    parser.add_argument(
        "--steps",
        type=int,
        default=defaults["steps"].default,
        help="training steps (about 0.65 s each on 2 cores)",
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    print(summary(run_demo(args.out.resolve(), args.seed, args.steps)))  # noqa: T201


if __name__ == "__main__":
    sys.exit(main())
