"""The documentation site: it builds strictly, and the API page covers the public API."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

import gridtick

ROOT = Path(__file__).resolve().parent.parent
DOCS_PACKAGES = {
    "mkdocs": "mkdocs",
    "material": "mkdocs-material",
    "mkdocstrings": "mkdocstrings",
    "mkdocstrings_handlers.python": "mkdocstrings-python",
}


def _missing_docs_packages() -> list[str]:
    missing = []
    for module, package in DOCS_PACKAGES.items():
        try:
            found = importlib.util.find_spec(module) is not None
        except ModuleNotFoundError:  # the parent package of a dotted name is missing
            found = False
        if not found:
            missing.append(package)
    return missing


def test_mkdocs_build_strict(tmp_path: Path) -> None:
    """`mkdocs build --strict` succeeds: no broken link, anchor, snippet or docstring."""
    missing = _missing_docs_packages()
    if missing:
        pytest.skip(
            f"docs packages not installed ({', '.join(missing)}): pip install -e '.[docs]'"
        )
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "mkdocs",
            "build",
            "--strict",
            "--config-file",
            str(ROOT / "mkdocs.yml"),
            "--site-dir",
            str(tmp_path / "site"),
        ],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert (tmp_path / "site" / "api" / "index.html").is_file()


def test_api_page_documents_every_public_name() -> None:
    """docs/api.md has a mkdocstrings `:::` entry for every name in gridtick.__all__."""
    api = (ROOT / "docs" / "api.md").read_text(encoding="utf-8")
    entries = {
        line.removeprefix(":::").strip() for line in api.splitlines() if line.startswith(":::")
    }
    missing = [name for name in gridtick.__all__ if f"gridtick.{name}" not in entries]
    assert not missing, f"not in docs/api.md: {missing}"
    assert "gridtick.testing" in entries
