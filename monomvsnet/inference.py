"""Depth inference over a test set: the library behind ``test.py`` and ``monomvsnet-test``.

    python test.py --config configs/dtu_test.yaml dataset.root=/path/to/dtu_test \\
        checkpoint=/path/to/dtu_best.ckpt output_dir=outputs/dtu
    monomvsnet-test --config dtu_test dataset.root=/path/to/dtu_test ...   # installed package

Output layout under ``output_dir`` (what depth-map fusion reads; fusion needs nothing else)::

    {scan}/depth_est/{ref:08d}.pfm     final (stage-4) WTA depth, float32, processed full resolution
    {scan}/depth_est/{ref:08d}.png     colour map (viridis, min-max over depth > 0)
    {scan}/confidence/{ref:08d}.pfm    confidence (see ``confidence``), float32, same size
    {scan}/confidence/{ref:08d}.png    colour map (viridis, min-max)
    {scan}/cams/{ref:08d}_cam.txt      E (world-to-camera) and K of the processed image, exactly the
                                       float32 values the network saw; depth line
                                       "d_min interval 192 d_max" of the range it searched
    {scan}/images/{ref:08d}.jpg        the processed reference image (fusion colours), JPEG quality 95
    {scan}/pair.txt                    byte copy of the dataset's pair file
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
split their reductions differently); give ``num_threads`` to compare runs bit for bit.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import resource
import tempfile
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from torch.utils.data import DataLoader, Subset
from tqdm import tqdm

from .atomic import (
    aside_dir_for,
    atomic_copy,
    atomic_write_json,
    recover_interrupted_swap,
    remove_dir,
    replace_dir,
    staging_dir_for,
)
from .checkpoint import read_checkpoint
from .config import ModelConfig
from .config_io import MISSING, ConfigError, check_required, load_config, merge, parse_overrides, read_yaml
from .config_io import save_yaml as save_config_yaml
from .data.common import MVSDataset
from .data.io import CAM_NUM_DEPTH, imwrite_atomic, write_cam_file, write_image, write_pfm
from .data.registry import DATASETS, build_dataset
from .distributed import DistInfo, init_distributed
from .errors import run_cli
from .malloc import fixed_mmap_threshold
from .models.monomvsnet import MonoMVSNet
from .models.weights import check_and_load_state_dict
from .resources import preset_path
from .visualize import colorize

logger = logging.getLogger(__name__)

CONFIDENCE_MODES = ("final", "product")
RUNTIMES = ("torch", "onnxruntime")
AUTOCAST_DTYPES = {"none": None, "bf16": torch.bfloat16, "fp16": torch.float16}
# Pair file of a scan, per loader (fusion reads {output_dir}/{scan}/pair.txt).
PAIR_FILES = {
    "dtu_test": lambda ds, scan: ds.root / scan / "pair.txt",
    "tanks": lambda ds, scan: ds.root / scan / ds.config.pair_name,
    "blendedmvs": lambda ds, scan: ds.root / scan / "cams" / "pair.txt",
    "generic": lambda ds, scan: ds.folders[scan] / "pair.txt",
}
# Model fields that change the state dict; named in the error for a checkpoint that does not fit.
ARCHITECTURE_FIELDS = (
    "group_channels",
    "mono_encoder",
    "use_mono_feature",
    "use_attention",
    "use_cvpe",
    "mono_sampling",
    "edge_guide",
    "return_mono_depth",
)


@dataclass
class InferenceDataConfig:
    """The test set: a loader of :data:`monomvsnet.data.registry.DATASETS` and its fields.

    Attributes:
        name: "dtu_test", "tanks", "blendedmvs" (its validation mode) or "generic".
        root: dataset folder (see the loader's docstring for the layout).
        scans: scan names or a list file (a relative path is tried from the working directory, then as
            a split list shipped in the package, ``datasets/dtu/test.txt``: see
            :func:`monomvsnet.resources.split_list`); None for a generic ``root`` that is itself the scene.
        num_views: reference + sources.
        max_h, max_w, split: loader fields, passed only when set (None = the loader's default).
        options: any other field of the loader's config, e.g. ``{pad_sources: true}``.
    """

    name: str = MISSING
    root: str = MISSING
    scans: list[str] | str | None = None
    num_views: int = 5
    max_h: int | None = None
    max_w: int | None = None
    split: str | None = None
    options: dict = field(default_factory=dict)


@dataclass
class InferenceConfig:
    """A test run (``test.py``); YAML presets in ``configs/`` override these defaults.

    Attributes:
        output_dir: where the layout of the module docstring is written.
        checkpoint: our checkpoint or the authors' ``dtu_best.ckpt``/``bld_best.ckpt``.
        random_weights: run untrained weights (tests, demos); exclusive with ``checkpoint``.
        mono_weights, edge_weights: ``depth_anything_v2_vits.pth`` / ``TEED_model.pth``; needed when the
            checkpoint lacks those parts (or with random weights), and override the checkpoint's.
        seed: seed of the random weights (every rank builds the same ones).
        model: network fields. With a checkpoint that stores its config (ours), the fields set in the
            YAML or on the command line override the stored ones and the rest come from the checkpoint;
            otherwise (authors' checkpoints, random weights) this is the model config.
        confidence: "final" or "product" (module docstring).
        confidence_final_scenes: scans that use "final" whatever ``confidence`` says.
        batch_size: reference views per forward pass.
        num_workers: DataLoader worker processes.
        device: "auto" (CUDA when available), "cpu" or "cuda".
        autocast: "none", "bf16" or "fp16" (CUDA only; outputs are written as float32).
        num_threads: torch CPU threads (0 = torch's default).
        write_png: also write the colour-mapped PNGs.
        overwrite: replace the earlier run in a non-empty ``output_dir`` (as a whole, once this run has
            succeeded); without it such a folder is an error.
        runtime: "torch" (the PyTorch network) or "onnxruntime": ``onnx_model``, an export of
            ``monomvsnet-export``, in ONNX Runtime (CPU; needs the ``onnx`` extra). The output layout is the
            same; the weights and model config are the export's (``checkpoint`` etc. are not read).
        onnx_model: the ``.onnx`` file for ``runtime=onnxruntime`` (its ``.json`` sidecar beside it).
    """

    dataset: InferenceDataConfig = field(default_factory=InferenceDataConfig)
    output_dir: str = MISSING
    checkpoint: str | None = None
    random_weights: bool = False
    mono_weights: str | None = None
    edge_weights: str | None = None
    seed: int = 0
    model: ModelConfig = field(default_factory=ModelConfig)
    confidence: str = "final"
    confidence_final_scenes: list[str] = field(default_factory=list)
    batch_size: int = 1
    num_workers: int = 2
    device: str = "auto"
    autocast: str = "none"
    num_threads: int = 0
    write_png: bool = True
    overwrite: bool = False
    runtime: str = "torch"
    onnx_model: str | None = None

    def validate(self) -> None:
        """Raise ConfigError for a missing required field or an impossible value."""
        check_required(self)
        if self.confidence not in CONFIDENCE_MODES:
            raise ConfigError(f"confidence={self.confidence!r}; expected one of {CONFIDENCE_MODES}")
        if self.autocast not in AUTOCAST_DTYPES:
            raise ConfigError(f"autocast={self.autocast!r}; expected one of {tuple(AUTOCAST_DTYPES)}")
        if self.device not in ("auto", "cpu", "cuda"):
            raise ConfigError(f"device={self.device!r}; expected auto, cpu or cuda")
        if self.batch_size < 1 or self.num_workers < 0 or self.num_threads < 0:
            raise ConfigError("batch_size must be >= 1, num_workers and num_threads >= 0")
        if self.dataset.name not in PAIR_FILES:
            raise ConfigError(f"dataset.name={self.dataset.name!r}; test sets: {sorted(PAIR_FILES)}")
        if self.runtime not in RUNTIMES:
            raise ConfigError(f"runtime={self.runtime!r}; expected one of {RUNTIMES}")
        if (self.runtime == "onnxruntime") != (self.onnx_model is not None):
            raise ConfigError("runtime=onnxruntime and onnx_model=/path/to/model.onnx go together")
        if self.runtime == "onnxruntime":
            from .onnx_runner import import_onnxruntime

            import_onnxruntime()  # a missing extra is an error before any data is read
            return  # the weights are the export's
        if self.checkpoint is not None and self.random_weights:
            raise ConfigError("checkpoint and random_weights=true exclude each other")
        if self.checkpoint is None and not self.random_weights:
            raise ConfigError(
                "no weights: set checkpoint=/path/to/model.ckpt (ours, or the authors' dtu_best.ckpt / "
                "bld_best.ckpt), or random_weights=true for an untrained smoke run"
            )


def load_inference_config(
    path: str | Path | None, overrides: list[str] | None = None
) -> tuple[InferenceConfig, set[str]]:
    """The run config (defaults < YAML < overrides) and the model fields that the YAML or the overrides set.

    ``path`` is a YAML file or a shipped preset (``dtu_test``, ``configs/dtu_test.yaml``: see
    :func:`monomvsnet.resources.preset_path`).

    Raises:
        ConfigError: unknown keys, wrong types, or the problems :meth:`InferenceConfig.validate` finds.
    """
    path = preset_path(path) if path is not None else None
    cfg = load_config(InferenceConfig, path, overrides)
    explicit = set(read_yaml(path).get("model") or {}) if path is not None else set()
    explicit |= set(parse_overrides(list(overrides or [])).get("model") or {})
    cfg.validate()
    return cfg, explicit


# ------------------------------------------------------------------------------------------ model


def build_model(cfg: InferenceConfig, explicit_model_keys: set[str] | None = None) -> MonoMVSNet:
    """The network in eval mode, on the CPU, with the weights the config names.

    Args:
        cfg: the run config.
        explicit_model_keys: model fields to take from ``cfg.model`` over a checkpoint's stored config;
            None: the fields where ``cfg.model`` differs from the defaults.

    Raises:
        ConfigError: a checkpoint that does not fit the model (listing the mismatching keys, with the
            model fields to set), or a checkpoint without backbone weights and no file for them.
    """
    model_cfg, state = cfg.model, None
    if cfg.checkpoint is not None:
        state, stored = read_checkpoint(cfg.checkpoint)
        if stored is not None:
            if explicit_model_keys is None:
                defaults = ModelConfig()
                explicit_model_keys = {
                    f.name
                    for f in dataclasses.fields(ModelConfig)
                    if getattr(cfg.model, f.name) != getattr(defaults, f.name)
                }
            model_cfg = merge(stored, {k: getattr(cfg.model, k) for k in explicit_model_keys})
        else:
            logger.warning(
                "%s carries no model config (authors' format): using the config's model section. The "
                "released checkpoints were most likely trained with model.cvpe_camera=legacy.",
                cfg.checkpoint,
            )
    if state is not None:
        _check_backbones(state, model_cfg, cfg)
    torch.manual_seed(cfg.seed)
    model = MonoMVSNet(model_cfg)
    if state is None:
        logger.warning(
            "\n%s\n  RANDOM WEIGHTS (random_weights=true): the network is UNTRAINED, its depth maps are "
            "meaningless.\n  Use checkpoint=/path/to/model.ckpt for real results.\n%s",
            "!" * 100,
            "!" * 100,
        )
    else:
        _load_checkpoint_state(model, state, cfg)
    if cfg.mono_weights is not None:
        model.load_mono_weights(cfg.mono_weights)
    if cfg.edge_weights is not None:
        model.load_edge_weights(cfg.edge_weights)
    return model.eval()


def build_runner(cfg: InferenceConfig, explicit_model_keys: set[str] | None = None):
    """What ``cfg.runtime`` runs: the PyTorch network (:func:`build_model`) or an ONNX Runtime session of
    ``cfg.onnx_model`` (:class:`monomvsnet.onnx_runner.OnnxNetwork`, same call and output keys)."""
    if cfg.runtime == "onnxruntime":
        if cfg.device == "cuda":
            raise ConfigError(
                "runtime=onnxruntime runs on the CPU (ONNX Runtime's CPU provider): set device=cpu"
            )
        from .onnx_runner import OnnxNetwork

        return OnnxNetwork(cfg.onnx_model, threads=cfg.num_threads)
    return build_model(cfg, explicit_model_keys)


BACKBONES = (  # (attribute, run-config field, official file name)
    ("mono", "mono_weights", "depth_anything_v2_vits.pth"),
    ("edge", "edge_weights", "TEED_model.pth"),
)


def _check_backbones(state: dict[str, torch.Tensor], model_cfg: ModelConfig, cfg: InferenceConfig) -> None:
    """Fail before building the model if a frozen backbone is in neither the checkpoint nor a file."""
    needed = {"mono": model_cfg.needs_mono, "edge": model_cfg.needs_edge}
    for attr, option, file in BACKBONES:
        has = any(k.startswith(attr + ".") for k in state)
        if needed[attr] and not has and getattr(cfg, option) is None:
            raise ConfigError(f"{cfg.checkpoint} holds no '{attr}.*' weights: set {option}=/path/to/{file}")


def _load_checkpoint_state(model: MonoMVSNet, state: dict[str, torch.Tensor], cfg: InferenceConfig) -> None:
    """Load a checkpoint; a frozen backbone it lacks keeps its place-holder until its file is loaded."""
    for attr, _, _ in BACKBONES:
        part = getattr(model, attr)
        if part is not None and not any(k.startswith(attr + ".") for k in state):
            state = {**state, **{f"{attr}.{k}": v for k, v in part.state_dict().items()}}
    try:
        check_and_load_state_dict(model, state, str(cfg.checkpoint))
    except ValueError as exc:
        current = ", ".join(f"{k}={getattr(model.config, k)}" for k in ARCHITECTURE_FIELDS)
        raise ConfigError(
            f"{exc}\nThe checkpoint was trained with another model configuration than the one built "
            f"({current}). Set the model.* fields it was trained with (e.g. model.group_channels=[8,8,4,4]) "
            "in the YAML or on the command line; our checkpoints store theirs, the authors' use the "
            "released defaults."
        ) from None


# ------------------------------------------------------------------------------------------ data


def build_test_dataset(cfg: InferenceDataConfig) -> MVSDataset:
    """The loader of ``cfg.name`` in its deterministic mode ("test", or "val" where it has none)."""
    fields: dict[str, Any] = {
        "root": cfg.root,
        "scans": cfg.scans,  # a list file: the loader's read_scan_list finds it (resources.split_list)
        "num_views": cfg.num_views,
    }
    for name in ("max_h", "max_w", "split"):
        if getattr(cfg, name) is not None:
            fields[name] = getattr(cfg, name)
    fields.update(cfg.options)
    modes = DATASETS[cfg.name].config_class.MODES
    fields.setdefault("mode", "test" if "test" in modes else "val")
    try:
        return build_dataset(cfg.name, **fields)
    except ValueError as exc:
        if str(exc).startswith("unknown "):  # a field the loader does not have
            raise ConfigError(f"dataset.options ({cfg.name}): {exc}") from None
        raise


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
    interrupted swap moved aside (:func:`monomvsnet.atomic.recover_interrupted_swap`) counts too.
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
        the staging folder (:func:`monomvsnet.atomic.staging_dir_for`).
    """
    target = output_target(path)
    staging = staging_dir_for(target)
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        recover_interrupted_swap(target)
        if staging.exists():
            remove_dir(staging)
            logger.warning("removed %s, the unfinished output of an interrupted run", staging)
        staging.mkdir()
        with tempfile.NamedTemporaryFile(dir=staging, prefix=".write_test_"):
            pass
    except OSError as exc:
        raise ConfigError(
            f"output_dir={path}: not a writable folder ({exc.strerror or exc}; the run is written to "
            f"{staging} next to it and moved into place when it has succeeded)"
        ) from None
    return staging


def confidence_mode(cfg: InferenceConfig, scan: str) -> str:
    """``cfg.confidence``, or "final" for a scan listed in ``confidence_final_scenes``."""
    return "final" if scan in cfg.confidence_final_scenes else cfg.confidence


def final_confidence(out: dict, mode: str) -> torch.Tensor:
    """[B, H, W] confidence: the stage-4 map ("final") or the product of all four, upsampled ("product")."""
    if mode == "final":
        return out["confidence"].float()
    if "confidence_product" in out:  # an exported graph computes it (monomvsnet.export)
        return out["confidence_product"].float()
    H, W = out["confidence"].shape[-2:]
    product = None
    for stage in out["stages"]:
        c = stage["confidence"].float()
        if c.shape[-2:] != (H, W):
            c = F.interpolate(c.unsqueeze(1), size=(H, W), mode="bilinear", align_corners=False).squeeze(1)
        product = c if product is None else product * c
    return product


def write_view(
    folder: Path,
    ref: int,
    depth: np.ndarray,
    confidence: np.ndarray,
    image: np.ndarray,
    K: np.ndarray,
    E: np.ndarray,
    depth_range: tuple[float, float],
    png: bool = True,
) -> None:
    """Write one reference view's files (module docstring) under ``folder`` = ``{output_dir}/{scan}``.

    Args:
        depth, confidence: [H, W] float32.
        image: [H, W, 3] uint8 RGB, the processed reference image.
        K, E: [3, 3] and [4, 4] of the processed image.
        depth_range: (d_min, d_max) the network searched.
    """
    name = f"{ref:08d}"
    write_pfm(folder / "depth_est" / f"{name}.pfm", depth)
    write_pfm(folder / "confidence" / f"{name}.pfm", confidence)
    d_min, d_max = (float(d) for d in depth_range)
    # CAM_NUM_DEPTH steps from d_min end at d_max: a loader in DTU's "test" mode reads the range back.
    write_cam_file(
        folder / "cams" / f"{name}_cam.txt",
        E,
        K,
        depth_min=d_min,
        depth_interval=(d_max - d_min) / (CAM_NUM_DEPTH - 1),
        num_depth=CAM_NUM_DEPTH,
        depth_max=d_max,
    )
    write_image(folder / "images" / f"{name}.jpg", image)
    if png:
        imwrite_atomic(folder / "depth_est" / f"{name}.png", colorize(depth, depth > 0))
        imwrite_atomic(folder / "confidence" / f"{name}.png", colorize(confidence))


def to_uint8_image(x: torch.Tensor) -> np.ndarray:
    """[3, H, W] float in [0, 1] -> [H, W, 3] uint8, rounded (the loaders' images come from uint8 exactly)."""
    return (x.float().clamp(0, 1) * 255).round().to(torch.uint8).permute(1, 2, 0).cpu().numpy()


# ------------------------------------------------------------------------------------------ running


def _peak_memory_gb(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**30
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux


def run_inference(cfg: InferenceConfig, explicit_model_keys: set[str] | None = None) -> dict:
    """Infer every reference view of the test set and write the output layout (module docstring).

    The views are written into a staging folder that replaces ``output_dir`` once the run has succeeded
    (module docstring); a failing run leaves ``output_dir`` as it was.

    It leaves glibc's malloc policy to the caller: a process that infers many views may want to call
    :func:`monomvsnet.malloc.fixed_mmap_threshold` once at start-up (``test.py`` does), for a peak
    memory that does not creep from view to view.

    Returns:
        the timing summary that is also written to ``timing.json``.

    Raises:
        ConfigError: among others, a non-empty ``output_dir`` without ``overwrite=true``.
    """
    cfg.validate()
    out_root = Path(cfg.output_dir)
    check_earlier_run(out_root, cfg.overwrite)  # every rank, before any of them writes
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device=cuda but CUDA is not available")
    rank = int(os.environ.get("RANK", "0"))
    staging = check_output_dir(out_root) if rank == 0 else staging_dir_for(output_target(out_root))
    ranks = init_distributed(cfg.device)
    if ranks.world_size > 1:
        dist.barrier()  # the staging folder is ready
    device = ranks.device
    threads = torch.get_num_threads()
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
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
    dtype = AUTOCAST_DTYPES[cfg.autocast]
    if dtype is not None and device.type != "cuda":
        logger.warning("autocast=%s is for CUDA; running float32 on the CPU", cfg.autocast)
        dtype = None
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)

    dataset = build_test_dataset(cfg.dataset)
    model = build_runner(cfg, explicit_model_keys).to(device)
    scans = scan_order(dataset)
    if ranks.rank == 0:
        for scan in scans:
            (out_root / scan).mkdir(exist_ok=True)
            atomic_copy(PAIR_FILES[cfg.dataset.name](dataset, scan), out_root / scan / "pair.txt")

    batches: list[tuple[int, str, int, float]] = []  # (rank, scan, views, forward seconds)
    for scan in scans:
        assigned = range(ranks.rank, len(dataset.metas), ranks.world_size)  # every world_size-th sample
        indices = [i for i in assigned if dataset.metas[i][0] == scan]
        folder = out_root / scan
        for sub in ("depth_est", "confidence", "cams", "images"):
            (folder / sub).mkdir(parents=True, exist_ok=True)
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

    peaks = [_peak_memory_gb(device)]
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
    folder: Path,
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
    return "random" if cfg.random_weights else str(cfg.checkpoint)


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
        "autocast": cfg.autocast if device.type == "cuda" else "none",
        "weights": _weights_label(cfg),
        "runtime": cfg.runtime,
        "views": views,
        "seconds_per_view": sum(b[3] for b in later) / max(sum(b[2] for b in later), 1),
        "seconds_per_view_all": sum(b[3] for b in batches) / max(views, 1),
        "peak_memory_gb": round(max(peaks), 4),
        "peak_memory_gb_per_rank": [round(p, 4) for p in peaks],
        "peak_memory_kind": "cuda_max_memory_allocated" if device.type == "cuda" else "process_max_rss",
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
    """:func:`main` under the CLI error contract (:func:`monomvsnet.errors.run_cli`): the exit status.

    Fixes glibc's mmap threshold for the whole process first (:func:`monomvsnet.malloc.fixed_mmap_threshold`).
    """
    fixed_mmap_threshold()
    return run_cli(main, argv, prog=prog)
