"""Reading D4RL's HDF5 files (``~/.d4rl/datasets/hopper_medium-v2.hdf5`` and friends) with h5py."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from sb3_spaars.data.dataset import DatasetError, OfflineDataset
from sb3_spaars.tasks import TaskSpec

REQUIRED_KEYS = ("observations", "actions", "rewards", "terminals")


def d4rl_dataset_dirs() -> list[Path]:
    """Where D4RL's downloader puts files: ``$D4RL_DATASET_DIR``, then ``~/.d4rl/datasets``."""
    dirs = []
    if os.environ.get("D4RL_DATASET_DIR"):
        dirs.append(Path(os.environ["D4RL_DATASET_DIR"]))
    dirs.append(Path.home() / ".d4rl" / "datasets")
    return dirs


def find_d4rl_hdf5(task: TaskSpec) -> Path | None:
    """The first of the task's known D4RL file names found in :func:`d4rl_dataset_dirs`, if any."""
    for folder in d4rl_dataset_dirs():
        for name in task.hdf5_names:
            if (folder / name).is_file():
                return folder / name
    return None


def read_d4rl_hdf5(task: TaskSpec, path: str | os.PathLike) -> OfflineDataset:
    """Load a D4RL-format HDF5 file as ``d4rl.qlearning_dataset`` would.

    Without a ``next_observations`` field, ``s'`` is the following row, and the last step of every episode
    cut by a timeout is dropped (its successor was never recorded), as D4RL does. AntMaze files get the
    goal (``infos/goal``) appended to each observation, this package's flat AntMaze layout.

    :param task: the task the file belongs to.
    :param path: the HDF5 file.
    """
    import h5py

    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"D4RL HDF5 file {path} does not exist.")
    try:
        with h5py.File(path, "r") as f:
            missing = [k for k in REQUIRED_KEYS if k not in f]
            if missing:
                raise DatasetError(f"D4RL HDF5 file {path} lacks the field(s) {missing}; it is not a D4RL dataset.")
            data = {k: f[k][()] for k in REQUIRED_KEYS}
            n = len(data["observations"])
            data["timeouts"] = f["timeouts"][()] if "timeouts" in f else np.zeros(n, dtype=bool)
            next_obs = f["next_observations"][()] if "next_observations" in f else None
            goals = f["infos/goal"][()] if task.family == "antmaze" and "infos/goal" in f else None
    except DatasetError:
        raise
    except Exception as exc:
        raise DatasetError(
            f"Cannot read the D4RL HDF5 file {path}: {type(exc).__name__}: {exc}. "
            "It is truncated or corrupt; download it again."
        ) from exc
    for key in ("actions", "rewards", "terminals", "timeouts"):
        if len(data[key]) != n:
            raise DatasetError(
                f"D4RL HDF5 file {path}: '{key}' has {len(data[key])} rows but 'observations' has {n}; the file is truncated."
            )
    obs = data["observations"]
    if task.family == "antmaze":
        if goals is None:
            raise DatasetError(f"D4RL AntMaze file {path} lacks 'infos/goal', needed for the flat observation.")
        obs = np.concatenate([obs, goals], axis=-1)
    terminals = data["terminals"].astype(bool)
    timeouts = data["timeouts"].astype(bool)
    if next_obs is not None:
        if task.family == "antmaze":
            next_obs = np.concatenate([next_obs, goals], axis=-1)
        keep = np.ones(n, dtype=bool)
    else:
        next_obs = np.concatenate([obs[1:], obs[-1:]], axis=0)
        # A timeout row's successor starts the next episode; the final row has no successor at all.
        keep = ~timeouts
        keep[-1] = False
    ends = np.flatnonzero(terminals | timeouts) + 1
    ends = np.unique(np.append(ends, n))
    # Episode ends of the kept rows: count the kept rows before each original end.
    kept_before = np.concatenate([[0], np.cumsum(keep)])
    new_ends = np.unique(kept_before[ends])
    new_ends = new_ends[new_ends > 0]
    metadata = {"source": "d4rl-hdf5", "path": str(path), "task_id": task.task_id, "dataset_id": path.name}
    return OfflineDataset(
        observations=obs[keep],
        actions=data["actions"][keep],
        rewards=data["rewards"][keep],
        next_observations=next_obs[keep],
        terminals=terminals[keep],
        timeouts=timeouts[keep],
        episode_ends=new_ends,
        metadata=metadata,
    )
