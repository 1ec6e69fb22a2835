"""Network parts every algorithm here builds from: plain MLPs and the log-std bounds of its Gaussians."""

from __future__ import annotations

from torch import nn

# SB3's SAC actor bounds (stable_baselines3.sac.policies): pre-tanh Gaussians whose std may become tiny.
SQUASHED_LOG_STD_BOUNDS = (-20.0, 2.0)
# Gaussians over targets that are never squashed (the skill models' latents and decoders, IQL's actor): a std
# below e^-5 would let a likelihood loss blow up on the first sample it cannot explain.
GAUSSIAN_LOG_STD_BOUNDS = (-5.0, 2.0)


def mlp(in_dim: int, out_dim: int, hidden: tuple[int, ...]) -> nn.Sequential:
    """ReLU MLP ``in_dim -> hidden... -> out_dim`` with a linear output layer."""
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_dim, width), nn.ReLU()]
        in_dim = width
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)
