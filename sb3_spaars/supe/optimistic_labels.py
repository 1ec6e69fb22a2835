"""SUPE's optimistic labels for offline transitions whose rewards are not trusted (Wilcox et al., 2024).

Every time an offline row x is sampled its reward is replaced by an upper confidence bound,

    r_hat(x) = R_phi(x) + rnd_coef * b(x),

where R_phi is a reward model regressed on the online transitions' rewards and b the RND novelty of x against what
the agent has visited (both fitted on online rows only). Unvisited regions of the data look rewarding until visited,
which is what drives the exploration. SUPE labels its H-step latent windows, x = (s, z); SPAARS-SUPE, whose critic is
over raw steps, labels (s, a).
"""

from __future__ import annotations

import torch as th
from torch import nn

from sb3_spaars.common.networks import mlp
from sb3_spaars.rnd import RND


def optimistic_reward(reward_model: th.Tensor, novelty: th.Tensor, rnd_coef: float) -> th.Tensor:
    """SUPE's label of an offline transition: the reward model's prediction plus ``rnd_coef`` times its novelty."""
    return reward_model + rnd_coef * novelty


class OptimisticLabeller(nn.Module):
    """R_phi and the RND of :func:`optimistic_reward`, each with its optimizer.

    :param input_dim: size of x (observation plus latent or action).
    :param hidden: hidden sizes of R_phi.
    :param rnd_coef: weight of the novelty bonus.
    :param learning_rate: R_phi's Adam step size.
    """

    def __init__(self, input_dim: int, hidden: tuple[int, ...], rnd_coef: float, learning_rate: float) -> None:
        super().__init__()
        self.rnd_coef = float(rnd_coef)
        self.reward_model = mlp(input_dim, 1, tuple(hidden))
        self.reward_optimizer = th.optim.Adam(self.reward_model.parameters(), lr=learning_rate)
        self.rnd = RND(input_dim)

    @staticmethod
    def inputs(obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """x = (s, z) or (s, a); a float64 observation space stays float64 in the buffer, the networks are float32."""
        return th.cat([obs.float(), actions.float()], dim=-1)

    def fit(self, obs: th.Tensor, actions: th.Tensor, rewards: th.Tensor) -> tuple[float, float]:
        """One step of R_phi toward the online rows' ``rewards`` ``(B, 1)`` and one of the RND on their x; the losses."""
        x = self.inputs(obs, actions)
        loss = ((self.reward_model(x) - rewards.float()) ** 2).mean()
        self.reward_optimizer.zero_grad()
        loss.backward()
        self.reward_optimizer.step()
        _, rnd_loss = self.rnd.update(x)
        return float(loss.detach()), rnd_loss

    @th.no_grad()
    def label(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """:func:`optimistic_reward` of the rows ``(obs, actions)``, ``(B, 1)``."""
        x = self.inputs(obs, actions)
        return optimistic_reward(self.reward_model(x), self.rnd.bonus(x).unsqueeze(-1), self.rnd_coef)
