"""Stopping a :class:`~monomvsnet.training.trainer.Trainer` on SIGINT or SIGTERM: the current step
finishes, a checkpoint is saved and :class:`TrainingInterrupted` is raised; a second signal (more than
:data:`SIGNAL_REPEAT_S` after the first) aborts at once. Under DDP the ranks agree on the stop every step.
The Trainer holds one :class:`StopSignals` and asks it after every step.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import NoReturn

import torch
import torch.distributed as tdist

from ..utils.distributed import DistInfo

logger = logging.getLogger(__name__)

SIGNAL_REPEAT_S = 2.0  # a second SIGINT/SIGTERM sooner than this is the same stop request, not "abort now"


class TrainingInterrupted(KeyboardInterrupt):
    """SIGINT/SIGTERM stopped the run after a checkpoint; the message names it and how to resume."""


class StopSignals:
    """SIGINT/SIGTERM as a request to stop at the next step boundary, and the agreement of the ranks on it.

    Args:
        dist: this process's place in the process group (the agreement is an all-reduce under DDP).
    """

    def __init__(self, dist: DistInfo) -> None:
        self.dist = dist
        self.signal: int | None = None  # the first SIGINT/SIGTERM this process received

    @contextlib.contextmanager
    def handled(self) -> Iterator[None]:
        """SIGINT/SIGTERM request a stop at the next step boundary (main thread only; else a no-op)."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return
        previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

        first = [0.0]

        def request_stop(signum, frame) -> None:
            if self.signal is not None:
                # A copy of the same stop (a terminal's Ctrl-C reaches torchrun and its workers, and
                # torchrun forwards it once more) arrives at once: ignored. A later one: stop now.
                if time.monotonic() - first[0] < SIGNAL_REPEAT_S:
                    return
                raise KeyboardInterrupt(f"{signal.Signals(signum).name} received twice")
            self.signal, first[0] = signum, time.monotonic()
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

    def requested(self) -> bool:
        """Whether any rank got SIGINT/SIGTERM (a collective call under DDP, made after every step)."""
        flag = self.signal is not None
        if self.dist.enabled:
            t = torch.tensor([int(flag)], dtype=torch.int32, device=self.dist.device)
            tdist.all_reduce(t, op=tdist.ReduceOp.MAX)
            flag = bool(t.item())
        return flag

    def interrupted(self, step: int, checkpoint: Path, run_dir: Path) -> TrainingInterrupted:
        """The exception that ends the run after ``step`` (its checkpoint saved); its message is logged."""
        name = signal.Signals(self.signal).name if self.signal else "a signal on another rank"
        message = (
            f"stopped by {name} after step {step}: saved {checkpoint}; continue with: "
            f"python train.py --resume {run_dir}"
        )
        logger.warning("%s", message)
        return TrainingInterrupted(message)

    def batches(self, loader: Iterable[dict], interrupt: Callable[[], NoReturn]) -> Iterator[dict]:
        """The loader's batches; a loader failure after a stop request (DataLoader workers ended by the same
        Ctrl-C) calls ``interrupt`` (which saves the last step and raises) instead of failing the run."""
        it = iter(loader)
        while True:
            try:
                batch = next(it)
            except StopIteration:
                return
            except Exception:
                if self.signal is None or self.dist.enabled:
                    raise
                logger.warning("the data loader stopped after the stop request; saving the last step")
                interrupt()
            yield batch
