"""Stopping a :class:`~monomvsnet.training.trainer.Trainer` on SIGINT or SIGTERM: the current step
finishes, a checkpoint is saved and :class:`TrainingInterrupted` is raised; a second signal (more than
:data:`SIGNAL_REPEAT_S` after the first) aborts at once. Under DDP the ranks agree on the stop every step.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from collections.abc import Iterator

import torch
import torch.distributed as tdist

logger = logging.getLogger(__name__)

SIGNAL_REPEAT_S = 2.0  # a second SIGINT/SIGTERM sooner than this is the same stop request, not "abort now"


class TrainingInterrupted(KeyboardInterrupt):
    """SIGINT/SIGTERM stopped the run after a checkpoint; the message names it and how to resume."""


class StopSignalMixin:
    """The stop-on-signal methods of :class:`~monomvsnet.training.trainer.Trainer`, which sets the
    attributes they use."""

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
