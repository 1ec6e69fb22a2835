import os
import random

import numpy as np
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


@pytest.fixture(autouse=True)
def seeded_global_rngs():
    """Every test starts from the same global RNG state, whichever tests ran before it: a network a test builds without
    a seed of its own (a tiny CVAE, say) is then the same on every run, and so is the test's outcome."""
    random.seed(0)
    np.random.seed(0)
    th.manual_seed(0)


@pytest.fixture
def harness_workspace(tmp_path, monkeypatch):
    """``setup(task, conf_name, yml)``: the benchmark harness run from ``tmp_path``, with a tiny CVAE for the task's
    manifold-distance column and ``hyperparams/<conf_name>`` holding ``yml``; returns that hyperparameter folder."""
    import gymnasium as gym

    from benchmarks import run as bench
    from sb3_spaars.skills import CVAE

    def setup(task: str, conf_name: str, yml: str):
        monkeypatch.chdir(tmp_path)
        env = gym.make(task)
        (tmp_path / "logs" / "skills").mkdir(parents=True, exist_ok=True)
        obs_dim, action_dim = env.observation_space.shape[0], env.action_space.shape[0]
        cvae = CVAE(obs_dim, action_dim, max(1, action_dim // 2), env.action_space.low, env.action_space.high, hidden=(16,))
        cvae.save(tmp_path / "logs" / "skills" / f"{task}_cvae.pt")
        conf = tmp_path / "hyperparams"
        conf.mkdir(exist_ok=True)
        (conf / conf_name).write_text(yml)
        monkeypatch.setattr(bench, "HYPERPARAMS_DIR", conf)
        return conf

    return setup
