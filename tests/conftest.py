"""Fixtures shared by the whole suite (see tests/README.md); plain helper functions live in helpers.py."""

import hashlib
import inspect
import json
from pathlib import Path

import pytest
import torch

from monomvsnet.synthetic import render_scene


@pytest.fixture(scope="module")
def one_torch_thread():
    """torch on one thread for a module: on a shared 2-core machine two OpenMP threads are many times
    slower than one for these small runs (per-op overhead dominates, and two spinning threads on two busy
    cores stall at OpenMP barriers: fusion ran 20x slower). A module takes it for all of its tests with
    ``pytestmark = pytest.mark.usefixtures("one_torch_thread")``, a fixture by naming it."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(autouse=True)
def _torch_seed():
    torch.manual_seed(0)


@pytest.fixture(autouse=True)
def _no_huge_page_switch_leaks(monkeypatch):
    """Entry points called in-process (test.py's, monomvsnet-reconstruct's, benchmark.py's main) set
    PyTorch's huge-page switch in the environment (monomvsnet.utils.malloc.huge_pages); it is undone after
    each test, so that the processes later tests start (training ones included) do not inherit it."""
    monkeypatch.delenv("THP_MEM_ALLOC_ENABLE", raising=False)


_RENDER_SIGNATURE = inspect.signature(render_scene)


def _render_key(args: dict) -> tuple:
    """render_scene's arguments with its defaults filled in, hashable: equal keys render equal scenes."""
    bound = _RENDER_SIGNATURE.bind(None, **args)
    bound.apply_defaults()
    del bound.arguments["out_dir"]
    return tuple((k, tuple(v) if isinstance(v, list | tuple) else v) for k, v in bound.arguments.items())


def _changed_files(root: Path) -> list[str]:
    """Files under a rendered folder that differ from the listing in its scene.json (changed, added or
    removed), as "path (how)"."""
    listed = json.loads((root / "scene.json").read_text())["files"]
    present = {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()} - {"scene.json"}
    changed = [f"{name} (added)" for name in sorted(present - set(listed))]
    for name, digest in sorted(listed.items()):
        if name not in present:
            changed.append(f"{name} (removed)")
        elif hashlib.sha256((root / name).read_bytes()).hexdigest() != digest:
            changed.append(f"{name} (changed)")
    return changed


@pytest.fixture(scope="session")
def synthetic_scene(tmp_path_factory):
    """The synthetic scene factory: ``synthetic_scene(**args)`` is the folder that
    :func:`monomvsnet.synthetic.render_scene` wrote with those keyword arguments (seed, num_views, width,
    height, layouts, lights, gt_voxel_mm; its defaults for the rest): one layout per sub-folder and
    scene.json, whose contents are render_scene's return value.

    Each set of arguments is rendered once per session and the folder is shared, so tests only read it; a
    test that writes into a scene copies it first (``shutil.copytree(synthetic_scene(...), tmp_path / "s")``).
    Each reuse and the end of the session check that the folder still holds exactly the files scene.json
    lists, and fail naming the files a test changed."""
    cache: dict[tuple, Path] = {}

    def check(root: Path, when: str) -> None:
        changed = _changed_files(root)
        if changed:
            pytest.fail(
                f"the shared synthetic scene {root} was written to ({when}): {', '.join(changed[:10])}; "
                "a test that writes must copy it first",
                pytrace=False,
            )

    def make(**args) -> Path:
        key = _render_key(args)
        if key in cache:
            check(cache[key], "found on reuse")
        else:
            cache[key] = tmp_path_factory.mktemp("synthetic_scene")
            render_scene(cache[key], **args)
        return cache[key]

    yield make
    for root in cache.values():
        check(root, "found at the end of the session")
