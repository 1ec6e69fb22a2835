"""Maze2d: D4RL's tasks on gymnasium-robotics' point maze, the waypoint controller, and data by D4RL's protocol."""

import json

import gymnasium as gym
import numpy as np
import pytest

import sb3_spaars
from sb3_spaars.data import load_dataset
from sb3_spaars.data.generate import main as generate_main
from sb3_spaars.data.maze2d import WaypointController, shortest_paths
from sb3_spaars.tasks import get_task
from sb3_spaars.tasks.maze2d_maps import MAPS


@pytest.mark.parametrize("name", ["umaze", "medium", "large"])
def test_waypoint_controller_reaches_the_goal_from_the_farthest_cell(name):
    env = gym.make(f"maze2d-{name}")
    task = env.unwrapped
    toward = shortest_paths(MAPS[name], task.goal_cell)
    far = max(toward, key=lambda c: abs(c[0] - task.goal_cell[0]) + abs(c[1] - task.goal_cell[1]))
    obs, info = env.reset(seed=0, options={"goal_cell": np.asarray(task.goal_cell), "reset_cell": np.asarray(far)})
    assert not info["success"]
    controller = WaypointController(task, np.random.default_rng(0))
    controller.set_goal(task.goal_xy, obs[:2])
    total, done = 0.0, False
    while not done:
        obs, reward, terminated, truncated, info = env.step(controller.action(obs))
        total, done = total + reward, terminated or truncated
    assert not terminated and truncated  # D4RL's maze2d episodes never end early
    assert info["success"] and total > 0.2 * get_task(f"maze2d-{name}").max_episode_steps  # reached it and stayed


def test_maze2d_reward_is_d4rls_half_unit_radius_around_the_fixed_goal():
    env = gym.make("maze2d-umaze")
    task = env.unwrapped
    obs, info = env.reset(seed=0, options={"goal_cell": np.asarray(task.goal_cell), "reset_cell": np.asarray(task.goal_cell)})
    assert info["success"]  # started within 0.1 of the goal's centre
    _, reward, *_ = env.step(np.zeros(2, dtype=np.float32))
    assert reward == 1.0
    obs, info = env.reset(seed=0, options={"goal_cell": np.asarray(task.goal_cell), "reset_cell": np.asarray((3, 1))})
    _, reward, _, _, info = env.step(np.zeros(2, dtype=np.float32))
    assert reward == 0.0 and not info["success"] and obs.shape == (4,)
    assert sb3_spaars.get_normalized_score("maze2d-medium", 277.39) == pytest.approx(100.0)  # D4RL's reference returns
    assert sb3_spaars.get_normalized_score("maze2d-large", 6.7) == pytest.approx(0.0)
    starts = {tuple(np.floor(env.reset(seed=s)[0][:2] + 2.5).astype(int)) for s in range(60)}
    assert len(starts) == 7  # every free cell of the U maze is a start, the goal's included (D4RL's reset)


def test_generated_maze2d_data_follow_d4rls_protocol(tmp_path):
    plot = tmp_path / "coverage.png"
    assert generate_main(["maze2d-umaze", "--n-steps", "3000", "--plot", str(plot)]) == 0
    data = load_dataset("maze2d-umaze", generate=False)
    assert data.n_transitions == 3000 and data["observations"].shape == (3000, 4) and data["actions"].shape == (3000, 2)
    assert np.abs(data["actions"]).max() <= 1.0 and not data["terminals"].any()
    # One run that never resets: each stretch toward a goal ends in a truncation and the next starts where it stopped.
    np.testing.assert_array_equal(data["next_observations"][:-1], data["observations"][1:])
    assert data["timeouts"].sum() >= 3000 // get_task("maze2d-umaze").max_episode_steps
    env = gym.make("maze2d-umaze").unwrapped
    at_goal = np.array([env.at_goal(xy) for xy in data["next_observations"][:, :2]])
    np.testing.assert_array_equal(data["rewards"], at_goal.astype(np.float32))  # relabelled to the evaluation goal
    assert 0 < data["rewards"].mean() < 0.5
    # The noise (std 0.5) is in the data: actions are not the controller's clean PD output.
    assert np.std(data["actions"]) > 0.3
    meta = json.loads((tmp_path / "minari" / "sb3_spaars" / "maze2d" / "umaze-v0" / "data" / "metadata.json").read_text())
    assert "NOT D4RL's data" in meta["sb3_spaars"]["protocol"] and meta["sb3_spaars"]["dataset_goals_reached_fraction"] > 0.5
    assert plot.stat().st_size > 10_000


def test_decoded_skills_are_drawn_from_each_start_inside_the_maze(tmp_path):
    import torch as th

    from sb3_spaars.plot import plot_maze_skills
    from sb3_spaars.skills import OPAL

    env = gym.make("maze2d-umaze")
    th.manual_seed(0)
    model = OPAL(4, 2, 1, env.action_space.low, env.action_space.high, horizon=5, hidden=(16,), gru_hidden=8, gru_layers=1).freeze()
    path, rollouts = plot_maze_skills("maze2d-umaze", model, tmp_path / "skills.png", starts=3, samples=4)
    assert rollouts.shape == (3, 4, 11, 2) and path.stat().st_size > 10_000
    np.testing.assert_array_equal(rollouts[:, 0, 0], rollouts[:, 1, 0])  # one start state per row
    assert np.abs(rollouts).max() < 2.5  # the walls hold the point mass inside the 5 x 5 maze
    assert np.linalg.norm(rollouts[:, :, -1] - rollouts[:, :, 0], axis=-1).max() > 0.01  # the skills move it


def test_opal_iql_trains_offline_on_latent_windows_and_reports_success():
    import torch as th

    from sb3_spaars.supe.opal_iql import evaluate, opal_iql
    from sb3_spaars.skills import OPAL
    from sb3_spaars.skills.relabel import latent_transitions

    assert generate_main(["maze2d-umaze", "--n-steps", "2000"]) == 0
    data = load_dataset("maze2d-umaze", generate=False)
    env = gym.make("maze2d-umaze")
    th.manual_seed(0)
    opal = OPAL(4, 2, 2, env.action_space.low, env.action_space.high, horizon=5, hidden=(16,), gru_hidden=8, gru_layers=1).freeze()
    model = opal_iql("maze2d-umaze", opal, dataset=data, offline_steps=200, batch_size=64, policy_kwargs={"net_arch": [16]}, seed=0)
    assert model.gamma == pytest.approx(0.99**5)  # one latent step is five env steps
    assert model.replay_buffer.size() == latent_transitions(data, opal, 0.99).n_transitions
    model.learn(0)
    assert model.offline_steps_done == 200 and model.num_timesteps == 0
    result = evaluate(model, "maze2d-umaze", episodes=2, seed=0)
    assert set(result) >= {"normalized", "success_rate", "return_mean"} and 0.0 <= result["success_rate"] <= 1.0


def test_supe_relabels_offline_windows_optimistically_and_round_trips(tmp_path):
    import torch as th

    from sb3_spaars import SUPE, LatentActionWrapper
    from sb3_spaars.skills import OPAL

    assert generate_main(["maze2d-umaze", "--n-steps", "2000"]) == 0
    env = gym.make("maze2d-umaze")
    th.manual_seed(0)
    opal = OPAL(4, 2, 2, env.action_space.low, env.action_space.high, horizon=4, hidden=(16,), gru_hidden=8, gru_layers=1).freeze()
    model = SUPE("MlpPolicy", LatentActionWrapper(env, opal, gamma=0.99), learning_starts=40, batch_size=32, seed=0,
                 policy_kwargs={"n_critics": 2, "layer_norm": True, "net_arch": [16]})
    assert model.gamma == pytest.approx(0.99**4) and model.offline_buffer is not None
    assert model.offline_buffer.actions.shape[-1] == 2  # the dataset entered as latent windows, not raw actions
    model.learn(120)
    # Optimistic: the label is the reward model's prediction plus the novelty bonus, larger where (s, z) is novel.
    seen = model.replay_buffer.sample(64)
    far = th.full((64, 4), 8.0)  # positions no rollout has visited
    x_seen, x_far = th.cat([seen.observations.float(), seen.actions], -1), th.cat([far, seen.actions], -1)
    with th.no_grad():
        lift_seen = model.offline_labels(seen.observations, seen.actions) - model.reward_model(x_seen)
        lift_far = model.offline_labels(far, seen.actions) - model.reward_model(x_far)
    assert (lift_seen >= 0).all() and lift_far.mean() > lift_seen.mean()
    model.save(tmp_path / "supe.zip")
    loaded = SUPE.load(tmp_path / "supe.zip", env=LatentActionWrapper(gym.make("maze2d-umaze"), opal, gamma=0.99))
    obs = seen.observations.numpy()
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    for name, tensor in model.reward_model.state_dict().items():
        assert th.equal(tensor, loaded.reward_model.state_dict()[name])
    assert th.equal(model.rnd.err_mean, loaded.rnd.err_mean) and loaded.gamma == model.gamma


def test_supe_runs_through_the_benchmark_harness_in_env_steps_with_its_success_rate(tmp_path, harness_workspace):
    import csv
    import json

    import torch as th

    from benchmarks import run as bench
    from sb3_spaars.skills import OPAL

    assert generate_main(["maze2d-umaze", "--n-steps", "2000"]) == 0
    harness_workspace(
        "maze2d-umaze", "supe.yml",
        "maze2d-umaze:\n  n_timesteps: 400\n  policy: 'MlpPolicy'\n  offline_data: true\n  learning_starts: 20\n"
        "  batch_size: 32\n  policy_kwargs: 'dict(n_critics=2, layer_norm=True, net_arch=[16])'\n  env_wrapper:\n"
        "    - sb3_spaars.wrappers.LatentActionWrapper:\n        skill_model: logs/skills/maze2d-umaze_opal4.pt\n"
        "        gamma: 0.99\n")
    space = gym.make("maze2d-umaze").action_space
    th.manual_seed(0)
    OPAL(4, 2, 2, space.low, space.high, horizon=4, hidden=(16,), gru_hidden=8, gru_layers=1).save("logs/skills/maze2d-umaze_opal4.pt")
    assert bench.main(["--tasks", "maze2d-umaze", "--methods", "supe", "--seeds", "0", "--steps", "400", "--eval-every", "200",
                       "--eval-episodes", "1", "--out", str(tmp_path / "runs")]) == 0
    csv_path = tmp_path / "runs" / "maze2d-umaze" / "supe" / "seed0.csv"
    rows = list(csv.DictReader(csv_path.open()))
    assert [int(r["step"]) for r in rows] == [0, 200, 400]  # env steps, not the high level's H-step decisions
    assert all(float(r["success"]) in (0.0, 1.0) for r in rows) and all(int(r["falls"]) == 0 for r in rows)  # never ends early
    meta = json.loads(csv_path.with_suffix(".json").read_text())
    assert meta["status"] == "finished" and meta["algo"] == "supe" and meta["steps"] == 400
