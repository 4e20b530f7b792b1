"""The package's import layers follow the pipeline: every module imports only from its own subpackage or
from a layer below it, a low module of a subpackage loads none of its higher ones, every ``monomvsnet``
import in the project names a module that exists, and files stay short enough to read in one sitting."""

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "monomvsnet"

# Lowest first. A module may import from its own entry or from any entry of a lower layer; entries of one
# layer (training and fusion) do not import each other.
LAYERS = [
    ["monomvsnet.utils"],  # atomic writes, errors, malloc, DDP helpers, colour maps
    ["monomvsnet.config"],  # config dataclasses, YAML I/O, shipped presets
    ["monomvsnet.sfm.colmap_model"],  # the sparse-model type and its pycolmap reader (loaders read it too)
    ["monomvsnet.geometry", "monomvsnet.sampling"],  # camera maths and depth hypotheses
    ["monomvsnet.models"],  # the network and its builder
    ["monomvsnet.data"],  # file formats (PLY, the inference output files) and loaders
    ["monomvsnet.eval"],  # metrics and benchmarks' evaluation
    ["monomvsnet.synthetic"],  # the synthetic scene renderer
    ["monomvsnet.training", "monomvsnet.fusion"],
    ["monomvsnet.export.onnx_ops"],  # ONNX translations of operators the exporter lacks
    ["monomvsnet.export"],  # checkpoint -> model.onnx + sidecar (the exporter and its CLI)
    [
        "monomvsnet.inference"
    ],  # the run config, the runner and its backends (torch, ONNX Runtime), test.py's CLI
    ["monomvsnet.sfm"],  # COLMAP conversion and the photos-to-cloud pipeline (runs inference and fusion)
    ["monomvsnet.report", "monomvsnet.viewer"],  # what a run made, drawn: panels, HTML page, 3-D viewer
    # the demo, the export's agreement check (it renders a scene and runs both runtimes), the package root
    ["monomvsnet.demo", "monomvsnet.export.check", "monomvsnet"],
]

# Files over MAX_LINES, each with the reason it is not split (yet).
MAX_LINES = 450
LONG_FILES: dict[str, str] = {}


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def module_file(module: str) -> Path | None:
    """The file of a module of this source tree (not of an installed copy), or None."""
    path = REPO.joinpath(*module.split("."))
    for candidate in (path.with_suffix(".py"), path / "__init__.py"):
        if candidate.is_file():
            return candidate
    return None


def entry(module: str) -> tuple[int, str]:
    """The layer and entry of a module: the longest matching prefix."""
    best = None
    for rank, prefixes in enumerate(LAYERS):
        for prefix in prefixes:
            if module == prefix or module.startswith(prefix + "."):
                if best is None or len(prefix) > len(best[1]):
                    best = (rank, prefix)
    assert best is not None, f"{module} is in no layer of LAYERS"
    return best


def imported_modules(path: Path) -> list[tuple[int, str]]:
    """(line, absolute module) of every monomvsnet import in ``path``, function-level imports included."""
    is_package = path.name == "__init__.py"
    here = module_name(path).split(".") if path.is_relative_to(PACKAGE) else []
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names if a.name.split(".")[0] == "monomvsnet"]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here if is_package else here[:-1]
                base = base[: len(base) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            if module.split(".")[0] != "monomvsnet":
                continue
            for a in node.names:  # ``from monomvsnet.eval import dtu`` imports the module monomvsnet.eval.dtu
                sub = f"{module}.{a.name}"
                found.append((node.lineno, sub if module_file(sub) else module))
    return found


PACKAGE_FILES = sorted(PACKAGE.rglob("*.py"))


def test_no_module_imports_from_a_layer_above_it():
    """Every import inside the package goes to the module's own entry of LAYERS or to a lower layer; the
    message lists every import that does not, in every file."""
    upward = []
    for path in PACKAGE_FILES:
        rank, own = entry(module_name(path))
        for line, module in imported_modules(path):
            target_rank, target = entry(module)
            if not (target == own or target_rank < rank):
                upward.append(
                    f"{path.relative_to(REPO)}:{line} imports {module} ({target}, layer {target_rank}) "
                    f"from {own} (layer {rank})"
                )
    assert not upward, "\n".join(upward)


def test_every_project_import_names_a_module_of_this_tree():
    """No file imports a module path that no longer exists (the layout moved modules, with no shims)."""
    files = [*PACKAGE_FILES, *sorted((REPO / "tests").glob("*.py")), *sorted((REPO / "scripts").glob("*.py"))]
    files += sorted(REPO.glob("*.py"))
    missing = []
    for path in files:
        for line, module in imported_modules(path):
            if module_file(module) is None:
                missing.append(f"{path.relative_to(REPO)}:{line} {module}")
    assert not missing


def test_files_stay_short():
    """No file of the package is over MAX_LINES lines unless LONG_FILES says why; LONG_FILES lists no
    file that has become short or gone."""
    lengths = {str(p.relative_to(REPO)): len(p.read_text().splitlines()) for p in PACKAGE_FILES}
    long = {name for name, n in lengths.items() if n > MAX_LINES}
    assert long <= set(LONG_FILES), {name: lengths[name] for name in long - set(LONG_FILES)}
    assert {name for name in LONG_FILES if lengths.get(name, 0) <= MAX_LINES} == set()


# A module, the modules importing it must not load with it, and names it must still give on first use.
LIGHT_IMPORTS = [
    (
        "monomvsnet.data.outputs",  # the inference output files: fusion and eval, below the runner, read them
        [
            "torch",
            "monomvsnet.inference.config",
            "monomvsnet.inference.runner",
            "monomvsnet.inference.runtime",
            "monomvsnet.inference.onnx_network",
            "monomvsnet.inference.cli",
        ],
        "from monomvsnet.inference import InferenceConfig, build_runner, cli_main, load_inference_config, "
        "run_inference",
    ),
    (
        "monomvsnet.inference.onnx_network",  # inference's runtime=onnxruntime
        [
            "monomvsnet.export.cli",
            "monomvsnet.export.check",
            "monomvsnet.export.onnx_ops",
            "monomvsnet.inference.config",
            "monomvsnet.inference.runner",
            "monomvsnet.inference.cli",
        ],
        "from monomvsnet.export import cli_main, export_onnx",
    ),
]


@pytest.mark.parametrize("module, absent, names", LIGHT_IMPORTS, ids=[m for m, *_ in LIGHT_IMPORTS])
def test_a_low_module_of_a_subpackage_loads_nothing_above_it(module, absent, names):
    """Importing a low module of a subpackage runs the subpackage's ``__init__.py`` first: neither loads
    the subpackage's higher modules, and the names the ``__init__`` re-exports resolve on first use."""
    code = (
        f"import sys\nimport {module}\n"
        f"loaded = [m for m in {absent!r} if m in sys.modules]\n"
        f"assert not loaded, loaded\n{names}\n"
    )
    env = {**os.environ, "PYTHONPATH": f"{REPO}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    proc = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
