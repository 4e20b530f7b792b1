"""Process set-up, one function per kind of process: glibc's malloc policy and PyTorch's transparent huge
pages (:mod:`monomvsnet.utils.malloc` says what each setting does and why).

The settings hold for the whole process, so the library never calls these functions: each entry point
calls the one of its kind first, before it reads its arguments (so before any model is built)::

    training    train.py, monomvsnet-train (every torchrun worker)    setup_training_process()
    inference   test.py, monomvsnet-test, monomvsnet-reconstruct,     setup_inference_process()
                scripts/benchmark.py
                the demo (it trains as well: no huge pages)          setup_inference_process(huge_pages=False)
    fusion      fusion.py, monomvsnet-fuse, benchmark_fusion.py      setup_fusion_process()

Fusion also wants OpenMP threads that wait passively (``OMP_WAIT_POLICY=PASSIVE``). OpenMP reads that
variable once, when torch loads it, which is before any function of a module that imports torch can
run; so the fusion console script's module (:mod:`monomvsnet.fusion.cli`) and the fusion benchmark set
it as their first statement, before their imports load torch.
"""

from __future__ import annotations

from . import malloc


def setup_training_process() -> None:
    """Training: freed memory kept for reuse (:func:`~monomvsnet.utils.malloc.keep_freed_memory`).

    Every step allocates the same large activations again; glibc's default policy hands them back to
    the system and they are page-faulted afresh. No huge pages: training steps measured slower on them.
    """
    malloc.keep_freed_memory()


def setup_inference_process(huge_pages: bool = True) -> bool:
    """Inference: a fixed mmap threshold (:func:`~monomvsnet.utils.malloc.fixed_mmap_threshold`), so the
    peak memory does not creep from view to view, and PyTorch's large tensors on transparent huge pages
    (:func:`~monomvsnet.utils.malloc.huge_pages`) unless ``huge_pages`` is False.

    Args:
        huge_pages: ask for huge pages; False for a process that also trains (the demo) and for a
            benchmark's ``--no-huge-pages``.

    Returns:
        Whether PyTorch's large tensors are on huge pages.
    """
    malloc.fixed_mmap_threshold()
    return huge_pages and malloc.huge_pages()


def setup_fusion_process() -> None:
    """Fusion: freed memory kept for reuse (:func:`~monomvsnet.utils.malloc.keep_freed_memory`): every
    per-view temporary is large, and unmapped it would be page-faulted and zeroed again for the next
    view. The OpenMP wait policy is set before torch loads (module docstring)."""
    malloc.keep_freed_memory()
