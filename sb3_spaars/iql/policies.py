"""IQL's networks: a Gaussian actor, twin Q-functions (with a target copy) and a state-value function V(s)."""

from __future__ import annotations

from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import get_flattened_obs_dim
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_spaars.choices import check_choice
from sb3_spaars.common.ensemble import EnsembleCritic
from sb3_spaars.common.networks import GAUSSIAN_LOG_STD_BOUNDS, mlp


class ValueMLP(nn.Sequential):
    """V(s): an :func:`~sb3_spaars.common.networks.mlp` that carries its optimizer (its state-dict keys are the MLP's)."""

    optimizer: th.optim.Optimizer


LOG_STD_FORMS = ("clamp", "sigmoid")


class IQLActor(nn.Module):
    """pi(a | s) = N(tanh(mu(s)), sigma), sigma state-independent (IQL's locomotion actor); samples are clipped to [-1, 1].

    :param obs_dim: observation size.
    :param action_dim: action size.
    :param net_arch: hidden sizes.
    :param log_std_form: how the parameter p gives log sigma within (-5, 2): ``"clamp"`` (IQL's: log sigma = p clamped,
        p = 0 at the start, so sigma = 1) or ``"sigmoid"`` (d3rlpy's: log sigma = -5 + 7 sigmoid(p), starting at -1.5,
        sigma 0.22, with a gradient at the bounds).
    """

    optimizer: th.optim.Optimizer

    def __init__(self, obs_dim: int, action_dim: int, net_arch: list[int], log_std_form: str = "clamp") -> None:
        super().__init__()
        check_choice("log_std_form", log_std_form, LOG_STD_FORMS)
        self.mean_net = mlp(obs_dim, action_dim, tuple(net_arch))
        self.log_std = nn.Parameter(th.zeros(action_dim))
        self.log_std_form = log_std_form

    def distribution(self, obs: th.Tensor) -> th.distributions.Normal:
        low, high = GAUSSIAN_LOG_STD_BOUNDS
        if self.log_std_form == "sigmoid":
            log_std = low + (high - low) * th.sigmoid(self.log_std)
        else:
            log_std = self.log_std.clamp(low, high)
        return th.distributions.Normal(th.tanh(self.mean_net(obs)), log_std.exp())

    def forward(self, obs: th.Tensor, deterministic: bool = False) -> th.Tensor:
        dist = self.distribution(obs)
        return dist.mean if deterministic else dist.sample().clamp(-1.0, 1.0)

    def log_prob(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        return self.distribution(obs).log_prob(actions).sum(-1)


class IQLPolicy(BasePolicy):
    """Actor, Q-ensemble (K = ``n_critics``, IQL uses 2), its target, and V, each with its own optimizer.

    :param observation_space: Box observations.
    :param action_space: Box actions (stored in [-1, 1]).
    :param lr_schedule: learning rate schedule (all three optimizers).
    :param net_arch: hidden sizes of every network.
    :param n_critics: K.
    :param log_std_form: the actor's log sigma parametrisation (:class:`IQLActor`); ``"clamp"`` is IQL's.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | None = None,
        n_critics: int = 2,
        log_std_form: str = "clamp",
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = False,
    ) -> None:
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=True,
            normalize_images=normalize_images,
        )
        self.net_arch, self.n_critics, self.log_std_form = list(net_arch or [256, 256]), n_critics, log_std_form
        obs_dim, action_dim = get_flattened_obs_dim(observation_space), action_space.shape[0]
        self.actor = IQLActor(obs_dim, action_dim, self.net_arch, log_std_form)
        self.critic = EnsembleCritic(obs_dim, action_dim, n_critics, self.net_arch)
        self.critic_target = EnsembleCritic(obs_dim, action_dim, n_critics, self.net_arch)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.value = ValueMLP(*mlp(obs_dim, 1, tuple(self.net_arch)))
        for net in (self.actor, self.critic, self.value):
            net.optimizer = self.optimizer_class(net.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)  # type: ignore[call-arg]
        self.to(self.device)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        assert isinstance(observation, th.Tensor)
        return self.actor(observation.float().flatten(1), deterministic)

    def set_training_mode(self, mode: bool) -> None:
        self.train(mode)
        self.training = mode

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            net_arch=self.net_arch,
            n_critics=self.n_critics,
            log_std_form=self.log_std_form,
            optimizer_class=self.optimizer_class,
            optimizer_kwargs=self.optimizer_kwargs,
            lr_schedule=self._dummy_schedule,
        )
        return data
