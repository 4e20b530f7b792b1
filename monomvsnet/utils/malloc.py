"""Process-wide glibc malloc settings.

PyTorch's CPU tensors come straight from malloc. glibc serves blocks above its mmap threshold with
mmap (returned to the system on free, and zeroed afresh by the kernel when they are mapped again) and
smaller ones from its heap (kept, and fragmented). The threshold starts at 128 KiB and rises to the size
of each freed mmapped block, up to 32 MiB, so under glibc's default policy the heap takes every
temporary below 32 MiB, fragments, and the peak RSS of repeated forward passes creeps up.

Every kind of process of this package keeps freed memory (:func:`keep_freed_memory`: the mmap and trim
thresholds raised to 1 GiB), so that the large temporaries of one view, source or step serve the next
one's without being faulted in again. On the CPU the inference forward hands the free heap back after
each of its phases (:func:`release_free_memory`, called by the model), which keeps its peak from
creeping (figures in docs/performance.md, "Memory policy").

The settings hold for the whole process, so the library never sets them itself: each entry point
(train.py, test.py, fusion.py, the demo, monomvsnet-reconstruct, the benchmarks) calls the set-up
function of its kind of process in :mod:`monomvsnet.utils.process`, one policy per process.
:func:`fixed_mmap_threshold` is the earlier inference policy, kept for comparisons
(``scripts/benchmark.py --mmap-threshold``). :func:`release_free_memory` sets nothing: it hands the
heap's free pages back once, so the library may call it after a step that frees much (loading an ONNX
Runtime session, a phase of the per-source forward). All are no-ops without glibc (other platforms,
musl). :func:`huge_pages` puts inference's large tensors on transparent huge pages (PyTorch's own
switch, Linux only).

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
# keep_freed_memory's mmap and trim thresholds.
KEEP_THRESHOLD = 1 << 30


def _mallopt(param: int, value: int) -> bool:
    try:
        return bool(ctypes.CDLL("libc.so.6").mallopt(param, value))
    except (OSError, AttributeError):
        return False


def keep_freed_memory() -> bool:
    """Keep freed large blocks in the heap for reuse instead of unmapping them (every kind of process).

    The per-view temporaries of the fusion, a training step's activations and the per-source temporaries
    of an inference forward are large and repeat; unmapped, they are page-faulted and zeroed again for
    the next view, step or source. Raising the mmap and trim thresholds to 1 GiB (for the rest of the
    process) keeps them. Returns whether glibc accepted it.
    """
    return _mallopt(_M_MMAP_THRESHOLD, KEEP_THRESHOLD) and _mallopt(_M_TRIM_THRESHOLD, KEEP_THRESHOLD)


def fixed_mmap_threshold(nbytes: int) -> bool:
    """Blocks of ``nbytes`` and more always use mmap (a fixed threshold: glibc's moving one stays put).

    Inference's policy before it kept freed memory (16 MiB): a lower peak by a fixed amount, slower per
    source view (docs/performance.md, "Memory policy"); ``scripts/benchmark.py --mmap-threshold MIB``
    sets it for a comparison. Returns whether glibc accepted it.
    """
    return _mallopt(_M_MMAP_THRESHOLD, nbytes)


def release_free_memory() -> bool:
    """Hand the free pages of glibc's heaps back to the system now (``malloc_trim(0)``), changing no setting.

    Loading an ONNX Runtime session reads the model file, parses it and copies its weights: the first two
    are freed again but stay in the heap as free memory (0.25 GB of RSS at the export of 1152x832).
    Returns whether glibc released anything.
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

    Every large temporary of a forward that the heap cannot serve from freed memory is fresh memory, and
    the kernel faults it in one 4 KiB page at a time: at 1152x832 that was a large share of the forward
    outside Depth Anything (figures in docs/performance.md, "Huge pages"). Where the kernel gives huge
    pages only on request (mode ``madvise``, the Debian and Ubuntu default), PyTorch asks for them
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
