"""Running inference (behaviour: :mod:`monomvsnet.inference`): the config checked, the staging folder
claimed (:mod:`.staging`), the network or session that ``runtime`` names built (:mod:`.runtime`), the
views inferred and written (:mod:`.loop`), ``timing.json`` (:mod:`.timing`) and the staging folder moved
into place.
"""

from __future__ import annotations

import dataclasses
import logging
import os
from pathlib import Path

import torch
import torch.distributed as dist

from ..config.io import save_yaml as save_config_yaml
from ..utils.atomic import atomic_write_json, remove_dir, staging_dir_for
from ..utils.distributed import DistInfo, init_distributed
from ..utils.run_dir import release_lock
from .config import InferenceConfig, build_test_dataset
from .loop import infer_views, scan_order, write_pair_files
from .runtime import build_runner
from .staging import check_earlier_run, check_output_dir, output_target, publish, run_inputs
from .timing import gather_batches, timing_summary

logger = logging.getLogger(__name__)


def run_inference(cfg: InferenceConfig) -> dict:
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
        return _run(cfg, staging, ranks, device, output_target(out_root))
    except BaseException:
        if ranks.world_size == 1:  # under torchrun other ranks may still write: the next run removes it
            remove_dir(staging)
        raise
    finally:
        torch.set_num_threads(threads)
        if lock is not None:
            release_lock(lock)


def _run(
    cfg: InferenceConfig, out_root: Path, ranks: DistInfo, device: torch.device, final_dir: Path
) -> dict:
    """Write every view into ``out_root`` (the staging folder), then move it to ``final_dir``."""
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    dataset = build_test_dataset(cfg.dataset)
    model = build_runner(cfg).to(device)
    scans = scan_order(dataset)
    if ranks.rank == 0:
        write_pair_files(dataset, scans, out_root)
    batches = infer_views(cfg, model, dataset, scans, out_root, ranks, device)
    batches, peaks = gather_batches(batches, device, ranks)
    summary = timing_summary(cfg, device, ranks.world_size, batches, peaks)
    if ranks.rank == 0:
        # Last, once every rank's views are written: the config marks a complete run.
        save_config_yaml(dataclasses.replace(cfg, model=model.config.to_dict()), out_root / "config.yaml")
        atomic_write_json(out_root / "timing.json", summary)
        publish(out_root, final_dir)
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
