"""Process-wide glibc malloc settings for the two memory patterns of this package.

PyTorch's CPU tensors come straight from malloc. glibc serves blocks above its mmap threshold with
mmap (returned to the system on free) and smaller ones from its heap (kept, and fragmented). The
threshold starts at 128 KiB and rises to the size of each freed mmapped block, up to 32 MiB, so after
a few forward passes every temporary below 32 MiB lives in a growing, fragmented heap, and the peak RSS
of inference creeps up from view to view (figures in docs/performance.md, "Memory policy").

The settings hold for the whole process, so the library never calls these functions itself: each entry
point (train.py, test.py, fusion.py, the demo, monomvsnet-reconstruct, the benchmarks) calls the set-up
function of its kind of process in :mod:`monomvsnet.utils.process`, one policy per process.
:func:`release_free_memory` sets nothing: it hands the heap's free pages back once, so the library may
call it after a step that frees much (loading an ONNX Runtime session, a stage of the per-source
forward). All three are no-ops without glibc (other platforms, musl). :func:`huge_pages` puts
inference's large tensors on transparent huge pages (PyTorch's own switch, Linux only).

:func:`peak_memory_gb` is the one peak-memory measure that inference's timing.json and the benchmarks
report.
"""

from __future__ import annotations

import ctypes
import os
import resource
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
# Inference's fixed mmap threshold (fixed_mmap_threshold's default).
INFERENCE_MMAP_THRESHOLD = 16 << 20


def _mallopt(param: int, value: int) -> bool:
    try:
        return bool(ctypes.CDLL("libc.so.6").mallopt(param, value))
    except (OSError, AttributeError):
        return False


def fixed_mmap_threshold(nbytes: int = INFERENCE_MMAP_THRESHOLD) -> bool:
    """Inference: blocks of ``nbytes`` and more always use mmap (a fixed threshold stops the creep).

    A smaller threshold lowers the peak a little more but page-faults more large temporaries afresh
    (slower); 16 MiB is the trade-off chosen (docs/performance.md, "Memory policy"). Returns whether glibc
    accepted it.
    """
    return _mallopt(_M_MMAP_THRESHOLD, nbytes)


def keep_freed_memory() -> bool:
    """Fusion and training: keep freed large blocks in the heap for reuse instead of unmapping them.

    Every per-view temporary of the fusion is large, as are a training step's activations; unmapped,
    they are page-faulted and zeroed again for the next view or step, which makes fusion on CPU much
    slower and a training step slower. Raising the mmap and trim thresholds to 1 GiB (for the rest of
    the process) keeps them. Returns whether glibc accepted it.
    """
    return _mallopt(_M_MMAP_THRESHOLD, 1 << 30) and _mallopt(_M_TRIM_THRESHOLD, 1 << 30)


def release_free_memory() -> bool:
    """Hand the free pages of glibc's heaps back to the system now (``malloc_trim(0)``), changing no setting.

    Loading an ONNX Runtime session reads the model file, parses it and copies its weights: the first two
    are freed again but, under a fixed mmap threshold, stay in the heap as free memory (0.25 GB of RSS at
    the export of 1152x832). Returns whether glibc released anything.
    """
    try:
        return bool(ctypes.CDLL("libc.so.6").malloc_trim(0))
    except (OSError, AttributeError):
        return False


# The kernel's transparent-huge-page mode: "always", "madvise" or "never", the one in use in brackets.
THP_MODE_FILE = Path("/sys/kernel/mm/transparent_hugepage/enabled")
HUGE_PAGE_BYTES = 2 << 20


def thp_mode() -> str:
    """The kernel's transparent-huge-page mode: "always", "madvise" or "never"; "" where it has none."""
    try:
        text = THP_MODE_FILE.read_text()
    except OSError:
        return ""
    return text.split("[", 1)[1].split("]", 1)[0] if "[" in text else ""


def huge_pages() -> bool:
    """Inference: PyTorch's CPU tensors of 2 MiB and more on transparent huge pages; returns whether they are.

    Above the mmap threshold every large temporary of a forward is fresh memory, and the kernel faults
    it in one 4 KiB page at a time: at 1152x832 that was a large share of the forward outside Depth
    Anything (figures in docs/performance.md, "Huge pages"). Where the kernel gives huge pages only on
    request (mode ``madvise``, the Debian and Ubuntu default), PyTorch asks for them
    (``madvise(MADV_HUGEPAGE)`` on each allocation of 2 MiB and more) when the environment variable
    ``THP_MEM_ALLOC_ENABLE`` is 1. PyTorch reads the variable once, at its first such allocation, so
    this must run before the model is built; it sets the variable unless the user has
    (``THP_MEM_ALLOC_ENABLE=0`` keeps 4 KiB pages) and asks the kernel whether a probe tensor's mapping
    is eligible. Training steps measured slower with it (docs/performance.md, "Huge pages"), so only the entry
    points that infer without training call it (test.py, monomvsnet-reconstruct, the benchmark). In mode
    ``always`` large blocks are eligible without it; in ``never``, or without the file (not Linux), there
    are none.
    """
    mode = thp_mode()
    if mode == "madvise":
        os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")
    elif mode != "always":
        return False
    # Imported here: this module is imported before torch by the entry points that configure it.
    import torch

    probe = torch.empty(HUGE_PAGE_BYTES // 2, dtype=torch.float32)  # 4 MiB, not written: no page is touched
    return _huge_page_eligible(probe.data_ptr())


def _huge_page_eligible(address: int) -> bool:
    """Whether the kernel may back the mapping of ``address`` with huge pages (``THPeligible`` in smaps)."""
    try:
        lines = Path("/proc/self/smaps").read_text().splitlines()
    except OSError:
        return False
    inside = False
    for line in lines:
        field = line.split(maxsplit=1)[0]
        if "-" in field and not field.endswith(":"):  # a mapping's header: "start-end perms ..."
            start, end = (int(x, 16) for x in field.split("-"))
            inside = start <= address < end
        elif inside and field == "THPeligible:":
            return line.split()[1] == "1"
    return False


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
