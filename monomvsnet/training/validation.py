"""Validation and logging of a :class:`~monomvsnet.training.trainer.Trainer`: the batch helpers that the
training step shares with validation, the TensorBoard writer's scalars and images (:class:`Summaries`)
and the validation pass with the best value so far (:class:`Validator`). The Trainer constructs one of
each and hands them only what they use.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections.abc import Callable, Sequence

import torch
import torch.distributed as tdist
from torch.utils.data import DataLoader

from ..utils.distributed import DistInfo

logger = logging.getLogger(__name__)


def to_device(x, device: torch.device):
    """Tensors of a (nested) batch moved to ``device``; other values as they are."""
    if isinstance(x, torch.Tensor):
        return x.to(device, non_blocking=True)
    if isinstance(x, dict):
        return {k: to_device(v, device) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(to_device(v, device) for v in x)
    return x


def scalars(d: dict) -> dict[str, torch.Tensor]:
    """The one-element tensors of ``d`` (losses, metrics), detached, as float32."""
    return {k: v.detach().float() for k, v in d.items() if isinstance(v, torch.Tensor) and v.numel() == 1}


def forward(net: torch.nn.Module, batch: dict, model_inputs: Sequence[str]) -> dict:
    """``net`` called with the batch's ``model_inputs`` (those it has) as keyword arguments."""
    return net(**{k: batch[k] for k in model_inputs if k in batch})


def autocast(device: torch.device, dtype: torch.dtype | None) -> contextlib.AbstractContextManager:
    """Mixed precision in ``dtype`` on ``device``'s type, or a disabled autocast for None (float32)."""
    return torch.autocast(device.type, dtype, enabled=dtype is not None)


class Summaries:
    """The run's TensorBoard scalars and images: written once :attr:`writer` is set (rank 0, when the run
    folder is open), a no-op before and on the other ranks.

    Args:
        samples_per_step: samples of one optimiser step over all ranks (for ``train/samples_per_second``).
        visuals_fn: ``(pred, batch) -> {name: [C, H, W] in [0, 1]}`` images to log, or None.
    """

    def __init__(self, samples_per_step: int, visuals_fn: Callable[[dict, dict], dict] | None = None) -> None:
        self.writer = None
        self.samples_per_step = samples_per_step
        self.visuals_fn = visuals_fn
        self._tic, self._tic_step = time.perf_counter(), 0

    def scalars(self, split: str, values: dict[str, float], step: int, **extra: float) -> None:
        """``{split}/{name}`` of each value at ``step``; the ``train`` split adds the sample rate since
        its previous call."""
        if self.writer is None:
            return
        for k, v in {**values, **extra}.items():
            self.writer.add_scalar(f"{split}/{k}", v, step)
        if split == "train":
            now = time.perf_counter()
            rate = (step - self._tic_step) * self.samples_per_step
            self.writer.add_scalar("train/samples_per_second", rate / max(now - self._tic, 1e-9), step)
            self._tic, self._tic_step = now, step

    def scalar(self, tag: str, value: float, step: int) -> None:
        """One scalar under its full tag."""
        if self.writer is not None:
            self.writer.add_scalar(tag, value, step)

    def images(self, split: str, pred: dict, batch: dict, step: int) -> None:
        """The images of ``visuals_fn(pred, batch)`` under ``{split}/{name}``."""
        if self.writer is None or self.visuals_fn is None:
            return
        for name, image in self.visuals_fn(pred, batch).items():
            self.writer.add_image(f"{split}/{name}", image.detach().float().cpu(), step)

    def flush(self) -> None:
        if self.writer is not None:
            self.writer.flush()

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


class Validator:
    """Mean losses and metrics over the validation set (all ranks), and whether they improve the best
    value of the run's selection metric.

    Args:
        model: the network (not its DDP wrapper): evaluated in eval mode, left in training mode.
        loader: this rank's shard of the validation set, or None (no validation).
        loss_fn: ``(pred, batch) -> dict``; its ``generator`` attribute, if any, is reseeded with ``seed``
            for each pass and restored after it.
        metrics_fn: ``(pred, batch) -> dict`` of further scalars, or None.
        summaries: where the means (``val/``) and the first batch's images go.
        dist: this process's place in the process group.
        model_inputs: batch keys passed to the model; the first one's length is the batch size.
        amp_dtype: the autocast dtype of the forward, or None for float32.
        seed: the loss generator's seed of this rank's validation stream.
        best_metric, best_mode: the key of the means that selects ``best.pt``, and "min" or "max".
    """

    def __init__(
        self,
        model: torch.nn.Module,
        loader: DataLoader | None,
        loss_fn: Callable[[dict, dict], dict],
        metrics_fn: Callable[[dict, dict], dict] | None,
        summaries: Summaries,
        dist: DistInfo,
        model_inputs: Sequence[str],
        amp_dtype: torch.dtype | None,
        seed: int,
        best_metric: str,
        best_mode: str,
    ) -> None:
        self.model, self.loader, self.loss_fn, self.metrics_fn = model, loader, loss_fn, metrics_fn
        self.summaries, self.dist, self.model_inputs = summaries, dist, tuple(model_inputs)
        self.amp_dtype, self.seed = amp_dtype, seed
        self.best_metric, self.best_mode = best_metric, best_mode
        self.best: float | None = None

    @torch.no_grad()
    def validate(self, step: int, epoch: int) -> dict[str, float] | None:
        """The means of one pass, logged under ``val/`` at ``step``; None without a validation set."""
        if self.loader is None:
            return None
        device = self.dist.device
        if self.dist.enabled:  # evaluate the weights that are saved: rank 0's BN statistics
            for buf in self.model.buffers():
                tdist.broadcast(buf, 0)
        gen = getattr(self.loss_fn, "generator", None)
        saved = gen.get_state() if gen is not None else None
        if gen is not None:
            gen.manual_seed(self.seed)
        self.model.eval()
        sums: dict[str, float] = {}
        counts: dict[str, int] = {}
        try:
            for i, batch in enumerate(self.loader):
                batch = to_device(batch, device)
                with autocast(device, self.amp_dtype):
                    pred = forward(self.model, batch, self.model_inputs)
                    values = scalars(self.loss_fn(pred, batch))
                values.update(scalars(self.metrics_fn(pred, batch)) if self.metrics_fn else {})
                n = len(batch[self.model_inputs[0]])
                for k, v in zip(values, torch.stack(list(values.values())).tolist()):
                    ok = math.isfinite(v)
                    sums[k] = sums.get(k, 0.0) + (v * n if ok else 0.0)
                    counts[k] = counts.get(k, 0) + (n if ok else 0)
                if i == 0:
                    self.summaries.images("val", pred, batch, step)
        finally:
            if gen is not None:
                gen.set_state(saved)
            self.model.train()
        keys = sorted(sums)
        totals = torch.tensor([sums[k] for k in keys] + [counts[k] for k in keys], dtype=torch.float64)
        if self.dist.enabled:
            totals = totals.to(device)
            tdist.all_reduce(totals)
        totals = totals.tolist()
        means = {k: totals[i] / c if (c := totals[len(keys) + i]) else math.nan for i, k in enumerate(keys)}
        self.summaries.scalars("val", means, step)
        logger.info(
            "validation after epoch %d: %s", epoch, ", ".join(f"{k} {v:.4g}" for k, v in means.items())
        )
        return means

    def improves(self, means: dict[str, float] | None) -> bool:
        """Whether ``means`` hold a finite selection metric better than the best so far (now the best)."""
        value = None if means is None else means.get(self.best_metric)
        if value is None or not math.isfinite(value):
            return False
        if self.best is None or (value < self.best if self.best_mode == "min" else value > self.best):
            self.best = value
            return True
        return False
