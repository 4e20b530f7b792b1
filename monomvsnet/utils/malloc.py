"""Process-wide glibc malloc settings for the two memory patterns of this package.

PyTorch's CPU tensors come straight from malloc. glibc serves blocks above its mmap threshold with
mmap (returned to the system on free) and smaller ones from its heap (kept, and fragmented). The
threshold starts at 128 KiB and rises to the size of each freed mmapped block, up to 32 MiB, so after
a few forward passes every temporary below 32 MiB lives in a growing, fragmented heap, and the peak RSS
of inference creeps up from view to view (figures in the README, "Speed and memory").

The settings hold for the whole process, so the library never calls these functions itself: the entry
points do (test.py, fusion.py, the demo, monomvsnet-reconstruct, the benchmarks), one policy per
process. Both functions are no-ops without glibc (other platforms, musl).

:func:`peak_memory_gb` is the one peak-memory measure that inference's timing.json and the benchmarks
report.
"""

from __future__ import annotations

import ctypes
import resource
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3


def _mallopt(param: int, value: int) -> bool:
    try:
        return bool(ctypes.CDLL("libc.so.6").mallopt(param, value))
    except (OSError, AttributeError):
        return False


def fixed_mmap_threshold(nbytes: int = 16 << 20) -> bool:
    """Inference: blocks of ``nbytes`` and more always use mmap (a fixed threshold stops the creep).

    A smaller threshold lowers the peak a little more but page-faults more large temporaries afresh
    (slower); 16 MiB is the trade-off chosen (README, "Speed and memory"). Returns whether glibc
    accepted it.
    """
    return _mallopt(_M_MMAP_THRESHOLD, nbytes)


def keep_freed_memory() -> bool:
    """Fusion: keep freed large blocks in the heap for reuse instead of unmapping them.

    Every per-view temporary of the fusion is large; unmapped, it is page-faulted and zeroed again for
    the next view, which makes fusion on CPU much slower. Raising the mmap and trim thresholds to 1 GiB
    (for the rest of the process) keeps them. Returns whether glibc accepted it.
    """
    return _mallopt(_M_MMAP_THRESHOLD, 1 << 30) and _mallopt(_M_TRIM_THRESHOLD, 1 << 30)


def peak_memory_gb(device: torch.device) -> tuple[float, str]:
    """The peak memory of this process on ``device`` so far, in GiB, and what was measured.

    Returns:
        ``(gib, kind)``: on CUDA the caching allocator's peak, kind "cuda_max_memory_allocated" (since
        the last ``torch.cuda.reset_peak_memory_stats``); elsewhere the process's maximum resident set
        size, kind "process_max_rss".
    """
    if device.type == "cuda":
        # Imported here: this module is imported before torch by the entry points that configure it.
        import torch

        return torch.cuda.max_memory_allocated(device) / 2**30, "cuda_max_memory_allocated"
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, "process_max_rss"  # KiB on Linux
