"""The documentation site (mkdocs.yml, docs/, the docstrings) builds with --strict: a warning is an error."""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys

import pytest
from _helpers import REPO

# one API page per package, each rendering it with a `::: kcbf.<package>` block
PACKAGES = (
    "systems",
    "backup",
    "legacy",
    "data",
    "dictionaries",
    "koopman",
    "bounds",
    "safety",
    "sim",
    "eval",
    "pipeline",
    "export",
)
DOCS_EXTRA = ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python")


def _docs_extra_installed() -> bool:
    try:
        return all(importlib.util.find_spec(name) is not None for name in DOCS_EXTRA)
    except ModuleNotFoundError:  # a parent package of a dotted name is missing
        return False


def test_every_package_has_an_api_page():
    nav = (REPO / "mkdocs.yml").read_text()
    for pkg in PACKAGES:
        page = REPO / "docs" / "api" / f"{pkg}.md"
        assert re.search(rf"^::: kcbf\.{pkg}(\.|$)", page.read_text(), flags=re.M), page
        assert f"api/{pkg}.md" in nav, pkg


@pytest.mark.slow  # `make test` builds the same site with --strict before the suite (the docs target)
@pytest.mark.skipif(
    not _docs_extra_installed(), reason="the [docs] extra is not installed (make test installs it)"
)
def test_site_builds_strict(tmp_path):
    site = tmp_path / "site"
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    cmd = [sys.executable, "-m", "mkdocs", "build", "--strict", "-f", str(REPO / "mkdocs.yml")]
    cmd += ["-d", str(site)]
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    assert "WARNING" not in r.stderr, r.stderr[-4000:]
    # the README is the guide page, its docs/ links pointing at the pages beside it
    guide = (site / "guide" / "index.html").read_text()
    assert "The two commands" in guide and 'href="../certificate/"' in guide
    # the API reference holds the docstrings, parsed as Google style (a Parameters table)
    export = (site / "api" / "export" / "index.html").read_text()
    assert 'id="kcbf.export.load_controller"' in export and "allow_imports" in export
    assert "Parameters:" in export
    for pkg in PACKAGES:
        assert (site / "api" / pkg / "index.html").is_file(), pkg
