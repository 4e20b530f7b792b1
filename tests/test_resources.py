"""The shipped presets and split lists (monomvsnet/config/resources.py): one copy of each file, found by
name from any working directory, and an error (never a fallback) that lists them when a name is not
shipped."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from monomvsnet.config import resources
from monomvsnet.config.io import ConfigError
from monomvsnet.data.views import read_scan_list
from monomvsnet.eval.tanks.submission import split_scenes
from monomvsnet.fusion.config import load_fusion_config
from monomvsnet.inference.config import load_inference_config
from monomvsnet.training.config import load_run_config

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "monomvsnet"


def test_one_copy_each_the_top_level_names_are_links():
    """configs/ and datasets/*/*.txt of the checkout are symlinks to the package's files."""
    assert (REPO / "configs").is_symlink() and (REPO / "configs").resolve() == PACKAGE / "configs"
    lists = sorted((REPO / "datasets").glob("*/*.txt"))
    assert len(lists) == 9  # dtu 3, blendedmvs 2, tnt 2, eth3d 2
    for path in lists:
        assert path.is_symlink(), path
        assert path.resolve() == PACKAGE / "datasets" / path.parent.name / path.name
    assert all(
        (REPO / "datasets" / name / "README.md").is_file() for name in ("dtu", "blendedmvs", "tnt", "eth3d")
    )


def test_package_data_declares_every_shipped_file():
    """pyproject's package-data patterns cover every preset and split list (the wheel test checks the
    wheel itself)."""
    block = (REPO / "pyproject.toml").read_text().split("[tool.setuptools.package-data]", 1)[1]
    patterns = re.findall(r'"([^"]+)"', re.search(r"^monomvsnet = \[(.*)\]$", block, re.M).group(1))
    shipped = [p.relative_to(PACKAGE) for p in [*PACKAGE.glob("configs/*"), *PACKAGE.glob("datasets/*/*")]]
    assert shipped and all(any(p.match(pattern) for pattern in patterns) for p in shipped)
    assert resources.presets() == sorted(p.stem for p in PACKAGE.glob("configs/*.yaml"))
    assert resources.split_lists() == sorted(
        f"datasets/{p.parent.name}/{p.name}" for p in PACKAGE.glob("datasets/*/*.txt")
    )


@pytest.mark.parametrize("spelling", ["dtu", "dtu.yaml", "configs/dtu.yaml", "./configs/dtu.yaml"])
def test_preset_names_resolve_from_any_directory(spelling, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert resources.preset_path(spelling) == PACKAGE / "configs" / "dtu.yaml"


def test_an_existing_file_wins_and_unknown_names_list_the_presets(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "configs").mkdir()
    (tmp_path / "configs" / "dtu.yaml").write_text("train: {lr: 0.5}\n")
    assert resources.preset_path("configs/dtu.yaml") == Path("configs/dtu.yaml")  # the user's own file
    assert load_run_config("configs/dtu.yaml").train.lr == 0.5
    assert load_run_config("dtu").train.lr == 1e-3  # the bare name: the shipped preset
    for bad in ("nope", "configs/nope.yaml", str(tmp_path / "dtu.yaml"), "../configs/dtu.yaml", "x/dtu.yaml"):
        with pytest.raises(ConfigError, match=r"not found \(tried .*; the shipped presets are .*dtu_te") as e:
            resources.preset_path(bad)
        assert bad in str(e.value)


def test_every_loader_takes_preset_names(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = load_inference_config("dtu_test", ["dataset.root=x", "output_dir=y", "weights.random=true"])
    assert cfg.dataset.fields["scans"] == "datasets/dtu/test.txt"
    assert load_fusion_config("fusion_dtu", [], "in").input == "in"
    assert list(load_run_config("synthetic").model.ndepths) == [8, 8, 4, 4]


def test_split_lists_resolve_from_any_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = resources.split_list("datasets/dtu/test.txt")
    assert path == PACKAGE / "datasets" / "dtu" / "test.txt"
    assert len(read_scan_list("datasets/dtu/test.txt")) == 22
    assert len(split_scenes("intermediate")) == 8
    # A list file of the working directory is used first; an unknown one is an error naming the shipped lists.
    (tmp_path / "datasets" / "dtu").mkdir(parents=True)
    (tmp_path / "datasets" / "dtu" / "test.txt").write_text("scan7\n")
    assert read_scan_list("datasets/dtu/test.txt") == ["scan7"]
    with pytest.raises(ConfigError, match=r"list file not found: datasets/dtu/nope\.txt .*datasets/tnt/"):
        read_scan_list("datasets/dtu/nope.txt")
    with pytest.raises(ConfigError, match=r"list file not found: /abs/list\.txt \(tried /abs/list\.txt\)"):
        read_scan_list("/abs/list.txt")


def test_training_check_names_the_key_of_a_missing_list(tmp_path, monkeypatch):
    from monomvsnet.training.config import check_run_config

    monkeypatch.chdir(tmp_path)
    cfg = load_run_config(
        "synthetic",
        [f"data.train.root={tmp_path}", "data.train.scans=datasets/x/y.txt", "data.val=null"],
    )
    with pytest.raises(ConfigError, match=r"data\.train\.scans: scan list file not found"):
        check_run_config(cfg)


def test_fusion_entry_sets_the_wait_policy_before_torch():
    """``monomvsnet-fuse`` (monomvsnet.fusion.cli) and fusion.py: OMP_WAIT_POLICY=PASSIVE is in the
    environment when torch is first imported (``import monomvsnet`` alone does not import torch)."""
    code = (
        "import os, sys\n"
        "seen = []\n"
        "class Hook:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'torch' and not seen:\n"
        "            seen.append(os.environ.get('OMP_WAIT_POLICY'))\n"
        "sys.meta_path.insert(0, Hook())\n"
        "import monomvsnet\n"
        "assert 'torch' not in sys.modules\n"
        "import {module}\n"
        "print(seen)\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    env["PYTHONPATH"] = f"{REPO}{os.pathsep}{env.get('PYTHONPATH', '')}"
    for module, cwd in (("monomvsnet.fusion.cli", None), ("fusion", REPO)):
        proc = subprocess.run(
            [sys.executable, "-c", code.format(module=module)],
            cwd=cwd,
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert proc.returncode == 0, proc.stderr
        assert proc.stdout.strip() == "['PASSIVE']", (module, proc.stdout)
