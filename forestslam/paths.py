"""Where the repository's own files are: the shipped configs beside the packages."""

from __future__ import annotations

from pathlib import Path

#: The repository root: the folder holding the `forestslam` package (and `configs/`).
REPO_ROOT = Path(__file__).resolve().parent.parent


def config_path(name: str) -> Path:
    """`<repo>/configs/<name>`, e.g. config_path("botanic_garden.yaml")."""
    return REPO_ROOT / "configs" / name
