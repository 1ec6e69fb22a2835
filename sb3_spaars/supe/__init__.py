"""SUPE (Wilcox et al., 2024) as a baseline: RLPD over a frozen skill model's latents, offline data relabelled."""

from typing import TYPE_CHECKING, Any

from sb3_spaars.supe.supe import SUPE

if TYPE_CHECKING:
    from sb3_spaars.supe.opal_iql import OPALIQL

__all__ = ["OPALIQL", "SUPE"]


def __getattr__(name: str) -> Any:
    # OPALIQL is imported on first use: `python -m sb3_spaars.supe.opal_iql` would otherwise find its own module
    # already imported (by `import sb3_spaars`) and warn before running it again as __main__.
    if name == "OPALIQL":
        from sb3_spaars.supe.opal_iql import OPALIQL

        return OPALIQL
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
