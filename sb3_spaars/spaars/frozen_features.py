"""What the frozen skill model says about each replay-buffer row, computed once per row instead of on every batch."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer

from sb3_spaars.skills import SkillModel

# BLAS multiplies a matrix of under ~5 rows with other kernels, whose results differ from a batch's in the last bit:
# rows are computed at least this many at a time, so a cached row equals what the batch would have computed.
MIN_ROWS = 16
# Rows computed per forward pass when a whole dataset is filled in.
CHUNK_ROWS = 65_536


@dataclass
class FrozenFeatures:
    """A batch's rows under the frozen skill model (all in the policy's float32)."""

    prior: tuple[th.Tensor, th.Tensor]  # p(z | s): mean, log-std, (B, k) each
    next_prior: tuple[th.Tensor, th.Tensor]  # p(z | s')
    embedding: th.Tensor  # embed_step(s, a), the latent of the row's action: RND's input beside s


class FrozenFeatureCache:
    """p(z | s), p(z | s') and the action's latent embedding of every row of a replay buffer.

    The skill model is frozen, so these depend on the row alone; an update needs them for the batch three times
    (pi_z's prior at s' for the soft target and at s for its loss, the embedding for RND's input). The cache fills
    every written row in a few large passes when it meets a buffer and after :meth:`forget` of all rows (a million
    rows: ~20 s), and computes a row that :meth:`forget` marks (over)written when a batch first samples it. Its
    values equal the per-batch ones bit for bit (:data:`MIN_ROWS`), so a run samples and learns exactly what it would
    without it.

    It holds only where a row's stored arrays are what a batch reads: SB3's own ``ReplayBuffer`` with one env,
    without ``optimize_memory_usage``, and no ``VecNormalize`` (:meth:`supports`); it costs ``5 k`` floats per row.

    :param skill_model: the policy's frozen skill model.
    :param action_embedding: the latent embedding of the buffer's [-1, 1] actions at their states
        (:meth:`~sb3_spaars.spaars.policies.SPAARSPolicy.action_embedding`).
    """

    def __init__(self, skill_model: SkillModel, action_embedding: Callable[[th.Tensor, th.Tensor], th.Tensor]) -> None:
        self.skill_model, self.action_embedding = skill_model, action_embedding
        self.buffer: ReplayBuffer | None = None
        self.table = th.zeros(0)
        self.valid = np.zeros(0, dtype=bool)
        self.refill = True  # every written row is due: a new buffer, or all rows forgotten

    @staticmethod
    def supports(buffer: Any, vec_normalize_env: Any) -> bool:
        """Whether a batch of ``buffer`` reads its rows' stored observations and actions unchanged."""
        return (
            type(buffer) is ReplayBuffer
            and buffer.n_envs == 1
            and not buffer.optimize_memory_usage
            and vec_normalize_env is None
        )

    def forget(self, row: int | None = None) -> None:
        """``row`` was (over)written; ``None``: every row may have changed."""
        if row is None:
            self.refill = True
        elif row < len(self.valid):
            self.valid[row] = False

    def lookup(self, buffer: ReplayBuffer, rows: np.ndarray) -> FrozenFeatures:
        """The features of ``rows`` of ``buffer``, computing the rows not cached yet."""
        k = self.skill_model.latent_dim
        if buffer is not self.buffer:  # a new or reloaded buffer
            self.buffer, self.refill = buffer, True
            self.table = th.zeros(buffer.buffer_size, 5 * k, device=self.skill_model.action_low.device)
        if self.refill:
            self.refill = False
            self.valid = np.zeros(buffer.buffer_size, dtype=bool)
            self._fill(buffer, np.arange(buffer.buffer_size if buffer.full else buffer.pos))
        stale = rows[~self.valid[rows]]
        if len(stale):
            self._fill(buffer, np.unique(stale))
        prior_mean, prior_log_std, next_mean, next_log_std, embedding = self.table[th.as_tensor(rows)].split(k, dim=-1)
        return FrozenFeatures((prior_mean, prior_log_std), (next_mean, next_log_std), embedding)

    @th.no_grad()
    def _fill(self, buffer: ReplayBuffer, rows: np.ndarray) -> None:
        """Compute ``rows``' prior at s and at s', then the embedding, as a batch computes them, and mark them valid."""
        device, prior = self.table.device, self.skill_model.prior
        for start in range(0, len(rows), CHUNK_ROWS):
            chunk = rows[start : start + CHUNK_ROWS]
            padded = np.resize(chunk, max(len(chunk), MIN_ROWS))
            obs = th.as_tensor(buffer.observations[padded, 0], device=device).float()
            next_obs = th.as_tensor(buffer.next_observations[padded, 0], device=device).float()
            actions = th.as_tensor(buffer.actions[padded, 0], device=device)
            features = th.cat([*prior(obs), *prior(next_obs), self.action_embedding(obs, actions)], dim=-1)
            self.table[th.as_tensor(chunk)] = features[: len(chunk)]
        self.valid[rows] = True


def chunk_rows(
    buffer: ReplayBuffer, rows: np.ndarray, horizon: int, sources: Sequence[int] = ()
) -> tuple[np.ndarray, np.ndarray]:
    """The buffer rows of the chunk each of ``rows`` starts, ``(B, H)``, and each chunk's length ``(B,)``: its own step
    and the next ``H - 1`` rows, cut short where the episode ends (``dones``), at the write head (the next row is
    unwritten, or the oldest one) and where another source begins (``sources``: the offline rows' first row and the
    first row after them). Columns past a chunk's length name rows outside it."""
    index = (rows[:, None] + np.arange(horizon)) % buffer.buffer_size
    breaks = buffer.dones[index[:, :-1], 0].astype(bool) | (index[:, 1:] == buffer.pos)
    for row in sources:
        breaks |= index[:, 1:] == row
    return index, 1 + np.cumprod(~breaks, axis=1).sum(1)


@th.no_grad()
def chunk_latents(
    skill_model: SkillModel,
    buffer: ReplayBuffer,
    chunk: tuple[np.ndarray, np.ndarray],
    to_env_scale: Callable[[th.Tensor], th.Tensor],
) -> th.Tensor:
    """The posterior mean of each chunk of ``chunk`` (:func:`chunk_rows`' rows and lengths): the latent of the skill
    that the buffer's next steps executed. With temporal skills one step's own posterior is a poor stand-in for it
    (maze2d-medium's H = 4 OPAL: 2.3 prior standard deviations from the window's latent, as far as the prior's mean).
    H = 1: ``embed_step``.

    :param to_env_scale: the buffer's [-1, 1] actions to the skill model's action bounds.
    """
    device, (index, lengths) = skill_model.action_low.device, chunk
    if skill_model.horizon == 1:
        first_obs = th.as_tensor(buffer.observations[index[:, 0], 0], device=device).float()
        first_actions = to_env_scale(th.as_tensor(buffer.actions[index[:, 0], 0], device=device))
        return skill_model.embed_step(first_obs, first_actions)
    obs, actions = buffer.observations[index, 0], buffer.actions[index, 0]
    latents = th.empty(len(index), skill_model.latent_dim, device=device)
    for length in np.unique(lengths):
        chosen = lengths == length
        chunk_obs = th.as_tensor(obs[chosen, :length], device=device).float()
        chunk_actions = to_env_scale(th.as_tensor(actions[chosen, :length], device=device))
        latents[th.as_tensor(chosen, device=device)] = skill_model.encode(chunk_obs, chunk_actions)[0]
    return latents
