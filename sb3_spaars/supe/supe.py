"""SUPE (Wilcox et al., 2024, rail-berkeley/supe): skills from unlabeled prior data for online exploration.

The high level is RLPD (half of every batch from the offline data, a LayerNorm critic ensemble) choosing a skill z
every H env steps; the frozen skill decoder executes it (:class:`~sb3_spaars.wrappers.LatentActionWrapper`). The
offline data enter as H-step latent transitions (:func:`~sb3_spaars.skills.relabel.latent_transitions`) whose rewards
SUPE does not trust: every time they are sampled they are relabelled with an upper confidence bound over (s, z)
(:mod:`sb3_spaars.supe.optimistic_labels`: a reward model fitted on the online transitions plus the RND novelty of
(s, z) against what the agent has visited). Unvisited regions of the data look rewarding until visited, which is what
drives the exploration.
"""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, ReplayBufferSamples

from sb3_spaars.data.dataset import OfflineDataset
from sb3_spaars.rlpd.policies import RLPDPolicy
from sb3_spaars.rlpd.rlpd import RLPD
from sb3_spaars.skills.base import SkillModel
from sb3_spaars.skills.relabel import as_latent_transitions
from sb3_spaars.supe.optimistic_labels import OptimisticLabeller
from sb3_spaars.wrappers import wrapped_latent_env


class SUPE(RLPD):
    """SUPE's high level: RLPD on a :class:`~sb3_spaars.wrappers.LatentActionWrapper` env, offline rewards replaced by
    :func:`~sb3_spaars.supe.optimistic_labels.optimistic_reward`.

    :param policy: ``"MlpPolicy"``.
    :param env: the task under a ``LatentActionWrapper`` (its skill model relabels the offline data; in rl-zoo3 YAML
        an ``env_wrapper`` entry, as ``hyperparams/supe.yml`` does).
    :param offline_data: the task's dataset (``True``) or a dataset of raw transitions; its rewards are not used.
    :param rnd_coef: weight of the novelty bonus in the offline labels.
    :param step_gamma: the per-env-step discount; the high level bootstraps with ``step_gamma ** H``.
    :param reward_model_arch: hidden sizes of R_phi.
    :param kwargs: :class:`~sb3_spaars.rlpd.RLPD`'s (``offline_ratio``, ``policy_kwargs``, ...) and SB3 SAC's.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": RLPDPolicy}
    labeller: OptimisticLabeller

    def __init__(
        self,
        policy: str | type[RLPDPolicy],
        env: GymEnv | str,
        offline_data: Any = True,
        rnd_coef: float = 1.0,
        step_gamma: float = 0.99,
        reward_model_arch: tuple[int, ...] = (256, 256),
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        self.rnd_coef, self.step_gamma, self.reward_model_arch = float(rnd_coef), float(step_gamma), tuple(reward_model_arch)
        if "gamma" in kwargs:
            raise ValueError("SUPE sets gamma to step_gamma ** H (one high-level step is H env steps): give step_gamma.")
        super().__init__(policy, env, offline_data=offline_data, _init_setup_model=_init_setup_model, **kwargs)

    @property
    def skill_model(self) -> SkillModel:
        assert self.env is not None, "SUPE needs its env (LatentActionWrapper) to know the skill model"
        return wrapped_latent_env(self.env, "SUPE")[0]

    def _setup_model(self) -> None:
        if self.env is not None:  # loaded without an env (to predict only), the saved gamma stands
            self.gamma = self.step_gamma**self.skill_model.horizon
        super()._setup_model()
        obs_dim, latent_dim = self.observation_space.shape[0], self.action_space.shape[0]  # type: ignore[index]
        self.labeller = OptimisticLabeller(obs_dim + latent_dim, self.reward_model_arch, self.rnd_coef, self.lr_schedule(1))
        self.labeller.to(self.device)

    def add_offline_data(self, dataset: OfflineDataset) -> None:
        """The dataset as the skill model's H-step latent transitions (their rewards are relabelled when sampled)."""
        super().add_offline_data(as_latent_transitions(dataset, self.skill_model, self.step_gamma))

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "labeller"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        return [*state_dicts, "labeller", "labeller.reward_optimizer", "labeller.rnd.optimizer"], variables

    def _offline_half(self, online: ReplayBufferSamples, offline: ReplayBufferSamples) -> ReplayBufferSamples:
        """Fit R_phi and the RND on the batch's online half, then label the offline half optimistically."""
        reward_loss, rnd_loss = self.labeller.fit(online.observations, online.actions, online.rewards)
        self.logger.record("train/reward_model_loss", reward_loss)
        self.logger.record("train/rnd_loss", rnd_loss)
        return offline._replace(rewards=self.offline_labels(offline.observations, offline.actions))

    def offline_labels(self, obs: th.Tensor, latents: th.Tensor) -> th.Tensor:
        """The optimistic label of ``(s, z)`` rows, ``(B, 1)`` (latents in SB3's [-1, 1] scale, as stored)."""
        return self.labeller.label(obs, latents)
