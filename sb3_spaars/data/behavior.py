"""The behaviour policies this package ships, one per locomotion ``medium`` task, so data is generated in minutes.

Each ``behavior_policies/<task>.zip`` is an SB3 ``SAC`` checkpoint, early-stopped at D4RL's "medium" level (a third
of expert, stochastic return), and ``<task>.json`` beside it says how it was trained and what it scores, with the
zip's SHA-256: a zip that does not match its file is refused rather than used to make data silently different.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

PACKAGED_DIR = Path(__file__).resolve().parent / "behavior_policies"


class PackagedPolicyError(RuntimeError):
    """A packaged behaviour policy is missing, or its zip does not match its provenance file."""


def sha256(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def packaged_tasks() -> list[str]:
    """Task ids with a packaged behaviour policy."""
    return sorted(p.stem for p in PACKAGED_DIR.glob("*.json"))


def packaged_policy_info(task_id: str) -> dict[str, Any] | None:
    """The provenance record of ``task_id``'s packaged policy, or ``None`` when there is none."""
    record = PACKAGED_DIR / f"{task_id}.json"
    return json.loads(record.read_text()) if record.is_file() else None


def packaged_policy(task_id: str) -> Path | None:
    """The checked zip of ``task_id``'s packaged behaviour policy, or ``None`` when the package has none.

    :raises PackagedPolicyError: the zip is missing or its hash differs from the one its provenance file records.
    """
    info = packaged_policy_info(task_id)
    if info is None:
        return None
    path = PACKAGED_DIR / f"{task_id}.zip"
    if not path.is_file():
        raise PackagedPolicyError(
            f"{path} is missing although {path.with_suffix('.json')} describes it; reinstall sb3_spaars."
        )
    digest = sha256(path)
    if digest != info["sha256"]:
        raise PackagedPolicyError(
            f"{path} does not match its provenance file (sha256 {digest[:12]}..., expected {info['sha256'][:12]}...): "
            "the file was changed or is corrupt; reinstall sb3_spaars, or pass --behavior-policy with your own checkpoint."
        )
    return path
