"""Reading and writing Minari datasets (local files under ``MINARI_DATASETS_PATH``, or a download)."""

from __future__ import annotations

import contextlib
import os
import socket
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from sb3_spaars.data.dataset import DatasetError, OfflineDataset
from sb3_spaars.tasks import TaskSpec, flatten_observation

# gymnasium-robotics' FrankaKitchen completion threshold (BONUS_THRESH).
KITCHEN_TASK_THRESHOLD = 0.3


def minari_root() -> Path:
    """Where Minari keeps datasets: ``$MINARI_DATASETS_PATH`` or ``~/.minari/datasets``."""
    return Path(os.environ.get("MINARI_DATASETS_PATH", Path.home() / ".minari" / "datasets"))


@contextlib.contextmanager
def minari_root_at(path: Path) -> Iterator[None]:
    """Point Minari (which reads ``MINARI_DATASETS_PATH`` on every call) at ``path`` for the duration of the block."""
    before = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    try:
        yield
    finally:
        if before is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = before


def minari_dataset_path(dataset_id: str) -> Path:
    """The folder of ``dataset_id`` (e.g. ``mujoco/hopper/medium-v0``) under :func:`minari_root`."""
    return minari_root() / dataset_id


def local_minari_exists(dataset_id: str) -> bool:
    return (minari_dataset_path(dataset_id) / "data").is_dir()


def kitchen_first_completion_rewards(achieved: dict[str, np.ndarray], desired: dict[str, np.ndarray]) -> np.ndarray:
    """D4RL's kitchen reward along one episode: +1 at the step a task is first completed.

    :param achieved: per task, the achieved-goal array of the *next* observations, ``(T, dim)``.
    :param desired: per task, the desired goal, ``(T, dim)`` or ``(dim,)``.
    """
    length = len(next(iter(achieved.values())))
    rewards = np.zeros(length, dtype=np.float32)
    for task, values in achieved.items():
        done = np.linalg.norm(values - np.asarray(desired[task]), axis=-1) < KITCHEN_TASK_THRESHOLD
        if done.any():
            rewards[int(np.argmax(done))] += 1.0
    return rewards


def _episode_arrays(task: TaskSpec, episode: Any) -> dict[str, np.ndarray]:
    observations = flatten_observation(task.family, episode.observations)
    rewards = np.asarray(episode.rewards, dtype=np.float32)
    if task.family == "kitchen" and isinstance(episode.observations, dict):
        # Minari stores gymnasium-robotics' per-step count of completed tasks; the env here pays D4RL's reward.
        achieved = {k: np.asarray(v)[1:] for k, v in episode.observations["achieved_goal"].items()}
        desired = {k: np.asarray(v)[1:] for k, v in episode.observations["desired_goal"].items()}
        rewards = kitchen_first_completion_rewards(achieved, desired)
    return dict(
        observations=observations[:-1],
        next_observations=observations[1:],
        actions=np.asarray(episode.actions),
        rewards=rewards,
        terminals=np.asarray(episode.terminations, dtype=bool),
        timeouts=np.asarray(episode.truncations, dtype=bool),
    )


def read_minari(task: TaskSpec, dataset_id: str, source: str = "minari") -> OfflineDataset:
    """Load a local Minari dataset into an :class:`OfflineDataset` with the task's flat observations.

    :param task: the task whose observation layout to use.
    :param dataset_id: Minari id, e.g. ``mujoco/hopper/medium-v0`` or ``sb3_spaars/hopper/medium-v0``.
    :param source: the label stored in the metadata (``"minari"``, ``"minari-download"``, ``"generated"``).
    """
    import minari

    path = minari_dataset_path(dataset_id)
    try:
        dataset = minari.load_dataset(dataset_id)
        raw_metadata = dict(dataset.storage.metadata)
        episodes = [_episode_arrays(task, ep) for ep in dataset.iterate_episodes()]
    except DatasetError:
        raise
    except Exception as exc:  # h5py/json/minari errors all mean the same thing to the user
        raise DatasetError(
            f"Cannot read the Minari dataset '{dataset_id}' at {path}: {type(exc).__name__}: {exc}. "
            "The files are missing, truncated or corrupt; delete the folder and fetch or generate it again."
        ) from exc
    if not episodes:
        raise DatasetError(f"The Minari dataset '{dataset_id}' at {path} holds no episodes.")
    fields = {name: np.concatenate([ep[name] for ep in episodes]) for name in episodes[0]}
    ends = np.cumsum([len(ep["rewards"]) for ep in episodes])
    metadata = {
        "source": source,
        "dataset_id": dataset_id,
        "path": str(path),
        "task_id": task.task_id,
        "minari_metadata": {k: v for k, v in raw_metadata.items() if k not in ("observation_space", "action_space")},
    }
    return OfflineDataset(**fields, episode_ends=ends, metadata=metadata)


def network_reachable(host: str = "huggingface.co", port: int = 443, timeout: float = 3.0) -> bool:
    """A quick look-up before a download, so an offline machine does not sit through Minari's retries."""
    try:
        socket.create_connection((host, port), timeout=timeout).close()
        return True
    except OSError:
        return False


def download_minari(dataset_id: str) -> None:
    """Download ``dataset_id`` with Minari; raises :class:`DatasetError` when it cannot."""
    import minari

    if not network_reachable():
        raise DatasetError(f"Cannot download '{dataset_id}': the Minari servers are unreachable from this machine.")
    try:
        minari.download_dataset(dataset_id)
    except Exception as exc:
        raise DatasetError(f"Downloading the Minari dataset '{dataset_id}' failed: {exc}") from exc


def write_minari(
    dataset_id: str,
    episodes: Iterable[dict[str, Any]],
    env: Any,
    metadata: dict[str, Any],
    description: str,
    algorithm_name: str,
) -> Path:
    """Write episodes as a Minari dataset and return its folder.

    :param dataset_id: the id to write, e.g. ``sb3_spaars/hopper/medium-v0``.
    :param episodes: dicts with ``observations`` (T+1 entries, the final one included), ``actions``,
        ``rewards``, ``terminations``, ``truncations`` (T entries each) and optionally ``seed``.
    :param env: the env (or id) the data came from; its spec is stored so ``recover_environment`` works.
    :param metadata: extra JSON-serializable metadata (provenance) merged into the dataset's metadata.
    :param description: human-readable description.
    :param algorithm_name: what produced the actions.
    """
    import minari
    from minari.data_collector import EpisodeBuffer

    buffers = [
        EpisodeBuffer(
            id=i,
            seed=ep.get("seed"),
            observations=np.asarray(ep["observations"]),
            actions=np.asarray(ep["actions"], dtype=np.float32),
            rewards=list(np.asarray(ep["rewards"], dtype=np.float64)),
            terminations=list(np.asarray(ep["terminations"], dtype=bool)),
            truncations=list(np.asarray(ep["truncations"], dtype=bool)),
            infos={},
        )
        for i, ep in enumerate(episodes)
    ]
    dataset = minari.create_dataset_from_buffers(
        dataset_id=dataset_id,
        buffer=buffers,
        env=env,
        eval_env=env,
        algorithm_name=algorithm_name,
        author="sb3_spaars",
        author_email="n/a",
        code_permalink="sb3_spaars.data.generate",
        description=description,
    )
    dataset.storage.update_metadata(metadata)
    return minari_dataset_path(dataset_id)
