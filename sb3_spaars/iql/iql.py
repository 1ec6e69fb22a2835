"""Implicit Q-Learning (Kostrikov et al., 2022) in SB3: offline training on a dataset, then online fine-tuning."""

from __future__ import annotations

import math
import time
from typing import Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule
from stable_baselines3.common.utils import polyak_update

from sb3_spaars.choices import check_choice
from sb3_spaars.common.advantage_weights import awr_weights
from sb3_spaars.common.ensemble import EnsembleCritic, critic_regression_loss, subset_min
from sb3_spaars.common.offline_buffer import OfflineDataLoadMixin, env_task_id, resolve_offline_data, seed_replay_buffer
from sb3_spaars.data.dataset import OfflineDataset
from sb3_spaars.iql.policies import IQLActor, IQLPolicy, ValueMLP


def expectile_loss(diff: th.Tensor, expectile: float) -> th.Tensor:
    """IQL's L_2^tau: ``|tau - 1(u < 0)| u^2`` with u = Q(s, a) - V(s), averaged; tau > 0.5 makes V an upper expectile."""
    weight = th.abs(expectile - (diff < 0).float())
    return (weight * diff**2).mean()


def return_range_scale(dataset: OfflineDataset, target: float = 1000.0) -> float:
    """IQL's locomotion reward scaling: ``target / (max episode return - min episode return)`` over the dataset."""
    returns = dataset.episode_returns()
    spread = float(returns.max() - returns.min()) if len(returns) > 1 else 0.0
    return target / spread if spread > 0 else 1.0


def cosine_lr(base: float, step: int, total: int) -> float:
    """IQL's actor schedule over the offline steps: ``base (1 + cos(pi step / total)) / 2``, 0 from ``total`` on."""
    return 0.5 * base * (1.0 + math.cos(math.pi * min(step, total) / max(total, 1)))


ACTOR_SCHEDULES = ("constant", "cosine")
Q_TARGET_VALUES = ("updated", "pre_update")


class IQL(OfflineDataLoadMixin, OffPolicyAlgorithm):
    """IQL: expectile value learning, a SARSA-style Q-update and advantage-weighted policy extraction.

    ``learn()`` first trains ``offline_steps`` gradient steps on the offline data in the replay buffer (counted
    in ``offline_steps_done``, not in ``num_timesteps``), then collects online experience with the stochastic
    actor and keeps training on the buffer, which still holds the offline data: IQL's online fine-tuning.
    Evaluate with ``deterministic=True`` (the actor's mean).

    :param policy: ``"MlpPolicy"`` or :class:`IQLPolicy`.
    :param env: the env.
    :param offline_data: an :class:`~sb3_spaars.data.OfflineDataset`, ``True`` for the task's dataset, or ``None``.
    :param offline_steps: gradient steps on the offline data before the first online step.
    :param expectile: tau of the value loss (IQL locomotion: 0.7).
    :param beta: inverse temperature of the AWR weights (IQL locomotion: 3.0).
    :param max_weight: clip of the AWR weights (IQL: 100).
    :param reward_scale: ``"normalize"`` (1000 / the dataset's return range, IQL's locomotion setting) or a number.
    :param offline_actor_schedule: the actor's learning rate during the offline steps: ``"constant"`` or
        ``"cosine"`` (IQL's and d3rlpy's offline locomotion setting: :func:`cosine_lr` from ``learning_rate`` to 0
        over the ``offline_steps`` given here, one step per gradient step). Online fine-tuning uses ``learning_rate``
        either way, as IQL's fine-tuning configuration does (no decay).
    :param q_target_value: which V(s') the Q target ``r + gamma V(s')`` reads: ``"updated"`` (IQL's reference code:
        V after this step's expectile update) or ``"pre_update"`` (d3rlpy's: Q and V are one loss under one optimizer
        step, so the target reads V from before it). Not a setting of the paper's; kept for the comparison with d3rlpy.
    :param task_id: whose dataset ``offline_data=True`` loads (default: the env's id).
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": IQLPolicy}
    policy: IQLPolicy
    actor: IQLActor
    critic: EnsembleCritic
    critic_target: EnsembleCritic
    value: ValueMLP
    load_only_kwargs = ("reward_scale",)  # fixed by the offline data the model was trained on
    skill_model_fingerprint: str | None = None  # set (and saved) when it acts in a skill model's latent space

    def __init__(
        self,
        policy: str | type[IQLPolicy],
        env: GymEnv | str,
        offline_data: Any = True,
        offline_steps: int = 200_000,
        expectile: float = 0.7,
        beta: float = 3.0,
        max_weight: float = 100.0,
        reward_scale: str | float = "normalize",
        offline_actor_schedule: str = "constant",
        q_target_value: str = "updated",
        task_id: str | None = None,
        learning_rate: float | Schedule = 3e-4,
        buffer_size: int = 2_000_000,
        learning_starts: int = 0,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        policy_kwargs: dict[str, Any] | None = None,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        if not 0.0 < expectile < 1.0:
            raise ValueError(f"expectile must be in (0, 1), got {expectile}.")
        check_choice("offline_actor_schedule", offline_actor_schedule, ACTOR_SCHEDULES)
        check_choice("q_target_value", q_target_value, Q_TARGET_VALUES)
        if kwargs.get("n_steps", 1) != 1:
            raise ValueError("IQL's Q-target r + gamma V(s') is 1-step; n_steps must be 1.")
        super().__init__(
            policy,
            env,
            learning_rate,
            buffer_size=buffer_size,
            learning_starts=learning_starts,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            policy_kwargs=policy_kwargs,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            seed=seed,
            device=device,
            support_multi_env=True,
            sde_support=False,
            supported_action_spaces=(spaces.Box,),
            **kwargs,
        )
        self.offline_steps, self.offline_steps_done = offline_steps, 0
        self.expectile, self.beta, self.max_weight = expectile, beta, max_weight
        self.offline_actor_schedule, self.offline_schedule_steps = offline_actor_schedule, offline_steps
        self.q_target_value = q_target_value
        self.reward_scale = 1.0 if reward_scale == "normalize" else float(reward_scale)
        self.dataset_metadata: dict[str, Any] | None = None
        if _init_setup_model:
            self._setup_model()
            dataset = resolve_offline_data(offline_data, task_id or env_task_id(self.env))
            if dataset is not None:
                if reward_scale == "normalize":
                    self.reward_scale = return_range_scale(dataset)
                self.add_offline_data(dataset)

    def _setup_model(self) -> None:
        super()._setup_model()
        self.actor, self.critic, self.critic_target, self.value = (
            self.policy.actor,
            self.policy.critic,
            self.policy.critic_target,
            self.policy.value,
        )

    def add_offline_data(self, dataset: OfflineDataset) -> None:
        """Put the dataset's transitions into the replay buffer (offline training and fine-tuning both sample it)."""
        seed_replay_buffer(self, dataset)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "actor", "critic", "critic_target", "value"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.actor.optimizer", "policy.critic.optimizer", "policy.value.optimizer"], []

    def _setup_learn(self, *args: Any, **kwargs: Any) -> Any:
        result = super()._setup_learn(*args, **kwargs)
        remaining = self.offline_steps - self.offline_steps_done
        # A model saved before the setting trains as it did: constant rate (train() reads both attributes).
        self.offline_actor_schedule = getattr(self, "offline_actor_schedule", "constant")
        self.offline_schedule_steps = getattr(self, "offline_schedule_steps", self.offline_steps)
        self.q_target_value = getattr(self, "q_target_value", "updated")
        check_choice("offline_actor_schedule", self.offline_actor_schedule, ACTOR_SCHEDULES)
        check_choice("q_target_value", self.q_target_value, Q_TARGET_VALUES)
        if self.offline_actor_schedule == "cosine" and remaining > 0 and self.offline_steps > self.offline_schedule_steps:
            raise ValueError(
                f"offline_steps {self.offline_steps} runs past the cosine actor schedule's horizon "
                f"{self.offline_schedule_steps} (the offline_steps given at construction), where the actor's rate is 0: "
                "construct the model with the offline steps it will train, or use offline_actor_schedule='constant'."
            )
        if remaining > 0 and self.replay_buffer is not None and self.replay_buffer.size() >= self.batch_size:
            print(f"[IQL] offline training: {remaining} gradient steps on {self.replay_buffer.size()} transitions", flush=True)
            chunk = 5000
            while self.offline_steps_done < self.offline_steps:
                n = min(chunk, self.offline_steps - self.offline_steps_done)
                self.train(n, self.batch_size, prefix="offline")
                self.offline_steps_done += n
                self.logger.record("offline/steps", self.offline_steps_done)
                self.logger.dump(step=self.offline_steps_done)
            self.start_time = time.time_ns()  # time/fps measures the online phase only
        return result

    def td_target(self, rewards: th.Tensor, not_done: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        """IQL's Q target ``r + gamma V(s')``, with V as it is when called (see ``q_target_value``)."""
        return rewards + not_done * self.gamma * self.value(next_obs).squeeze(-1)

    def train(self, gradient_steps: int, batch_size: int = 256, prefix: str = "train") -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.actor.optimizer, self.critic.optimizer, self.value.optimizer])
        logs: dict[str, list[float]] = {"value_loss": [], "critic_loss": [], "actor_loss": [], "advantage": []}
        cosine = prefix == "offline" and self.offline_actor_schedule == "cosine"
        target_before_value_step = self.q_target_value == "pre_update"
        base_lr = self.actor.optimizer.param_groups[0]["lr"]
        for i in range(gradient_steps):
            if cosine:
                for group in self.actor.optimizer.param_groups:
                    group["lr"] = cosine_lr(base_lr, self.offline_steps_done + i, self.offline_schedule_steps)
            data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            obs, actions = data.observations.float(), data.actions
            rewards = data.rewards.reshape(-1) * self.reward_scale
            not_done = 1.0 - data.dones.reshape(-1)
            next_obs = data.next_observations.float()

            with th.no_grad():
                q_target = subset_min(self.critic_target(obs, actions))
                if target_before_value_step:
                    td_target = self.td_target(rewards, not_done, next_obs)
            v = self.value(obs).squeeze(-1)
            value_loss = expectile_loss(q_target - v, self.expectile)
            self.value.optimizer.zero_grad()
            value_loss.backward()
            self.value.optimizer.step()

            if not target_before_value_step:
                with th.no_grad():
                    td_target = self.td_target(rewards, not_done, next_obs)
            q = self.critic(obs, actions)
            critic_loss = critic_regression_loss(q, td_target)  # IQL's has no 0.5: the same step under Adam
            self.critic.optimizer.zero_grad()
            critic_loss.backward()
            self.critic.optimizer.step()

            with th.no_grad():  # the actor weighs by the value just updated, as IQL's reference implementation does
                advantage = q_target - self.value(obs).squeeze(-1)
            actor_loss = -(awr_weights(advantage, self.beta, self.max_weight) * self.actor.log_prob(obs, actions)).mean()
            self.actor.optimizer.zero_grad()
            actor_loss.backward()
            self.actor.optimizer.step()

            polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)
            self._n_updates += 1
            for key, value in (
                ("value_loss", value_loss),
                ("critic_loss", critic_loss),
                ("actor_loss", actor_loss),
                ("advantage", advantage.mean()),
            ):
                logs[key].append(float(value.detach()))
        for key, values in logs.items():
            self.logger.record(f"{prefix}/{key}", float(np.mean(values)))
        if cosine:
            self.logger.record(f"{prefix}/actor_learning_rate", self.actor.optimizer.param_groups[0]["lr"])
        self.logger.record(f"{prefix}/n_updates", self._n_updates, exclude="tensorboard")
