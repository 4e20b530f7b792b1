"""One dataset-agnostic trainer: epochs of steps, DDP through torchrun, AMP, TensorBoard, exact resume.

    python train.py --config configs/dtu.yaml data.train.root=/path/to/dtu_training ...
    monomvsnet-train --config dtu data.train.root=/path/to/dtu_training ...   # installed package
    torchrun --nproc_per_node=4 train.py --config configs/dtu.yaml ...
    python train.py --resume outputs/train/dtu

:class:`Trainer` knows no MVS: it calls ``model(**batch[k] for k in model_inputs)``, logs every scalar
of ``loss_fn(pred, batch)`` (``"total"`` is minimised) and of ``metrics_fn``, and the images of
``visuals_fn``. :func:`~monomvsnet.training.run.build_trainer` wires the MVS pieces (model, loss, metrics,
datasets) from a :class:`~monomvsnet.training.config.RunConfig`.

Randomness: the model is initialised from ``train.seed`` on every rank (DDP also broadcasts rank 0's
weights); everything else draws from per-rank streams derived from ``(train.seed, rank, stream)``:
the global torch/NumPy/Python RNGs, the loss's ``torch.Generator`` (RC pair sampling) and the
DataLoader's generator. The data order is a permutation of ``(train.seed, epoch)`` split over the ranks
(DistributedSampler's), and a dataset sample depends on ``(its seed, epoch, index)`` only.

Exact resume: a checkpoint holds model, optimizer, scheduler, scaler, epoch, step, the position in the
epoch, the best validation value, every rank's RNG states and the resolved config. ``--resume RUN_DIR``
rebuilds everything from ``RUN_DIR/config.yaml``, skips the consumed part of the epoch's permutation
(without loading it) and restores the RNGs, so the following steps are those of an uninterrupted run.

Failure behaviour (see also :mod:`monomvsnet.utils.atomic`):

* Nothing is written to the run folder before the model is built and, on ``--resume``, the checkpoint
  loaded into it: overrides that do not fit the checkpoint (``model.group_channels=...``) fail with
  RUN_DIR untouched. ``config.yaml`` and every checkpoint are written atomically.
* A new run into a folder that holds one (config.yaml or checkpoints) is refused unless
  ``log.overwrite=true``: then the earlier run is moved to ``RUN_DIR/.previous-run/`` at the start and
  deleted once the new run has saved its first checkpoint.
* ``--resume`` takes the newest step checkpoint; an unreadable one (truncated, corrupt) is renamed to
  ``*.pt.corrupt`` and the next older one is used, with a warning naming both.
* SIGINT or SIGTERM lets the current step finish, saves a checkpoint and raises
  :class:`TrainingInterrupted` (a KeyboardInterrupt: exit status 130 under the CLI) after a log line
  naming the checkpoint; ``--resume`` continues exactly. A second signal (more than 2 s after the
  first) aborts at once, without a checkpoint. Under DDP the ranks agree on the stop every step (an
  all-reduce of the flag), so all of them stop after the same step and save one checkpoint together;
  torchrun forwards SIGINT/SIGTERM to its workers and kills them if they take longer than its
  shutdown timeout (30 s), so a checkpoint that takes longer to write is lost (the previous one stays).
* A kill (SIGKILL, power loss) loses the steps since the last checkpoint; temporaries it leaves are
  removed at the next start.
"""

from __future__ import annotations

import bisect
import contextlib
import logging
import math
import os
import re
import signal
import threading
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from functools import partial
from pathlib import Path

import torch
import torch.distributed as tdist
from torch.nn.parallel import DistributedDataParallel
from torch.optim.lr_scheduler import LambdaLR
from torch.utils.data import DataLoader, Dataset
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from ..config.io import ConfigError, save_yaml, to_dict
from ..models.checkpoint import RANDOM_BACKBONES_WARNING, atomic_torch_save
from ..models.weights import check_and_load_state_dict
from ..utils.atomic import remove_dir, remove_stale_temporaries
from ..utils.distributed import (
    STREAM_LOADER,
    STREAM_LOSS,
    STREAM_VAL,
    DistInfo,
    ShardSampler,
    capture_rng_state,
    derive_seed,
    gather_objects,
    mean_over_ranks,
    restore_rng_state,
    seed_process,
)
from .config import (
    PREVIOUS_RUN,
    RunConfig,
    check_run_dir,
    earlier_run,
)

logger = logging.getLogger(__name__)


MODEL_INPUTS = ("images", "intrinsics", "extrinsics", "depth_range", "edge_images")


STEP_CHECKPOINT = re.compile(r"^step_(\d+)\.pt$")


SIGNAL_REPEAT_S = 2.0  # a second SIGINT/SIGTERM sooner than this is the same stop request, not "abort now"


def warmup_multistep(
    steps_per_epoch: int, milestones: Sequence[int], gamma: float, warmup_iters: int, warmup_factor: float
) -> Callable[[int], float]:
    """LR factor of iteration ``it`` (the authors' WarmupMultiStepLR, stepped every iteration): linear
    warm-up from ``warmup_factor`` to 1 over ``warmup_iters`` iterations, times ``gamma`` per milestone
    epoch reached (``it >= epoch x steps``)."""
    steps = [m * steps_per_epoch for m in milestones]

    def factor(it: int) -> float:
        alpha = it / warmup_iters if it < warmup_iters else 1.0
        return (warmup_factor * (1.0 - alpha) + alpha) * gamma ** bisect.bisect_right(steps, it)

    return factor


def to_device(x, device: torch.device):
    """Tensors of a (nested) batch moved to ``device``; other values as they are."""
    if isinstance(x, torch.Tensor):
        return x.to(device, non_blocking=True)
    if isinstance(x, dict):
        return {k: to_device(v, device) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(to_device(v, device) for v in x)
    return x


class TrainingInterrupted(KeyboardInterrupt):
    """SIGINT/SIGTERM stopped the run after a checkpoint; the message names it and how to resume."""


def _scalars(d: dict) -> dict[str, torch.Tensor]:
    return {k: v.detach().float() for k, v in d.items() if isinstance(v, torch.Tensor) and v.numel() == 1}


class Trainer:
    """Epoch/step loop with DDP, AMP, gradient clipping, a NaN guard, TensorBoard and checkpoints.

    Args:
        cfg: the run configuration (``train``, ``log`` and ``data.num_workers`` are used here).
        model: the initialised network; its ``requires_grad`` parameters are trained, and every one of
            them must receive a gradient (DDP runs without ``find_unused_parameters``).
        loss_fn: ``(pred, batch) -> dict`` whose ``"total"`` is minimised; its ``generator``
            attribute, if any, is checkpointed and reseeded for each validation.
        train_set, val_set: map-style datasets of dict samples; ``set_epoch(e)`` is called if present.
        metrics_fn: ``(pred, batch) -> dict`` of further scalars to log.
        visuals_fn: ``(pred, batch) -> {name: [C, H, W] in [0, 1]}`` images to log.
        model_inputs: batch keys passed to the model as keyword arguments.
        dist: this process's place in the process group.
    """

    def __init__(
        self,
        cfg: RunConfig,
        model: torch.nn.Module,
        loss_fn: Callable[[dict, dict], dict],
        train_set: Dataset,
        val_set: Dataset | None = None,
        metrics_fn: Callable[[dict, dict], dict] | None = None,
        visuals_fn: Callable[[dict, dict], dict] | None = None,
        model_inputs: Sequence[str] = MODEL_INPUTS,
        dist: DistInfo | None = None,
    ) -> None:
        self.cfg, t = cfg, cfg.train
        self.dist = dist = dist or DistInfo()
        self.device = dist.device
        self.model = model.to(self.device)
        self.loss_fn, self.metrics_fn, self.visuals_fn = loss_fn, metrics_fn, visuals_fn
        self.model_inputs = tuple(model_inputs)
        self.train_set, self.val_set = train_set, val_set
        self.named_params = [(n, p) for n, p in self.model.named_parameters() if p.requires_grad]
        self.params = [p for _, p in self.named_params]
        self.optimizer = torch.optim.Adam(self.params, t.lr, betas=t.betas, weight_decay=t.weight_decay)
        ids = [dist.local_rank] if self.device.type == "cuda" else None
        self.net = (
            DistributedDataParallel(self.model, ids, find_unused_parameters=False)
            if dist.enabled
            else self.model
        )

        amp = cfg.compute.autocast
        if amp != "none" and self.device.type != "cuda":
            logger.warning("compute.autocast=%s needs CUDA; training on %s in float32", amp, self.device)
            amp = "none"
        self.amp_dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(amp)
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=amp == "fp16")

        bs, workers = t.batch_size, cfg.data.num_workers
        self.sampler = ShardSampler(train_set, dist.world_size, dist.rank, t.seed)
        self.steps_per_epoch = len(self.sampler) // bs
        if self.steps_per_epoch == 0:
            raise ConfigError(
                f"train.batch_size={bs}: {len(train_set)} training samples give {len(self.sampler)} per "
                f"process ({dist.world_size} processes), less than one batch"
            )
        if val_set is not None and len(val_set) < dist.world_size:
            raise ConfigError(f"data.val: {len(val_set)} samples, fewer than the {dist.world_size} processes")
        self.loader_generator = torch.Generator()
        loader = partial(DataLoader, num_workers=workers, pin_memory=self.device.type == "cuda")
        self.train_loader = loader(
            train_set, bs, sampler=self.sampler, drop_last=True, generator=self.loader_generator
        )
        self.val_loader = None
        if val_set is not None:
            shard = list(range(dist.rank, len(val_set), dist.world_size))  # no padding: exact means
            self.val_loader = loader(val_set, bs, sampler=shard, generator=self.loader_generator)
        factor = warmup_multistep(
            self.steps_per_epoch, t.milestones, t.lr_gamma, t.warmup_iters, t.warmup_factor
        )
        self.scheduler = LambdaLR(self.optimizer, factor)

        self.epoch = self.step = self.step_in_epoch = self.nonfinite_run = 0
        self.best: float | None = None
        self.history: list[dict[str, float]] = []  # one record per step of this process
        self._grads_checked = False
        self._tic, self._tic_step = time.perf_counter(), 0
        self.run_dir = Path(cfg.log.run_dir)
        # The run folder is written from fit() on (after a resume's checkpoint has loaded), not here.
        self.writer = None
        self.resumed = False  # load_state_dict() was called
        self._opened = False
        self._previous: Path | None = None  # the earlier run, moved aside until our first checkpoint
        self._stop_signal: int | None = None
        self._saved_step: int | None = None
        self._seed()

    # ------------------------------------------------------------------ randomness
    def _generators(self) -> dict[str, torch.Generator]:
        gens = {"loader": self.loader_generator}
        if getattr(self.loss_fn, "generator", None) is not None:
            gens["loss"] = self.loss_fn.generator
        return gens

    def _seed(self) -> None:
        streams = {"loader": STREAM_LOADER, "loss": STREAM_LOSS}
        gens = {k: (g, streams[k]) for k, g in self._generators().items()}
        seed_process(self.cfg.train.seed, self.dist.rank, gens)

    # ------------------------------------------------------------------ loop
    def fit(self) -> list[dict[str, float]]:
        """Train until ``train.epochs`` (or ``train.max_steps``); returns this process's step records.

        Raises:
            TrainingInterrupted: SIGINT/SIGTERM; a checkpoint of the last finished step was saved first.
        """
        if self.dist.is_main and not self._opened:
            self.open_run_dir()
        try:
            with self._stop_on_signals():
                self._fit()
        except BaseException:
            if self._previous is not None:
                logger.warning(
                    "this run saved no checkpoint: the earlier run it replaces is still in %s", self._previous
                )
            raise
        return self.history

    def open_run_dir(self) -> None:
        """Rank 0, before the first step: stale temporaries out, the earlier run aside (log.overwrite),
        then config.yaml (atomically) and the TensorBoard writer.

        Raises:
            ConfigError: a new run into a folder that holds one, without ``log.overwrite=true``.
        """
        self._opened = True
        run, folder = self.run_dir, self.run_dir / "checkpoints"
        remove_stale_temporaries(run)
        remove_stale_temporaries(folder)
        if not self.resumed:
            check_run_dir(self.cfg.log)
            if earlier_run(run) or (run / PREVIOUS_RUN).exists():
                self._move_previous_run_aside()
        folder.mkdir(parents=True, exist_ok=True)
        save_yaml(self.cfg, run / "config.yaml")
        self.writer = SummaryWriter(str(run / "tb"))
        if self.cfg.weights.random:
            self.writer.add_text("warnings/random_backbones", RANDOM_BACKBONES_WARNING, 0)

    def _move_previous_run_aside(self) -> None:
        """log.overwrite=true: the earlier config.yaml, checkpoints/ and tb/ into RUN/.previous-run/."""
        run = self.run_dir
        previous = run / PREVIOUS_RUN
        parts = ("config.yaml", "checkpoints", "tb")
        if previous.exists():
            if list_checkpoints(run) or (run / "checkpoints" / "best.pt").exists():
                remove_dir(previous)  # what is in the run folder now is newer: keep that one
            else:  # an overwrite run that died before its first checkpoint: the real run is the aside one
                for name in parts:
                    remove_dir(run / name)
                self._previous = previous
                return
        previous.mkdir(parents=True)
        for name in parts:
            if (run / name).exists():
                os.replace(run / name, previous / name)
        self._previous = previous
        logger.warning(
            "log.overwrite=true: moved the earlier run in %s (config.yaml, checkpoints/, tb/) to %s; it is "
            "deleted once this run has saved its first checkpoint",
            run,
            previous,
        )

    @contextlib.contextmanager
    def _stop_on_signals(self) -> Iterator[None]:
        """SIGINT/SIGTERM request a stop at the next step boundary (main thread only; else a no-op)."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

        first = [0.0]

        def request_stop(signum, frame) -> None:
            if self._stop_signal is not None:
                # A copy of the same stop (a terminal's Ctrl-C reaches torchrun and its workers, and
                # torchrun forwards it once more) arrives at once: ignored. A later one: stop now.
                if time.monotonic() - first[0] < SIGNAL_REPEAT_S:
                    return
                raise KeyboardInterrupt(f"{signal.Signals(signum).name} received twice")
            self._stop_signal, first[0] = signum, time.monotonic()
            logger.warning(
                "%s received: stopping after this step with a checkpoint (send it again to stop at once, "
                "without one)",
                signal.Signals(signum).name,
            )

        for s in previous:
            signal.signal(s, request_stop)
        try:
            yield
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)

    def _stop_requested(self) -> bool:
        """Whether any rank got SIGINT/SIGTERM (a collective call under DDP, made after every step)."""
        flag = self._stop_signal is not None
        if self.dist.enabled:
            t = torch.tensor([int(flag)], dtype=torch.int32, device=self.device)
            tdist.all_reduce(t, op=tdist.ReduceOp.MAX)
            flag = bool(t.item())
        return flag

    def _interrupt(self, improved: bool = False) -> None:
        """Save a checkpoint of the last finished step (unless just saved) and raise TrainingInterrupted."""
        path = self.run_dir / "checkpoints" / f"step_{self.step:08d}.pt"
        if self._saved_step != self.step:
            path = self.save_checkpoint(improved)
        name = signal.Signals(self._stop_signal).name if self._stop_signal else "a signal on another rank"
        message = (
            f"stopped by {name} after step {self.step}: saved {path}; continue with: "
            f"python train.py --resume {self.run_dir}"
        )
        logger.warning("%s", message)
        raise TrainingInterrupted(message)

    def _batches(self) -> Iterator[dict]:
        """The train loader's batches; a loader failure after a stop request (DataLoader workers ended by
        the same Ctrl-C) ends the epoch's iteration instead of failing the run."""
        it = iter(self.train_loader)
        while True:
            try:
                batch = next(it)
            except StopIteration:
                return
            except Exception:
                if self._stop_signal is None or self.dist.enabled:
                    raise
                logger.warning("the data loader stopped after the stop request; saving the last step")
                self._interrupt()
            yield batch

    def _fit(self) -> None:
        t = self.cfg.train
        max_steps = t.max_steps if t.max_steps is not None else math.inf
        trained, total = sum(p.numel() for p in self.params), sum(p.numel() for p in self.model.parameters())
        world = f"{self.dist.world_size} x {self.device}"
        batch = f"{t.batch_size} x {self.dist.world_size} samples"
        logger.info(
            "training %d of %d parameters on %s: %d steps/epoch of %s, amp %s",
            *(trained, total, world, self.steps_per_epoch, batch, self.amp_dtype or "off"),
        )
        # One bar over the whole run (to max_steps or the last epoch), so that its remaining time is the
        # run's; the description names the epoch.
        total = min(max_steps, t.epochs * self.steps_per_epoch)
        show = self.dist.is_main and self.cfg.log.progress
        bar = tqdm(total=total, initial=self.step, unit="step", disable=not show)
        with bar, logging_redirect_tqdm():  # log lines above the bar; closed before an error propagates
            while self.epoch < t.epochs and self.step < max_steps:
                self._run_epoch(bar, max_steps)
        if self.writer is not None:
            self.writer.flush()

    def _run_epoch(self, bar: tqdm, max_steps: float) -> None:
        cfg, bs = self.cfg, self.cfg.train.batch_size
        if hasattr(self.train_set, "set_epoch"):
            self.train_set.set_epoch(self.epoch)
        self.sampler.set_epoch(self.epoch, start=self.step_in_epoch * bs)
        self.net.train()
        bar.set_description(f"epoch {self.epoch + 1}/{cfg.train.epochs}")
        self._run_steps(bar, max_steps)

    def _run_steps(self, bar: tqdm, max_steps: float) -> None:
        cfg = self.cfg
        for batch in self._batches():
            record = self.train_step(batch)
            bar.update(1)
            bar.set_postfix(loss=f"{record['total']:.4f}", lr=f"{record['lr']:.2e}")
            epoch_done = self.step_in_epoch == self.steps_per_epoch
            improved = False
            if epoch_done:
                self.epoch, self.step_in_epoch = self.epoch + 1, 0
                improved = self._update_best(self.validate())
            stop = self.step >= max_steps
            every = cfg.log.checkpoint_every
            if epoch_done or stop or (every and self.step % every == 0):
                self.save_checkpoint(improved)
            if self._stop_requested():  # SIGINT/SIGTERM on any rank
                self._interrupt(improved)
            if epoch_done or stop:
                break

    def _autocast(self):
        return torch.autocast(self.device.type, self.amp_dtype, enabled=self.amp_dtype is not None)

    def _forward(self, net: torch.nn.Module, batch: dict) -> dict:
        return net(**{k: batch[k] for k in self.model_inputs if k in batch})

    def train_step(self, batch: dict) -> dict[str, float]:
        """One optimiser step (skipped when the loss or gradient is not finite); returns its record."""
        t = self.cfg.train
        batch = to_device(batch, self.device)
        lr = self.optimizer.param_groups[0]["lr"]
        with self._autocast():
            pred = self._forward(self.net, batch)
            losses = self.loss_fn(pred, batch)
        self.optimizer.zero_grad(set_to_none=True)
        self.scaler.scale(losses["total"]).backward()
        if not self._grads_checked:
            self._check_every_parameter_has_grad()
        self.scaler.unscale_(self.optimizer)
        norm = torch.nn.utils.clip_grad_norm_(self.params, t.grad_clip if t.grad_clip > 0 else math.inf)
        # fp16: the GradScaler itself skips steps with overflowing gradients and lowers its scale.
        finite = torch.isfinite(losses["total"].detach()) & (torch.isfinite(norm) | self.scaler.is_enabled())
        if self.dist.enabled:  # all ranks must take the same decision
            finite = finite.to(torch.int32)
            tdist.all_reduce(finite, op=tdist.ReduceOp.MIN)
        ok = bool(finite)
        if ok:
            self.scaler.step(self.optimizer)
        self.scaler.update()
        with warnings.catch_warnings():  # the schedule counts iterations, skipped or not
            warnings.filterwarnings("ignore", "Detected call of `lr_scheduler.step")
            self.scheduler.step()
        self.step, self.step_in_epoch = self.step + 1, self.step_in_epoch + 1

        values = _scalars(losses)
        record = dict(zip(values, torch.stack(list(values.values())).tolist()))
        record.update(step=self.step, lr=lr, grad_norm=float(norm))
        self.history.append(record)
        self._guard(ok, record)
        if self.step % self.cfg.log.summary_every == 0:
            with torch.no_grad():
                values.update(_scalars(self.metrics_fn(pred, batch)) if self.metrics_fn else {})
            self._log_scalars("train", mean_over_ranks(values, self.dist), lr=lr, grad_norm=float(norm))
        every = self.cfg.log.image_every
        if every and self.step % every == 0:
            self._log_images("train", pred, batch)
        return record

    def _check_every_parameter_has_grad(self) -> None:
        self._grads_checked = True
        unused = [n for n, p in self.named_params if p.grad is None]
        if unused:
            raise RuntimeError(
                f"{len(unused)} trainable parameter tensors got no gradient in the first step, e.g. "
                f"{unused[:8]}. DDP runs without find_unused_parameters: a configuration that leaves "
                "parameters unused must freeze them (requires_grad_(False)) or not build them."
            )

    def _guard(self, ok: bool, record: dict) -> None:
        if ok:
            self.nonfinite_run = 0
            return
        self.nonfinite_run += 1
        limit = self.cfg.train.max_nonfinite_steps
        logger.warning(
            "step %d: non-finite loss %s or gradient norm %s; step skipped (%d in a row, limit %d)",
            *(self.step, record["total"], record["grad_norm"], self.nonfinite_run, limit),
        )
        if self.writer is not None:
            self.writer.add_scalar("train/skipped_step", 1.0, self.step)
        if self.nonfinite_run >= limit:
            raise FloatingPointError(
                f"{limit} consecutive steps with a non-finite loss or gradient (last: step {self.step}); "
                f"stopping. The last checkpoint in {self.run_dir / 'checkpoints'} is from before them."
            )

    # ------------------------------------------------------------------ validation and logging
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
                    values = _scalars(self.loss_fn(pred, batch))
                values.update(_scalars(self.metrics_fn(pred, batch)) if self.metrics_fn else {})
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

    # ------------------------------------------------------------------ checkpoints
    def _update_best(self, val: dict[str, float] | None) -> bool:
        key, mode = self.cfg.log.best_metric, self.cfg.log.best_mode
        value = None if val is None else val.get(key)
        if value is None or not math.isfinite(value):
            return False
        if self.best is None or (value < self.best if mode == "min" else value > self.best):
            self.best = value
            return True
        return False

    def state_dict(self) -> dict:
        """The full training state (a collective call under DDP: every rank's RNG states are gathered)."""
        rngs = gather_objects(capture_rng_state(self._generators(), self.device), self.dist)
        return {
            "model": self.model.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict(),
            "epoch": self.epoch,
            "step": self.step,
            "step_in_epoch": self.step_in_epoch,
            "best": self.best,
            "world_size": self.dist.world_size,
            "rng": rngs,
            "config": to_dict(self.cfg),
        }

    def load_state_dict(self, state: dict, source: str = "checkpoint") -> None:
        """Continue from :meth:`state_dict` (RNG states last, so nothing after this draws before training)."""
        check_and_load_state_dict(self.model, state["model"], source)
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        if state["scaler"]:
            self.scaler.load_state_dict(state["scaler"])
        self.epoch, self.step, self.step_in_epoch = state["epoch"], state["step"], state["step_in_epoch"]
        self.best = state["best"]
        self.resumed = True
        if state["world_size"] == self.dist.world_size:
            restore_rng_state(state["rng"][self.dist.rank], self._generators(), self.device)
        else:
            logger.warning(
                "%s was written by %d processes, this run has %d: the data order and random streams "
                "continue differently from the original run",
                *(source, state["world_size"], self.dist.world_size),
            )
        logger.info("resumed from %s at epoch %d, step %d", source, self.epoch, self.step)

    def save_checkpoint(self, best: bool = False) -> Path:
        """Write ``checkpoints/step_{step:08d}.pt`` (and ``best.pt``) on rank 0, atomically; keep the last N.

        The first one of a ``log.overwrite=true`` run deletes the earlier run it replaces.
        """
        state = self.state_dict()
        folder = self.run_dir / "checkpoints"
        path = folder / f"step_{self.step:08d}.pt"
        if self.dist.is_main:
            if not self._opened:
                self.open_run_dir()
            atomic_torch_save(state, path)
            if best:
                atomic_torch_save(state, folder / "best.pt")
            for old in list_checkpoints(self.run_dir)[: -self.cfg.log.keep_last]:
                old.unlink()
            logger.info("saved %s%s", path, " (best)" if best else "")
            if self._previous is not None:
                remove_dir(self._previous)
                logger.info("deleted the earlier run %s (replaced by this one)", self._previous)
                self._previous = None
        self._saved_step = self.step
        return path

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """The step checkpoints of a run folder, oldest first."""
    folder = Path(run_dir) / "checkpoints"
    found = [(int(m.group(1)), p) for p in folder.glob("step_*.pt") if (m := STEP_CHECKPOINT.match(p.name))]
    return [p for _, p in sorted(found)]
