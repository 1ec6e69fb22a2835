"""A dataset relabelled into H-step latent transitions (OPAL's offline RL over skills, SPAARS-SUPE's warm start).

Every H-step window ``(s_t, a_t, ..., s_{t+H})`` inside one episode becomes one transition of a latent MDP:
``(s_t, z, R, s_{t+H}, done)`` with z the skill encoder's posterior mean of the window (clipped to the latent box),
``R = sum_{k<H} gamma^k r_{t+k}`` and ``done`` the window's last terminal. An agent on it bootstraps with
``gamma^H``, as :class:`~sb3_spaars.wrappers.LatentActionWrapper` does online (``gamma`` there sums a window's rewards
the same way), so an IQL trained here fine-tunes on the wrapper unchanged.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch as th

from sb3_spaars.skills.base import SkillModel
from sb3_spaars.skills.training_data import chunk_starts

if TYPE_CHECKING:
    from sb3_spaars.data.dataset import OfflineDataset


def windowed_returns(rewards: np.ndarray, starts: np.ndarray, horizon: int, gamma: float) -> np.ndarray:
    """``R_i = sum_{k<H} gamma^k r_{starts_i + k}`` for windows that lie inside one episode."""
    offsets = np.arange(horizon)
    return (rewards[starts[:, None] + offsets] * gamma**offsets).sum(-1)


@th.no_grad()
def latent_transitions(
    dataset: OfflineDataset, skill_model: SkillModel, gamma: float, batch_size: int = 4096
) -> OfflineDataset:
    """``dataset`` as H-step latent transitions of ``skill_model`` (see the module docstring).

    :param gamma: the per-step discount (the latent MDP's is ``gamma ** H``).
    """
    from sb3_spaars.data.dataset import OfflineDataset

    horizon = int(skill_model.horizon)
    starts = chunk_starts(dataset.episode_ends, horizon)
    if len(starts) == 0:
        raise ValueError(f"no episode of this dataset is {horizon} steps long: it has no {horizon}-step skill windows")
    obs, actions = dataset["observations"], dataset["actions"]
    offsets = np.arange(horizon)
    skill_model.eval()
    latents = np.empty((len(starts), skill_model.latent_dim), dtype=np.float32)
    for begin in range(0, len(starts), batch_size):
        rows = starts[begin : begin + batch_size, None] + offsets
        window_obs = th.as_tensor(obs[rows], dtype=th.float32)
        window_actions = th.as_tensor(actions[rows], dtype=th.float32)
        if horizon == 1:  # a CVAE encodes single pairs
            window_obs, window_actions = window_obs[:, 0], window_actions[:, 0]
        mean, _ = skill_model.encode(window_obs, window_actions)
        latents[begin : begin + len(rows)] = mean.clamp(-skill_model.latent_bound, skill_model.latent_bound).numpy()
    last = starts + horizon - 1
    metadata = {
        **dataset.metadata,
        "relabelled": f"{horizon}-step latent transitions of a {skill_model.kind.upper()} (z = posterior mean), "
        f"rewards summed with gamma = {gamma}; bootstrap with gamma ** {horizon}",
    }
    return OfflineDataset(
        obs[starts],
        latents,
        windowed_returns(dataset["rewards"], starts, horizon, gamma).astype(np.float32),
        dataset["next_observations"][last],
        dataset["terminals"][last],
        dataset["timeouts"][last],
        metadata=metadata,
    )


def as_latent_transitions(dataset: OfflineDataset, skill_model: SkillModel, gamma: float) -> OfflineDataset:
    """``dataset`` as :func:`latent_transitions`, unless it holds them already (made by it: its metadata says so).
    The action width cannot tell: a skill model's latent may be as wide as the raw action."""
    return dataset if "relabelled" in dataset.metadata else latent_transitions(dataset, skill_model, gamma)
