"""Fusion of whole scans: read a scan's depth maps once, fuse every reference view, write the PLY
(:func:`fuse_scan`, :func:`run_fusion`).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path, PurePath, PurePosixPath

import numpy as np
import torch
from tqdm import tqdm

from ..config.io import check_required
from ..data.io import imwrite_atomic
from ..data.outputs import (
    ScanOutputs,
    is_scan_dir,
    read_cam,
    read_confidence,
    read_depth,
    read_view_image,
)
from ..data.pairs import read_pair_file
from ..geometry import backproject, projection_matrix
from ..utils.atomic import (
    atomic_write_json,
    ensure_writable_dir,
    is_temporary,
    remove_stale_temporaries,
)
from ..utils.run_dir import check_owned_file, owner_of, record_files
from .config import FusionConfig, FusionError, rule_for_scan
from .kernel import fuse_view
from .stream import DepthCache, KeptMaskArchive, PlyStream

logger = logging.getLogger(__name__)

MASKS = ("photo", "geo", "final")  # the per-view masks of save_masks=true, under {scan}/mask/


@dataclass
class ScanResult:
    """What fusing one scan produced."""

    scan: str
    num_points: int
    ply: Path | None  # None when no point survived
    seconds: float
    num_views: int
    # No point survived and an earlier run's PLY of this scan exists: it is deleted once the run has
    # succeeded (it must not pass for this run's result); this names it.
    stale_ply: Path | None = None


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def find_scans(input_dir: Path) -> list[str]:
    """Sorted names of the scan folders of ``input_dir`` (:func:`monomvsnet.data.outputs.is_scan_dir`)."""
    if not input_dir.is_dir():
        raise FusionError(f"input folder not found: {input_dir}")
    scans = sorted(p.name for p in input_dir.iterdir() if is_scan_dir(p))
    if not scans:
        raise FusionError(f"no scan folder with a depth_est/ folder under {input_dir}")
    return scans


def check_writable(folder: Path) -> None:
    """Create ``folder`` if needed and prove that a file can be written there."""
    try:
        ensure_writable_dir(folder)
    except OSError as exc:
        raise FusionError(f"output folder {folder} is not writable: {exc}") from exc


def ply_name_for(template: str, scan: str) -> str:
    """The PLY file of ``scan`` under the output folder: ``template`` filled, as a relative POSIX path.

    Raises:
        FusionError: a template that cannot be filled, that does not end in ``.ply``, or whose result
            leaves the output folder (an absolute path, ``..``).
    """
    digits = re.findall(r"\d+", scan)
    try:
        name = template.format(scan=scan, scan_number=int("".join(digits)) if digits else None)
    except (TypeError, ValueError, KeyError, IndexError, AttributeError) as exc:
        raise FusionError(
            f"scan {scan}: ply_name {template!r} cannot be filled (scan_number needs digits in the scan "
            f"name; use e.g. ply_name='{{scan}}.ply'): {exc}"
        ) from exc
    rel = PurePosixPath(os.path.normpath(name.replace("\\", "/")))
    if rel.is_absolute() or not rel.parts or rel.parts[0] == ".." or rel.suffix.lower() != ".ply":
        raise FusionError(
            f"scan {scan}: ply_name {template!r} gives {name!r}: it must be a .ply file inside the output "
            "folder (no absolute path, no '..')"
        )
    return rel.as_posix()


def plan_outputs(cfg: FusionConfig, scans: list[str]) -> dict[str, str]:
    """The PLY of each scan (relative to the output folder), checked before anything is written: one PLY
    per scan (names compared case-insensitively, for file systems that fold case), and an existing PLY
    is replaced only if an earlier fusion of the same scan made it (:mod:`monomvsnet.utils.run_dir`).

    Raises:
        FusionError: two scans that map to one PLY, or a PLY in the way that this fusion did not make.
    """
    out_dir = Path(cfg.output or cfg.input)
    plys: dict[str, str] = {}
    taken: dict[str, str] = {}
    for scan in scans:
        rel = ply_name_for(cfg.ply_name, scan)
        other = taken.setdefault(rel.casefold(), scan)
        if other != scan:
            raise FusionError(
                f"scans {other} and {scan} would both be fused into {out_dir / rel} "
                f"(ply_name={cfg.ply_name!r}): choose a ply_name that tells them apart, e.g. "
                "ply_name='{scan}.ply'"
            )
        for made in (rel, *record_names(rel)):
            check_owned_file(out_dir, made, f"fusion:{scan}", f"scan {scan}", FusionError)
        masks = out_dir / scan / "mask"
        if cfg.save_masks and masks.is_dir():
            for path in sorted(p for p in masks.iterdir() if not is_temporary(p.name)):
                rel_mask = path.relative_to(out_dir).as_posix()
                check_owned_file(out_dir, rel_mask, f"fusion:{scan}", f"scan {scan}", FusionError)
        plys[scan] = rel
    return plys


def _check_inputs(scan: str, pair_path: Path, pairs: list, scan_dir: ScanOutputs) -> None:
    """Fail before any work if a file that the pair list needs is missing (name the first one)."""
    refs = [r for r, _ in pairs]
    needed = {
        (v, kind, f"reference view {v}") for v in refs for kind in ("depth", "confidence", "cam", "image")
    }
    for ref, srcs in pairs:
        needed |= {(s, kind, f"source of reference view {ref}") for s in srcs for kind in ("depth", "cam")}
    missing = sorted((v, kind, why) for v, kind, why in needed if not scan_dir.path(kind, v).is_file())
    if missing:
        v, kind, why = missing[0]
        raise FusionError(
            f"scan {scan}: {kind} of view {v} ({why} in {pair_path}) not found: "
            f"{scan_dir.path(kind, v)}"
            + (f" (and {len(missing) - 1} more missing files)" if len(missing) > 1 else "")
        )


def fusion_record_paths(ply_path: PurePath) -> tuple[PurePath, PurePath]:
    """The fusion record of a PLY ``{stem}.ply``: ``{stem}.fusion.json`` (the scan folder, the rule and
    the resolved config, per view the pixels with depth, those passing the photometric test and those
    kept) and ``{stem}.kept.npz`` (per view ``v{id:08d}``, the kept-pixel mask, bit-packed row-major,
    with ``shape``)."""
    return ply_path.with_name(ply_path.stem + ".fusion.json"), ply_path.with_name(ply_path.stem + ".kept.npz")


def record_names(ply_rel: str) -> tuple[str, str]:
    """The fusion record's two files of the PLY ``ply_rel`` (relative POSIX paths, as in the marker)."""
    json_path, masks_path = fusion_record_paths(PurePosixPath(ply_rel))
    return json_path.as_posix(), masks_path.as_posix()


def _write_record_json(json_path: Path, masks_path: Path, record: dict) -> None:
    """The fusion record's JSON (:func:`fusion_record_paths`), written after its masks, which it points at."""
    try:
        atomic_write_json(json_path, record)
    except (OSError, ValueError) as exc:
        raise FusionError(f"could not write {json_path} / {masks_path}: {exc}") from exc


def _write_mask(path: Path, mask: np.ndarray) -> None:
    try:
        imwrite_atomic(path, mask.astype(np.uint8) * 255)
    except (OSError, ValueError) as exc:
        raise FusionError(f"could not write {path}: {exc}") from exc


def fuse_scan(cfg: FusionConfig, scan: str, device: torch.device | None = None) -> ScanResult:
    """Fuse one scan of ``cfg.input`` into ``{output}/{ply_name}`` (see the module docstring).

    The PLY is replaced atomically. If no point survives, an earlier PLY of the scan is deleted (with a
    warning naming it) after the fusion has succeeded; a failure leaves it as it was.

    It leaves the process-wide settings to the caller: on CPU a process that fuses many views may want
    to call :func:`monomvsnet.utils.malloc.keep_freed_memory` once (``fusion.py`` does), which keeps the large
    per-view temporaries for reuse, and to start with ``OMP_WAIT_POLICY=PASSIVE`` (see
    :mod:`monomvsnet.fusion.cli`).
    """
    if not (Path(cfg.input) / scan).is_dir():
        raise FusionError(f"scan folder not found: {Path(cfg.input) / scan}")
    result = _fuse_scan(cfg, scan, plan_outputs(cfg, [scan])[scan], device)
    remove_stale_plys(cfg, [result])
    return result


def remove_stale_plys(cfg: FusionConfig, results: list[ScanResult]) -> None:
    """Delete the earlier runs' PLYs of the scans where this run found no point (warning per file); each
    was checked to be an earlier fusion's PLY of the same scan (:func:`plan_outputs`)."""
    out_dir = Path(cfg.output or cfg.input)
    for r in results:
        if r.stale_ply is not None and r.stale_ply.is_file():
            rel = r.stale_ply.relative_to(out_dir).as_posix()
            if owner_of(out_dir, rel) != f"fusion:{r.scan}":
                continue  # changed hands since the start: not ours to delete
            r.stale_ply.unlink()
            record_files(out_dir, "fusion", {}, forget=[rel])
            logger.warning(
                "scan %s: removed %s, the PLY of an earlier run (this run fused no point, so it must not "
                "pass for this run's result)",
                r.scan,
                r.stale_ply,
            )


def _fuse_scan(cfg: FusionConfig, scan: str, ply_rel: str, device: torch.device | None = None) -> ScanResult:
    """Fuse one scan into ``output/ply_rel``; an earlier PLY that this run cannot replace is reported, not
    deleted."""
    start = time.perf_counter()
    device = device or resolve_device(cfg.device)
    scan_dir = ScanOutputs(Path(cfg.input) / scan)
    out_dir = Path(cfg.output or cfg.input)
    pair_path = (Path(cfg.pair_dir) if cfg.pair_dir else Path(cfg.input)) / scan / cfg.pair_name
    if not pair_path.is_file():
        raise FusionError(f"scan {scan}: pair file not found: {pair_path}")
    pairs = read_pair_file(pair_path)
    _check_inputs(scan, pair_path, pairs, scan_dir)
    rule = rule_for_scan(cfg, scan)
    ply_path = out_dir / ply_rel
    check_writable(ply_path.parent)
    # This scan's outputs only: a fusion of another scan may be writing into the same folder now.
    record_json, record_masks = fusion_record_paths(ply_path)
    remove_stale_temporaries(ply_path.parent, targets=[ply_path.name, record_json.name, record_masks.name])
    if cfg.save_masks:
        check_writable(out_dir / scan / "mask")
        remove_stale_temporaries(out_dir / scan / "mask")

    # Recorded before they are written, so that the rerun after a kill may replace what the kill left.
    made = {rel: f"fusion:{scan}" for rel in (ply_rel, *record_names(ply_rel))}
    if cfg.save_masks:
        made |= {f"{scan}/mask/{ref:08d}_{n}.png": f"fusion:{scan}" for ref, _ in pairs for n in MASKS}
    record_files(out_dir, "fusion", made)

    # Cameras are small: all are read here. Depth maps are read when a reference needs them and held
    # cfg.cached_depths at a time (DepthCache); confidences and images are read per reference.
    views = sorted({v for r, s in pairs for v in (r, *s)})
    row = {v: k for k, v in enumerate(views)}
    cams = [read_cam(scan_dir, v) for v in views]
    K = torch.tensor(np.stack([c.intrinsic for c in cams]), dtype=torch.float64)
    E = torch.tensor(np.stack([c.extrinsic for c in cams]), dtype=torch.float64)
    P = projection_matrix(K, E)
    shape: list[tuple] = []  # the first depth map's shape, which every other must have

    def load(view: int) -> torch.Tensor:
        depth = read_depth(scan_dir, view)
        shape[:] = shape or [depth.shape]
        if depth.shape != shape[0] or depth.ndim != 2:
            raise FusionError(
                f"scan {scan}: depth maps must be single-channel and of one size: {scan_dir.depth(view)} is "
                f"{depth.shape}, the first one read {shape[0]}"
            )
        return torch.from_numpy(depth)

    capacity = cfg.cached_depths or len(views)
    depths = DepthCache(load, [(ref, *srcs) for ref, srcs in pairs], capacity)
    points, view_stats = 0, []
    kept = KeptMaskArchive(record_masks)
    cloud = PlyStream(ply_path)
    try:
        # The record's masks are renamed into place after the PLY (the record after the cloud it
        # describes), the JSON last; a failure leaves neither new.
        with kept.writing(), tqdm(pairs, desc=f"fusion {scan}", unit="view") as bar:
            # "with": the bar is closed before an error propagates, so the error line is the last one.
            for step, (ref, srcs) in enumerate(bar):
                ref_depth, *src_depths = depths.step(step)
                H, W = ref_depth.shape
                conf = read_confidence(scan_dir, ref)
                image = read_view_image(scan_dir, ref)
                if conf.shape != (H, W) or image.shape[:2] != (H, W):
                    raise FusionError(
                        f"scan {scan} view {ref}: confidence {conf.shape} / image {image.shape[:2]} do not "
                        f"match the depth size {(H, W)} ({scan_dir.confidence(ref)}, {scan_dir.image(ref)})"
                    )
                r = row[ref]
                idx = torch.tensor([row[s] for s in srcs], dtype=torch.long)
                with torch.no_grad():
                    out = fuse_view(
                        ref_depth.to(device),
                        torch.from_numpy(conf).to(device),
                        P[r].to(device),
                        src_depths,
                        P[idx],
                        rule,
                        cfg.source_chunk,
                        all_pixels=cfg.save_masks,
                    )
                    final = out["final"]
                    pts = backproject(out["depth"][None], K[r : r + 1].to(device), E[r : r + 1].to(device))[0]
                    xyz = pts[final].float().cpu().numpy()
                del pts
                final_np = final.cpu().numpy()
                cloud.append(xyz, image[final_np])
                points += len(xyz)
                kept.add(ref, final_np)
                view_stats.append(
                    {
                        "view": int(ref),
                        "pixels": int(H * W),
                        "valid": int((ref_depth > 0).sum()),
                        "photo": int(out["photo"].sum()),
                        "kept": int(final_np.sum()),
                    }
                )
                if cfg.save_masks:
                    for name in MASKS:
                        mask_path = out_dir / scan / "mask" / f"{ref:08d}_{name}.png"
                        _write_mask(mask_path, out[name].cpu().numpy())
                del out, final, ref_depth, src_depths
            depths.clear()
            if points:
                cloud.commit()
    finally:
        cloud.close()

    seconds = time.perf_counter() - start
    record = {
        "scan": scan,
        "input": str(scan_dir.root.resolve()),
        "pair": str(pair_path.resolve()),
        "ply": ply_path.name if points else None,
        "num_points": int(points),
        "rule": dataclasses.asdict(rule),
        "config": dataclasses.asdict(cfg),
        "views": view_stats,
    }
    _write_record_json(record_json, record_masks, record)
    if points == 0:
        stale = ply_path if ply_path.is_file() else None
        logger.warning(
            "scan %s: no point survived fusion (method %s, %d views); no PLY written%s",
            scan,
            cfg.method,
            len(pairs),
            f" (the earlier {ply_path} is removed when the run has succeeded)" if stale else "",
        )
        return ScanResult(scan, 0, None, seconds, len(pairs), stale_ply=stale)
    logger.info("scan %s: %d points -> %s (%.1f s)", scan, points, ply_path, seconds)
    return ScanResult(scan, points, ply_path, seconds, len(pairs))


def run_fusion(cfg: FusionConfig) -> list[ScanResult]:
    """Fuse every scan of ``cfg.scans`` (default: all scan folders of ``cfg.input``).

    Earlier PLYs of scans without surviving points are deleted only after every scan has succeeded.

    Process-wide settings are the caller's, as for :func:`fuse_scan`.
    """
    check_required(cfg)
    scans = list(cfg.scans) or find_scans(Path(cfg.input))
    for scan in scans:
        if not (Path(cfg.input) / scan).is_dir():
            raise FusionError(f"scan folder not found: {Path(cfg.input) / scan}")
    check_writable(Path(cfg.output or cfg.input))
    plys = plan_outputs(cfg, scans)
    device = resolve_device(cfg.device)
    results = [_fuse_scan(cfg, scan, plys[scan], device) for scan in scans]
    remove_stale_plys(cfg, results)
    return results
