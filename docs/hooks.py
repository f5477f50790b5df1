"""mkdocs hook: the repository's README.md becomes the site's guide page (guide.md), its links made
relative to docs/ (README links `docs/x.md` and shows `docs/x.png`; the page sits beside them)."""

from __future__ import annotations

import re
from pathlib import Path

from mkdocs.structure.files import File, Files

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_as_page(text: str) -> str:
    """README markdown with its `](docs/...)` links and images pointed at the page beside them."""
    return re.sub(r"\]\(docs/", "](", text)


def on_files(files: Files, config) -> Files:
    files.append(File.generated(config, "guide.md", content=readme_as_page(README.read_text())))
    return files
