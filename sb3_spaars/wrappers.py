"""``LatentActionWrapper``: a frozen skill decoder exposed as a smaller, bounded action space."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from sb3_spaars.skills.base import SkillModel


def wrapped_latent_env(env: Any, algo: str) -> tuple[SkillModel, float]:
    """The skill model and in-window ``gamma`` of the :class:`LatentActionWrapper` inside an SB3 VecEnv ``env``, for
    algorithms that train on its latent MDP (``algo``: SUPE, OPAL-IQL); a clear error where there is none."""
    try:
        return env.get_attr("skill_model")[0], float(env.get_attr("gamma")[0])
    except AttributeError as err:
        raise TypeError(
            f"{algo} acts in a skill model's latent space: wrap the env in sb3_spaars.wrappers.LatentActionWrapper "
            "(in rl-zoo3 YAML: env_wrapper: [{sb3_spaars.wrappers.LatentActionWrapper: {skill_model: PATH}}])."
        ) from err


class LatentActionWrapper(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Acts in the skill model's latent space: ``step(z)`` executes ``a = Dec(z, s)`` on the wrapped env.

    With a temporal skill (``horizon`` H > 1) the wrapper commits to ``z`` for H env steps, decoding it with
    each new observation, and returns the sum of the rewards discounted by ``gamma`` within the window
    (``gamma=1``: the plain sum). The window stops early at termination or truncation. ``info`` carries the
    executed raw actions (``raw_actions``, ``(n, action_dim)``) and the number of env steps (``env_steps``); a
    per-step ``collisions`` count (maze2d's wall strikes) is summed over the window.

    Plain SB3 SAC on this wrapper is the latent-only (PLAS-style) baseline.

    :param env: env with a Box action space matching the skill model.
    :param skill_model: a skill model, or the path of one saved with ``SkillModel.save``; it is frozen.
    :param gamma: discount applied to rewards inside one H-step window.
    """

    def __init__(self, env: gym.Env, skill_model: SkillModel | str, gamma: float = 1.0) -> None:
        gym.utils.RecordConstructorArgs.__init__(self, skill_model=skill_model, gamma=gamma)
        gym.Wrapper.__init__(self, env)
        if not isinstance(skill_model, SkillModel):
            skill_model = SkillModel.load(skill_model)
        skill_model.check_spaces(env.observation_space, env.action_space, what=f"env {env.spec.id if env.spec else env}")
        self.skill_model = skill_model.freeze()
        self.gamma = float(gamma)
        self.latent_space = skill_model.latent_space
        self.action_space = self.latent_space
        self._obs: np.ndarray | None = None

    @property
    def horizon(self) -> int:
        return self.skill_model.horizon

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._obs = obs
        return obs, info

    def step(self, z: np.ndarray) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        if self._obs is None:
            raise gym.error.ResetNeeded("Call reset() before step().")
        z = np.clip(np.asarray(z, dtype=np.float32), self.latent_space.low, self.latent_space.high)
        total, discount = 0.0, 1.0
        raw_actions = []
        terminated = truncated = False
        info: dict[str, Any] = {}
        obs, collisions = self._obs, 0
        for _ in range(self.horizon):
            action = self.skill_model.decode_numpy(z, obs)
            obs, reward, terminated, truncated, info = self.env.step(action)
            raw_actions.append(action)
            collisions += int(info.get("collisions", 0))
            total += discount * float(reward)
            discount *= self.gamma
            if terminated or truncated:
                break
        self._obs = obs
        info = dict(info, raw_actions=np.asarray(raw_actions), env_steps=len(raw_actions))
        if "collisions" in info:
            info["collisions"] = collisions
        return obs, total, terminated, truncated, info
