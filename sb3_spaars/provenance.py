"""What produced a file: the commit, package versions and time, stored beside every dataset and result."""

from __future__ import annotations

import datetime
import importlib.metadata
import subprocess
from pathlib import Path
from typing import Any

# What a result depends on: a change elsewhere (result files written by running jobs, notes) leaves it clean.
CODE_PATHS = ("sb3_spaars", "benchmarks/*.py", "hyperparams", "train.py", "enjoy.py", "setup.py")
PACKAGES = ("sb3_spaars", "stable-baselines3", "torch", "gymnasium", "gymnasium-robotics", "mujoco", "minari")


def git_commit() -> str:
    """The commit of this package's checkout, with ``-dirty`` if its code (:data:`CODE_PATHS`) has local changes."""
    root = Path(__file__).resolve().parent.parent
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True, timeout=10
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--", *CODE_PATHS], cwd=root, capture_output=True, text=True, timeout=10
        ).stdout.strip()
        return commit + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def package_versions() -> dict[str, str]:
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def provenance(**extra: Any) -> dict[str, Any]:
    """Commit, versions and UTC time, plus whatever the caller adds (dataset, steps, seeds, command)."""
    return {
        "commit": git_commit(),
        "versions": package_versions(),
        "created_utc": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        **extra,
    }


def result_path(path: str | Path, overwrite: bool, elsewhere: str = "") -> Path:
    """``path``, checked before a long job writes it: an existing result is replaced only when asked.

    :param elsewhere: the caller's flags that choose another path (for the error), e.g. ``"--label or --out"``.
    :raises FileExistsError: ``path`` exists and ``overwrite`` is off.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        also = f", or {elsewhere} to write elsewhere" if elsewhere else ""
        raise FileExistsError(f"{path} already exists (a committed result?); pass --overwrite to replace it{also}.")
    return path
