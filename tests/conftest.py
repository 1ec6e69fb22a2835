import os

import pytest
import torch as th

import sb3_spaars  # noqa: F401  (registers the task ids)

# Tiny networks: a second thread costs more in synchronisation than it gains.
th.set_num_threads(1)


@pytest.fixture(autouse=True)
def isolated_data_dirs(tmp_path, monkeypatch):
    """Every test gets empty Minari and D4RL folders of its own, no downloads and no generation on first use."""
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.delenv("D4RL_DATASET_DIR", raising=False)
    monkeypatch.setenv("SB3_SPAARS_NO_DOWNLOAD", "1")
    monkeypatch.setenv("SB3_SPAARS_NO_GENERATE", "1")
    os.makedirs(tmp_path / "home", exist_ok=True)
    return tmp_path
