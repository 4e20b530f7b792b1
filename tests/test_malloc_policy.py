"""The entry points that run inference and fusion in one process (the demo, monomvsnet-reconstruct) set
one malloc policy for it, inference's fixed mmap threshold, before reading their arguments; the library
functions they call leave it alone (tests/test_inference.py, tests/test_fusion.py)."""

import pytest
from conftest import record_mallopt

from monomvsnet import demo
from monomvsnet.sfm import reconstruct

FIXED_MMAP_THRESHOLD = [(-3, 16 << 20)]  # M_MMAP_THRESHOLD, monomvsnet.utils.malloc.fixed_mmap_threshold()


def test_demo_main_fixes_the_mmap_threshold(monkeypatch):
    calls = record_mallopt(monkeypatch)
    with pytest.raises(SystemExit):  # argparse: --steps needs a number
        demo.main(["--steps", "many"])
    assert calls == FIXED_MMAP_THRESHOLD


def test_reconstruct_main_fixes_the_mmap_threshold(monkeypatch, tmp_path):
    calls = record_mallopt(monkeypatch)
    assert reconstruct.main([str(tmp_path / "no_photos"), str(tmp_path / "out")]) == 2
    assert calls == FIXED_MMAP_THRESHOLD
