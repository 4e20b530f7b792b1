"""Depth inference over a test set: the library behind ``test.py`` and ``monomvsnet-test``.

    python test.py --config configs/dtu_test.yaml dataset.root=/path/to/dtu_test \\
        weights.checkpoint=/path/to/dtu_best.ckpt output_dir=outputs/dtu
    monomvsnet-test --config dtu_test dataset.root=/path/to/dtu_test ...   # installed package

Output layout under ``output_dir`` (what depth-map fusion reads; fusion needs nothing else): one folder
per scan in the layout of :mod:`monomvsnet.outputs` (depth, confidence, cams and images per reference
view, the scan's pair file), and::

    config.yaml                        the resolved run config, with the model config actually built
    timing.json                        seconds per view, peak memory, device

Confidence: "final" = the stage-4 probability (DTU); "product" = the product c1*c2*c3*c4 of the four
stage confidences, each bilinearly upsampled (align_corners=False) to full size (the authors' Tanks and
Temples scripts); scenes in ``confidence_final_scenes`` use "final" (their Lighthouse exception).

A run is all or nothing: it is written into the sibling folder ``.{output_dir name}.incomplete`` and
moved to ``output_dir`` only when every view is done (config.yaml and timing.json are written last), so
``output_dir`` always holds one complete run, never a mix. An ``output_dir`` that exists and is not empty
(an earlier run) is refused unless ``overwrite=true``; then it is replaced as a whole after the new run
has succeeded, and a run that fails or is killed leaves it untouched. A staging folder left by a killed
run is deleted when the next run into the same ``output_dir`` starts. Two runs into one ``output_dir`` at
the same time are not supported.

Under ``torchrun`` rank r of W takes samples r, r + W, ... of the dataset (one GPU per process on
CUDA, gloo on CPU) and writes its own files into the same staging folder (its name follows from
``output_dir``, so every rank knows it); rank 0 prepares it before and moves it into place after a
barrier, so the output equals a single-process run. Floating-point
results depend, at the last bit, on the CPU thread count and on the batch composition (the kernels
split their reductions differently); give ``compute.threads`` to compare runs bit for bit.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Subset
from tqdm import tqdm

from .config.io import MISSING, ConfigError, check_required, load_config, parse_overrides, read_yaml
from .config.io import save_yaml as save_config_yaml
from .config.model import ModelConfig
from .config.resources import preset_path
from .config.sections import ComputeSection, DatasetSection, WeightsSection
from .data.common import MVSDataConfig, MVSDataset
from .data.registry import DATASETS, dataset_config, loader_error
from .models.checkpoint import build_model
from .models.monomvsnet import MonoMVSNet
from .models.stage import final_confidence
from .outputs import ScanOutputs, write_view
from .utils.atomic import (
    aside_dir_for,
    atomic_copy,
    atomic_write_json,
    ensure_writable_dir,
    recover_interrupted_swap,
    remove_dir,
    replace_dir,
    staging_dir_for,
)
from .utils.distributed import DistInfo, init_distributed
from .utils.errors import run_cli
from .utils.malloc import fixed_mmap_threshold, peak_memory_gb

logger = logging.getLogger(__name__)

CONFIDENCE_MODES = ("final", "product")
RUNTIMES = ("torch", "onnxruntime")
AUTOCAST_DTYPES = {"none": None, "bf16": torch.bfloat16, "fp16": torch.float16}
# Pair file of a scan, per loader (copied to the scan's ScanOutputs.pair, which fusion reads).
PAIR_FILES = {
    "dtu_test": lambda ds, scan: ds.root / scan / "pair.txt",
    "tanks": lambda ds, scan: ds.root / scan / ds.config.pair_name,
    "blendedmvs": lambda ds, scan: ds.root / scan / "cams" / "pair.txt",
    "generic": lambda ds, scan: ds.folders[scan] / "pair.txt",
}
# Old key -> new key (still read, with a warning): the sections shared with training.
RENAMED = {
    "checkpoint": "weights.checkpoint",
    "random_weights": "weights.random",
    "mono_weights": "weights.mono",
    "edge_weights": "weights.edge",
    "device": "compute.device",
    "autocast": "compute.autocast",
    "num_threads": "compute.threads",
    "dataset.options.*": "dataset.*",
}


def _default_dataset() -> DatasetSection:
    return DatasetSection(MISSING, {"root": MISSING})


@dataclass
class InferenceConfig:
    """A test run (``test.py``); YAML presets in ``configs/`` override these defaults.

    Attributes:
        dataset: the test set: ``name`` ("dtu_test", "tanks", "blendedmvs" in its validation mode, or
            "generic") and that loader's fields beside it (``root``, ``scans``, ``num_views``, ``max_h``,
            ...; unset ones take the loader's default, ``mode`` its deterministic one: "test", or "val"
            where it has none). A relative ``scans`` list file is tried from the working directory, then
            as a split list shipped in the package (:func:`monomvsnet.config.resources.split_list`).
        output_dir: where the layout of the module docstring is written.
        weights: ``checkpoint`` (ours or the authors' ``dtu_best.ckpt``/``bld_best.ckpt``), or ``random``
            for untrained weights (tests, demos); ``mono`` / ``edge`` load ``depth_anything_v2_vits.pth``
            / ``TEED_model.pth``, needed when the checkpoint lacks those parts, and override the
            checkpoint's (:class:`~monomvsnet.config.sections.WeightsSection`).
        compute: ``device``, ``autocast`` (CUDA only; outputs are written as float32) and CPU ``threads``
            (:class:`~monomvsnet.config.sections.ComputeSection`).
        seed: seed of the random weights (every rank builds the same ones).
        model: network fields. With a checkpoint that stores its config (ours), the fields set in the
            YAML or on the command line override the stored ones and the rest come from the checkpoint;
            otherwise (authors' checkpoints, random weights) this is the model config.
        confidence: "final" or "product" (module docstring).
        confidence_final_scenes: scans that use "final" whatever ``confidence`` says.
        batch_size: reference views per forward pass.
        num_workers: DataLoader worker processes.
        write_png: also write the colour-mapped PNGs.
        overwrite: replace the earlier run in a non-empty ``output_dir`` (as a whole, once this run has
            succeeded); without it such a folder is an error.
        runtime: "torch" (the PyTorch network) or "onnxruntime": ``onnx_model``, an export of
            ``monomvsnet-export``, in ONNX Runtime (CPU; needs the ``onnx`` extra). The output layout is the
            same; the weights and model config are the export's (``checkpoint`` etc. are not read).
        onnx_model: the ``.onnx`` file for ``runtime=onnxruntime`` (its ``.json`` sidecar beside it).
    """

    RENAMED: ClassVar[dict[str, str]] = RENAMED

    dataset: DatasetSection = field(default_factory=_default_dataset)
    output_dir: str = MISSING
    weights: WeightsSection = field(default_factory=WeightsSection)
    compute: ComputeSection = field(default_factory=ComputeSection)
    seed: int = 0
    model: ModelConfig = field(default_factory=ModelConfig)
    confidence: str = "final"
    confidence_final_scenes: list[str] = field(default_factory=list)
    batch_size: int = 1
    num_workers: int = 2
    write_png: bool = True
    overwrite: bool = False
    runtime: str = "torch"
    onnx_model: str | None = None

    def validate(self) -> None:
        """Raise ConfigError for a missing required field or an impossible value."""
        check_required(self)
        if self.confidence not in CONFIDENCE_MODES:
            raise ConfigError(
                f"confidence={self.confidence!r}; expected one of {CONFIDENCE_MODES}", "confidence"
            )
        self.compute.validate("compute")
        if self.batch_size < 1 or self.num_workers < 0:
            raise ConfigError("batch_size must be >= 1, num_workers >= 0")
        if self.dataset.name not in PAIR_FILES:
            raise ConfigError(
                f"dataset.name={self.dataset.name!r}; test sets: {sorted(PAIR_FILES)}", "dataset.name"
            )
        inference_dataset_config(self.dataset)
        if self.runtime not in RUNTIMES:
            raise ConfigError(f"runtime={self.runtime!r}; expected one of {RUNTIMES}", "runtime")
        if (self.runtime == "onnxruntime") != (self.onnx_model is not None):
            raise ConfigError(
                "runtime=onnxruntime and onnx_model=/path/to/model.onnx go together", "onnx_model"
            )
        if self.runtime == "onnxruntime":
            from .onnx_runner import import_onnxruntime

            import_onnxruntime()  # a missing extra is an error before any data is read
            return  # the weights are the export's
        if self.weights.checkpoint is not None and self.weights.random:
            raise ConfigError(
                "weights.checkpoint and weights.random=true exclude each other", "weights.random"
            )
        if self.weights.checkpoint is None and not self.weights.random:
            raise ConfigError(
                "no weights: set weights.checkpoint=/path/to/model.ckpt (ours, or the authors' "
                "dtu_best.ckpt / bld_best.ckpt), or weights.random=true for an untrained smoke run",
                "weights.checkpoint",
            )


def load_inference_config(
    path: str | Path | None, overrides: list[str] | None = None, check: bool = True
) -> tuple[InferenceConfig, set[str]]:
    """The run config (defaults < YAML < overrides) and the model fields that the YAML or the overrides set.

    ``path`` is a YAML file or a shipped preset (``dtu_test``, ``configs/dtu_test.yaml``: see
    :func:`monomvsnet.config.resources.preset_path`). With ``check=False`` the config is returned unchecked,
    for a caller that completes it (``dataclasses.replace``); :func:`run_inference` checks it.

    Raises:
        ConfigError: unknown keys, wrong types, or the problems :meth:`InferenceConfig.validate` finds.
    """
    path = preset_path(path) if path is not None else None
    cfg = load_config(InferenceConfig, path, overrides)
    explicit = set(read_yaml(path).get("model") or {}) if path is not None else set()
    explicit |= set(parse_overrides(list(overrides or [])).get("model") or {})
    if check:
        cfg.validate()
    elif cfg.dataset.name in DATASETS:  # the loader fields, as soon as the loader is known
        dataset_config(cfg.dataset, "dataset", required=False)
    return cfg, explicit


# ------------------------------------------------------------------------------------------ model


def model_keys(cfg: InferenceConfig, explicit_model_keys: set[str] | None = None) -> set[str]:
    """The model fields to take from ``cfg.model`` over a checkpoint's stored config: ``explicit_model_keys``
    (what the YAML or the overrides set, :func:`load_inference_config`), or, if None, the fields where
    ``cfg.model`` differs from the defaults."""
    if explicit_model_keys is not None:
        return set(explicit_model_keys)
    defaults = ModelConfig()
    return {
        f.name
        for f in dataclasses.fields(ModelConfig)
        if getattr(cfg.model, f.name) != getattr(defaults, f.name)
    }


def build_runner(cfg: InferenceConfig, explicit_model_keys: set[str] | None = None):
    """What ``cfg.runtime`` runs: the PyTorch network (:func:`monomvsnet.models.checkpoint.build_model`, in
    eval mode) or an ONNX Runtime session of ``cfg.onnx_model`` (:class:`monomvsnet.onnx_runner.OnnxNetwork`,
    the same call and output keys)."""
    if cfg.runtime == "onnxruntime":
        if cfg.compute.device == "cuda":
            raise ConfigError(
                "runtime=onnxruntime runs on the CPU (ONNX Runtime's CPU provider): set compute.device=cpu",
                "compute.device",
            )
        from .onnx_runner import OnnxNetwork

        return OnnxNetwork(cfg.onnx_model, threads=cfg.compute.threads)
    keys = model_keys(cfg, explicit_model_keys)
    model = build_model(cfg.model, cfg.weights, seed=cfg.seed, model_keys=keys, need_checkpoint=True)
    return model.eval()


# ------------------------------------------------------------------------------------------ data


def inference_dataset_config(section: DatasetSection) -> tuple[str, MVSDataConfig]:
    """The loader name and typed config of a test set, ``mode`` defaulting to the loader's deterministic
    one ("test", or "val" where it has none).

    Raises:
        ConfigError: an unknown, wrongly typed or missing field, naming its key (``dataset.scnas``).
    """
    modes = DATASETS[section.name].config_class.MODES if section.name in DATASETS else ()
    defaults = {"mode": "test" if "test" in modes else "val"}
    return dataset_config(section, "dataset", defaults=defaults)


def build_test_dataset(section: DatasetSection) -> MVSDataset:
    """The loader of ``section`` (:func:`inference_dataset_config`); its complaint names the config key."""
    name, ds_cfg = inference_dataset_config(section)
    try:
        return DATASETS[name](ds_cfg)
    except ConfigError as exc:
        raise loader_error(exc, "dataset", name) from None


def scan_order(dataset: MVSDataset) -> list[str]:
    """Scans in the order of the dataset's samples."""
    return list(dict.fromkeys(meta[0] for meta in dataset.metas))


# ------------------------------------------------------------------------------------------ outputs


def output_target(path: str | os.PathLike) -> Path:
    """The folder a run replaces: ``output_dir``, or the folder it links to if it is a symbolic link."""
    path = Path(path)
    return path.resolve() if path.is_symlink() else path


def check_earlier_run(path: Path, overwrite: bool) -> None:
    """Refuse an ``output_dir`` that holds an earlier run (exists, not empty) unless ``overwrite``.

    Reads only, so that every rank can check before any of them writes. An earlier run that an
    interrupted swap moved aside (:func:`monomvsnet.utils.atomic.recover_interrupted_swap`) counts too.
    """
    target = output_target(path)
    aside = aside_dir_for(target)
    where = target if target.exists() else aside
    if not where.exists():
        return
    if not where.is_dir():
        raise ConfigError(f"output_dir={path}: exists and is not a folder")
    if not overwrite and any(where.iterdir()):
        raise ConfigError(
            f"output_dir={path} already holds an earlier run: set overwrite=true to replace it (as a whole, "
            "once the new run has succeeded) or choose another output_dir"
        )


def check_output_dir(path: Path) -> Path:
    """Create the run's staging folder next to ``path`` and prove it writable, before any data or weights
    are read (rank 0 only). A staging folder of a killed run is deleted first, and an earlier result
    that a killed swap left moved aside is put back.

    Returns:
        the staging folder (:func:`monomvsnet.utils.atomic.staging_dir_for`).
    """
    target = output_target(path)
    staging = staging_dir_for(target)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        recover_interrupted_swap(target)
        if staging.exists():
            remove_dir(staging)
            logger.warning("removed %s, the unfinished output of an interrupted run", staging)
        ensure_writable_dir(staging)
    except OSError as exc:
        raise ConfigError(
            f"output_dir={path}: not a writable folder ({exc.strerror or exc}; the run is written to "
            f"{staging} next to it and moved into place when it has succeeded)"
        ) from None
    return staging


def confidence_mode(cfg: InferenceConfig, scan: str) -> str:
    """``cfg.confidence``, or "final" for a scan listed in ``confidence_final_scenes``."""
    return "final" if scan in cfg.confidence_final_scenes else cfg.confidence


def to_uint8_image(x: torch.Tensor) -> np.ndarray:
    """[3, H, W] float in [0, 1] -> [H, W, 3] uint8, rounded (the loaders' images come from uint8 exactly)."""
    return (x.float().clamp(0, 1) * 255).round().to(torch.uint8).permute(1, 2, 0).cpu().numpy()


# ------------------------------------------------------------------------------------------ running


def run_inference(cfg: InferenceConfig, explicit_model_keys: set[str] | None = None) -> dict:
    """Infer every reference view of the test set and write the output layout (module docstring).

    The views are written into a staging folder that replaces ``output_dir`` once the run has succeeded
    (module docstring); a failing run leaves ``output_dir`` as it was.

    It leaves glibc's malloc policy to the caller: a process that infers many views may want to call
    :func:`monomvsnet.utils.malloc.fixed_mmap_threshold` once at start-up (``test.py`` does), for a peak
    memory that does not creep from view to view.

    Returns:
        the timing summary that is also written to ``timing.json``.

    Raises:
        ConfigError: among others, a non-empty ``output_dir`` without ``overwrite=true``.
    """
    cfg.validate()
    out_root = Path(cfg.output_dir)
    check_earlier_run(out_root, cfg.overwrite)  # every rank, before any of them writes
    rank = int(os.environ.get("RANK", "0"))
    staging = check_output_dir(out_root) if rank == 0 else staging_dir_for(output_target(out_root))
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
            atomic_copy(PAIR_FILES[cfg.dataset.name](dataset, scan), ScanOutputs(out_root / scan).pair)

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


# ------------------------------------------------------------------------------------------ command line


def main(argv: list[str] | None = None) -> None:
    """``test.py`` / ``monomvsnet-test``: load the config and run inference (errors are raised)."""
    parser = argparse.ArgumentParser(
        description="Depth inference on a test set: per-view depth, confidence, cams and images."
    )
    parser.add_argument(
        "--config", required=True, help="YAML file or shipped preset, e.g. dtu_test or configs/dtu_test.yaml"
    )
    parser.add_argument("overrides", nargs="*", help="dotted KEY=VALUE overrides, e.g. dataset.root=/x")
    args = parser.parse_args(argv)
    rank = int(os.environ.get("RANK", "0"))
    logging.basicConfig(
        level=logging.INFO if rank == 0 else logging.WARNING,
        format=f"%(asctime)s %(levelname)s [rank {rank}] %(name)s: %(message)s",
    )
    cfg, model_keys = load_inference_config(args.config, args.overrides)
    run_inference(cfg, model_keys)


def cli_main(argv: list[str] | None = None, prog: str = "monomvsnet-test") -> int:
    """:func:`main` under the CLI error contract (:func:`monomvsnet.utils.errors.run_cli`): the exit status.

    Fixes glibc's mmap threshold for the whole process first
    (:func:`monomvsnet.utils.malloc.fixed_mmap_threshold`).
    """
    fixed_mmap_threshold()
    return run_cli(main, argv, prog=prog)
