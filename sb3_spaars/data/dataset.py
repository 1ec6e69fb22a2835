"""The offline dataset in D4RL's q-learning layout, with its episodes and its provenance."""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any

import numpy as np
from gymnasium import spaces

FLOAT_FIELDS = ("observations", "actions", "rewards", "next_observations")
BOOL_FIELDS = ("terminals", "timeouts")
FIELDS = FLOAT_FIELDS + BOOL_FIELDS


class DatasetError(ValueError):
    """A dataset that cannot be used as it is: the message names the file or field, and the fix."""


# Actions within this fraction of the bound range beyond a bound are float noise of a recorded, squashed action.
ACTION_BOUND_TOLERANCE = 1e-3


class OfflineDataset(Mapping):
    """Transitions ``(s, a, r, s', terminal, timeout)`` as float32 / bool arrays, D4RL's q-learning layout.

    It is a read-only mapping, so ``dataset["observations"]`` works as with ``d4rl.qlearning_dataset``.
    Episodes are contiguous: ``episode_ends[i]`` is the exclusive end index of episode ``i``.

    :param observations: ``(N, obs_dim)``.
    :param actions: ``(N, act_dim)``.
    :param rewards: ``(N,)``.
    :param next_observations: ``(N, obs_dim)``.
    :param terminals: ``(N,)``, true where the MDP terminated (no bootstrap).
    :param timeouts: ``(N,)``, true where the episode was cut by a time limit.
    :param episode_ends: exclusive end index of every episode; derived from ``terminals | timeouts`` if omitted.
    :param metadata: provenance: ``source``, ``path``, ``dataset_id``, and how the data was made.
    """

    def __init__(
        self,
        observations: np.ndarray,
        actions: np.ndarray,
        rewards: np.ndarray,
        next_observations: np.ndarray,
        terminals: np.ndarray,
        timeouts: np.ndarray,
        episode_ends: np.ndarray | None = None,
        metadata: dict[str, Any] | None = None,
    ) -> None:
        self.metadata: dict[str, Any] = dict(metadata or {})
        origin = self.metadata.get("path") or self.metadata.get("dataset_id") or "dataset"
        arrays = dict(
            observations=observations,
            actions=actions,
            rewards=rewards,
            next_observations=next_observations,
            terminals=terminals,
            timeouts=timeouts,
        )
        n = len(observations)
        for name, value in arrays.items():
            if len(value) != n:
                raise DatasetError(
                    f"{origin}: field '{name}' has {len(value)} entries but 'observations' has {n}; "
                    "the file is truncated or its fields come from different datasets."
                )
        self._data: dict[str, np.ndarray] = {}
        for name in FLOAT_FIELDS:
            value = np.asarray(arrays[name], dtype=np.float32)
            bad = int(np.size(value) - np.count_nonzero(np.isfinite(value)))
            if bad:
                raise DatasetError(f"{origin}: field '{name}' holds {bad} NaN/inf values; clean or regenerate the dataset.")
            self._data[name] = value
        for name in BOOL_FIELDS:
            self._data[name] = np.asarray(arrays[name]).astype(bool)
        if self._data["actions"].ndim == 1:
            self._data["actions"] = self._data["actions"][:, None]
        if episode_ends is None:
            ends = np.flatnonzero(self._data["terminals"] | self._data["timeouts"]) + 1
            if n and (len(ends) == 0 or ends[-1] != n):
                ends = np.append(ends, n)
            episode_ends = ends
        self.episode_ends = np.asarray(episode_ends, dtype=np.int64)

    def __getitem__(self, key: str) -> np.ndarray:
        return self._data[key]

    def __iter__(self) -> Iterator[str]:
        return iter(FIELDS)

    def __len__(self) -> int:
        return len(FIELDS)

    @property
    def n_transitions(self) -> int:
        return len(self._data["observations"])

    @property
    def n_episodes(self) -> int:
        return len(self.episode_ends)

    @property
    def observation_shape(self) -> tuple[int, ...]:
        return self._data["observations"].shape[1:]

    @property
    def action_shape(self) -> tuple[int, ...]:
        return self._data["actions"].shape[1:]

    def episode_slices(self) -> Iterator[slice]:
        """One slice per episode, in order."""
        start = 0
        for end in self.episode_ends:
            yield slice(start, int(end))
            start = int(end)

    def iter_episodes(self) -> Iterator[dict[str, np.ndarray]]:
        """Whole episodes as dicts of the six fields (OPAL cuts its chunks from these)."""
        for sl in self.episode_slices():
            yield {name: value[sl] for name, value in self._data.items()}

    def episode_returns(self) -> np.ndarray:
        """Undiscounted return of every episode."""
        return np.array([self._data["rewards"][sl].sum() for sl in self.episode_slices()], dtype=np.float64)

    def check_spaces(self, observation_space: spaces.Space, action_space: spaces.Space, what: str = "the env") -> None:
        """Raise :class:`DatasetError` naming both shapes if the dataset does not fit ``what``'s spaces."""
        origin = self.metadata.get("path") or self.metadata.get("dataset_id") or "dataset"
        for name, shape, space in (
            ("observation", self.observation_shape, observation_space),
            ("action", self.action_shape, action_space),
        ):
            if tuple(shape) != tuple(space.shape or ()):
                raise DatasetError(
                    f"{origin}: {name} shape {tuple(shape)} does not match {what}'s {name} space shape "
                    f"{tuple(space.shape or ())}; the dataset was made for another env or observation layout."
                )

        if isinstance(action_space, spaces.Box) and self.n_transitions:
            self._check_action_bounds(action_space, what, origin)

    def _check_action_bounds(self, action_space: spaces.Box, what: str, origin: str) -> None:
        """Actions outside the env's bounds mean another action scaling: an error, never a silent clip."""
        low, high = action_space.low.astype(np.float64), action_space.high.astype(np.float64)
        slack = ACTION_BOUND_TOLERANCE * np.where(np.isfinite(high - low), high - low, 1.0)
        actions = self._data["actions"]
        outside = (actions < low - slack) | (actions > high + slack)
        if outside.any():
            worst = float(np.max(np.maximum(low - actions, actions - high)))
            raise DatasetError(
                f"{origin}: {int(outside.any(-1).sum())} of {len(actions)} actions lie outside {what}'s action bounds "
                f"[{action_space.low.min():g}, {action_space.high.max():g}] (by up to {worst:.3g}); the data was recorded "
                "with another action scaling or for another env. Rescale it, or clip it deliberately with "
                "dataset.with_actions_clipped(low, high) if the excess is noise."
            )

    def with_actions_clipped(self, low: np.ndarray, high: np.ndarray) -> OfflineDataset:
        """A copy whose actions are clipped to ``[low, high]`` (the metadata says so)."""
        fields = {name: self._data[name] for name in FIELDS}
        fields["actions"] = np.clip(fields["actions"], low, high)
        metadata = {**self.metadata, "actions_clipped_to": [np.asarray(low).tolist(), np.asarray(high).tolist()]}
        return OfflineDataset(**fields, episode_ends=self.episode_ends, metadata=metadata)

    def __repr__(self) -> str:
        return (
            f"OfflineDataset({self.n_transitions} transitions, {self.n_episodes} episodes, "
            f"obs {self.observation_shape}, act {self.action_shape}, source={self.metadata.get('source')!r})"
        )
