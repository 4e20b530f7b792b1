"""Running inference: the network or ONNX Runtime session that ``runtime`` names, the staging folder
that replaces ``output_dir`` once every view is written, the loop over the test set's views (split over
the ranks under ``torchrun``) and ``timing.json`` (behaviour: :mod:`monomvsnet.inference`).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Subset
from tqdm import tqdm

from ..config.io import MISSING, ConfigError
from ..config.io import save_yaml as save_config_yaml
from ..data.common import MVSDataset
from ..data.outputs import ScanOutputs, write_view
from ..data.pairs import write_pair_file
from ..models.checkpoint import build_model
from ..models.monomvsnet import MonoMVSNet
from ..models.stage import final_confidence
from ..utils.atomic import (
    aside_dir_for,
    atomic_copy,
    atomic_write_json,
    ensure_writable_dir,
    recover_interrupted_swap,
    remove_dir,
    replace_dir,
    staging_dir_for,
)
from ..utils.distributed import DistInfo, init_distributed
from ..utils.malloc import peak_memory_gb
from ..utils.run_dir import check_output_folder, claim_staging, mark_folder, release_lock
from .config import PAIR_FILES, InferenceConfig, build_test_dataset, confidence_mode, model_keys

logger = logging.getLogger(__name__)

AUTOCAST_DTYPES = {"none": None, "bf16": torch.bfloat16, "fp16": torch.float16}


# ------------------------------------------------------------------------------------------ model


def build_runner(cfg: InferenceConfig, explicit_model_keys: set[str] | None = None):
    """What ``cfg.runtime`` runs: the PyTorch network (:func:`monomvsnet.models.checkpoint.build_model`, in
    eval mode) or an ONNX Runtime session of ``cfg.onnx_model``
    (:class:`monomvsnet.export.runtime.OnnxNetwork`, the same call and output keys)."""
    if cfg.runtime == "onnxruntime":
        if cfg.compute.device == "cuda":
            raise ConfigError(
                "runtime=onnxruntime runs on the CPU (ONNX Runtime's CPU provider): set compute.device=cpu",
                "compute.device",
            )
        from ..export.runtime import OnnxNetwork

        return OnnxNetwork(cfg.onnx_model, threads=cfg.compute.threads)
    keys = model_keys(cfg, explicit_model_keys)
    model = build_model(cfg.model, cfg.weights, seed=cfg.seed, model_keys=keys, need_checkpoint=True)
    return model.set_runtime(cfg.compute).eval()


# ------------------------------------------------------------------------------------------ data


def scan_order(dataset: MVSDataset) -> list[str]:
    """Scans in the order of the dataset's samples."""
    return list(dict.fromkeys(meta[0] for meta in dataset.metas))


# ------------------------------------------------------------------------------------------ outputs


def output_target(path: str | os.PathLike) -> Path:
    """The folder a run replaces: ``output_dir``, or the folder it links to if it is a symbolic link."""
    path = Path(path)
    return path.resolve() if path.is_symlink() else path


def run_inputs(cfg: InferenceConfig) -> dict[str, str | None]:
    """The files and folders the run reads (dataset roots, weights, the ONNX model), by config key: an
    output_dir may be none of them, nor contain or lie inside one."""
    roots = cfg.dataset.fields.get("root")
    roots = roots if isinstance(roots, (list, tuple)) else [roots]
    inputs: dict[str, str | None] = {
        f"dataset.root[{i}]" if len(roots) > 1 else "dataset.root": r for i, r in enumerate(roots)
    }
    if cfg.runtime == "onnxruntime":
        inputs["onnx_model"] = cfg.onnx_model
    else:
        inputs.update({f"weights.{k}": getattr(cfg.weights, k) for k in ("checkpoint", "mono", "edge")})
    return {k: v for k, v in inputs.items() if isinstance(v, (str, os.PathLike)) and v != MISSING}


def check_earlier_run(path: Path, overwrite: bool, inputs: dict[str, str | None] | None = None) -> bool:
    """Refuse an ``output_dir`` that holds an earlier run unless ``overwrite``, and with it every folder
    that :func:`monomvsnet.utils.run_dir.check_output_folder` refuses (not made by test.py, holding files
    test.py did not make, overlapping an input, the working or home directory).

    Reads only, so that every rank can check before any of them writes. An earlier run that an
    interrupted swap moved aside (:func:`monomvsnet.utils.atomic.recover_interrupted_swap`) counts too.

    Returns:
        whether an earlier run will be replaced.
    """
    target = output_target(path)
    aside = aside_dir_for(target)
    return check_output_folder(
        path,
        "inference",
        replace=overwrite,
        option="output_dir",
        hint="set overwrite=true to replace it (as a whole, once the new run has succeeded)",
        inputs=inputs,
        error=ConfigError,
        look_in=target if target.exists() or not aside.exists() else aside,
    )


def check_output_dir(path: Path) -> tuple[Path, int]:
    """Create the run's staging folder next to ``path``, lock it for this run and prove it writable, before
    any data or weights are read (rank 0 only). A staging folder of a killed run is deleted first, one
    that another running test.py holds is refused, and an earlier result that a killed swap left moved
    aside is put back.

    Returns:
        the staging folder (:func:`monomvsnet.utils.atomic.staging_dir_for`) and its lock's descriptor
        (:func:`monomvsnet.utils.run_dir.claim_staging`).
    """
    target = output_target(path)
    staging = staging_dir_for(target)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        recover_interrupted_swap(target)
        staging, lock = claim_staging(target, "output_dir", ConfigError)
    except OSError as exc:
        raise ConfigError(
            f"output_dir={path}: not a writable folder ({exc.strerror or exc}; the run is written to "
            f"{staging} next to it and moved into place when it has succeeded)"
        ) from None
    try:
        ensure_writable_dir(staging)
    except OSError as exc:
        release_lock(lock)
        raise ConfigError(f"output_dir={path}: cannot write into {staging} ({exc.strerror or exc})") from None
    return staging, lock


def to_uint8_image(x: torch.Tensor) -> np.ndarray:
    """[3, H, W] float in [0, 1] -> [H, W, 3] uint8, rounded (the loaders' images come from uint8 exactly)."""
    return (x.float().clamp(0, 1) * 255).round().to(torch.uint8).permute(1, 2, 0).cpu().numpy()


# ------------------------------------------------------------------------------------------ running


def run_inference(cfg: InferenceConfig, explicit_model_keys: set[str] | None = None) -> dict:
    """Infer every reference view of the test set and write the output layout of
    :mod:`monomvsnet.inference`.

    The views are written into a staging folder that replaces ``output_dir`` once the run has succeeded
    (:mod:`monomvsnet.inference`); a failing run leaves ``output_dir`` as it was.

    It leaves glibc's malloc policy to the caller: a process that infers many views may want to call
    :func:`monomvsnet.utils.malloc.fixed_mmap_threshold` once at start-up (``test.py`` does), for a peak
    memory that does not creep from view to view, and :func:`monomvsnet.utils.malloc.huge_pages` before
    the model is built, for fewer page faults.

    Returns:
        the timing summary that is also written to ``timing.json``.

    Raises:
        ConfigError: among others, a non-empty ``output_dir`` without ``overwrite=true``.
    """
    cfg.validate()
    out_root = Path(cfg.output_dir)
    check_earlier_run(out_root, cfg.overwrite, run_inputs(cfg))  # every rank, before any writes
    rank = int(os.environ.get("RANK", "0"))
    staging, lock = (
        check_output_dir(out_root) if rank == 0 else (staging_dir_for(output_target(out_root)), None)
    )
    ranks = init_distributed(cfg.compute.device)
    if ranks.world_size > 1:
        dist.barrier()  # the staging folder is ready
    device = ranks.device
    threads = torch.get_num_threads()
    if cfg.compute.threads:
        torch.set_num_threads(cfg.compute.threads)
    try:
        return _run(cfg, explicit_model_keys, staging, ranks, device, output_target(out_root))
    except BaseException:
        if ranks.world_size == 1:  # under torchrun other ranks may still write: the next run removes it
            remove_dir(staging)
        raise
    finally:
        torch.set_num_threads(threads)
        if lock is not None:
            release_lock(lock)


def _run(
    cfg: InferenceConfig,
    explicit_model_keys: set[str] | None,
    out_root: Path,
    ranks: DistInfo,
    device: torch.device,
    final_dir: Path,
) -> dict:
    """Write every view into ``out_root`` (the staging folder), then move it to ``final_dir``."""
    dtype = AUTOCAST_DTYPES[cfg.compute.autocast]
    if dtype is not None and device.type != "cuda":
        logger.warning("compute.autocast=%s is for CUDA; running float32 on the CPU", cfg.compute.autocast)
        dtype = None
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)

    dataset = build_test_dataset(cfg.dataset)
    model = build_runner(cfg, explicit_model_keys).to(device)
    scans = scan_order(dataset)
    if ranks.rank == 0:
        for scan in scans:
            (out_root / scan).mkdir(exist_ok=True)
            source = PAIR_FILES[cfg.dataset.name](dataset, scan)
            if isinstance(source, list):
                write_pair_file(ScanOutputs(out_root / scan).pair, source)
            else:
                atomic_copy(source, ScanOutputs(out_root / scan).pair)

    batches: list[tuple[int, str, int, float]] = []  # (rank, scan, views, forward seconds)
    for scan in scans:
        assigned = range(ranks.rank, len(dataset.metas), ranks.world_size)  # every world_size-th sample
        indices = [i for i in assigned if dataset.metas[i][0] == scan]
        folder = ScanOutputs(out_root / scan)
        folder.make_dirs()
        loader = DataLoader(
            Subset(dataset, indices),
            cfg.batch_size,
            num_workers=cfg.num_workers,
            pin_memory=device.type == "cuda",
        )
        # "with": the bar is closed before an error propagates, so the error line is the last one.
        with tqdm(total=len(indices), desc=scan, unit="view", disable=ranks.rank != 0) as bar:
            for batch in loader:
                seconds = _infer_batch(model, batch, device, dtype, confidence_mode(cfg, scan), folder, cfg)
                batches.append((ranks.rank, scan, len(batch["ref_id"]), seconds))
                bar.update(len(batch["ref_id"]))
        mine = [(n, sec) for _, s, n, sec in batches if s == scan]
        if mine:
            views, seconds = sum(n for n, _ in mine), sum(sec for _, sec in mine)
            logger.info("%s: %d views, %.3f s per view (this process)", scan, views, seconds / views)

    peaks = [peak_memory_gb(device)[0]]
    if ranks.world_size > 1:
        gathered: list[Any] = [None] * ranks.world_size
        dist.all_gather_object(gathered, (batches, peaks[0]))
        batches, peaks = [b for rows, _ in gathered for b in rows], [p for _, p in gathered]
        dist.barrier()
        dist.destroy_process_group()
    summary = timing_summary(cfg, device, ranks.world_size, batches, peaks)
    if ranks.rank == 0:
        # Last, once every rank's views are written: the config marks a complete run.
        save_config_yaml(dataclasses.replace(cfg, model=model.config), out_root / "config.yaml")
        atomic_write_json(out_root / "timing.json", summary)
        mark_folder(out_root, "inference")
        replaced = final_dir.is_dir() and any(final_dir.iterdir())
        replace_dir(out_root, final_dir)
        if replaced:
            logger.info("replaced the earlier run in %s (overwrite=true)", final_dir)
        logger.info(
            "%d views in %d scans: %.3f s per view (first batch excluded), peak memory %.2f GB (%s) -> %s",
            summary["views"],
            len(scans),
            summary["seconds_per_view"],
            summary["peak_memory_gb"],
            summary["peak_memory_kind"],
            final_dir,
        )
    return summary


def _infer_batch(
    model: MonoMVSNet,
    batch: dict,
    device: torch.device,
    dtype: torch.dtype | None,
    mode: str,
    folder: ScanOutputs,
    cfg: InferenceConfig,
) -> float:
    """Run one batch, write its views, return the forward time in seconds."""
    inputs = [
        batch[k].to(device, non_blocking=True) for k in ("images", "intrinsics", "extrinsics", "depth_range")
    ]
    edge = batch["edge_images"].to(device, non_blocking=True)
    autocast = torch.autocast(device.type, dtype=dtype) if dtype is not None else nullcontext()
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    start = time.perf_counter()
    with torch.inference_mode(), autocast:
        out = model(*inputs, edge_images=edge)
        confidence = final_confidence(out, mode)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    seconds = time.perf_counter() - start
    depth = out["depth"].float().cpu().numpy()
    confidence = confidence.float().cpu().numpy()
    for b, ref in enumerate(batch["ref_id"].tolist()):
        write_view(
            folder,
            ref,
            depth[b],
            confidence[b],
            to_uint8_image(batch["images"][b, 0]),
            batch["intrinsics"][b, 0].numpy(),
            batch["extrinsics"][b, 0].numpy(),
            tuple(batch["depth_range"][b].tolist()),
            cfg.write_png,
        )
    return seconds


def _weights_label(cfg: InferenceConfig) -> str:
    if cfg.runtime == "onnxruntime":
        return str(cfg.onnx_model)
    return "random" if cfg.weights.random else str(cfg.weights.checkpoint)


def timing_summary(
    cfg: InferenceConfig,
    device: torch.device,
    world: int,
    batches: list[tuple[int, str, int, float]],
    peaks: list[float],
) -> dict:
    """timing.json from (rank, scan, views, forward seconds) per batch and each rank's peak memory (GB: CUDA
    allocator peak on GPU, process max RSS on CPU). ``seconds_per_view`` leaves out each rank's first batch,
    which includes warm-up (``seconds_per_view_all`` does not)."""
    firsts = {rank: i for i, (rank, *_) in reversed(list(enumerate(batches)))}
    later = [b for i, b in enumerate(batches) if i not in firsts.values()] or batches
    scans: dict[str, dict] = {}
    for _, scan, n, sec in batches:
        entry = scans.setdefault(scan, {"views": 0, "seconds": 0.0})
        entry["views"] += n
        entry["seconds"] += sec
    for entry in scans.values():
        entry["seconds_per_view"] = entry["seconds"] / entry["views"]
    views = sum(b[2] for b in batches)
    return {
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "world_size": world,
        "batch_size": cfg.batch_size,
        "autocast": cfg.compute.autocast if device.type == "cuda" else "none",
        "weights": _weights_label(cfg),
        "runtime": cfg.runtime,
        "views": views,
        "seconds_per_view": sum(b[3] for b in later) / max(sum(b[2] for b in later), 1),
        "seconds_per_view_all": sum(b[3] for b in batches) / max(views, 1),
        "peak_memory_gb": round(max(peaks), 4),
        "peak_memory_gb_per_rank": [round(p, 4) for p in peaks],
        "peak_memory_kind": peak_memory_gb(device)[1],
        "scans": scans,
    }
