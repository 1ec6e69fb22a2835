"""``load_dataset(task_id)``: find a task's offline data among the sources a user may have."""

from __future__ import annotations

import os

import gymnasium as gym

from sb3_spaars.choices import check_choice
from sb3_spaars.data.dataset import DatasetError, OfflineDataset
from sb3_spaars.data.hdf5_source import d4rl_dataset_dirs, find_d4rl_hdf5, read_d4rl_hdf5
from sb3_spaars.data.minari_source import download_minari, local_minari_exists, minari_dataset_path, read_minari
from sb3_spaars.tasks import TaskSpec, get_task

SOURCES = ("minari", "hdf5", "download", "generated")


def load_dataset(
    task_id: str,
    source: str | None = None,
    hdf5_path: str | os.PathLike | None = None,
    download: bool | None = None,
    generate: bool | None = None,
    verbose: int = 1,
) -> OfflineDataset:
    """Load ``task_id``'s dataset in D4RL's q-learning layout.

    Sources, tried in this order unless ``source`` names one:

    1. ``"minari"``: a local Minari dataset under the real id (``mujoco/hopper/medium-v0``, ...),
       found under ``MINARI_DATASETS_PATH``;
    2. ``"hdf5"``: a D4RL HDF5 file, ``hdf5_path`` or one in ``$D4RL_DATASET_DIR`` / ``~/.d4rl/datasets``;
    3. ``"download"``: a Minari download, when the network allows;
    4. ``"generated"``: a dataset made here by ``python -m sb3_spaars.data.generate`` (D4RL's protocol,
       stored under ``sb3_spaars/<env>/<level>-v0``; never D4RL's own data). When none of the sources has the
       data and the package ships a behaviour policy for the task (``hopper-``, ``walker2d-``,
       ``halfcheetah-medium``), it is generated now, once (a few minutes), and then loaded.

    The source used is printed and stored in ``dataset.metadata["source"]``.

    :param task_id: registered task id, e.g. ``"hopper-medium"``.
    :param source: use only this source.
    :param hdf5_path: an explicit D4RL HDF5 file; implies ``source="hdf5"``.
    :param download: allow a download (default: unless ``SB3_SPAARS_NO_DOWNLOAD`` is set).
    :param generate: allow generating a missing dataset from the packaged behaviour policy (default: unless
        ``SB3_SPAARS_NO_GENERATE`` is set).
    :param verbose: 0 for silence.
    """
    task = get_task(task_id)
    if hdf5_path is not None:
        source = "hdf5"
    if source is not None:
        check_choice("dataset source", source, SOURCES)
    if download is None:
        download = not os.environ.get("SB3_SPAARS_NO_DOWNLOAD")
    if generate is None:
        generate = not os.environ.get("SB3_SPAARS_NO_GENERATE")
    tried: list[str] = []  # why each source had nothing, for the error
    dataset: OfflineDataset | None = None
    for name in SOURCES:
        if source in (None, name):
            dataset = _read_source(name, task, tried, hdf5_path, download, generate, verbose)
            if dataset is not None:
                break
    if dataset is None:
        fix = (
            f" Generate one with: python -m sb3_spaars.data.generate {task.task_id}"
            if task.generatable
            else f" Put the Minari dataset '{task.minari_id}' under MINARI_DATASETS_PATH or a D4RL HDF5 file "
            f"in {d4rl_dataset_dirs()[-1]}."
        )
        raise DatasetError(f"No dataset found for '{task.task_id}': {'; '.join(tried)}.{fix}")

    env = gym.make(task.task_id)
    try:
        dataset.check_spaces(env.observation_space, env.action_space, what=f"env '{task.task_id}'")
    finally:
        env.close()
    if verbose:
        print(
            f"[sb3_spaars] {task.task_id}: {dataset.n_transitions} transitions, {dataset.n_episodes} episodes "
            f"from {dataset.metadata['source']} ({dataset.metadata.get('path')})"
        )
    return dataset


def _read_source(
    name: str,
    task: TaskSpec,
    tried: list[str],
    hdf5_path: str | os.PathLike | None,
    download: bool,
    generate: bool,
    verbose: int,
) -> OfflineDataset | None:
    """The dataset source ``name`` holds for ``task``, or ``None`` with the reason appended to ``tried``."""
    if name == "minari" and task.minari_id:
        if local_minari_exists(task.minari_id):
            return read_minari(task, task.minari_id, source="minari")
        tried.append(f"no local Minari dataset at {minari_dataset_path(task.minari_id)}")
    elif name == "hdf5":
        path = hdf5_path or find_d4rl_hdf5(task)
        if path is not None:
            return read_d4rl_hdf5(task, path)
        dirs = ", ".join(str(d) for d in d4rl_dataset_dirs())
        tried.append(f"no D4RL HDF5 file {' or '.join(task.hdf5_names)} in {dirs}")
    elif name == "download" and task.minari_id:
        if not download:
            tried.append("downloads disabled")
            return None
        try:
            download_minari(task.minari_id)
            return read_minari(task, task.minari_id, source="minari-download")
        except DatasetError as exc:
            tried.append(str(exc))
    elif name == "generated" and task.local_minari_id:
        if not local_minari_exists(task.local_minari_id) and generate:
            from sb3_spaars.data.generate import generate_on_first_use  # SB3 and the envs load only when needed

            try:
                generate_on_first_use(task, verbose=verbose)
            except RuntimeError as exc:  # GenerationError, PackagedPolicyError: their message says what to change
                raise DatasetError(f"Generating '{task.task_id}' on first use failed: {exc}") from exc
        if local_minari_exists(task.local_minari_id):
            return read_minari(task, task.local_minari_id, source="generated")
        tried.append(f"no generated dataset at {minari_dataset_path(task.local_minari_id)}")
        if not generate:
            tried.append("generation on first use turned off (SB3_SPAARS_NO_GENERATE / generate=False)")
    return None
