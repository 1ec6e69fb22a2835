"""What the frozen skill model says about each replay-buffer row, computed once per row instead of on every batch."""

from __future__ import annotations

from collections.abc import Callable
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
    the rows already written in one pass, on first use (a million rows: seconds), then computes a row when a batch
    first samples it after it was written (:meth:`forget` marks written rows). Its values equal the per-batch ones
    bit for bit (:data:`MIN_ROWS`), so a run samples and learns exactly what it would without it.

    It holds only where a row's stored arrays are what a batch reads: SB3's own ``ReplayBuffer`` with one env,
    without ``optimize_memory_usage``, and no ``VecNormalize`` (:meth:`supports`); it costs ``5 k`` floats per row.

    :param skill_model: the policy's frozen skill model.
    :param to_env_scale: maps the buffer's [-1, 1] actions to the env's scale, which the encoder reads.
    """

    def __init__(self, skill_model: SkillModel, to_env_scale: Callable[[th.Tensor], th.Tensor]) -> None:
        self.skill_model, self.to_env_scale = skill_model, to_env_scale
        self.buffer: ReplayBuffer | None = None
        self.table = th.zeros(0)
        self.valid = np.zeros(0, dtype=bool)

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
            self.valid[:] = False
        elif row < len(self.valid):
            self.valid[row] = False

    def lookup(self, buffer: ReplayBuffer, rows: np.ndarray) -> FrozenFeatures:
        """The features of ``rows`` of ``buffer``, computing the rows not cached yet."""
        if buffer is not self.buffer or len(self.valid) != buffer.buffer_size:  # a new or reloaded buffer
            self.buffer = buffer
            k = self.skill_model.latent_dim
            self.table = th.zeros(buffer.buffer_size, 5 * k, device=self.skill_model.action_low.device)
            self.valid = np.zeros(buffer.buffer_size, dtype=bool)
        stale = rows[~self.valid[rows]]
        if len(stale):
            upper = buffer.buffer_size if buffer.full else buffer.pos
            # Many stale rows (a fresh cache, a dataset just added): fill every written row in a few large passes.
            todo = np.flatnonzero(~self.valid[:upper]) if len(stale) > MIN_ROWS else np.unique(stale)
            for start in range(0, len(todo), CHUNK_ROWS):
                chunk = todo[start : start + CHUNK_ROWS]
                self.table[th.as_tensor(chunk)] = self._compute(buffer, chunk)
            self.valid[todo] = True
        k = self.skill_model.latent_dim
        prior_mean, prior_log_std, next_mean, next_log_std, embedding = self.table[th.as_tensor(rows)].split(k, dim=-1)
        return FrozenFeatures((prior_mean, prior_log_std), (next_mean, next_log_std), embedding)

    @th.no_grad()
    def _compute(self, buffer: ReplayBuffer, rows: np.ndarray) -> th.Tensor:
        """``(len(rows), 5 k)``: the rows' prior at s and at s', then the embedding, as a batch computes them."""
        n = len(rows)
        padded = np.resize(rows, max(n, MIN_ROWS))
        device = self.table.device
        obs = th.as_tensor(buffer.observations[padded, 0], device=device).float()
        next_obs = th.as_tensor(buffer.next_observations[padded, 0], device=device).float()
        actions = th.as_tensor(buffer.actions[padded, 0], device=device)
        model = self.skill_model
        embedding = model.embed_step(obs, self.to_env_scale(actions))
        return th.cat([*model.prior(obs), *model.prior(next_obs), embedding], dim=-1)[:n]
