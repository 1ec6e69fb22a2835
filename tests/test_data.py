"""Dataset sources on data the tests make: D4RL HDF5, local Minari, the generator, and every bad input."""

import json

import gymnasium as gym
import h5py
import numpy as np
import pytest

from sb3_spaars.data import FIELDS, DatasetError, OfflineDataset, load_dataset
from sb3_spaars.data.generate import collect_episodes, main as generate_main, uniform_policy
from sb3_spaars.data.minari_source import (
    kitchen_first_completion_rewards,
    minari_dataset_path,
    read_minari,
    write_minari,
)
from sb3_spaars.tasks import get_task


def write_d4rl_hdf5(path, n=60, obs_dim=11, act_dim=3, episode_len=20, next_obs=False, goal=False, nan_at=None):
    """A small file in D4RL's layout: episodes of ``episode_len`` steps, each ending in a timeout."""
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(n, obs_dim)).astype(np.float32)
    timeouts = np.zeros(n, dtype=bool)
    timeouts[episode_len - 1 :: episode_len] = True
    terminals = np.zeros(n, dtype=bool)
    with h5py.File(path, "w") as f:
        if nan_at is not None:
            obs[nan_at] = np.nan
        f["observations"] = obs
        f["actions"] = rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32)
        f["rewards"] = rng.normal(size=n).astype(np.float32)
        f["terminals"] = terminals
        f["timeouts"] = timeouts
        if next_obs:
            f["next_observations"] = np.roll(obs, -1, axis=0)
        if goal:
            f["infos/goal"] = np.tile(np.array([20.0, 20.0], dtype=np.float32), (n, 1))
    return obs


def test_d4rl_hdf5_loads_in_qlearning_layout(tmp_path):
    path = tmp_path / "hopper_medium-v2.hdf5"
    obs = write_d4rl_hdf5(path)
    ds = load_dataset("hopper-medium", hdf5_path=path)
    assert set(ds) == set(FIELDS)
    assert ds["observations"].dtype == np.float32 and ds["terminals"].dtype == bool
    # As d4rl.qlearning_dataset: the timeout row has no recorded successor and is dropped.
    assert ds.n_transitions == 60 - 3
    assert ds.n_episodes == 3
    np.testing.assert_array_equal(ds["observations"][:19], obs[:19])
    np.testing.assert_array_equal(ds["next_observations"][:19], obs[1:20])
    assert ds.metadata["source"] == "d4rl-hdf5" and ds.metadata["path"] == str(path)
    assert [len(ep["rewards"]) for ep in ds.iter_episodes()] == [19, 19, 19]


def test_d4rl_hdf5_is_found_in_the_d4rl_folder(isolated_data_dirs):
    folder = isolated_data_dirs / "home" / ".d4rl" / "datasets"
    folder.mkdir(parents=True)
    write_d4rl_hdf5(folder / "hopper_medium-v2.hdf5", next_obs=True)
    ds = load_dataset("hopper-medium")
    assert ds.metadata["source"] == "d4rl-hdf5"
    assert ds.n_transitions == 60  # next_observations present: nothing dropped


def test_d4rl_antmaze_hdf5_gets_the_goal_appended(tmp_path):
    path = tmp_path / "antmaze.hdf5"
    write_d4rl_hdf5(path, obs_dim=29, act_dim=8, goal=True)
    ds = load_dataset("antmaze-umaze", hdf5_path=path)
    assert ds.observation_shape == (31,)
    np.testing.assert_array_equal(ds["observations"][:, -2:], 20.0)


def test_observation_shape_mismatch_names_both_shapes(tmp_path):
    path = tmp_path / "bad.hdf5"
    write_d4rl_hdf5(path, obs_dim=17)
    with pytest.raises(DatasetError, match=r"observation shape \(17,\).*\(11,\)"):
        load_dataset("hopper-medium", hdf5_path=path)


def test_action_shape_mismatch_names_both_shapes(tmp_path):
    path = tmp_path / "bad.hdf5"
    write_d4rl_hdf5(path, act_dim=6)
    with pytest.raises(DatasetError, match=r"action shape \(6,\).*\(3,\)"):
        load_dataset("hopper-medium", hdf5_path=path)


def test_nan_in_dataset_is_reported_with_count_and_field(tmp_path):
    path = tmp_path / "nan.hdf5"
    write_d4rl_hdf5(path, nan_at=(slice(0, 2), 0))
    with pytest.raises(DatasetError, match=r"'observations' holds 2 NaN/inf"):
        load_dataset("hopper-medium", hdf5_path=path)


def test_truncated_hdf5_names_the_file(tmp_path):
    path = tmp_path / "hopper_medium-v2.hdf5"
    write_d4rl_hdf5(path, n=4000)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(DatasetError, match=str(path)):
        load_dataset("hopper-medium", hdf5_path=path)


def test_hdf5_with_fields_of_different_lengths_is_refused(tmp_path):
    path = tmp_path / "short.hdf5"
    write_d4rl_hdf5(path)
    with h5py.File(path, "a") as f:
        del f["rewards"]
        f["rewards"] = np.zeros(50, dtype=np.float32)
    with pytest.raises(DatasetError, match="'rewards' has 50 rows but 'observations' has 60"):
        load_dataset("hopper-medium", hdf5_path=path)


def test_offline_dataset_rejects_inf_and_ragged_fields():
    n = 5
    ok = dict(
        observations=np.zeros((n, 2)),
        actions=np.zeros((n, 1)),
        rewards=np.zeros(n),
        next_observations=np.zeros((n, 2)),
        terminals=np.zeros(n),
        timeouts=np.zeros(n),
    )
    with pytest.raises(DatasetError, match="'rewards' holds 1 NaN/inf"):
        OfflineDataset(**{**ok, "rewards": np.array([0, 0, np.inf, 0, 0])})
    with pytest.raises(DatasetError, match="'actions' has 4 entries"):
        OfflineDataset(**{**ok, "actions": np.zeros((4, 1))})


def test_minari_round_trip_keeps_arrays_identical():
    task = get_task("hopper-random")
    env = gym.make(task.task_id)
    episodes = collect_episodes(task.task_id, uniform_policy(env.action_space, 0), 1500, 3, 0, "test")
    write_minari("sb3_spaars/hopper/random-v0", episodes, env=task.task_id, metadata={"note": "test"}, description="t", algorithm_name="uniform")
    ds = read_minari(task, "sb3_spaars/hopper/random-v0", source="generated")
    assert ds.n_transitions == 1500
    assert ds.n_episodes == len(episodes)
    for loaded, original in zip(ds.iter_episodes(), episodes):
        np.testing.assert_array_equal(loaded["observations"], original["observations"][:-1].astype(np.float32))
        np.testing.assert_array_equal(loaded["next_observations"], original["observations"][1:].astype(np.float32))
        np.testing.assert_array_equal(loaded["actions"], original["actions"].astype(np.float32))
        np.testing.assert_array_equal(loaded["rewards"], original["rewards"].astype(np.float32))
        np.testing.assert_array_equal(loaded["terminals"], original["terminations"])
        np.testing.assert_array_equal(loaded["timeouts"], original["truncations"])
    # Every episode ends in a termination or a truncation; the step budget cut the unfinished ones.
    assert all(ep["terminals"][-1] or ep["timeouts"][-1] for ep in ds.iter_episodes())
    assert ds.metadata["minari_metadata"]["note"] == "test"


def test_local_minari_under_the_real_id_comes_first(tmp_path, isolated_data_dirs):
    task = get_task("hopper-medium")
    env = gym.make(task.task_id)
    episodes = collect_episodes(task.task_id, uniform_policy(env.action_space, 1), 300, 1, 1, "test")
    write_minari("mujoco/hopper/medium-v0", episodes, env=task.task_id, metadata={}, description="t", algorithm_name="u")
    folder = isolated_data_dirs / "home" / ".d4rl" / "datasets"
    folder.mkdir(parents=True)
    write_d4rl_hdf5(folder / "hopper_medium-v2.hdf5")
    assert load_dataset("hopper-medium").metadata["source"] == "minari"
    assert load_dataset("hopper-medium", source="hdf5").metadata["source"] == "d4rl-hdf5"


def test_corrupt_minari_dataset_names_the_folder():
    task = get_task("hopper-medium")
    env = gym.make(task.task_id)
    episodes = collect_episodes(task.task_id, uniform_policy(env.action_space, 1), 200, 1, 1, "test")
    write_minari("mujoco/hopper/medium-v0", episodes, env=task.task_id, metadata={}, description="t", algorithm_name="u")
    main_file = minari_dataset_path("mujoco/hopper/medium-v0") / "data" / "main_data.hdf5"
    main_file.write_bytes(main_file.read_bytes()[:500])
    with pytest.raises(DatasetError, match="mujoco/hopper/medium-v0"):
        load_dataset("hopper-medium")


def test_missing_dataset_says_how_to_generate_it():
    with pytest.raises(DatasetError, match="python -m sb3_spaars.data.generate walker2d-medium"):
        load_dataset("walker2d-medium")
    with pytest.raises(DatasetError, match="D4RL/kitchen/mixed-v2"):
        load_dataset("kitchen-mixed")


def test_kitchen_rewards_are_relabelled_to_first_completions():
    achieved = {"microwave": np.array([[0.0], [-0.6], [-0.75], [-0.75]]), "kettle": np.zeros((4, 7))}
    desired = {"microwave": np.array([-0.75]), "kettle": np.ones(7)}
    np.testing.assert_array_equal(kitchen_first_completion_rewards(achieved, desired), [0, 1, 0, 0])


TINY = ["--train-steps", "600", "--learning-starts", "100", "--eval-freq", "300", "--eval-episodes", "1", "--net-arch", "8", "8"]


def test_generator_writes_a_d4rl_protocol_dataset_with_provenance():
    assert generate_main(["hopper-medium", "--n-steps", "2000", "--n-envs", "4", "--train-behavior", *TINY]) == 0
    ds = load_dataset("hopper-medium")
    assert ds.metadata["source"] == "generated"
    assert ds.metadata["dataset_id"] == "sb3_spaars/hopper/medium-v0"  # never D4RL's or Minari's id
    assert ds.n_transitions == 2000
    info = ds.metadata["minari_metadata"]["sb3_spaars"]
    assert "NOT D4RL's data" in info["protocol"]
    assert info["behavior_train_steps"] == 600 and info["seed"] == 0
    assert np.isfinite(info["behavior_stochastic_return_mean"])
    assert "behavior_normalized_score" in info and "commit" in info
    assert (minari_dataset_path("sb3_spaars/hopper/medium-v0") / "behavior_policy.zip").is_file()


def test_generator_refuses_to_overwrite_without_the_flag(capsys):
    args = ["hopper-random", "--n-steps", "300", "--n-envs", "2"]
    assert generate_main(args) == 0
    before = load_dataset("hopper-random")["actions"].copy()
    assert generate_main([*args, "--seed", "1"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    np.testing.assert_array_equal(load_dataset("hopper-random")["actions"], before)  # nothing was lost
    assert generate_main([*args, "--seed", "1", "--overwrite"]) == 0
    assert not np.array_equal(load_dataset("hopper-random")["actions"], before)


def test_generator_uses_a_given_behavior_policy_and_checks_its_shapes(tmp_path, capsys):
    from stable_baselines3 import SAC

    model = SAC("MlpPolicy", gym.make("Walker2d-v5"), policy_kwargs={"net_arch": [8]}, device="cpu")
    model.save(tmp_path / "walker.zip")
    assert generate_main(["hopper-medium", "--behavior-policy", str(tmp_path / "walker.zip"), "--n-steps", "100"]) == 2
    assert "(17,)" in capsys.readouterr().err
    model = SAC("MlpPolicy", gym.make("Hopper-v5"), policy_kwargs={"net_arch": [8]}, device="cpu")
    model.save(tmp_path / "hopper.zip")
    args = ["hopper-expert", "--behavior-policy", str(tmp_path / "hopper.zip"), "--n-steps", "500", "--eval-episodes", "1"]
    assert generate_main(args) == 0
    first = load_dataset("hopper-expert")
    info = first.metadata["minari_metadata"]["sb3_spaars"]
    assert info["behavior_policy"].endswith("hopper.zip") and "behavior_train_steps" not in info
    # the same seed gives the same data, so every machine that regenerates a dataset gets the same one
    again = [*args, "--overwrite"]
    assert generate_main(again) == 0
    np.testing.assert_array_equal(load_dataset("hopper-expert")["actions"], first["actions"])
    assert generate_main([*again, "--seed", "1"]) == 0
    assert not np.array_equal(load_dataset("hopper-expert")["actions"], first["actions"])


def test_medium_replay_is_the_training_replay_buffer_and_medium_expert_concatenates():
    assert generate_main(["hopper-medium-replay", *TINY]) == 0
    replay = load_dataset("hopper-medium-replay")
    assert replay.n_transitions == 600  # every step the behaviour training took
    assert generate_main(["hopper-medium-expert", "--n-steps", "100"]) == 2  # parts missing
    assert generate_main(["hopper-medium", "--n-steps", "300", "--train-behavior", *TINY]) == 0
    assert generate_main(["hopper-expert", "--n-steps", "200", *TINY]) == 0
    assert generate_main(["hopper-medium-expert"]) == 0
    both = load_dataset("hopper-medium-expert")
    assert both.n_transitions == 500
    info = both.metadata["minari_metadata"]["sb3_spaars"]
    assert info["parts"] == ["sb3_spaars/hopper/medium-v0", "sb3_spaars/hopper/expert-v0"]
    json.dumps(info)  # provenance stays plain JSON


def test_env_get_dataset_is_load_dataset(tmp_path):
    path = tmp_path / "hopper_medium-v2.hdf5"
    write_d4rl_hdf5(path)
    ds = gym.make("hopper-medium").unwrapped.get_dataset(hdf5_path=path)
    assert ds.n_transitions == 57


def test_kitchen_and_antmaze_cannot_be_generated(capsys):
    assert generate_main(["kitchen-mixed"]) == 2
    assert "only locomotion" in capsys.readouterr().err


def test_hdf5_without_a_required_field_names_it(tmp_path):
    path = tmp_path / "hopper_medium-v2.hdf5"
    write_d4rl_hdf5(path)
    with h5py.File(path, "a") as f:
        del f["rewards"]
    with pytest.raises(DatasetError, match=r"lacks the field\(s\) \['rewards'\]"):
        load_dataset("hopper-medium", hdf5_path=path)


def test_antmaze_hdf5_without_goals_is_refused(tmp_path):
    path = tmp_path / "antmaze.hdf5"
    write_d4rl_hdf5(path, obs_dim=29, act_dim=8, goal=False)
    with pytest.raises(DatasetError, match="lacks 'infos/goal'"):
        load_dataset("antmaze-umaze", hdf5_path=path)


def test_empty_minari_dataset_is_refused():
    write_minari("mujoco/hopper/medium-v0", [], env="hopper-medium", metadata={}, description="t", algorithm_name="u")
    with pytest.raises(DatasetError, match="holds no episodes"):
        load_dataset("hopper-medium", source="minari")


def test_actions_outside_the_bounds_are_an_error_not_a_silent_clip(tmp_path):
    path = tmp_path / "hopper_medium-v2.hdf5"
    write_d4rl_hdf5(path)
    with h5py.File(path, "a") as f:
        actions = f["actions"][()]
        actions[5, 1] = 1.5  # a dataset recorded with another action scaling
        actions[7, 0] = -1.0 - 1e-5  # float noise of a squashed action: accepted
        del f["actions"]
        f["actions"] = actions
    with pytest.raises(DatasetError, match=r"1 of 57 actions lie outside env 'hopper-medium''s action bounds \[-1, 1\] \(by up to 0.5\)"):
        load_dataset("hopper-medium", hdf5_path=path)


def test_clipping_out_of_bounds_actions_is_explicit_and_recorded():
    n = 4
    ds = OfflineDataset(
        observations=np.zeros((n, 11)), actions=np.array([[0.0, 1.5, -3.0]] * n), rewards=np.zeros(n),
        next_observations=np.zeros((n, 11)), terminals=np.zeros(n), timeouts=np.ones(n), metadata={"source": "test"},
    )
    space = gym.make("hopper-medium").action_space
    with pytest.raises(DatasetError, match="outside"):
        ds.check_spaces(space.__class__(-np.inf, np.inf, (11,)), space)
    clipped = ds.with_actions_clipped(space.low, space.high)
    clipped.check_spaces(space.__class__(-np.inf, np.inf, (11,)), space)
    np.testing.assert_array_equal(clipped["actions"][0], [0.0, 1.0, -1.0])
    assert clipped.metadata["actions_clipped_to"] == [[-1.0] * 3, [1.0] * 3] and clipped.metadata["source"] == "test"
