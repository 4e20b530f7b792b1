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
  :class:`~monomvsnet.training.signals.TrainingInterrupted` (a KeyboardInterrupt: exit status 130 under
  the CLI) after a log line naming the checkpoint; ``--resume`` continues exactly. A second signal (more
  than 2 s after the first) aborts at once, without a checkpoint. Under DDP the ranks agree on the stop
  every step (an all-reduce of the flag), so all of them stop after the same step and save one checkpoint
  together; torchrun forwards SIGINT/SIGTERM to its workers and kills them if they take longer than its
  shutdown timeout (30 s), so a checkpoint that takes longer to write is lost (the previous one stays).
* A kill (SIGKILL, power loss) loses the steps since the last checkpoint; temporaries it leaves are
  removed at the next start.
"""

from __future__ import annotations

import logging
import math
import warnings
from collections.abc import Callable, Sequence
from functools import partial
from pathlib import Path
from typing import NoReturn

import torch
import torch.distributed as tdist
from torch.nn.parallel import DistributedDataParallel
from torch.optim.lr_scheduler import LambdaLR
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from ..config.io import ConfigError, to_dict
from ..models.weights import check_and_load_state_dict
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
from .checkpoints import RunFolder
from .config import RunConfig
from .optim import pack_gradients, warmup_multistep
from .signals import StopSignals
from .validation import Summaries, Validator, autocast, forward, scalars, to_device

logger = logging.getLogger(__name__)


MODEL_INPUTS = ("images", "intrinsics", "extrinsics", "depth_range", "edge_images")


class Trainer:
    """Epoch/step loop with DDP, AMP, gradient clipping, a NaN guard, TensorBoard and checkpoints.

    The loop and the training state are this class. It constructs its collaborators, each given only what
    it uses: the run folder and its checkpoints (:class:`~.checkpoints.RunFolder`), the stop on
    SIGINT/SIGTERM (:class:`~.signals.StopSignals`), the TensorBoard writer
    (:class:`~.validation.Summaries`) and the validation pass with the best value so far
    (:class:`~.validation.Validator`).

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
        # foreach: PyTorch's multi-tensor Adam, its default on CUDA only. On the CPU it takes the same steps,
        # bit for bit, in 0.65x the time of the per-parameter loop (measured on this model's 329 tensors).
        self.optimizer = torch.optim.Adam(
            self.params, t.lr, betas=t.betas, weight_decay=t.weight_decay, foreach=True
        )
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
        val_loader = None
        if val_set is not None:
            shard = list(range(dist.rank, len(val_set), dist.world_size))  # no padding: exact means
            val_loader = loader(val_set, bs, sampler=shard, generator=self.loader_generator)
        factor = warmup_multistep(
            self.steps_per_epoch, t.milestones, t.lr_gamma, t.warmup_iters, t.warmup_factor
        )
        self.scheduler = LambdaLR(self.optimizer, factor)

        self.epoch = self.step = self.step_in_epoch = self.nonfinite_run = 0
        self.history: list[dict[str, float]] = []  # one record per step of this process
        self._grads_checked = False
        self._grads_packed = False  # pack_gradients() after the first step of this process
        self.run_dir = Path(cfg.log.run_dir)
        # The run folder is written from fit() on (after a resume's checkpoint has loaded), not here.
        self.run_folder = RunFolder(cfg, dist.is_main)
        self.summaries = Summaries(bs * dist.world_size, visuals_fn)
        self.stops = StopSignals(dist)
        self.validator = Validator(
            self.model,
            val_loader,
            loss_fn,
            metrics_fn,
            self.summaries,
            dist,
            self.model_inputs,
            amp_dtype=self.amp_dtype,
            seed=derive_seed(t.seed, dist.rank, STREAM_VAL),
            best_metric=cfg.log.best_metric,
            best_mode=cfg.log.best_mode,
        )
        self.resumed = False  # load_state_dict() was called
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

    # ------------------------------------------------------------------ state and checkpoints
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
            "best": self.validator.best,
            "world_size": self.dist.world_size,
            "rng": rngs,
            "config": to_dict(self.cfg),
        }

    def load_state_dict(self, state: dict, source: str = "checkpoint") -> None:
        """Continue from :meth:`state_dict` (RNG states last, so nothing after this draws before training)."""
        check_and_load_state_dict(self.model, state["model"], source)
        self.optimizer.load_state_dict(state["optimizer"])
        for group in self.optimizer.param_groups:  # a checkpoint's group settings replace ours; keep this one
            group["foreach"] = self.optimizer.defaults["foreach"]
        self.scheduler.load_state_dict(state["scheduler"])
        if state["scaler"]:
            self.scaler.load_state_dict(state["scaler"])
        self.epoch, self.step, self.step_in_epoch = state["epoch"], state["step"], state["step_in_epoch"]
        self.validator.best = state["best"]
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

    def open_run_dir(self) -> None:
        """Rank 0, before the first step: the run folder opened (:meth:`RunFolder.open`), TensorBoard on."""
        self.summaries.writer = self.run_folder.open(self.resumed)

    def save_checkpoint(self, best: bool = False) -> Path:
        """The training state as the checkpoint of this step (and ``best.pt``), written by rank 0."""
        state = self.state_dict()
        if self.dist.is_main and not self.run_folder.opened:
            self.open_run_dir()
        path = self.run_folder.save(state, self.step, best)
        self._saved_step = self.step
        return path

    def _interrupt(self, improved: bool = False) -> NoReturn:
        """Save a checkpoint of the last finished step (unless just saved) and raise TrainingInterrupted."""
        path = self.run_folder.step_path(self.step)
        if self._saved_step != self.step:
            path = self.save_checkpoint(improved)
        raise self.stops.interrupted(self.step, path, self.run_dir)

    # ------------------------------------------------------------------ loop
    def fit(self) -> list[dict[str, float]]:
        """Train until ``train.epochs`` (or ``train.max_steps``); returns this process's step records.

        Raises:
            TrainingInterrupted: SIGINT/SIGTERM; a checkpoint of the last finished step was saved first.
        """
        if self.dist.is_main and not self.run_folder.opened:
            self.open_run_dir()
        try:
            with self.stops.handled():
                self._fit()
        except BaseException:
            if self.run_folder.previous is not None:
                logger.warning(
                    "this run saved no checkpoint: the earlier run it replaces is still in %s",
                    self.run_folder.previous,
                )
            raise
        return self.history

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
        self.summaries.flush()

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
        for batch in self.stops.batches(self.train_loader, self._interrupt):
            record = self.train_step(batch)
            bar.update(1)
            bar.set_postfix(loss=f"{record['total']:.4f}", lr=f"{record['lr']:.2e}")
            epoch_done = self.step_in_epoch == self.steps_per_epoch
            improved = False
            if epoch_done:
                self.epoch, self.step_in_epoch = self.epoch + 1, 0
                improved = self.validator.improves(self.validator.validate(self.step, self.epoch))
            stop = self.step >= max_steps
            every = cfg.log.checkpoint_every
            at_epoch_end = epoch_done and (cfg.log.epoch_checkpoints or improved)
            if at_epoch_end or stop or (every and self.step % every == 0):
                self.save_checkpoint(improved)
            if self.stops.requested():  # SIGINT/SIGTERM on any rank
                self._interrupt(improved)
            if epoch_done or stop:
                break

    def _autocast(self):
        return autocast(self.device, self.amp_dtype)

    def train_step(self, batch: dict) -> dict[str, float]:
        """One optimiser step (skipped when the loss or gradient is not finite); returns its record."""
        t = self.cfg.train
        batch = to_device(batch, self.device)
        lr = self.optimizer.param_groups[0]["lr"]
        with self._autocast():
            pred = forward(self.net, batch, self.model_inputs)
            losses = self.loss_fn(pred, batch)
        # In place once the gradients are packed (after this process's first step); until then there are none.
        self.optimizer.zero_grad(set_to_none=not self._grads_packed)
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
        if not self._grads_packed:
            self._grads_packed = pack_gradients(self.params)

        values = scalars(losses)
        record = dict(zip(values, torch.stack(list(values.values())).tolist()))
        record.update(step=self.step, lr=lr, grad_norm=float(norm))
        self.history.append(record)
        self._guard(ok, record)
        if self.step % self.cfg.log.summary_every == 0:
            with torch.no_grad():
                values.update(scalars(self.metrics_fn(pred, batch)) if self.metrics_fn else {})
            means = mean_over_ranks(values, self.dist)
            self.summaries.scalars("train", means, self.step, lr=lr, grad_norm=float(norm))
        every = self.cfg.log.image_every
        if every and self.step % every == 0:
            self.summaries.images("train", pred, batch, self.step)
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
        self.summaries.scalar("train/skipped_step", 1.0, self.step)
        if self.nonfinite_run >= limit:
            raise FloatingPointError(
                f"{limit} consecutive steps with a non-finite loss or gradient (last: step {self.step}); "
                f"stopping. The last checkpoint in {self.run_dir / 'checkpoints'} is from before them."
            )

    def close(self) -> None:
        """The TensorBoard writer closed and the run folder's lock released."""
        self.summaries.close()
        self.run_folder.close()
