"""MkDocs hook: the per-dataset READMEs (datasets/<name>/README.md) become the site's datasets/<name>.md.

They stay where a checkout's reader finds them, next to the split lists, and are not copied into docs/.
"""

from __future__ import annotations

from pathlib import Path

from mkdocs.structure.files import File, Files

DATASETS = Path(__file__).resolve().parents[1] / "datasets"


def on_files(files: Files, config) -> Files:
    for readme in sorted(DATASETS.glob("*/README.md")):
        files.append(File.generated(config, f"datasets/{readme.parent.name}.md", abs_src_path=str(readme)))
    return files
