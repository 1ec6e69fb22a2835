"""The CVAE of standalone SPAARS: q(z | s, a), Dec(z, s) and a learned prior p(z | s), over unordered (s, a) pairs."""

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


class CVAE(SkillModel):
    """Conditional VAE over single (s, a) pairs (Preliminaries; Remark 1: no order, episodes or rewards needed).

    :param obs_dim: observation size.
    :param action_dim: action size d.
    :param latent_dim: k < d.
    :param action_low: action lower bounds.
    :param action_high: action upper bounds.
    :param hidden: hidden layer sizes of the encoder, decoder and prior.
    :param latent_bound: the latent action space is ``[-latent_bound, latent_bound]^k``.
    :param mu_batchnorm_gamma: if > 0, batch-normalize the posterior mean and scale it by this fixed gamma
        (BN-VAE; the appendix's "batch normalization of mu_z"). Against a fixed N(0, I) prior this puts a floor
        under every dimension's KL; with the learned prior p(z | s) the floor holds only for the part of mu_z
        that s does not predict, so it conditions the latent scale rather than guaranteeing activity.
    :param allow_large_latent: accept ``latent_dim >= action_dim``.
    """

    kind = "cvae"
    horizon = 1

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        latent_dim: int,
        action_low: Any,
        action_high: Any,
        hidden: tuple[int, ...] = (256, 256),
        latent_bound: float = DEFAULT_LATENT_BOUND,
        mu_batchnorm_gamma: float = 0.0,
        allow_large_latent: bool = False,
    ) -> None:
        check_latent_dim(latent_dim, action_dim, "action_dim", allow_large_latent)
        config = constructor_config(locals())
        super().__init__(obs_dim, action_dim, latent_dim, action_low, action_high, latent_bound)
        self.config = config
        self.encoder = mlp(obs_dim + action_dim, 2 * latent_dim, hidden)
        self.decoder = mlp(obs_dim + latent_dim, action_dim, hidden)
        self.prior_net = mlp(obs_dim, 2 * latent_dim, hidden)
        self.mu_batchnorm_gamma = float(mu_batchnorm_gamma)
        self.mu_norm = nn.BatchNorm1d(latent_dim, affine=False) if mu_batchnorm_gamma > 0 else None

    def encode(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        mean, log_std = gaussian_params(self.encoder(th.cat([obs, actions], dim=-1)))
        if self.mu_norm is not None:
            mean = self.mu_batchnorm_gamma * self.mu_norm(mean)
        return mean, log_std

    def embed_step(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        return self.encode(obs, actions)[0]

    def decode(self, z: th.Tensor, obs: th.Tensor) -> th.Tensor:
        return self.squash_action(self.decoder(th.cat([obs, z], dim=-1)))
