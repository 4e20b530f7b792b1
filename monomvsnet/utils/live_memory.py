"""Count the bytes of live tensor storages while code runs, and record what is alive at the peak.

:class:`LiveTensorBytes` is a ``TorchDispatchMode``: every ATen op's output storage is registered when it
first appears and released when the last tensor viewing it is garbage-collected, so ``peak`` is the
largest sum of live storage bytes created inside the block. Storages that existed before the block
(parameters, buffers, inputs) are not counted. Kernel-internal scratch buffers that never become tensors
(oneDNN workspaces) are not seen either: this counts tensors, not the process's RSS. It makes every op
slower (a Python call per op), so it is a tool for small sizes and for tests of memory claims.
"""

from __future__ import annotations

import gc
import traceback
import warnings
import weakref
from dataclasses import dataclass

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_flatten


@dataclass
class LiveStorage:
    """One counted storage: its size, the first tensor's shape, and where it was made."""

    nbytes: int
    shape: tuple[int, ...]
    op: str
    site: str


def _site() -> str:
    """The innermost frame in the ``monomvsnet`` package, as ``file.py:function``."""
    for frame in reversed(traceback.extract_stack(limit=40)):
        if "monomvsnet" in frame.filename and "live_memory" not in frame.filename:
            return f"{frame.filename.rsplit('/', 1)[-1]}:{frame.name}"
    return "?"


class LiveTensorBytes(TorchDispatchMode):
    """``with LiveTensorBytes() as m: ...`` then ``m.peak`` (bytes) and ``m.at_peak`` (what was alive).

    Args:
        record_sites: note the creating function of each storage (for an account; slower).
    """

    def __init__(self, record_sites: bool = False) -> None:
        super().__init__()
        self.record_sites = record_sites
        self.current = 0
        self.peak = 0
        self.at_peak: list[LiveStorage] = []
        self._live: dict[int, list] = {}  # data_ptr -> [LiveStorage, number of live tensors]
        self._tensors: set[int] = set()  # ids of tracked tensor objects
        self.window_peak = 0  # the peak since the last reset_window()

    def reset_window(self) -> int:
        """Start a new window (its peak is ``window_peak``); returns the bytes alive now."""
        self.window_peak = self.current
        return self.current

    def __enter__(self) -> LiveTensorBytes:
        gc.collect()
        self._external: set[int] = set()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # isinstance on deprecated module attributes warns
            for obj in gc.get_objects():
                if isinstance(obj, torch.Tensor) and obj.device.type != "meta":
                    try:
                        self._external.add(obj.untyped_storage().data_ptr())
                    except (RuntimeError, NotImplementedError):
                        pass
        return super().__enter__()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        for t in tree_flatten(out)[0]:
            if isinstance(t, torch.Tensor) and t.device.type != "meta":
                self._track(t, func)
        return out

    def _track(self, t: torch.Tensor, func) -> None:
        if id(t) in self._tensors:
            return  # an in-place op returned a tensor already counted
        storage = t.untyped_storage()
        ptr, nbytes = storage.data_ptr(), storage.nbytes()
        if nbytes == 0 or ptr in self._external:
            return
        entry = self._live.get(ptr)
        if entry is None:
            site = _site() if self.record_sites else ""
            entry = self._live[ptr] = [LiveStorage(nbytes, tuple(t.shape), str(func), site), 0]
            self.current += nbytes
            self.window_peak = max(self.window_peak, self.current)
            if self.current > self.peak:
                self.peak = self.current
                self.at_peak = [e[0] for e in self._live.values()]
        entry[1] += 1
        self._tensors.add(id(t))
        weakref.finalize(t, self._release, id(t), ptr)

    def _release(self, tensor_id: int, ptr: int) -> None:
        self._tensors.discard(tensor_id)
        entry = self._live.get(ptr)
        if entry is None:
            return
        entry[1] -= 1
        if entry[1] == 0:
            self.current -= entry[0].nbytes
            del self._live[ptr]

    def account(self) -> dict[str, int]:
        """Bytes alive at the peak, summed per creating site (with ``record_sites``) and shape."""
        out: dict[str, int] = {}
        for s in self.at_peak:
            key = f"{s.site} {list(s.shape)}"
            out[key] = out.get(key, 0) + s.nbytes
        return dict(sorted(out.items(), key=lambda kv: -kv[1]))
