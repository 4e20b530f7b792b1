"""The README as the front door and the manual in docs/: its links, its generated tables, the site build.

The site is built with MkDocs in strict mode (a link to a missing page or heading fails the build); the
configuration tables of docs/configuration.md are generated from the dataclasses by
scripts/config_tables.py and must be what the script writes now.
"""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
PAGE = REPO / "docs" / "configuration.md"


def config_tables():
    spec = importlib.util.spec_from_file_location("config_tables", REPO / "scripts" / "config_tables.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def slug(heading: str) -> str:
    """The anchor GitHub and MkDocs give a heading: lower case, punctuation dropped, spaces as dashes."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    text = re.sub(r"^```.*?^```", "", path.read_text(), flags=re.S | re.M)
    return {slug(m.group(1)) for m in re.finditer(r"^#{1,6} (.*)$", text, flags=re.M)}


def test_readme_is_short_and_has_no_dated_measurements():
    """At most 250 lines, and no date: the measurements live in docs/performance.md."""
    text = README.read_text()
    assert len(text.splitlines()) <= 250
    assert not re.findall(r"20\d\d-\d\d-\d\d", text)


def test_readme_links_resolve():
    """Every relative link of the README names a file of the checkout, and its #anchor a heading there."""
    links = re.findall(r"\]\(([^)\s]+)\)", README.read_text())
    local = [link for link in links if not re.match(r"[a-z]+://", link)]
    assert len(local) > 20
    for link in local:
        target, _, anchor = link.partition("#")
        path = (REPO / target) if target else README
        assert path.is_file(), f"README links to {target}, which does not exist"
        if anchor:
            assert anchor in anchors(path), f"README links to {link}: no such heading in {target or 'README'}"


def test_readme_reaches_weights_recipes_and_configuration():
    """The weights table (one row per file, each with its settings), the DTU recipe and the own-photos
    recipe are on the README itself; the configuration reference is one link away."""
    text = README.read_text()
    weights = text.split("## Weights\n", 1)[1].split("\n## ", 1)[0]
    rows = [line for line in weights.splitlines() if line.startswith("| `")]
    files = [re.match(r"\| `([^`]+)`", row).group(1) for row in rows]
    assert files == [
        "depth_anything_v2_vits.pth",
        "depth_anything_v2_vitb.pth",
        "depth_anything_v2_vitl.pth",
        "TEED_model.pth",
        "dtu_best.ckpt",
        "bld_best.ckpt",
    ]
    for row in rows:
        assert "`weights." in row.rsplit("|", 2)[-2], f"no setting named for {row[:40]}"
    for heading in ("## Your own photos", "## DTU: test, fuse, evaluate", "## Training", "## Python API"):
        assert f"\n{heading}\n" in text
    dtu = text.split("## DTU: test, fuse, evaluate\n", 1)[1].split("\n## ", 1)[0]
    assert [c.split()[1] for c in re.findall(r"^python [^\n]+", dtu, flags=re.M)] == [
        "test.py",
        "fusion.py",
        "-m",
    ]
    assert "(docs/configuration.md)" in text and "(docs/own-photos.md)" in text


def test_config_tables_are_generated_and_current():
    """docs/configuration.md is what scripts/config_tables.py writes from the dataclasses now."""
    text = PAGE.read_text()
    assert config_tables().render(text) == text, "run python scripts/config_tables.py"


def test_config_tables_notice_a_missing_field():
    """A field row taken out of the page (as when a dataclass gains a field) makes the page stale, and
    regenerating puts it back with the dataclass's type and default."""
    text = PAGE.read_text()
    row = next(line for line in text.splitlines() if line.startswith("| `train.lr` |"))
    assert row.startswith("| `train.lr` | float | `0.001` |")
    stale = text.replace(row + "\n", "")
    module = config_tables()
    regenerated = module.render(stale)
    assert regenerated != stale
    assert "| `train.lr` | float | `0.001` | " in regenerated


def test_config_tables_script_check_exits_1_on_a_stale_page(tmp_path):
    """``--check`` exits 1 on a page whose table lacks a field, 0 on the page as committed."""
    stale = tmp_path / "configuration.md"
    text = PAGE.read_text()
    stale.write_text(re.sub(r"^\| `log\.keep_last` .*\n", "", text, flags=re.M))
    script = [sys.executable, str(REPO / "scripts" / "config_tables.py"), "--check"]
    assert subprocess.run([*script, "--page", str(stale)], capture_output=True).returncode == 1
    assert subprocess.run(script, capture_output=True).returncode == 0


def test_docs_site_builds_in_strict_mode(tmp_path):
    """``mkdocs build --strict``: every page of the nav exists, every link and anchor resolves."""
    pytest.importorskip("mkdocs", reason="the dev extra installs mkdocs")
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=REPO,
        capture_output=True,
        text=True,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    for page in ("", "configuration", "datasets/dtu", "performance"):  # a dataset README, via the hook
        assert (tmp_path / "site" / page / "index.html").is_file(), page


def test_strict_build_fails_on_a_broken_link(tmp_path):
    """The strict build is a real check: a page with a link to a missing page fails it."""
    pytest.importorskip("mkdocs", reason="the dev extra installs mkdocs")
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "index.md").write_text("# Home\n\nSee [the missing page](missing.md).\n")
    (tmp_path / "mkdocs.yml").write_text("site_name: t\ndocs_dir: docs\n")
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
    )
    assert proc.returncode != 0 and "missing.md" in proc.stderr
