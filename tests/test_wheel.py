"""The wheel works from any folder: built with ``pip wheel``, installed into a fresh virtual environment,
and run from a folder outside the checkout with the source tree out of sight (no PYTHONPATH).

The venv is created with ``--system-site-packages`` and a ``.pth`` file naming this interpreter's
site-packages, so torch, numpy, ... come from the environment that runs the tests and nothing is
downloaded; the venv's own site-packages comes first, so ``import monomvsnet`` is the installed wheel
(checked through ``monomvsnet.__file__``). Checked there: every preset and split list resolves to the
files of the source tree; the demo (``--steps 1``) runs; the console scripts exist and train, test and fuse
a tiny synthetic scene; and ``monomvsnet-reconstruct`` with a checkpoint gives the same depth maps and
point cloud as the source checkout.

Cost on 2 cores (idle / shared with other jobs): build + venv + install 5-12 s, the demo 45-80 s, the
console-script runs 14-40 s, the reconstruct comparison 18-36 s: 1.5 to 3 minutes in all.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import site
import subprocess
import sys
import time
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "monomvsnet"

pytestmark = pytest.mark.slow


class Installed:
    """The installed wheel: a venv, and a working folder outside the checkout to run it in."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.venv = root / "venv"
        self.bin = self.venv / "bin"
        self.python = self.bin / "python"
        self.work = root / "work"

    def env(self, source_tree: bool = False) -> dict[str, str]:
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "MONOMVSNET_DEBUG")}
        env["PATH"] = f"{self.bin}{os.pathsep}{env.get('PATH', '')}"
        env["OMP_NUM_THREADS"] = "1"
        if source_tree:  # the checkout's package instead of the installed one (for comparisons)
            env["PYTHONPATH"] = str(REPO)
        return env

    def run(self, args: list[str], expect: int = 0, timeout: int = 600, **kw) -> subprocess.CompletedProcess:
        start = time.perf_counter()
        proc = subprocess.run(
            [str(a) for a in args],
            cwd=self.work,
            env=self.env(**kw),
            capture_output=True,
            text=True,
            timeout=timeout,
        )
        sys.stderr.write(f"[{time.perf_counter() - start:5.1f} s] {' '.join(map(str, args))}\n")
        assert proc.returncode == expect, (
            f"{args}: exit {proc.returncode}\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"
        )
        return proc

    def python_json(self, code: str, **kw) -> dict:
        """Run ``code`` with the venv's Python in the working folder; it prints one JSON object last."""
        return json.loads(self.run([self.python, "-c", code], **kw).stdout.strip().splitlines()[-1])


def shipped_files() -> dict[str, str]:
    """Every preset and split list of the source tree, by the name the package gives it."""
    files = {f"configs/{p.name}": p.read_text() for p in sorted(PACKAGE.glob("configs/*.yaml"))}
    files |= {
        f"datasets/{p.parent.name}/{p.name}": p.read_text() for p in sorted(PACKAGE.glob("datasets/*/*.txt"))
    }
    return files


def console_scripts() -> list[str]:
    block = (REPO / "pyproject.toml").read_text().split("[project.scripts]", 1)[1].split("\n[", 1)[0]
    return re.findall(r"^(monomvsnet-[\w-]+) = ", block, flags=re.M)


def _has_setuptools(major: int) -> bool:
    try:
        import setuptools
    except ImportError:
        return False
    return int(setuptools.__version__.split(".")[0]) >= major


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Installed:
    inst = Installed(tmp_path_factory.mktemp("wheel"))
    # Build from a copy of what the wheel is made of: the build leaves nothing in the checkout.
    src = inst.root / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    shutil.copytree(PACKAGE, src / "monomvsnet", ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    # This environment's setuptools when it has one that builds pyproject.toml projects (offline);
    # else pip's isolated build, which fetches setuptools from the package index.
    isolation = ["--no-build-isolation"] if _has_setuptools(64) else []
    start = time.perf_counter()
    subprocess.run([*pip, "wheel", "--no-deps", *isolation, "-w", inst.root / "dist", src], check=True)
    (wheel,) = (inst.root / "dist").glob("monomvsnet-*.whl")
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", inst.venv], check=True)
    purelib = subprocess.run(
        [inst.python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    # This interpreter's packages (torch, ...), after the venv's own site-packages.
    (Path(purelib) / "_outer_site_packages.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    subprocess.run(
        [
            inst.python,
            "-m",
            "pip",
            "--disable-pip-version-check",
            "-q",
            "install",
            "--no-deps",
            wheel,
        ],
        check=True,
    )
    sys.stderr.write(f"[{time.perf_counter() - start:5.1f} s] wheel built and installed into {inst.venv}\n")
    inst.wheel = wheel
    inst.purelib = Path(purelib)
    inst.work.mkdir()
    return inst


def test_wheel_holds_the_shipped_files(installed):
    names = set(zipfile.ZipFile(installed.wheel).namelist())
    assert {f"monomvsnet/{name}" for name in shipped_files()} <= names


def test_installed_package_is_imported_and_resolves_every_preset_and_split_list(installed):
    """From a folder outside the checkout: ``monomvsnet`` is the installed copy, and every preset (by
    name, name.yaml and configs/name.yaml) and split list (as the presets name it, datasets/...) resolves to
    a file with the source tree's content; every split list a preset names is shipped and parses
    (datasets/blendedmvs/train.txt, a template that no preset names, is empty)."""
    result = installed.python_json(
        "import json, sys, yaml, monomvsnet\n"
        "from monomvsnet.config import resources\n"
        "from monomvsnet.data.views import read_scan_list\n"
        "from monomvsnet.eval.tanks.submission import split_scenes\n"
        "files, named = {}, []\n"
        "def walk(v):\n"
        "    if isinstance(v, dict): [walk(x) for x in v.values()]\n"
        "    elif isinstance(v, list): [walk(x) for x in v]\n"
        "    elif isinstance(v, str) and v.startswith('datasets/'): named.append(v)\n"
        "for name in resources.presets():\n"
        "    spellings = (name, name + '.yaml', f'configs/{name}.yaml')\n"
        "    paths = {str(resources.preset_path(s)) for s in spellings}\n"
        "    assert len(paths) == 1, paths\n"
        "    files[f'configs/{name}.yaml'] = open(paths.pop()).read()\n"
        "    walk(yaml.safe_load(files[f'configs/{name}.yaml']))\n"
        "for name in resources.split_lists():\n"
        "    files[name] = resources.split_list(name).read_text()\n"
        "for name in named:\n"
        "    assert read_scan_list(name), name\n"
        "print(json.dumps({'file': monomvsnet.__file__, 'path': sys.path, 'files': files, 'named': named,\n"
        "                  'tnt': len(split_scenes('intermediate')),\n"
        "                  'where': str(resources.preset_path('dtu'))}))\n"
    )
    assert Path(result["file"]).is_relative_to(installed.purelib), result["file"]
    assert Path(result["where"]).is_relative_to(installed.purelib / "monomvsnet" / "configs")
    assert not any(p and Path(p).resolve() == REPO for p in result["path"]), result["path"]
    assert result["files"] == shipped_files()
    assert {"datasets/dtu/train.txt", "datasets/dtu/test.txt", "datasets/tnt/intermediate.txt"} <= set(
        result["named"]
    )
    assert result["tnt"] == 8


def test_console_scripts_exist(installed):
    scripts = console_scripts()
    assert {"monomvsnet-train", "monomvsnet-test", "monomvsnet-fuse", "monomvsnet-reconstruct"} <= set(
        scripts
    )
    for name in scripts:
        assert (installed.bin / name).is_file(), name
    for name in ("monomvsnet-reconstruct", "monomvsnet-colmap2mvs"):
        installed.run([name, "--help"])
    # The error contract, with the shipped presets listed.
    proc = installed.run(["monomvsnet-test", "--config", "nope"], expect=2)
    assert proc.stderr.strip().splitlines()[-1].startswith("monomvsnet-test: error: config 'nope' not found")
    assert "generic_test" in proc.stderr


def test_demo_runs_from_the_installed_package(installed):
    """``python -m monomvsnet.demo --steps 1`` (its presets read from the package). One training step
    leaves the network's cloud empty, most likely: then metrics.json says so and no points.ply is
    written; the baseline's cloud is always there."""
    out = installed.work / "demo"
    start = time.perf_counter()
    installed.run([installed.python, "-m", "monomvsnet.demo", "--steps", "1", "--out", out])
    sys.stderr.write(f"demo --steps 1: {time.perf_counter() - start:.1f} s\n")
    metrics = json.loads((out / "metrics.json").read_text(), parse_constant=lambda c: 1 / 0)
    assert (out / "points.ply").is_file() == (metrics["point_cloud_mm"]["monomvsnet"]["points"] > 0)
    assert (out / "baseline_median_plane.ply").is_file()
    assert len(list((out / "depth" / "generic" / "depth_est").glob("*.pfm"))) == 16


def test_console_scripts_train_test_and_fuse(installed):
    """monomvsnet-train --config synthetic (on the scans of the shipped datasets/dtu/val.txt),
    monomvsnet-test --config generic_test and monomvsnet-fuse --config fusion_dtu on a 6-view 128x128
    scene, from the working folder (no configs/ or datasets/ there)."""
    w = installed.work
    assert not (w / "configs").exists() and not (w / "datasets").exists()
    installed.run(
        [installed.python, "-m", "monomvsnet.synthetic", "--out", "scene", "--size", "128x128"]
        + ["--views", "6", "--lights", "1", "--layouts", "generic,dtu_training"]
    )
    # DTU training layout whose scans are those of the shipped validation list, all the one scene.
    dtu = w / "dtu_training"
    (dtu / "Rectified").mkdir(parents=True)
    (dtu / "Depths_raw").mkdir()
    (dtu / "Cameras").symlink_to(w / "scene" / "dtu_training" / "Cameras")
    for scan in (PACKAGE / "datasets" / "dtu" / "val.txt").read_text().split():
        (dtu / "Rectified" / f"{scan}_train").symlink_to(
            w / "scene" / "dtu_training" / "Rectified" / "scan1_train"
        )
        (dtu / "Depths_raw" / scan).symlink_to(w / "scene" / "dtu_training" / "Depths_raw" / "scan1")
    installed.run(
        ["monomvsnet-train", "--config", "synthetic", f"data.train.root={dtu}"]
        + ["data.train.scans=datasets/dtu/val.txt", "data.train.lights=[0]", "data.val=null"]
        + [
            "data.num_workers=0",
            "train.max_steps=1",
            "train.batch_size=1",
            "log.run_dir=run",
            "log.progress=false",
        ]
    )
    assert (w / "run" / "checkpoints" / "step_00000001.pt").is_file()
    installed.run(
        ["monomvsnet-test", "--config", "generic_test", "dataset.root=scene/generic", "weights.random=true"]
        + ["dataset.num_views=3", "output_dir=depth", "num_workers=0"]
    )
    assert len(list((w / "depth" / "generic" / "depth_est").glob("*.pfm"))) == 6
    proc = installed.run(
        [
            "monomvsnet-fuse",
            "--config",
            "fusion_dtu",
            "--input",
            "depth",
            "output=fused",
            "ply_name='{scan}.ply'",
        ]
    )
    assert re.search(r"^generic: \d+ points, 6 views", proc.stdout, flags=re.M), proc.stdout


def test_reconstruct_matches_the_source_checkout(installed):
    """monomvsnet-reconstruct with a checkpoint (random weights) on 8 photos, installed; then the source
    checkout's steps 7-8 (reconstruct.run_depth and run_fusion_step, same options, default presets) on the
    scene that run's SfM gave: byte-identical depth maps, confidence maps and points.ply. (SfM itself is
    not repeatable to the bit between two runs, multi-threaded, so it is run once.) Fusion accepts every
    pixel, as in test_colmap, so that random weights leave points."""
    pytest.importorskip("pycolmap", minversion="4.0")
    w = installed.work
    installed.run(
        [installed.python, "-m", "monomvsnet.synthetic", "--out", "photo_scene", "--size", "320x256"]
        + ["--views", "16", "--layouts", "generic"]
    )
    (w / "photos").mkdir()
    for vid in range(0, 16, 2):
        shutil.copy(w / "photo_scene" / "generic" / "images" / f"{vid:08d}.png", w / "photos")
    installed.run(
        [installed.python, "-c", "import torch; from monomvsnet import ModelConfig, MonoMVSNet; "
         "from monomvsnet.models.checkpoint import save_model_checkpoint; torch.manual_seed(0); "
         "save_model_checkpoint(MonoMVSNet(ModelConfig()), 'model.ckpt')"]
    )  # fmt: skip
    infer = ["dataset.max_w=128", "dataset.max_h=128", "num_workers=0"]
    fuse = ["scenes={}", "method=normal", "normal.conf=0", "normal.min_views=0"]
    installed.run(
        ["monomvsnet-reconstruct", "photos", "installed", "--checkpoint", "model.ckpt"]
        + ["--camera-model", "SIMPLE_PINHOLE", "--single-camera"]
        + [a for o in infer for a in ("--infer", o)]
        + [a for o in fuse for a in ("--fuse", o)]
    )
    summary = json.loads((w / "installed" / "summary.json").read_text())
    assert summary["num_points"] > 0 and summary["num_views"] == 8
    checkout = (
        "import json, monomvsnet\n"
        "from pathlib import Path\n"
        "from monomvsnet.sfm.reconstruct import SCENE, run_depth, run_fusion_step\n"
        "from monomvsnet.sfm.steps import ReconstructConfig\n"
        "from monomvsnet.config.sections import WeightsSection\n"
        f"cfg = ReconstructConfig(weights=WeightsSection('model.ckpt'), inference_overrides={infer!r}, "
        f"fusion_overrides={fuse!r})\n"
        "run_depth(Path('installed') / SCENE, Path('checkout') / 'depth', cfg)\n"
        "fused = run_fusion_step(Path('checkout') / 'depth', Path('checkout'), SCENE, cfg)\n"
        "print(json.dumps({'file': monomvsnet.__file__, 'num_points': int(fused.num_points)}))\n"
    )
    result = json.loads(
        installed.run([sys.executable, "-c", checkout], source_tree=True).stdout.strip().splitlines()[-1]
    )
    assert Path(result["file"]).resolve() == PACKAGE / "__init__.py"
    assert result["num_points"] == summary["num_points"]
    maps = sorted(p.relative_to(w / "installed") for p in (w / "installed" / "depth").rglob("*.pfm"))
    assert len(maps) == 16  # 8 depth + 8 confidence maps
    for rel in [*maps, Path("points.ply")]:
        assert (w / "installed" / rel).read_bytes() == (w / "checkout" / rel).read_bytes(), rel
