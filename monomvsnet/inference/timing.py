"""``timing.json``: seconds per view and peak memory of a run, from the forward time of each batch."""

from __future__ import annotations

from typing import Any

import torch
import torch.distributed as dist

from ..utils.distributed import DistInfo
from ..utils.malloc import peak_memory_gb
from .config import InferenceConfig

Batches = list[tuple[int, str, int, float]]  # (rank, scan, views, forward seconds) per batch


def gather_batches(batches: Batches, device: torch.device, ranks: DistInfo) -> tuple[Batches, list[float]]:
    """Every rank's batches and each rank's peak memory (GB), on every rank; ends the process group."""
    peaks = [peak_memory_gb(device)[0]]
    if ranks.world_size > 1:
        gathered: list[Any] = [None] * ranks.world_size
        dist.all_gather_object(gathered, (batches, peaks[0]))
        batches, peaks = [b for rows, _ in gathered for b in rows], [p for _, p in gathered]
        dist.barrier()
        dist.destroy_process_group()
    return batches, peaks


def _weights_label(cfg: InferenceConfig) -> str:
    if cfg.runtime == "onnxruntime":
        return str(cfg.onnx_model)
    return "random" if cfg.weights.random else str(cfg.weights.checkpoint)


def timing_summary(
    cfg: InferenceConfig, device: torch.device, world: int, batches: Batches, peaks: list[float]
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
