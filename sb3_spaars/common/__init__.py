"""Parts shared by this package's algorithms (SPAARS, RLPD, IQL)."""

from sb3_spaars.common.ensemble import EnsembleCritic
from sb3_spaars.common.offline_buffer import fill_replay_buffer, offline_replay_buffer

__all__ = ["EnsembleCritic", "fill_replay_buffer", "offline_replay_buffer"]
