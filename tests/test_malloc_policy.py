"""The entry points that run inference and fusion in one process (the demo, monomvsnet-reconstruct) set
one malloc policy for it, inference's fixed mmap threshold, before reading their arguments; train.py
keeps freed memory; the library functions they call leave it alone (tests/test_inference.py,
tests/test_fusion.py). Inference's entry
points also put PyTorch's large tensors on transparent huge pages (huge_pages, tested here in fresh
processes: PyTorch reads its switch once)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import record_mallopt

from monomvsnet import demo
from monomvsnet.sfm import reconstruct
from monomvsnet.training import run as training_run
from monomvsnet.utils import malloc

REPO = Path(__file__).resolve().parents[1]

FIXED_MMAP_THRESHOLD = [(-3, 16 << 20)]  # M_MMAP_THRESHOLD, monomvsnet.utils.malloc.fixed_mmap_threshold()
KEEP_FREED_MEMORY = [(-3, 1 << 30), (-1, 1 << 30)]  # M_MMAP_THRESHOLD, M_TRIM_THRESHOLD: keep_freed_memory()


def test_demo_main_fixes_the_mmap_threshold(monkeypatch):
    """The demo trains, which measured slower on huge pages: it fixes the mmap threshold only (where the
    kernel's mode is madvise, huge_pages would have set PyTorch's switch in the environment, which
    conftest clears before each test)."""
    calls = record_mallopt(monkeypatch)
    with pytest.raises(SystemExit):  # argparse: --steps needs a number
        demo.main(["--steps", "many"])
    assert calls == FIXED_MMAP_THRESHOLD
    assert "THP_MEM_ALLOC_ENABLE" not in os.environ


def test_train_cli_keeps_freed_memory(monkeypatch, tmp_path):
    """train.py (and each torchrun worker) keeps freed memory for the next step's activations, before it
    reads its arguments, and asks for no huge pages (training measured slower on them)."""
    calls = record_mallopt(monkeypatch)
    assert training_run.cli_main(["--config", str(tmp_path / "missing.yaml")]) == 2
    assert calls == KEEP_FREED_MEMORY
    assert "THP_MEM_ALLOC_ENABLE" not in os.environ


def test_reconstruct_main_fixes_the_mmap_threshold_and_asks_for_huge_pages(monkeypatch, tmp_path):
    """monomvsnet-reconstruct infers and fuses under inference's policy, on huge pages (no training)."""
    calls = record_mallopt(monkeypatch)
    monkeypatch.setattr(malloc, "huge_pages", lambda: calls.append("huge_pages") or True)
    assert reconstruct.main([str(tmp_path / "no_photos"), str(tmp_path / "out")]) == 2
    assert calls == [*FIXED_MMAP_THRESHOLD, "huge_pages"]


# --- transparent huge pages (monomvsnet.utils.malloc.huge_pages) ---------------------------------------

PROBE = r"""
import sys
import torch
if sys.argv[1] == "late":
    torch.empty(1 << 21)  # 8 MiB: PyTorch reads THP_MEM_ALLOC_ENABLE at its first allocation of 2 MiB+
from monomvsnet.utils.malloc import _huge_page_eligible, huge_pages
said = huge_pages()
big = torch.empty(16 << 20)  # 64 MiB, allocated after the call
small = torch.empty(16)  # in malloc's heap: never asked for huge pages
print(said, _huge_page_eligible(big.data_ptr()), _huge_page_eligible(small.data_ptr()))
"""


def _probe(when: str, **env: str) -> tuple[bool, bool, bool]:
    environ = os.environ | env  # without THP_MEM_ALLOC_ENABLE unless given (conftest removes it)
    proc = subprocess.run(
        [sys.executable, "-c", PROBE, when],
        capture_output=True,
        text=True,
        timeout=120,
        env=environ,
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr
    return tuple(word == "True" for word in proc.stdout.split())


needs_madvise = pytest.mark.skipif(
    malloc.thp_mode() != "madvise", reason="the kernel's transparent huge pages are not in madvise mode"
)


@needs_madvise
def test_huge_pages_puts_later_large_tensors_on_huge_pages():
    """Called before PyTorch's first large allocation (where test.py and benchmark.py call it), it makes
    the kernel mark later large tensors' mappings eligible for huge pages (and not the heap of small
    ones), and says so."""
    assert _probe("early") == (True, True, False)


@needs_madvise
def test_huge_pages_says_when_it_comes_too_late_or_is_turned_off():
    """After a large allocation PyTorch has read its switch, so nothing changes, and huge_pages says so
    rather than claiming success; a user's THP_MEM_ALLOC_ENABLE=0 wins over it."""
    assert _probe("late") == (False, False, False)
    assert _probe("early", THP_MEM_ALLOC_ENABLE="0") == (False, False, False)


def test_huge_page_eligibility_of_an_unmapped_address_is_false():
    """An address in no mapping of the process (page 0) is not eligible: the reader does not carry an
    answer over from another mapping."""
    assert malloc._huge_page_eligible(0) is False


RELEASE_PROBE = """
import ctypes
from monomvsnet.utils.malloc import keep_freed_memory, release_free_memory

def rss_mib():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20

libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
keep_freed_memory()  # 256 MiB below both thresholds: freed, it stays in the heap
blocks = [libc.malloc(1 << 20) for _ in range(256)]
for b in blocks:
    ctypes.memset(b, 1, 1 << 20)  # touched, so resident
guard = libc.malloc(64)  # above the blocks: the heap's top cannot shrink past it
before = rss_mib()
for b in blocks:
    libc.free(ctypes.c_void_p(b))
freed = rss_mib()
print(before - freed, release_free_memory(), freed - rss_mib())
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc_trim and /proc")
def test_release_free_memory_returns_freed_heap_pages():
    """Freed heap blocks below the trim threshold stay resident until release_free_memory() (what
    OnnxNetwork calls after loading a session), which hands them back: 256 MiB of freed blocks under a
    live guard block."""
    proc = subprocess.run(
        [sys.executable, "-c", RELEASE_PROBE], capture_output=True, text=True, timeout=120, cwd=REPO
    )
    assert proc.returncode == 0, proc.stderr
    kept, released, returned = proc.stdout.split()
    assert float(kept) < 16  # free() alone gave (almost) nothing back
    assert released == "True"
    assert float(returned) > 200
