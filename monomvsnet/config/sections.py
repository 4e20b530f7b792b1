"""The config sections that training and inference share, with the same names in both.

    data.train / data.val (training), dataset (inference)   DatasetSection: a loader and its fields
    weights                                                 WeightsSection: checkpoint, mono, edge, random
    compute                                                 ComputeSection: device, autocast, threads,
                                                            and how the network runs

A :class:`DatasetSection` is ``name`` plus the fields of that loader's config dataclass written flat
beside it (``data.train.root=...``, ``dataset.num_views=5``). Which fields exist depends on the
loader, so they are type-checked against its config class (:data:`monomvsnet.data.registry.DATASETS`)
once ``name`` is known, by :func:`dataset_config`; an unknown or wrongly typed field is an error naming
its dotted key. A ``null`` value for a field that does not take ``null`` leaves the loader's default.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from .io import ConfigError

DEVICES = ("auto", "cpu", "cuda")


AUTOCAST_MODES = ("none", "bf16", "fp16")


@dataclass
class DatasetSection:
    """One dataset: a loader of :data:`monomvsnet.data.registry.DATASETS` and its config fields.

    In YAML and on the command line the loader's fields sit beside ``name`` (``root``, ``scans``,
    ``num_views``, ``mode``, ``lights``, ...); in Python they are the ``fields`` mapping. A mapping given
    as one value (``data.train={root: /x, scans: [scan1]}``) replaces the loader fields as a whole
    (``name`` stays unless the mapping gives it); dotted keys merge one field at a time.
    """

    name: str = ""  # a DATASETS key; data.val defaults to data.train's
    # The loader's own fields, flat beside name in YAML (config_io's "extra" section field).
    fields: dict[str, Any] = field(default_factory=dict, metadata={"extra": True})

    def replace(self, **fields: Any) -> DatasetSection:
        """A copy with ``fields`` set (``name=...`` sets the loader)."""
        name = fields.pop("name", self.name)
        return DatasetSection(name, {**self.fields, **fields})


@dataclass
class WeightsSection:
    """Where the network's weights come from (``weights.*`` in training and inference).

    ``random`` means one thing in both: go without the weight files that a run otherwise requires.
    Which files those are differs, so its effect does too:

    * training needs the frozen backbones (``mono`` and ``edge``, or a ``checkpoint`` that holds
      them); ``random=true`` trains with random frozen backbones instead and excludes ``mono`` and
      ``edge``. The trained part starts from random weights (``train.seed``) anyway, unless
      ``checkpoint`` is set.
    * inference needs the trained network (``checkpoint``); ``random=true`` runs the untrained network
      instead and excludes ``checkpoint``; ``mono`` and ``edge``, if set, are still loaded.

    Both are meant for tests and demos and are warned about loudly.
    """

    # Whole-model checkpoint, ours or the authors' dtu_best.ckpt / bld_best.ckpt. Training: the
    # network is initialised from it (fine-tuning); inference: the trained network. It holds the
    # backbones too, so mono and edge are then optional.
    checkpoint: str | None = None
    mono: str | None = (
        None  # Depth Anything V2 depth_anything_v2_vit{s,b,l}.pth; loaded over the checkpoint's
    )
    edge: str | None = None  # TEED_model.pth; loaded over the checkpoint's
    random: bool = False  # go without the required weight files (see the class docstring)

    def check_trained_network(self, prefix: str = "weights") -> None:
        """Inference's rule: the trained network comes from ``checkpoint``, or ``random=true`` runs it
        untrained.

        The one place of this check: the inference config runs it before any file is read, and the
        builder (:func:`monomvsnet.models.checkpoint.build_model`) for a caller that skipped the config.

        Raises:
            ConfigError: neither or both of them, naming the ``weights.*`` key to set.
        """
        if self.checkpoint is not None and self.random:
            raise ConfigError(
                f"{prefix}.checkpoint and {prefix}.random=true exclude each other", f"{prefix}.random"
            )
        if self.checkpoint is None and not self.random:
            raise ConfigError(
                f"no weights: set {prefix}.checkpoint=/path/to/model.ckpt (ours, or the authors' "
                f"dtu_best.ckpt / bld_best.ckpt), or {prefix}.random=true for an untrained smoke run",
                f"{prefix}.checkpoint",
            )


@dataclass
class ComputeSection:
    """Where and how the network runs (``compute.*`` in training and inference).

    ``fast_kernels``, ``fpn_decode_chunk`` and ``stream_sources`` choose how the network is computed, not
    what: they reach the model's execution policy (:mod:`monomvsnet.models.execution`) and are not stored
    in checkpoints.
    """

    device: str = "auto"  # "auto" (CUDA when available, else CPU), "cpu" or "cuda"
    # Mixed precision on CUDA: "bf16" or "fp16" (training adds a GradScaler to fp16; inference writes
    # float32 outputs either way). On the CPU a request is logged as a warning and float32 is used.
    autocast: str = "none"
    threads: int = 0  # torch CPU threads (0 = torch's default)
    # CPU, float32: the cost regularisers' 3-D convolutions through oneDNN, the (1, 3, 3) ones as 2-D
    # convolutions over the depth slices, and the FPN in channels-last memory (same maths, summation order
    # differs by about 1e-6 relative; 6-9x faster than PyTorch's batch-1 conv3d kernel). False: PyTorch's
    # own dispatch.
    fast_kernels: bool = True
    # Run the FPN decoder's two finest levels on this many images at a time. 0 = automatic: one image at
    # a time without autograd for images of 256x256 pixels and more (inference: the full-resolution
    # 64-channel maps of all views would otherwise dominate peak memory, more than twice as high), all
    # images at once with autograd (training keeps every image's maps for backward anyway). N >= 1
    # forces N images at a time (N >= B*V: all at once). The features are the same either way.
    fpn_decode_chunk: int = 0
    # Inference on the CPU: make each source view's features again at every stage instead of keeping
    # them, so that the peak memory hardly grows with the number of views (the same outputs, more time:
    # docs/many-views.md). No effect with autograd, on a GPU, or where the FPN decodes all images at once.
    stream_sources: bool = False

    def validate(self, prefix: str = "compute") -> None:
        """Raise ConfigError naming the key of an impossible value."""
        if self.device not in DEVICES:
            raise ConfigError(
                f"{prefix}.device={self.device!r}; expected one of {DEVICES}", f"{prefix}.device"
            )
        if self.autocast not in AUTOCAST_MODES:
            raise ConfigError(
                f"{prefix}.autocast={self.autocast!r}; expected one of {AUTOCAST_MODES}", f"{prefix}.autocast"
            )
        if self.threads < 0:
            raise ConfigError(f"{prefix}.threads={self.threads} must be >= 0", f"{prefix}.threads")
        if self.fpn_decode_chunk < 0:
            raise ConfigError(
                f"{prefix}.fpn_decode_chunk={self.fpn_decode_chunk} must be >= 0 (0 = automatic)",
                f"{prefix}.fpn_decode_chunk",
            )
        if self.device == "cuda":
            import torch

            if not torch.cuda.is_available():
                raise ConfigError(
                    f"{prefix}.device=cuda but CUDA is not available (use auto or cpu)", f"{prefix}.device"
                )
