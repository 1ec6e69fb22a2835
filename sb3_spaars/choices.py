"""The one check for a setting that takes one of a few named values."""

from __future__ import annotations

from collections.abc import Collection
from typing import Any


def check_choice(name: str, value: Any, choices: Collection[Any]) -> None:
    """Raise a ``ValueError`` that names the setting, the value given and the values it takes, if ``value`` is not one."""
    if value not in choices:
        raise ValueError(f"Unknown {name} {value!r}; choose one of {tuple(choices)}.")
