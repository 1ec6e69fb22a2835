"""RLPD's policy: SB3 SAC's actor with a LayerNorm ensemble critic."""

from __future__ import annotations

from typing import Any

from stable_baselines3.common.preprocessing import get_action_dim, get_flattened_obs_dim
from stable_baselines3.sac.policies import SACPolicy

from sb3_spaars.common.ensemble import EnsembleCritic


class RLPDPolicy(SACPolicy):
    """SAC's squashed-Gaussian actor; the critic is an :class:`EnsembleCritic` of ``n_critics`` members.

    :param layer_norm: LayerNorm in the critic's hidden layers (RLPD's key stabilizer with offline data).
    :param kwargs: SB3 ``SACPolicy``'s (``n_critics`` = K, ``net_arch``, ...).
    """

    def __init__(self, *args: Any, layer_norm: bool = True, **kwargs: Any) -> None:
        self.layer_norm = layer_norm
        kwargs.setdefault("n_critics", 10)
        super().__init__(*args, **kwargs)

    def make_critic(self, features_extractor: Any = None) -> EnsembleCritic:  # type: ignore[override]
        return EnsembleCritic(
            get_flattened_obs_dim(self.observation_space),
            get_action_dim(self.action_space),
            int(self.critic_kwargs["n_critics"]),  # type: ignore[call-overload]
            list(self.critic_kwargs["net_arch"]),  # type: ignore[call-overload]
            layer_norm=self.layer_norm,
            activation_fn=self.critic_kwargs["activation_fn"],  # type: ignore[arg-type]
        ).to(self.device)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {**super()._get_constructor_parameters(), "layer_norm": self.layer_norm}
