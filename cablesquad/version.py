"""The software version, written into logs, dataset manifests and model cards."""

from __future__ import annotations

import functools
import subprocess
from importlib.metadata import PackageNotFoundError
from importlib.metadata import version as package_version
from pathlib import Path

SOURCE = Path(__file__).resolve().parent.parent


@functools.cache
def software_version() -> str:
    """The package version, plus the git commit when running from the project's own checkout."""
    try:
        base = package_version("cablesquad")
    except PackageNotFoundError:
        base = "0+unknown"
    if not (SOURCE / ".git").exists() or not (SOURCE / "pyproject.toml").is_file():
        return base  # an installed wheel: site-packages may lie inside somebody else's repository
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=SOURCE, capture_output=True, text=True, timeout=5, check=True
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return base
    return f"{base}+git.{commit}" if commit else base
