"""The loop over a test set's views: each rank's share of the samples, batched through the network, every
view written in the layout of :mod:`.layout`, with the forward time of each batch for ``timing.json``."""

from __future__ import annotations

import logging
import time
from contextlib import nullcontext
from pathlib import Path

import torch
from torch.utils.data import DataLoader, Subset
from tqdm import tqdm

from ..data.common import MVSDataset
from ..data.outputs import ScanOutputs, write_view
from ..data.pairs import write_pair_file
from ..models.monomvsnet import MonoMVSNet
from ..models.stage import final_confidence
from ..utils.atomic import atomic_copy
from ..utils.distributed import DistInfo
from ..utils.pixels import uint8_image
from .config import InferenceConfig, confidence_mode
from .timing import Batches

logger = logging.getLogger(__name__)

AUTOCAST_DTYPES = {"none": None, "bf16": torch.bfloat16, "fp16": torch.float16}


def autocast_dtype(cfg: InferenceConfig, device: torch.device) -> torch.dtype | None:
    """The autocast dtype ``compute.autocast`` names on CUDA; None (float32) on the CPU, with a warning
    where one was asked for."""
    dtype = AUTOCAST_DTYPES[cfg.compute.autocast]
    if dtype is not None and device.type != "cuda":
        logger.warning("compute.autocast=%s is for CUDA; running float32 on the CPU", cfg.compute.autocast)
        return None
    return dtype


def scan_order(dataset: MVSDataset) -> list[str]:
    """Scans in the order of the dataset's samples."""
    return list(dict.fromkeys(meta[0] for meta in dataset.metas))


def write_pair_files(dataset: MVSDataset, scans: list[str], out_root: Path) -> None:
    """Each scan's folder under ``out_root`` with its pair file: the loader's ``pair_file(scan)`` copied,
    or written where the loader computes the pairs."""
    for scan in scans:
        (out_root / scan).mkdir(exist_ok=True)
        source = dataset.pair_file(scan)
        if isinstance(source, list):
            write_pair_file(ScanOutputs(out_root / scan).pair, source)
        else:
            atomic_copy(source, ScanOutputs(out_root / scan).pair)


def infer_views(
    cfg: InferenceConfig,
    model: MonoMVSNet,
    dataset: MVSDataset,
    scans: list[str],
    out_root: Path,
    ranks: DistInfo,
    device: torch.device,
) -> Batches:
    """Infer and write this rank's views (samples rank, rank + world_size, ...) of every scan.

    Returns:
        (rank, scan, views, forward seconds) of each batch.
    """
    dtype = autocast_dtype(cfg, device)
    batches: Batches = []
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
    return batches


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
            uint8_image(batch["images"][b, 0]).numpy(),
            batch["intrinsics"][b, 0].numpy(),
            batch["extrinsics"][b, 0].numpy(),
            tuple(batch["depth_range"][b].tolist()),
            cfg.write_png,
        )
    return seconds
