"""SUPE (Wilcox et al., 2024) as a baseline: RLPD over a frozen skill model's latents, offline data relabelled."""

from sb3_spaars.supe.opal_iql import OPALIQL
from sb3_spaars.supe.supe import SUPE

__all__ = ["OPALIQL", "SUPE"]
