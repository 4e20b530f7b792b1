"""The inference run config: :class:`InferenceConfig` (defaults < YAML < ``KEY=VALUE`` overrides), with
the model fields it sets over a checkpoint's, and the test set its ``dataset`` section names.

What a run does with it is in :mod:`monomvsnet.inference` and :mod:`monomvsnet.inference.runner`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from ..config.io import MISSING, ConfigError, check_required, load_config, partial_of
from ..config.model import ModelConfig
from ..config.resources import preset_path
from ..config.sections import ComputeSection, DatasetSection, WeightsSection
from ..data.common import MVSDataConfig, MVSDataset
from ..data.registry import DATASETS, TEST_SETS, dataset_config, loader_error

CONFIDENCE_MODES = ("final", "product")
RUNTIMES = ("torch", "onnxruntime")
# Old key -> new key (still read, with a warning): the sections shared with training.
RENAMED = {
    "checkpoint": "weights.checkpoint",
    "random_weights": "weights.random",
    "mono_weights": "weights.mono",
    "edge_weights": "weights.edge",
    "device": "compute.device",
    "autocast": "compute.autocast",
    "num_threads": "compute.threads",
    "model.fast_kernels": "compute.fast_kernels",
    "model.fpn_decode_chunk": "compute.fpn_decode_chunk",
    "dataset.options.*": "dataset.*",
}


def _default_dataset() -> DatasetSection:
    return DatasetSection(MISSING, {"root": MISSING})


@dataclass
class InferenceConfig:
    """A test run (``test.py``); YAML presets in ``configs/`` override these defaults.

    Attributes:
        dataset: the test set: ``name`` ("dtu_test", "tanks", "eth3d", "blendedmvs" in its validation mode,
            or "generic") and that loader's fields beside it (``root``, ``scans``, ``num_views``, ``max_h``,
            ...; unset ones take the loader's default, ``mode`` its deterministic one: "test", or "val"
            where it has none). A relative ``scans`` list file is tried from the working directory, then
            as a split list shipped in the package (:func:`monomvsnet.config.resources.split_list`).
        output_dir: where the layout of :mod:`monomvsnet.inference` is written.
        weights: ``checkpoint`` (ours or the authors' ``dtu_best.ckpt``/``bld_best.ckpt``), or ``random``
            for untrained weights (tests, demos); ``mono`` / ``edge`` load ``depth_anything_v2_vits.pth``
            / ``TEED_model.pth``, needed when the checkpoint lacks those parts, and override the
            checkpoint's (:class:`~monomvsnet.config.sections.WeightsSection`).
        compute: ``device``, ``autocast`` (CUDA only; outputs are written as float32) and CPU ``threads``
            (:class:`~monomvsnet.config.sections.ComputeSection`).
        seed: seed of the random weights (every rank builds the same ones).
        model: the network fields that the YAML or the command line set, by name, each checked against
            :class:`~monomvsnet.config.model.ModelConfig` as it is read. They are set over the config
            that a checkpoint stores (ours), else over the released one (authors' checkpoints, random
            weights); the run's ``config.yaml`` writes the whole config that was built.
        confidence: "final" or "product" (:mod:`monomvsnet.inference`).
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
    model: dict[str, Any] = field(default_factory=dict, metadata=partial_of(ModelConfig))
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
        if self.dataset.name not in TEST_SETS:
            raise ConfigError(
                f"dataset.name={self.dataset.name!r}; test sets: {sorted(TEST_SETS)}", "dataset.name"
            )
        self.loader_config()
        if self.runtime not in RUNTIMES:
            raise ConfigError(f"runtime={self.runtime!r}; expected one of {RUNTIMES}", "runtime")
        if (self.runtime == "onnxruntime") != (self.onnx_model is not None):
            raise ConfigError(
                "runtime=onnxruntime and onnx_model=/path/to/model.onnx go together", "onnx_model"
            )
        if self.runtime == "onnxruntime":
            from .onnx_network import import_onnxruntime

            import_onnxruntime()  # a missing extra is an error before any data is read
            return  # the weights are the export's
        self.weights.check_trained_network()

    def loader_config(self) -> MVSDataConfig:
        """The test set's typed loader config (``num_views``, ``root``, ... as the loader's dataclass has
        them), ``mode`` defaulting to the loader's deterministic one ("test", or "val" where it has none).

        Raises:
            ConfigError: an unknown, wrongly typed or missing field, naming its key (``dataset.scnas``).
        """
        return inference_dataset_config(self.dataset)[1]


def load_inference_config(
    path: str | Path | None, overrides: list[str] | None = None, check: bool = True
) -> InferenceConfig:
    """The run config: defaults < YAML < overrides.

    ``path`` is a YAML file or a shipped preset (``dtu_test``, ``configs/dtu_test.yaml``: see
    :func:`monomvsnet.config.resources.preset_path`). With ``check=False`` the config is returned unchecked,
    for a caller that completes it (``dataclasses.replace``); :func:`.runner.run_inference` checks it.

    Raises:
        ConfigError: unknown keys, wrong types, or the problems :meth:`InferenceConfig.validate` finds.
    """
    cfg = load_config(InferenceConfig, preset_path(path) if path is not None else None, overrides)
    if check:
        cfg.validate()
    elif cfg.dataset.name in DATASETS:  # the loader fields, as soon as the loader is known
        dataset_config(cfg.dataset, "dataset", required=False)
    return cfg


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


def confidence_mode(cfg: InferenceConfig, scan: str) -> str:
    """``cfg.confidence``, or "final" for a scan listed in ``confidence_final_scenes``."""
    return "final" if scan in cfg.confidence_final_scenes else cfg.confidence
