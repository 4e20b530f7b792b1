"""Validation and logging of a :class:`~monomvsnet.training.trainer.Trainer`: the batch helpers that the
training step shares with validation, the validation pass (means over all ranks) and the TensorBoard
scalars and images.
"""

from __future__ import annotations

import logging
import math
import time

import torch
import torch.distributed as tdist

from ..utils.distributed import STREAM_VAL, derive_seed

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


class ValidationMixin:
    """The validation and TensorBoard methods of :class:`~monomvsnet.training.trainer.Trainer`, which sets
    the attributes they use."""

    @torch.no_grad()
    def validate(self) -> dict[str, float] | None:
        """Mean losses and metrics over the validation set (all ranks), logged under ``val/``."""
        if self.val_loader is None:
            return None
        if self.dist.enabled:  # evaluate the weights that are saved: rank 0's BN statistics
            for buf in self.model.buffers():
                tdist.broadcast(buf, 0)
        gen = getattr(self.loss_fn, "generator", None)
        saved = gen.get_state() if gen is not None else None
        if gen is not None:
            gen.manual_seed(derive_seed(self.cfg.train.seed, self.dist.rank, STREAM_VAL))
        self.model.eval()
        sums: dict[str, float] = {}
        counts: dict[str, int] = {}
        try:
            for i, batch in enumerate(self.val_loader):
                batch = to_device(batch, self.device)
                with self._autocast():
                    pred = self._forward(self.model, batch)
                    values = scalars(self.loss_fn(pred, batch))
                values.update(scalars(self.metrics_fn(pred, batch)) if self.metrics_fn else {})
                n = len(batch[self.model_inputs[0]])
                for k, v in zip(values, torch.stack(list(values.values())).tolist()):
                    ok = math.isfinite(v)
                    sums[k] = sums.get(k, 0.0) + (v * n if ok else 0.0)
                    counts[k] = counts.get(k, 0) + (n if ok else 0)
                if i == 0:
                    self._log_images("val", pred, batch)
        finally:
            if gen is not None:
                gen.set_state(saved)
            self.net.train()
        keys = sorted(sums)
        totals = torch.tensor([sums[k] for k in keys] + [counts[k] for k in keys], dtype=torch.float64)
        if self.dist.enabled:
            totals = totals.to(self.device)
            tdist.all_reduce(totals)
        totals = totals.tolist()
        means = {k: totals[i] / c if (c := totals[len(keys) + i]) else math.nan for i, k in enumerate(keys)}
        self._log_scalars("val", means)
        logger.info(
            "validation after epoch %d: %s", self.epoch, ", ".join(f"{k} {v:.4g}" for k, v in means.items())
        )
        return means

    def _log_scalars(self, split: str, values: dict[str, float], **extra: float) -> None:
        if self.writer is None:
            return
        for k, v in {**values, **extra}.items():
            self.writer.add_scalar(f"{split}/{k}", v, self.step)
        if split == "train":
            now = time.perf_counter()
            rate = (self.step - self._tic_step) * self.cfg.train.batch_size * self.dist.world_size
            self.writer.add_scalar("train/samples_per_second", rate / max(now - self._tic, 1e-9), self.step)
            self._tic, self._tic_step = now, self.step

    def _log_images(self, split: str, pred: dict, batch: dict) -> None:
        if self.writer is None or self.visuals_fn is None:
            return
        for name, image in self.visuals_fn(pred, batch).items():
            self.writer.add_image(f"{split}/{name}", image.detach().float().cpu(), self.step)
