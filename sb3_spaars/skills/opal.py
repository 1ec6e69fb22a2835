"""OPAL temporal skills (SPAARS-SUPE): a BiGRU encoder over H-step chunks, a step-wise decoder and a prior p(z | s_1)."""

from __future__ import annotations

from typing import Any

import torch as th
from torch import nn

from sb3_spaars.common.networks import mlp
from sb3_spaars.skills.base import (
    DEFAULT_LATENT_BOUND,
    SkillModel,
    check_latent_dim,
    constructor_config,
    gaussian_params,
)

# OPAL's KL weight (Ajay et al., 2021).
OPAL_KL_WEIGHT = 0.1


class OPAL(SkillModel):
    """OPAL: q(z | s_1..H, a_1..H) by a bidirectional GRU, p(a_t | s_t, z) step by step, p(z | s_1).

    ``decode(z, obs)`` is the step-wise decoder: the same z is decoded with each new observation for H steps.
    ``encode`` and the ELBO take chunks shaped ``(B, H, obs_dim)`` and ``(B, H, action_dim)``.

    :param obs_dim: observation size.
    :param action_dim: action size d.
    :param latent_dim: k (OPAL: 8); must be below H * d, the size of the action chunk it encodes.
    :param action_low: action lower bounds.
    :param action_high: action upper bounds.
    :param horizon: H, the chunk length (OPAL: 10, SUPE: 4).
    :param hidden: hidden sizes of the decoder and prior MLPs.
    :param gru_hidden: hidden size of each GRU direction.
    :param gru_layers: stacked GRU layers.
    :param latent_bound: the latent action space is ``[-latent_bound, latent_bound]^k``.
    :param allow_large_latent: accept ``latent_dim >= horizon * action_dim``.
    """

    kind = "opal"

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        latent_dim: int,
        action_low: Any,
        action_high: Any,
        horizon: int = 10,
        hidden: tuple[int, ...] = (256, 256),
        gru_hidden: int = 200,
        gru_layers: int = 2,
        latent_bound: float = DEFAULT_LATENT_BOUND,
        allow_large_latent: bool = False,
    ) -> None:
        if horizon < 1:
            raise ValueError(f"horizon must be at least 1, got {horizon}.")
        check_latent_dim(latent_dim, horizon * action_dim, "horizon * action_dim", allow_large_latent)
        config = constructor_config(locals())
        super().__init__(obs_dim, action_dim, latent_dim, action_low, action_high, latent_bound)
        self.config = config
        self.horizon = int(horizon)
        self.gru = nn.GRU(obs_dim + action_dim, gru_hidden, num_layers=gru_layers, batch_first=True, bidirectional=True)
        self.encoder_head = nn.Linear(2 * gru_hidden, 2 * latent_dim)
        self.decoder = mlp(obs_dim + latent_dim, action_dim, hidden)
        self.prior_net = mlp(obs_dim, 2 * latent_dim, hidden)

    def encode(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Posterior of a chunk: ``obs`` ``(B, H, obs_dim)``, ``actions`` ``(B, H, action_dim)``."""
        _, h_n = self.gru(th.cat([obs, actions], dim=-1))
        # Last layer's final states, forward and backward: the chunk read in both directions.
        last = th.cat([h_n[-2], h_n[-1]], dim=-1)
        return gaussian_params(self.encoder_head(last))

    def embed_step(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """A one-step chunk through the encoder (the GRU reads sequences of any length)."""
        return self.encode(obs.unsqueeze(-2), actions.unsqueeze(-2))[0]

    def decode(self, z: th.Tensor, obs: th.Tensor) -> th.Tensor:
        """a_t = Dec(z, s_t); ``obs`` may carry a time axis ``(B, H, obs_dim)``, then z is shared along it."""
        if obs.ndim == z.ndim + 1:
            z = z.unsqueeze(-2).expand(*obs.shape[:-1], z.shape[-1])
        return self.squash_action(self.decoder(th.cat([obs, z], dim=-1)))

    def prior_obs(self, obs: th.Tensor) -> th.Tensor:
        """p(z | s_1): a chunk's first observation."""
        return obs[:, 0] if obs.ndim == 3 else obs
