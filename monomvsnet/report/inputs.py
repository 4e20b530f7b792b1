"""What a report shows, found and read: the scans and views of a test.py output folder (or of the demo's
folder), their ground truth and the fusion records (:func:`find_run`, :func:`load_view`).

A *test.py output folder* holds scan folders (:func:`monomvsnet.data.outputs.is_scan_dir`) and, once
the run has completed, ``config.yaml``. The *demo's folder* (``python -m monomvsnet.demo --out DIR``)
holds ``metrics.json``, the test.py output folder ``depth/``, the rendered scene (its GT depth in
``scene/generic/depths``) and the fusion records next to ``points.ply``. A fusion record
(:func:`monomvsnet.fusion.scan.fusion_record_paths`) belongs to the scan folder it names as its
``input``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..data.io import check_depth_values, read_pfm
from ..data.outputs import ScanOutputs, ViewOutput, is_scan_dir, read_view
from ..eval.depth import depth_metrics
from ..utils.errors import UserError

PathLike = str | os.PathLike

RECORD_SUFFIX = ".fusion.json"
MASKS_SUFFIX = ".kept.npz"
DEMO_METRICS = "metrics.json"


class ReportError(UserError, ValueError):
    """An input of the report that is missing or not what it should be; the message names it."""


@dataclass
class FusionRecord:
    """One fusion run of a scan, read back (:func:`load_fusion_record`).

    Attributes:
        path: its ``.fusion.json``.
        record: the JSON (scan, input, ply, num_points, rule, config, views).
        masks: per view, the [H, W] bool mask of the pixels fusion kept.
    """

    path: Path
    record: dict
    masks: dict[int, np.ndarray]

    def view_stats(self, view: int) -> dict | None:
        """The record's counts of ``view`` (pixels, valid, photo, kept), None if fusion skipped it."""
        return next((v for v in self.record["views"] if v["view"] == view), None)


@dataclass
class ScanInputs:
    """One scan of the report.

    Attributes:
        name: the scan folder's name.
        outputs: its files.
        views: the views to show.
        gt_dir: folder of its GT depth maps (``gt_name`` per view), None without GT.
        gt_name: GT file name template of view ``vid``.
        fusion: the fusion record of this scan folder, None when fusion has not run.
    """

    name: str
    outputs: ScanOutputs
    views: list[int]
    gt_dir: Path | None = None
    gt_name: str = "{vid:08d}.pfm"
    fusion: FusionRecord | None = None


@dataclass
class RunInputs:
    """Everything a report shows.

    Attributes:
        source: the folder the user gave.
        output_dir: the test.py output folder (``source``, or ``source/depth`` for the demo).
        scans: the scans, sorted by name.
        config_text: test.py's ``config.yaml``, None when the folder has none.
        demo_metrics: the demo's ``metrics.json`` (its comparison with the baseline), None otherwise.
        is_project_output: whether ``source`` was written by test.py or the demo (its report may go inside).
    """

    source: Path
    output_dir: Path
    scans: list[ScanInputs] = field(default_factory=list)
    config_text: str | None = None
    demo_metrics: dict | None = None
    is_project_output: bool = False


def is_demo_dir(path: Path) -> bool:
    """Whether ``path`` is the demo's output folder (its ``metrics.json`` and ``depth/``)."""
    return (path / DEMO_METRICS).is_file() and (path / "depth").is_dir()


def load_fusion_record(path: PathLike) -> FusionRecord:
    """Read a ``{stem}.fusion.json`` and its ``{stem}.kept.npz``.

    Raises:
        ReportError: not a fusion record, or its masks file missing or not matching it.
    """
    path = Path(path)
    if not path.name.endswith(RECORD_SUFFIX):
        raise ReportError(f"{path}: a fusion record is named {{stem}}{RECORD_SUFFIX} (fusion writes it)")
    try:
        record = json.loads(path.read_text())
        if not isinstance(record, dict) or not {"scan", "input", "views"} <= set(record):
            raise ValueError("no scan, input or views key")
    except (OSError, ValueError) as exc:
        raise ReportError(f"{path}: not a fusion record ({exc})") from exc
    masks_path = path.with_name(path.name[: -len(RECORD_SUFFIX)] + MASKS_SUFFIX)
    try:
        with np.load(masks_path) as npz:
            H, W = (int(x) for x in npz["shape"])
            masks = {
                v["view"]: np.unpackbits(npz[f"v{v['view']:08d}"], count=H * W).reshape(H, W).astype(bool)
                for v in record["views"]
            }
    except (OSError, KeyError, ValueError) as exc:
        raise ReportError(
            f"{masks_path}: the kept-pixel masks of {path} are missing or broken ({exc})"
        ) from exc
    for v in record["views"]:
        if int(masks[v["view"]].sum()) != v["kept"]:
            raise ReportError(f"{masks_path}: view {v['view']}'s mask does not match its count in {path}")
    return FusionRecord(path, record, masks)


def find_fusion_records(folders: list[Path]) -> list[Path]:
    """The fusion records directly in ``folders`` (sorted, each once)."""
    found = {p.resolve() for f in folders if f.is_dir() for p in f.glob(f"*{RECORD_SUFFIX}")}
    return sorted(found)


def _record_for(scan_dir: Path, records: list[FusionRecord]) -> FusionRecord | None:
    """The record whose input is ``scan_dir``; the newest if several fusions read it."""
    mine = [r for r in records if Path(r.record["input"]) == scan_dir.resolve()]
    return max(mine, key=lambda r: r.path.stat().st_mtime) if mine else None


def find_run(
    source: PathLike,
    views: list[int] | None = None,
    scans: list[str] | None = None,
    gt: str | None = None,
    gt_name: str = "{vid:08d}.pfm",
    fusion: list[PathLike] | None = None,
) -> RunInputs:
    """The scans and views of a test.py output folder or of the demo's folder, checked.

    Args:
        source: the folder.
        views: the views to show (default: every view with a depth map); each must exist in every scan.
        scans: the scans to show (default: all).
        gt: GT depth folder, ``{scan}`` filled with the scan's name (default: none; the demo's scene).
        gt_name: GT file name of view ``vid`` in that folder.
        fusion: fusion records to use (default: the ``*.fusion.json`` in ``source`` and the output folder).

    Raises:
        ReportError: ``source`` is no such folder, a scan or view that is not there, a GT file missing.
    """
    source = Path(source)
    if not source.is_dir():
        raise ReportError(f"{source}: no such folder (give a test.py output folder or the demo's --out)")
    demo = is_demo_dir(source)
    output_dir = source / "depth" if demo else source
    names = sorted(p.name for p in output_dir.iterdir() if is_scan_dir(p))
    if not names:
        raise ReportError(
            f"{source}: not a test.py output folder (no scan folder with a depth_est/ folder in it)"
        )
    run = RunInputs(source, output_dir, is_project_output=demo or (source / "config.yaml").is_file())
    if (output_dir / "config.yaml").is_file():
        run.config_text = (output_dir / "config.yaml").read_text()
    if demo:
        try:
            run.demo_metrics = json.loads((source / DEMO_METRICS).read_text())
        except ValueError as exc:
            raise ReportError(f"{source / DEMO_METRICS}: not JSON ({exc})") from exc
        if gt is None and (source / "scene" / "generic" / "depths").is_dir():
            gt = str(source / "scene" / "generic" / "depths")
    for name in scans or []:
        if name not in names:
            raise ReportError(f"scan {name!r} not in {output_dir} (scans: {', '.join(names)})")
    record_paths = [Path(p) for p in fusion] if fusion else find_fusion_records([source, output_dir])
    records = [load_fusion_record(p) for p in record_paths]
    for name in scans or names:
        outputs = ScanOutputs(output_dir / name)
        available = outputs.view_ids()
        chosen = list(views) if views else available
        missing = [v for v in chosen if v not in available]
        if missing:
            raise ReportError(
                f"view {missing[0]} not in {outputs.depth_dir} (its views: {_ranges(available) or 'none'})"
            )
        gt_dir = Path(gt.format(scan=name)) if gt else None
        if gt_dir is not None:
            for v in chosen:
                path = gt_dir / gt_name.format(vid=v)
                if not path.is_file():
                    raise ReportError(f"GT depth of scan {name} view {v} not found: {path}")
        record = _record_for(outputs.root, records)
        if fusion and record is None and len(records) == 1 and len(names) == 1:
            record = records[0]  # given explicitly: the folder may have moved since fusion ran
        run.scans.append(ScanInputs(name, outputs, chosen, gt_dir, gt_name, record))
    return run


def _ranges(ids: list[int]) -> str:
    """``[0, 1, 2, 5]`` -> ``"0-2, 5"``."""
    parts, start = [], None
    for i, v in enumerate(ids):
        if start is None:
            start = v
        if i + 1 == len(ids) or ids[i + 1] != v + 1:
            parts.append(f"{start}" if start == v else f"{start}-{v}")
            start = None
    return ", ".join(parts)


@dataclass(eq=False)
class ViewData:
    """One view's maps for its panel row.

    Attributes:
        view: its id.
        outputs: depth [H, W] (0 = none), confidence, image [H, W, 3] uint8 and camera.
        gt: [H, W] GT depth (0 = unknown), None without GT.
        kept: [H, W] bool, the pixels fusion kept, None when fusion has not run.
        metrics: :func:`monomvsnet.eval.depth.depth_metrics` against the GT, None without GT.
        fusion: the fusion record's counts of the view, None when fusion has not run.
    """

    view: int
    outputs: ViewOutput
    gt: np.ndarray | None = None
    kept: np.ndarray | None = None
    metrics: dict | None = None
    fusion: dict | None = None


def load_view(scan: ScanInputs, view: int) -> ViewData:
    """Read one view of ``scan`` with its GT and fusion mask (checked against the depth map's size).

    Raises:
        ReportError: a GT or mask of another size than the depth map.
        MVSFormatError: a malformed file (named).
    """
    out = read_view(scan.outputs, view)
    data = ViewData(view, out)
    if scan.gt_dir is not None:
        path = scan.gt_dir / scan.gt_name.format(vid=view)
        gt = read_pfm(path)
        check_depth_values(gt, path, "depth")
        if gt.shape != out.depth.shape:
            raise ReportError(f"GT depth {path} is {gt.shape}, the prediction {out.depth.shape}")
        data.gt, data.metrics = gt, depth_metrics(out.depth, gt)
    if scan.fusion is not None and view in scan.fusion.masks:
        kept = scan.fusion.masks[view]
        if kept.shape != out.depth.shape:
            raise ReportError(
                f"{scan.fusion.path}: view {view}'s mask is {kept.shape}, its depth map {out.depth.shape} "
                "(fuse again)"
            )
        data.kept, data.fusion = kept, scan.fusion.view_stats(view)
    return data


def scan_depth_range(scan: ScanInputs) -> tuple[float, float]:
    """The scan's depth range: from the nearest to the farthest depth its views' cameras searched (the
    same for every view, so that the depth colours compare across views).

    Raises:
        ReportError: a camera file without a depth range.
    """
    from ..data.outputs import read_cam

    lo, hi = [], []
    for v in scan.views:
        cam = read_cam(scan.outputs, v)
        if cam.depth_min is None or cam.depth_max is None:
            raise ReportError(f"{scan.outputs.cam(v)}: no depth range line (d_min interval num d_max)")
        lo.append(cam.depth_min)
        hi.append(cam.depth_max)
    return float(min(lo)), float(max(hi))
