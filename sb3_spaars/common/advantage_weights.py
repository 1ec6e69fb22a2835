"""Advantage-weighted regression's weights, shared by IQL's actor and SPAARS's ``latent_actor_loss="awr"``."""

from __future__ import annotations

import torch as th


def awr_weights(advantage: th.Tensor, beta: float | th.Tensor, max_weight: float) -> th.Tensor:
    """Advantage-weighted regression's ``exp(beta (Q - V))``, clipped at ``max_weight``."""
    return th.exp(beta * advantage).clamp(max=max_weight)
