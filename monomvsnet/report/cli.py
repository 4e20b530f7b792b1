"""``python -m monomvsnet.report OUT_DIR`` / ``monomvsnet-report``: write the report folder of a test.py
output folder or of the demo's folder (:func:`write_report`).

The report folder holds ``index.html`` (self-contained, :mod:`monomvsnet.report.page`), the panel rows
``{scan}/{view:08d}.png``, ``report.json`` (the tables' numbers) and the marker of
:mod:`monomvsnet.utils.run_dir` that says the report command made it. It is built next to its
destination and renamed into place (:func:`monomvsnet.utils.atomic.replace_dir`). By default it is
``OUT_DIR/report``, but only when ``OUT_DIR`` is a project output folder (test.py's, with its
``config.yaml``, or the demo's); otherwise ``--out`` is needed. An existing folder is replaced only with
``--overwrite`` and only if its marker says the report command made every file in it.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import yaml

from ..eval.depth import mean_metrics
from ..utils.atomic import (
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    remove_dir,
    replace_dir,
    staging_dir_for,
)
from ..utils.errors import run_cli
from ..utils.run_dir import check_output_folder, files_under, mark_folder, read_marker, record_files
from . import page
from .inputs import ReportError, RunInputs, find_run, load_view, scan_depth_range
from .panels import draw_row, finite_or_none, scan_error_range

logger = logging.getLogger(__name__)

REPORT_DIR = "report"


def default_report_dir(run: RunInputs) -> Path:
    """``OUT_DIR/report`` for a project output folder.

    Raises:
        ReportError: ``OUT_DIR`` was not written by test.py or the demo (the report must not land among
            the user's files unasked): give ``--out``.
    """
    if not run.is_project_output:
        raise ReportError(
            f"{run.source} has no config.yaml of test.py (not a completed test.py output folder): "
            "give the report folder with --out"
        )
    return run.source / REPORT_DIR


def check_destination(dest: Path, overwrite: bool) -> None:
    """Refuse an existing ``dest`` unless ``overwrite`` and it is a report folder whose every file the
    report command made (:func:`monomvsnet.utils.run_dir.check_output_folder`)."""
    check_output_folder(
        dest,
        "report",
        replace=overwrite,
        option="--out",
        hint="pass --overwrite to replace the report",
        error=ReportError,
    )


def _config_sections(run: RunInputs) -> list[str]:
    parts = []
    if run.config_text is not None:
        parts.append(page.section("test.py config", page.pre(run.config_text), level=3))
    for scan in run.scans:
        if scan.fusion is not None:
            rec = scan.fusion.record
            text = yaml.safe_dump({"rule": rec.get("rule"), "config": rec.get("config")}, sort_keys=False)
            parts.append(
                page.section(f"fusion config ({scan.name}, {scan.fusion.path.name})", page.pre(text), level=3)
            )
    return parts


def _demo_section(m: dict) -> str:
    names = {"monomvsnet": "MonoMVSNet", "baseline_median_plane": "median-depth planes (baseline)"}
    rows = [
        [names.get(k, k), r.get("acc"), r.get("comp"), r.get("overall"), r.get("points")]
        for k, r in m.get("point_cloud_mm", {}).items()
    ]
    return page.section(
        "demo: the cloud against the baseline (DTU protocol)",
        page.paragraph(f"weights: {m.get('weights', '?')}"),
        page.table(["cloud", "acc (mm)", "comp (mm)", "overall (mm)", "points"], rows),
    )


def write_report(
    run: RunInputs, dest: Path, overwrite: bool = False, unit: str = "mm", error_max: float | None = None
) -> Path:
    """Draw every view's row and write the report folder ``dest`` (module docstring); return its
    ``index.html``.

    Args:
        run: the inputs (:func:`~monomvsnet.report.inputs.find_run`).
        dest: the report folder.
        overwrite: replace an existing report folder (one with the marker).
        unit: the depth unit, for the labels.
        error_max: half-range of the error colour scale (default: per scan, :func:`scan_error_range`).
    """
    dest = Path(dest)
    check_destination(dest, overwrite)
    dest.parent.mkdir(parents=True, exist_ok=True)
    staging = staging_dir_for(dest)
    remove_dir(staging)  # the remains of a killed report run (the name is only ever ours)
    staging.mkdir()
    try:
        body, summary = _build(run, staging, unit, error_max)
        html_text = page.page(f"MonoMVSNet results: {run.source.name}", body)
        atomic_write_text(staging / "index.html", html_text)
        atomic_write_json(staging / "report.json", summary)
        mark_folder(staging, "report")
        replace_dir(staging, dest)
        # A report inside a project's output folder becomes part of it: a later overwrite may replace it.
        if read_marker(dest.parent) is not None:
            files = {f"{dest.name}/{rel}": "report" for rel in files_under(dest)}
            earlier = [rel for rel in read_marker(dest.parent)["files"] if rel.startswith(f"{dest.name}/")]
            record_files(dest.parent, "report", files, forget=earlier)
    except BaseException:
        remove_dir(staging)
        raise
    return dest / "index.html"


def _build(run: RunInputs, staging: Path, unit: str, error_max: float | None) -> tuple[list[str], dict]:
    body: list[str] = []
    if run.demo_metrics is not None:
        body.append(_demo_section(run.demo_metrics))
    summary: dict = {"source": str(run.source), "scans": {}}
    scan_rows = []
    for scan in run.scans:
        views = [load_view(scan, v) for v in scan.views]
        depth_range = scan_depth_range(scan)
        err = error_max if error_max is not None else scan_error_range(views)
        (staging / scan.name).mkdir()
        rows_html, table_rows, per_view = [], [], {}
        for data in views:
            row = draw_row(data, depth_range, err, unit, title=f"{scan.name} / view {data.view}")
            png = row.png()
            atomic_write_bytes(staging / scan.name / f"{data.view:08d}.png", png)
            rows_html.append(page.png_tag(png, f"{scan.name} view {data.view}"))
            table_rows.append(page.metrics_row(str(data.view), data.metrics, data.fusion))
            per_view[data.view] = {"metrics": data.metrics, "fusion": data.fusion}
        with_gt = [v.metrics for v in views if v.metrics is not None]
        mean = mean_metrics(with_gt) if with_gt else None
        fusion = scan.fusion.record if scan.fusion is not None else None
        fused = None
        if fusion is not None:
            shown = [v.fusion for v in views if v.fusion is not None]
            fused = {"kept": sum(f["kept"] for f in shown), "valid": sum(f["valid"] for f in shown)}
        table_rows.append(page.metrics_row("mean" if fused is None else "mean / total", mean, fused))
        scan_rows.append(page.metrics_row(scan.name, mean, fused))
        parts = [
            page.paragraph(
                f"{len(views)} views; depth colour range {depth_range[0]:.4g}-{depth_range[1]:.4g} {unit} "
                f"(the scan's searched range, one for all views); error range +-{err:.3g} {unit}"
            )
        ]
        if fusion is not None:
            parts.append(
                page.paragraph(
                    f"fusion ({scan.fusion.path.name}): {fusion['num_points']} points in "
                    f"{fusion.get('ply') or 'no PLY (no point survived)'}"
                )
            )
        parts.append(page.table(page.metrics_header(unit, fusion is not None), table_rows))
        body.append(page.section(f"scan {scan.name}", *parts, *rows_html))
        summary["scans"][scan.name] = {
            "depth_range": list(depth_range),
            "error_range": err,
            "mean": {k: finite_or_none(v) for k, v in mean.items()} if mean else None,
            "fusion": {"record": str(scan.fusion.path), "num_points": fusion["num_points"]}
            if fusion
            else None,
            "views": {
                str(v): {
                    "metrics": {k: finite_or_none(x) for k, x in d["metrics"].items()}
                    if d["metrics"]
                    else None,
                    "fusion": d["fusion"],
                }
                for v, d in per_view.items()
            },
        }
    with_fusion = any(s.fusion is not None for s in run.scans)
    if len(run.scans) > 1:
        overview = page.table(page.metrics_header(unit, with_fusion), scan_rows)
        body.insert(1 if run.demo_metrics is not None else 0, page.section("scans", overview))
    body.append(page.section("configuration", *_config_sections(run)))
    return body, summary


def main(argv: list[str] | None = None) -> int:
    """``python -m monomvsnet.report`` / ``monomvsnet-report``: the exit status (2 with ``error: ...``)."""
    return run_cli(_main, argv, prog="monomvsnet-report")


def _main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(
        prog="monomvsnet-report",
        description="Panels (image, depth, confidence, fusion mask, GT, error) and an HTML report page of a "
        "test.py output folder or the demo's folder.",
    )
    parser.add_argument("out_dir", type=Path, help="test.py's output folder, or the demo's --out folder")
    parser.add_argument("--views", type=int, nargs="+", help="view ids to show (default: all)")
    parser.add_argument("--scans", nargs="+", help="scan folders to show (default: all)")
    parser.add_argument("--gt", help="GT depth folder, {scan} = the scan's name (the demo's: its scene)")
    parser.add_argument("--gt-name", default="{vid:08d}.pfm", help="GT file name of view vid")
    parser.add_argument("--fusion", nargs="+", help="fusion records {stem}.fusion.json (default: found)")
    parser.add_argument("--out", type=Path, help="report folder (default: OUT_DIR/report)")
    parser.add_argument("--overwrite", action="store_true", help="replace an earlier report folder")
    parser.add_argument("--unit", default="mm", help="the depth unit (default mm: DTU, the synthetic scene)")
    parser.add_argument("--error-max", type=float, help="half-range of the error scale (default: per scan)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    run = find_run(args.out_dir, args.views, args.scans, args.gt, args.gt_name, args.fusion)
    dest = args.out if args.out is not None else default_report_dir(run)
    index = write_report(run, dest, args.overwrite, args.unit, args.error_max)
    sys.stdout.write(f"report: {index}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
