"""Maze2d: D4RL's tasks on gymnasium-robotics' point maze, the waypoint controller, and data by D4RL's protocol."""

import json

import gymnasium as gym
import numpy as np
import pytest

import sb3_spaars
from sb3_spaars.data import load_dataset
from sb3_spaars.data.generate import main as generate_main
from sb3_spaars.data.maze2d import WaypointController, cells_to_goal, shortest_paths
from sb3_spaars.spaars.warm_start import load_latent_teacher
from sb3_spaars.tasks import get_task
from sb3_spaars.tasks.maze2d_maps import EVAL_GOAL_CELLS, MAPS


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


@pytest.mark.parametrize("name", ["umaze", "medium", "large"])
def test_path_distances_to_the_goal_grow_by_one_move_along_the_shortest_paths(name):
    goal = EVAL_GOAL_CELLS[name]
    toward, distance = shortest_paths(MAPS[name], goal), cells_to_goal(MAPS[name], goal)
    assert set(distance) == set(toward) and distance[goal] == 0
    for cell, step in toward.items():
        if cell != goal:
            assert distance[cell] == distance[step] + 1
        for di, dj in ((-1, 0), (1, 0), (0, -1), (0, 1)):  # no free neighbour is more than one move nearer
            if (nxt := (cell[0] + di, cell[1] + dj)) in distance:
                assert distance[nxt] >= distance[cell] - 1
    assert all(d >= abs(c[0] - goal[0]) + abs(c[1] - goal[1]) for c, d in distance.items())  # walls only lengthen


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


def test_a_wall_strike_counts_once_per_contact_in_the_env_and_summed_over_a_skill_window():
    import torch as th

    from sb3_spaars.skills import OPAL
    from sb3_spaars.wrappers import LatentActionWrapper

    push = np.asarray([1.0, 0.3], dtype=np.float32)  # full thrust east, a little north: into the walls and along them
    env = gym.make("maze2d-medium")
    env.reset(seed=0)
    strikes, touching = [], []
    for _ in range(200):
        *_, info = env.step(push)
        strikes.append(info["collisions"])
        touching.append(env.unwrapped.touches_wall())
    assert set(strikes) <= {0, 1} and 1 <= sum(strikes) < sum(touching)  # pressed against a wall: struck once, not per step
    assert not any(strike and before for strike, before in zip(strikes[1:], touching[:-1], strict=True))
    # A skill that decodes to the same push for H = 4 steps: the window's count is the sum of its steps'.
    th.manual_seed(0)
    space = env.action_space
    opal = OPAL(4, 2, 2, space.low, space.high, horizon=4, hidden=(16,), gru_hidden=8, gru_layers=1)
    last = opal.decoder[-1]
    with th.no_grad():
        last.weight.zero_()
        last.bias.copy_(th.atanh(th.as_tensor(push * 0.999)))  # squashed back to ~push
    latent = LatentActionWrapper(gym.make("maze2d-medium"), opal.freeze())
    latent.reset(seed=0)
    windows = [latent.step(np.zeros(2, dtype=np.float32))[4] for _ in range(50)]
    assert all(w["env_steps"] == 4 for w in windows)
    assert sum(w["collisions"] for w in windows) == sum(strikes)  # the same path, the same strikes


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
    n_windows = latent_transitions(data, opal, 0.99).n_transitions
    assert model.replay_buffer.size() == n_windows
    assert model.replay_buffer.buffer_size == n_windows  # sized to the data: maze2d-large's 3.9M windows fit unasked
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
        lift_seen = model.offline_labels(seen.observations, seen.actions) - model.labeller.reward_model(x_seen)
        lift_far = model.offline_labels(far, seen.actions) - model.labeller.reward_model(x_far)
    assert (lift_seen >= 0).all() and lift_far.mean() > lift_seen.mean()
    model.save(tmp_path / "supe.zip")
    loaded = SUPE.load(tmp_path / "supe.zip", env=LatentActionWrapper(gym.make("maze2d-umaze"), opal, gamma=0.99))
    obs = seen.observations.numpy()
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    for name, tensor in model.labeller.state_dict().items():  # R_phi and the RND, its running error moments included
        assert th.equal(tensor, loaded.labeller.state_dict()[name]), name
    assert loaded.gamma == model.gamma and loaded.labeller.reward_optimizer.state_dict()["state"]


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
    assert all(float(r["success"]) in (0.0, 1.0) for r in rows)
    episodes = list(csv.DictReader(csv_path.with_name("seed0_episodes.csv").open()))
    assert episodes and not any(int(e["fell"]) for e in episodes)  # maze2d's episodes never end early
    strikes = [int(r["falls"]) for r in rows]  # so the column counts the task's own unsafe events, wall strikes
    assert strikes == sorted(strikes)
    meta = json.loads(csv_path.with_suffix(".json").read_text())
    assert meta["status"] == "finished" and meta["algo"] == "supe" and meta["steps"] == 400
    from benchmarks.report import write_report

    report = write_report(tmp_path / "runs", tmp_path / "RESULTS.md").read_text()
    assert "| wall strikes, first 100k |" in report and "| falls, first 100k |" not in report
    assert "waypoint controller's stretches toward random goals" in report  # no return or score to print for its data


def _opal_and_opal_iql(tmp_path, seed=0):
    """A tiny OPAL (H = 4) on 2000 generated maze2d-umaze steps and an OPAL-IQL on its windows, saved."""
    import torch as th

    from sb3_spaars.skills import OPAL
    from sb3_spaars.supe.opal_iql import opal_iql

    assert generate_main(["maze2d-umaze", "--n-steps", "2000"]) == 0
    data = load_dataset("maze2d-umaze", generate=False)
    space = gym.make("maze2d-umaze").action_space
    th.manual_seed(seed)
    opal = OPAL(4, 2, 2, space.low, space.high, horizon=4, hidden=(16,), gru_hidden=8, gru_layers=1).freeze()
    teacher = opal_iql("maze2d-umaze", opal, dataset=data, offline_steps=300, batch_size=64, policy_kwargs={"net_arch": [16]}, seed=0)
    teacher.learn(0)
    teacher.save(tmp_path / "opal_iql.zip")
    return opal, data, teacher


def test_pi_z_inherits_opal_iqls_latent_policy_and_keeps_it_through_save_and_load(tmp_path):
    import torch as th

    from sb3_spaars import SPAARS

    opal, data, teacher = _opal_and_opal_iql(tmp_path)
    kwargs = dict(skill_model=opal, variant="gate", offline_data=data, policy_kwargs={"net_arch": [16], "keep_accepted_latent": True}, seed=0)
    cold = SPAARS("MlpPolicy", "maze2d-umaze", **kwargs)
    warm = SPAARS("MlpPolicy", "maze2d-umaze", latent_init=str(tmp_path / "opal_iql.zip"), latent_init_steps=400, **kwargs)
    report = warm.latent_init_report
    assert report["states"] == 2000 and report["teacher_fingerprint"] == opal.fingerprint()
    assert report["loss_after"] < 0.25 * report["loss_before"]
    obs = th.as_tensor(data["observations"][:500], dtype=th.float32)
    target = th.as_tensor(teacher.predict(obs.numpy(), deterministic=True)[0])
    with th.no_grad():
        def distance(model):
            return float(((model.policy.latent_actor.sample(obs, deterministic=True)[0] - target) ** 2).sum(-1).mean())
        assert distance(warm) < 0.25 * distance(cold)  # the cold pi_z plays the prior's mean
        accepted = warm.policy.accepted_latent_actor.sample(obs, deterministic=True)[0]
        th.testing.assert_close(accepted, warm.policy.latent_actor.sample(obs, deterministic=True)[0])  # what predict plays
    assert not warm.policy.latent_actor.optimizer.state  # fresh moments: the regression had its own optimizer
    warm.save(tmp_path / "warm.zip")
    loaded = SPAARS.load(tmp_path / "warm.zip", env=gym.make("maze2d-umaze"), latent_init="nowhere.zip", offline_data=data)
    assert loaded.latent_init_report == report  # inherited once, at construction: load neither redoes nor needs it
    np.testing.assert_array_equal(loaded.predict(obs.numpy(), deterministic=True)[0], warm.predict(obs.numpy(), deterministic=True)[0])


def test_latent_init_refuses_a_policy_of_another_skill_model_and_names_a_missing_file(tmp_path):
    from sb3_spaars import SPAARS
    from sb3_spaars.skills import OPAL

    opal, data, _ = _opal_and_opal_iql(tmp_path)
    space = gym.make("maze2d-umaze").action_space
    other = OPAL(4, 2, 2, space.low, space.high, horizon=4, hidden=(16,), gru_hidden=8, gru_layers=1).freeze()  # other weights
    kwargs = dict(variant="gate", offline_data=data, policy_kwargs={"net_arch": [16]}, latent_init_steps=10)
    with pytest.raises(ValueError, match="another skill model"):
        SPAARS("MlpPolicy", "maze2d-umaze", skill_model=other, latent_init=tmp_path / "opal_iql.zip", **kwargs)
    with pytest.raises(FileNotFoundError, match="sb3_spaars.supe.opal_iql"):
        SPAARS("MlpPolicy", "maze2d-umaze", skill_model=opal, latent_init=tmp_path / "missing.zip", **kwargs)
    wider = OPAL(4, 2, 3, space.low, space.high, horizon=4, hidden=(16,), gru_hidden=8, gru_layers=1).freeze()  # k = 3
    with pytest.raises(ValueError, match="latent box"):
        SPAARS("MlpPolicy", "maze2d-umaze", skill_model=wider, latent_init=tmp_path / "opal_iql.zip", **kwargs)


def test_a_model_saved_mid_window_resumes_with_fresh_windows_and_the_same_decisions(tmp_path):
    import torch as th

    from sb3_spaars import SPAARS

    opal, data, _ = _opal_and_opal_iql(tmp_path)
    model = SPAARS("MlpPolicy", "maze2d-umaze", skill_model=opal, variant="gate", offline_data=data, warmup_steps=4,
                   learning_starts=0, batch_size=32, policy_kwargs={"net_arch": [16], "n_critics": 2}, seed=0)
    model.learn(10)  # H = 4: the rollout's third window is two steps in
    assert model.policy._held["rollout"]["left"].tolist() == [2]
    model.save(tmp_path / "mid.zip")
    loaded = SPAARS.load(tmp_path / "mid.zip", env=gym.make("maze2d-umaze"), offline_data=data)
    assert not loaded.policy._held  # an open window's z is not saved: the next episode (SB3 resets the env) starts one
    obs = th.as_tensor(data["observations"][:3], dtype=th.float32).numpy()
    for step in range(6):  # the same deterministic windows: one z (and one gate decision) per 4 steps, from the start
        starts = np.full(3, step == 0)
        np.testing.assert_array_equal(loaded.predict(obs, episode_start=starts, deterministic=True)[0],
                                      model.predict(obs, episode_start=starts, deterministic=True)[0])
    assert loaded.policy._held["predict"]["left"].tolist() == [2, 2, 2]
    loaded.learn(3, reset_num_timesteps=False)
    assert loaded.num_timesteps == 13 and loaded.policy._held["rollout"]["left"].tolist() == [1]  # a fresh window, 3 in


def test_spaars_supe_runs_through_the_harness_on_its_own_opal_with_pi_z_inherited(tmp_path, harness_workspace):
    import csv

    from benchmarks import run as bench

    harness_workspace(
        "maze2d-umaze", "spaars_gate_unguarded.yml",
        "maze2d-umaze:\n  n_timesteps: 400\n  policy: 'MlpPolicy'\n  offline_data: true\n  learning_starts: 20\n  batch_size: 32\n"
        "  variant: 'gate'\n  warmup_steps: 100\n  latent_init_steps: 200\n  policy_kwargs: 'dict(n_critics=2, net_arch=[16])'\n"
        "  skill_model: logs/skills/maze2d-umaze_opal4.pt\n  latent_init: logs/skills/maze2d-umaze_opal4_iql.zip\n")
    opal, _, _ = _opal_and_opal_iql(tmp_path / "logs" / "skills")
    opal.save(tmp_path / "logs" / "skills" / "maze2d-umaze_opal4.pt")
    (tmp_path / "logs" / "skills" / "opal_iql.zip").rename(tmp_path / "logs" / "skills" / "maze2d-umaze_opal4_iql.zip")
    # Had the harness given SPAARS the task's CVAE (k = 1, H = 1) instead of the entry's OPAL, latent_init would be refused.
    assert bench.main(["--tasks", "maze2d-umaze", "--methods", "spaars_supe", "--seeds", "0", "--steps", "400", "--eval-every", "200",
                       "--eval-episodes", "1", "--out", str(tmp_path / "runs")]) == 0
    csv_path = tmp_path / "runs" / "maze2d-umaze" / "spaars_supe" / "seed0.csv"
    rows = list(csv.DictReader(csv_path.open()))
    assert [int(r["step"]) for r in rows] == [0, 200, 400] and all(float(r["success"]) in (0.0, 1.0) for r in rows)
    assert 0.0 <= float(rows[-1]["gate_fire_rate"]) <= 1.0  # past the lockout, the gate decided (not NaN)
    meta = json.loads(csv_path.with_suffix(".json").read_text())
    assert meta["status"] == "finished" and meta["steps"] == 400 and meta["phase_log"][0][:2] == [100, 2]  # lockout over
    assert set(meta["entry_files_sha256"]) == {"logs/skills/maze2d-umaze_opal4.pt", "logs/skills/maze2d-umaze_opal4_iql.zip"}
    assert meta["latent_init_report"]["steps"] == 200 and meta["latent_init_report"]["loss_after"] < meta["latent_init_report"]["loss_before"]


def test_gate_map_draws_where_the_window_held_gate_fires_and_refuses_what_it_cannot_draw(tmp_path, capsys):
    from benchmarks import gate_map
    from benchmarks.gate_stats import rollout_stats
    from sb3_spaars import SPAARS

    opal, data, _ = _opal_and_opal_iql(tmp_path)
    settings = dict(skill_model=opal, offline_data=data, learning_starts=0, batch_size=32,
                    policy_kwargs={"net_arch": [16], "n_critics": 2}, seed=0)
    gate = SPAARS("MlpPolicy", "maze2d-umaze", variant="gate", warmup_steps=8, **settings)
    gate.learn(40)
    gate.save(tmp_path / "gate.zip")
    out = tmp_path / "maps"
    assert gate_map.main(["maze2d-umaze", str(tmp_path / "gate.zip"), "--steps", "120", "--out", str(out), "--label", "g"]) == 0
    record = json.loads((out / "maze2d-umaze_g.json").read_text())
    assert (out / "maze2d-umaze_g.png").stat().st_size > 10_000 and record["horizon"] == 4
    assert sum(band["states"] for band in record["fire_rate_by_goal_distance"]) == 120 and 0.0 <= record["fire_rate"] <= 1.0
    # m = 0: the gate fires where the ensemble's mean advantage is positive, on some windows and not on others.
    loaded = SPAARS.load(tmp_path / "gate.zip", env=gym.make("maze2d-umaze"), offline_data=False, buffer_size=1, gate_margin=0.0)
    stats = rollout_stats(loaded, gym.make("maze2d-umaze"), 80, seed=0)
    assert 0.0 < stats["fired"].mean() < 1.0 and (stats["advantage"] > 0).any() and (stats["advantage"] <= 0).any()
    assert np.all(stats["fired"].reshape(-1, 4) == stats["fired"].reshape(-1, 4)[:, :1])  # one choice per H = 4 window
    again = rollout_stats(loaded, gym.make("maze2d-umaze"), 80, seed=0)
    np.testing.assert_array_equal(again["obs"], stats["obs"])  # seeded: the same rollout
    assert gate_map.main(["maze2d-umaze", str(tmp_path / "gate.zip"), "--steps", "10", "--out", str(out), "--label", "g"]) == 2
    assert "exists" in capsys.readouterr().err  # never overwritten without --overwrite
    SPAARS("MlpPolicy", "maze2d-umaze", variant="schedule", **settings).save(tmp_path / "schedule.zip")
    assert gate_map.main(["maze2d-umaze", str(tmp_path / "schedule.zip"), "--steps", "10", "--out", str(out)]) == 2
    assert "schedule-variant" in capsys.readouterr().err
    assert gate_map.main(["hopper-medium", str(tmp_path / "gate.zip"), "--out", str(out)]) == 2
    assert "not a maze2d task" in capsys.readouterr().err


def test_gate_cost_evaluates_a_gate_model_as_trained_and_with_its_gate_shut_and_open_from_the_same_starts(tmp_path, capsys):
    import torch as th
    from stable_baselines3.common.evaluation import evaluate_policy

    from benchmarks import gate_cost
    from sb3_spaars import SPAARS

    opal, data, _ = _opal_and_opal_iql(tmp_path)
    settings = dict(skill_model=opal, offline_data=data, learning_starts=0, batch_size=32, gate_margin=0.0,
                    policy_kwargs={"net_arch": [16], "n_critics": 2}, seed=0)  # fmt: skip
    gate = SPAARS("MlpPolicy", "maze2d-umaze", variant="gate", warmup_steps=8, **settings)
    gate.learn(40)
    gate.save(tmp_path / "gate.zip")
    argv = ["maze2d-umaze", str(tmp_path / "gate.zip"), "--episodes", "2", "--out", str(tmp_path), "--label", "g"]
    assert gate_cost.main(argv) == 0
    record = json.loads((tmp_path / "maze2d-umaze_g.json").read_text())
    assert record["gate_margin"] == 0.0 and record["episodes"] == 2 and "commit" in record
    loaded = SPAARS.load(tmp_path / "gate.zip", env=gym.make("maze2d-umaze"), offline_data=False, buffer_size=1)
    sigma_max = loaded.policy.gate_sigma_max
    arms = (("unanimous", float("inf"), "unanimous"), ("as_trained", 0.0, "margin"), ("gate_shut", float("inf"), "margin"),
            ("gate_open", -float("inf"), "margin"))  # fmt: skip
    for name, margin, rule in arms:  # by hand
        env = gym.make("maze2d-umaze")
        env.reset(seed=0)
        loaded.policy.gate_margin, loaded.policy.gate_sigma_max = margin, (sigma_max if name == "as_trained" else float("inf"))
        loaded.policy.gate_rule = rule
        returns, _ = evaluate_policy(loaded, env, n_eval_episodes=2, deterministic=True, return_episode_rewards=True, warn=False)
        assert record[name]["returns"] == [float(r) for r in returns] and record[name]["success"] in (0.0, 0.5, 1.0)
    assert record["gate_rule"] == "margin"
    with th.no_grad():  # held open, every window goes to pi_raw: predict plays it alone (no guard, no blend)
        obs = th.as_tensor(data["observations"][:16], dtype=th.float32)
        action, _ = loaded.predict(obs.numpy(), episode_start=np.ones(16, dtype=bool), deterministic=True)
        np.testing.assert_allclose(action, loaded.policy.to_env_scale(loaded.policy.actor(obs, deterministic=True)).numpy(), atol=1e-5)
    gate_cost.evaluate_arm(loaded, "maze2d-umaze", 1, 0, 5.0, 1.0, gate_rule="unanimous")
    assert (loaded.policy.gate_margin, loaded.policy.gate_sigma_max) == (-float("inf"), float("inf"))  # put back afterwards
    assert loaded.policy.gate_rule == "margin"
    assert gate_cost.main(argv) == 2 and "exists" in capsys.readouterr().err  # never overwritten without --overwrite
    assert "raw_alone" not in record  # unguarded: the open arm already plays pi_raw alone
    guarded = SPAARS("MlpPolicy", "maze2d-umaze", variant="gate", warmup_steps=8, handover_guard=True, **settings)
    guarded.learn(40)
    guarded.save(tmp_path / "guarded.zip")
    assert gate_cost.main(["maze2d-umaze", str(tmp_path / "guarded.zip"), "--episodes", "1", "--out", str(tmp_path), "--label", "h"]) == 0
    record = json.loads((tmp_path / "maze2d-umaze_h.json").read_text())
    assert record["accepted_alpha"] == 0.0 and record["gate_open"]["returns"] == record["gate_shut"]["returns"]  # alpha 0
    env = gym.make("maze2d-umaze")
    env.reset(seed=0)
    raw = gate_cost.RawAlone(guarded)
    returns, _ = evaluate_policy(raw, env, n_eval_episodes=1, deterministic=True, return_episode_rewards=True, warn=False)
    assert record["raw_alone"]["returns"] == [float(r) for r in returns]
    obs = th.as_tensor(data["observations"][:16], dtype=th.float32)
    with th.no_grad():
        expected = guarded.policy.to_env_scale(guarded.policy.actor(obs, deterministic=True)).numpy()
    np.testing.assert_allclose(raw.predict(obs.numpy())[0], expected, atol=1e-6)  # pi_raw's own mode, not the blend
    SPAARS("MlpPolicy", "maze2d-umaze", **settings).save(tmp_path / "schedule.zip")
    assert gate_cost.main(["maze2d-umaze", str(tmp_path / "schedule.zip"), "--out", str(tmp_path)]) == 2
    assert "no gate" in capsys.readouterr().err


def test_report_reads_the_steps_each_method_needs_to_hold_supes_final_success_rate_and_reach_its_score(tmp_path):
    import csv

    from benchmarks import run as bench
    from benchmarks.report import write_report

    success = {"supe": [(0.0, 0.5, 0.8), (0.0, 0.2, 0.6)], "sac": [(0.0, 0.7, 0.9), (0.0, 0.1, 0.3)],  # SUPE's final: 0.7
               "opal_iql": [(0.8, 0.5, 0.9)]}  # a warm start at the target that dips: it holds the target from 100k
    for method, seeds in success.items():
        folder = tmp_path / "runs" / "maze2d-medium" / method
        folder.mkdir(parents=True)
        for seed, rates in enumerate(seeds):
            with (folder / f"seed{seed}.csv").open("w", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=bench.COLUMNS, restval="nan")
                writer.writeheader()
                for step, rate in zip((0, 50_000, 100_000), rates, strict=True):
                    score = (100 if method == "supe" else 50) * rate  # SAC succeeds as often at half SUPE's score
                    writer.writerow({"step": step, "normalized": score, "return": rate, "falls": step // 1000,
                                     "steps_per_s": 50.0, "success": rate})
            draw = {"task_id": "maze2d-medium", "protocol": "generated", "dataset_goal_step_fraction": 0.025,
                    "dataset_normalized_score": None}
            (folder / f"seed{seed}.json").write_text(json.dumps({"status": "finished", "commit": "abc", "dataset_provenance": draw,
                                                               "command": f"python -m benchmarks.run --methods {method} --seeds {seed}"}))
    report = write_report(tmp_path / "runs", tmp_path / "RESULTS.md").read_text()
    assert "| steps to hold SUPE's final success rate (70%) | steps to SUPE's final score (70.0) |" in report
    rows = {line.split(" | ")[0][2:]: line for line in report.splitlines() if line.startswith(("| supe |", "| sac |", "| opal_iql |"))}
    assert "| 100k (1/2 seeds) | 100k (1/2 seeds) |" in rows["supe"]  # seed 0 at 100k; seed 1 ended at 60%
    assert "| 50k (1/2 seeds) | not reached (0/2 seeds) |" in rows["sac"]
    assert "| 100k (1/1 seeds) | not reached (0/1 seeds) |" in rows["opal_iql"]  # reached at 0k, lost at 50k
    assert "| rlpd | not run | not run | not run | not run | - | - | - | - | - | - | - | - | 0 |" in report
    assert "| spaars_supe | not run |" in report and "| spaars_paper |" not in report  # the navigation rows, not locomotion's
    assert "| iql |" not in report  # the table's IQL is OPAL-IQL fine-tuned
    line = next(x for x in report.splitlines() if x.startswith("Against SUPE"))
    assert line == ("Against SUPE at 100k (means over seeds, SUPE 70.0, n=2): loses to SUPE: **sac** (-40.0, n=2), "
                    "**opal_iql** (-25.0, n=1); at or above SUPE: none. No row is separated from SUPE by the 95% Welch "
                    "interval of the difference: every row's interval contains 0 or has one seed.")


def test_the_soft_target_charges_pi_z_once_per_h_step_decision_when_asked(tmp_path):
    import torch as th

    from sb3_spaars import SPAARS
    from sb3_spaars.spaars.equations import latent_charge_share

    opal, data, _ = _opal_and_opal_iql(tmp_path)
    obs = th.as_tensor(data["observations"][:256], dtype=th.float32)
    charges = {}
    for per_decision in (False, True):
        model = SPAARS("MlpPolicy", "maze2d-umaze", skill_model=opal, offline_data=data, policy_kwargs={"net_arch": [16]},
                       seed=0, latent_charge_per_decision=per_decision)
        th.manual_seed(1)  # the same a' at every s' for both models (same seed, same weights)
        with th.no_grad():
            charges[per_decision] = model.next_behaviour(obs, model.policy.role)[1]
    assert model.policy.role.target_charges == "latent" and charges[False].abs().min() > 0
    th.testing.assert_close(charges[True], charges[False] / 4)  # one charge spread over the skill's H = 4 steps
    model.save(tmp_path / "per_decision.zip")
    loaded = SPAARS.load(tmp_path / "per_decision.zip", env=gym.make("maze2d-umaze"), offline_data=False, buffer_size=1)
    assert loaded.latent_charge_per_decision
    assert latent_charge_share(1, True) == latent_charge_share(4, False) == 1.0  # a CVAE (H = 1) decides every step


def test_the_locomotion_lockout_holds_an_inherited_pi_z_on_skills_then_lets_it_train(tmp_path):
    import torch as th

    from sb3_spaars import SPAARS

    opal, data, _ = _opal_and_opal_iql(tmp_path)
    safe = dict(latent_divergence="prior_kl", latent_kl_ramp="returns", latent_kl_tolerance=2.0, latent_kl_evidence="mode",
                latent_kl_rollback=True, latent_target_kl=5.0)  # an untrained OPAL has no report to read the posterior's KL from
    model = SPAARS("MlpPolicy", "maze2d-umaze", skill_model=opal, variant="gate", offline_data=data, offline_ratio=0.5,
                   offline_reward="optimistic", latent_init=str(tmp_path / "opal_iql.zip"), latent_init_steps=200,
                   warmup_steps=400, learning_starts=20, batch_size=32, policy_kwargs={"net_arch": [16], "n_critics": 2},
                   seed=0, **safe)
    obs = th.as_tensor(data["observations"][:64], dtype=th.float32)

    def mode() -> th.Tensor:
        with th.no_grad():
            return model.policy.latent_action(obs, deterministic=True)[2].clone()

    inherited = mode()
    model.learn(390)  # inside the lockout, shorter than one window of 10 probes: pi_z takes no step
    assert int(model.policy.phase) == 1 and model.kl_trust_region.reference is None
    th.testing.assert_close(mode(), inherited)
    model.learn(210, reset_num_timesteps=False)  # gate_latent "train": pi_z's SAC step starts with the gate
    assert int(model.policy.phase) == 2 and not th.allclose(mode(), inherited)


def test_the_guarded_gate_over_skills_holds_pi_z_and_plays_it_where_it_fires_until_a_window_accepts_the_blend(tmp_path):
    """spaars_supe+guarded_gate's settings (the locomotion gate entry's): pi_z frozen after the lockout, and where the
    window-held gate fires it executes the blend at the hand-over guard's alpha, 0 until a window of probes accepts."""
    import torch as th

    from sb3_spaars import SPAARS

    opal, data, _ = _opal_and_opal_iql(tmp_path)
    guarded = dict(latent_divergence="prior_kl", latent_kl_ramp="returns", latent_kl_tolerance=2.0, latent_kl_evidence="mode",
                   latent_kl_rollback=True, latent_target_kl=5.0, handover_guard=True, gate_latent="frozen")
    model = SPAARS("MlpPolicy", "maze2d-umaze", skill_model=opal, variant="gate", offline_data=data, offline_ratio=0.5,
                   latent_init=str(tmp_path / "opal_iql.zip"), latent_init_steps=200, warmup_steps=100, learning_starts=20,
                   batch_size=32, gate_margin=0.0, gate_sigma_max=1e9, policy_kwargs={"net_arch": [16], "n_critics": 2},
                   seed=0, **guarded)  # fmt: skip
    obs = th.as_tensor(data["observations"][:64], dtype=th.float32)

    def mode() -> th.Tensor:
        with th.no_grad():
            return model.policy.latent_action(obs, deterministic=True)[2].clone()

    model.learn(120)
    assert int(model.policy.phase) == 2
    after_lockout = mode()
    model.learn(300, reset_num_timesteps=False)  # inside the guard's reference window (10 probes of 300 steps)
    th.testing.assert_close(mode(), after_lockout)  # gate_latent='frozen': pi_z takes no step after the lockout
    assert model.gate_tally[0] > 0 and float(model.policy.accepted_alpha) == 0.0  # the gate fired; nothing accepted yet
    with th.no_grad():
        a_z = model.policy.latent_action(obs, True)[2]
    starts = np.ones(64, dtype=bool)
    for step in range(4):  # one window: fired or not, each state plays Dec(z, s) of the window's z at alpha 0
        action, _ = model.predict(obs.numpy(), episode_start=starts if step == 0 else ~starts, deterministic=True)
        with th.no_grad():
            held = model.policy.decode(model.policy._held["predict"]["z"], obs)
        np.testing.assert_allclose(action, model.policy.to_env_scale(held).numpy(), atol=1e-5)
        if step == 0:
            assert model.policy._held["predict"]["raw"].any()  # some windows fired: they too play Dec(z, s)
            np.testing.assert_allclose(action, model.policy.to_env_scale(a_z).numpy(), atol=1e-5)
    with pytest.raises(ValueError, match="and not handover_guard"):
        SPAARS("MlpPolicy", "maze2d-umaze", skill_model=opal, variant="gate", offline_data=data,
               **{**guarded, "gate_latent": "guarded"})  # fmt: skip


def test_latent_charge_training_only_charges_no_density_for_a_pi_z_that_holds_still(tmp_path):
    """latent_charge_training_only: the soft target charges pi_z's density only while pi_z trains; in the trust
    region's reference window and after the lockout with gate_latent='frozen' it charges pi_raw's alone, where the gate
    gave the window to pi_raw."""
    import torch as th

    from sb3_spaars import SPAARS

    opal, data, _ = _opal_and_opal_iql(tmp_path)
    guarded = dict(latent_divergence="prior_kl", latent_kl_ramp="returns", latent_kl_tolerance=2.0, latent_kl_evidence="mode",
                   latent_kl_rollback=True, latent_target_kl=5.0, handover_guard=True, gate_latent="frozen")
    obs = th.as_tensor(data["observations"][:256], dtype=th.float32)
    charges = {}
    for only in (False, True):
        model = SPAARS("MlpPolicy", "maze2d-umaze", skill_model=opal, variant="gate", offline_data=data, warmup_steps=50,
                       learning_starts=20, batch_size=32, gate_margin=0.0, gate_sigma_max=1e9, seed=0,
                       latent_charge_training_only=only, policy_kwargs={"net_arch": [16], "n_critics": 2}, **guarded)  # fmt: skip
        for phase, steps in ((1, 30), (2, 40)):  # inside the reference window, then past the lockout
            model.learn(steps, reset_num_timesteps=False)
            assert int(model.policy.phase) == phase and model.latent_holds_still
            with th.no_grad():
                nxt, charge = model.next_behaviour(obs, model.policy.role)
                ent_z, ent_raw = model.log_latent_ent_coef.exp(), model.log_ent_coef.exp()
            latent = ent_z * nxt.log_prob_z
            raw = ent_raw * nxt.log_prob_raw if nxt.log_prob_raw is not None else th.zeros_like(latent)
            fired = nxt.uses_raw
            th.testing.assert_close(charge, th.where(fired, raw, th.zeros_like(latent) if only else latent))
            charges[only, phase] = (charge, fired, latent)
    for phase in (1, 2):
        charge, fired, latent = charges[False, phase]
        assert latent[~fired].abs().min() > 0  # what the paper's target charges and the setting leaves out
    assert charges[True, 2][1].any() and (charges[True, 2][0][charges[True, 2][1]] != 0).all()  # pi_raw's windows: charged
    saved = tmp_path / "uncharged.zip"
    model.save(saved)
    assert SPAARS.load(saved, offline_data=data).latent_charge_training_only


def test_greedy_gate_target_bootstraps_from_the_better_actor_while_acting_keeps_the_margin(tmp_path):
    """gate_target='greedy': the soft target's a' is pi_raw's action wherever the target ensemble's mean rates it above
    pi_z's, whatever the margin; the gate that acts still decides with the margin, and the setting survives save/load."""
    import torch as th

    from sb3_spaars import SPAARS
    from sb3_spaars.spaars.spaars import check_settings

    opal, data, _ = _opal_and_opal_iql(tmp_path)
    obs = th.as_tensor(data["observations"][:256], dtype=th.float32)
    picks = {}
    for target in ("gate", "greedy"):
        model = SPAARS("MlpPolicy", "maze2d-umaze", skill_model=opal, variant="gate", offline_data=data, warmup_steps=20,
                       learning_starts=10, batch_size=32, gate_margin=1e6, gate_target=target, seed=0,
                       policy_kwargs={"net_arch": [16], "n_critics": 2})  # fmt: skip
        model.learn(40)
        role = model.policy.role
        assert role.acts == "gate"
        with th.no_grad():
            th.manual_seed(1)
            nxt, _ = model.next_behaviour(obs, role)
            th.manual_seed(1)
            acting = model.policy.behaviour_action(obs, critic=model.critic_target, with_latent=False, role=role)
            q_raw, q_z = model.critic_target(obs, nxt.a_raw).mean(0), model.critic_target(obs, nxt.a_z).mean(0)
        assert not acting.uses_raw.any()  # acting keeps its margin: nothing clears 1e6
        picks[target] = (nxt.uses_raw, q_raw > q_z)
    assert not picks["gate"][0].any()  # the paper's target: the gate's own pick, pi_z everywhere
    fired, better = picks["greedy"]
    assert 0 < int(better.sum()) < len(better) and th.equal(fired, better)
    model.save(tmp_path / "greedy.zip")
    assert SPAARS.load(tmp_path / "greedy.zip", offline_data=data).gate_target == "greedy"
    with pytest.raises(ValueError, match="variant='gate'"):
        check_settings(variant="schedule", gate_target="greedy")
    with pytest.raises(ValueError, match="gate_target"):
        check_settings(variant="gate", gate_target="max")


def _gate_past_its_lockout(tmp_path, n_critics: int, **settings):
    """A tiny SPAARS-SUPE gate model 40 steps past its 20-step lockout, with a margin (1e6) no advantage clears; its
    offline data and 256 of the data's observations."""
    import torch as th

    from sb3_spaars import SPAARS

    opal, data, _ = _opal_and_opal_iql(tmp_path)
    model = SPAARS("MlpPolicy", "maze2d-umaze", skill_model=opal, variant="gate", offline_data=data, warmup_steps=20,
                   learning_starts=10, batch_size=32, gate_margin=1e6, seed=0,
                   policy_kwargs={"net_arch": [16], "n_critics": n_critics}, **settings)  # fmt: skip
    model.learn(60)
    return model, data, th.as_tensor(data["observations"][:256], dtype=th.float32)


def test_thompson_gate_explores_by_one_member_in_training_while_predict_keeps_the_margin(tmp_path):
    """gate_exploration='thompson': training's windows go to pi_raw exactly where a randomly drawn ensemble member
    rates its action above pi_z's, on some windows and not all; predict's gate keeps the margin (nothing clears 1e6);
    the setting survives save/load and is refused outside the gate variant."""
    import torch as th

    from sb3_spaars import SPAARS
    from sb3_spaars.spaars.equations import thompson_gate_fires
    from sb3_spaars.spaars.spaars import check_settings

    model, data, obs = _gate_past_its_lockout(tmp_path, n_critics=5, gate_exploration="thompson")
    policy, role = model.policy, model.policy.role
    assert role.acts == "gate" and policy.thompson_gate
    with th.no_grad():
        th.manual_seed(3)  # by the modes, the member drawn per state is the only random draw
        explored = policy.behaviour_action(obs, True, role=role, thompson=True)
        q_raw, q_z = policy.critic(obs, explored.a_raw), policy.critic(obs, explored.a_z)
        th.manual_seed(3)
        expected = thompson_gate_fires(q_raw, q_z)
        assert th.equal(explored.uses_raw, expected) and 0 < int(expected.sum()) < len(expected)
        votes = (q_raw > q_z).float().mean(0)  # where every member agrees, every draw decides alike
        assert expected[votes == 1].all() and not expected[votes == 0].any()
        assert policy.act(obs, caller="rollout").uses_raw.any()  # training's windows: Thompson's picks
        assert not policy.act(obs, caller="predict").uses_raw.any()  # predict keeps its margin: nothing clears 1e6
    model.save(tmp_path / "thompson.zip")
    loaded = SPAARS.load(tmp_path / "thompson.zip", offline_data=data)
    assert loaded.gate_exploration == "thompson" and loaded.policy.thompson_gate
    off = SPAARS.load(tmp_path / "thompson.zip", offline_data=data, gate_exploration="gate")
    assert not off.policy.thompson_gate
    with pytest.raises(ValueError, match="variant='gate'"):
        check_settings(variant="schedule", gate_exploration="thompson")
    with pytest.raises(ValueError, match="gate_exploration"):
        check_settings(variant="gate", gate_exploration="ucb")


def test_unanimous_gate_rule_hands_pi_raw_the_windows_every_member_rates_it_better_on(tmp_path):
    """gate_rule='unanimous': predict's window goes to pi_raw exactly where every ensemble member rates its action
    above pi_z's, whatever the margin; the setting is saved, can be given at load, and is refused outside the gate
    variant."""
    import torch as th

    from sb3_spaars import SPAARS
    from sb3_spaars.spaars.spaars import check_settings

    model, data, obs = _gate_past_its_lockout(tmp_path, n_critics=2, gate_rule="unanimous")
    policy = model.policy
    assert policy.role.acts == "gate" and policy.gate_rule == "unanimous"
    with th.no_grad():
        out = policy.behaviour_action(obs, True, role=policy.role)
        q_raw, q_z = policy.critic(obs, out.a_raw), policy.critic(obs, out.a_z)
        unanimous = (q_raw > q_z).all(0)
        assert th.equal(out.uses_raw, unanimous) and 0 < int(unanimous.sum()) < len(unanimous)  # no margin clears 1e6
        action, _ = model.predict(obs.numpy(), episode_start=np.ones(len(obs), dtype=bool), deterministic=True)
        expected = th.where(unanimous.unsqueeze(-1), out.a_raw, out.a_z)  # a fresh window: this step's pick
        np.testing.assert_allclose(action, policy.to_env_scale(expected).numpy(), atol=1e-5)
    model.save(tmp_path / "unanimous.zip")
    assert SPAARS.load(tmp_path / "unanimous.zip", offline_data=data).policy.gate_rule == "unanimous"
    margin = SPAARS.load(tmp_path / "unanimous.zip", offline_data=data, gate_rule="margin")
    assert margin.policy.gate_rule == "margin"
    with th.no_grad():
        assert not margin.policy.behaviour_action(obs, True, role=margin.policy.role).uses_raw.any()  # 1e6 again
    with pytest.raises(ValueError, match="variant='gate'"):
        check_settings(variant="schedule", gate_rule="unanimous")
    with pytest.raises(ValueError, match="gate_rule"):
        check_settings(variant="gate", gate_rule="majority")


def test_a_guard_over_predict_alone_deploys_the_unanimous_gate_only_once_probes_pass_and_never_rolls_back_pi_raw(tmp_path):
    """handover_guard_scope='predict': after the lockout training's gate plays pi_raw's own action where it fires (alpha
    1) and pi_raw trains through the reference window; probes play the gate's rule, not Thompson's draw; predict plays
    pi_z alone until a window passes, then the candidate that passed; a failure leaves both the accepted copy and the
    training pi_raw as they are. Saved; refused on the schedule variant, without the guard, and as a change at load."""
    import torch as th

    from sb3_spaars import SPAARS
    from sb3_spaars.spaars.curriculum import WindowVerdict
    from sb3_spaars.spaars.equations import thompson_gate_fires
    from sb3_spaars.spaars.spaars import check_settings

    settings = dict(gate_exploration="thompson", gate_rule="unanimous", handover_guard=True)
    model, data, obs = _gate_past_its_lockout(tmp_path, n_critics=2, handover_guard_scope="predict", **settings)
    policy = model.policy

    def weights(actor) -> th.Tensor:
        return th.cat([p.detach().flatten() for p in actor.parameters()])

    assert policy.role.acts == "gate" and float(policy.alpha) == 1.0 and float(policy.accepted_alpha) == 0.0
    assert float(policy.candidate("alpha")) == 0.0  # the reference window's candidate: pi_z alone
    assert not model.raw_holds_still and not th.equal(weights(policy.actor), weights(policy.candidate("raw")))
    with th.no_grad():
        probes = th.arange(len(obs)) % 2 == 0
        th.manual_seed(5)
        out = policy.behaviour_action(obs, probes, role=policy.role, thompson=True)
        q_raw, q_z = policy.critic(obs, out.a_raw), policy.critic(obs, out.a_z)
        assert th.equal(out.uses_raw[probes], (q_raw > q_z).all(0)[probes])  # the probes: the unanimous rule
        th.manual_seed(5)  # the same draws with no probe: the sampled rows' picks are Thompson's
        explored = policy.behaviour_action(obs, th.zeros_like(probes), role=policy.role, thompson=True)
        assert th.equal(out.uses_raw[~probes], explored.uses_raw[~probes])
        q_raw, q_z = policy.critic(obs, explored.a_raw), policy.critic(obs, explored.a_z)
        th.manual_seed(5)
        policy.behaviour_action(obs, th.zeros_like(probes), role=policy.role)  # the draws before the gate's
        assert th.equal(explored.uses_raw, thompson_gate_fires(q_raw, q_z))
        fired = out.uses_raw & ~probes  # training's sampled rows: where they fire, pi_raw's own action
        assert fired.any()
        th.testing.assert_close(out.action[fired], out.a_raw[fired])

        def predicted() -> np.ndarray:
            return model.predict(obs.numpy(), episode_start=np.ones(len(obs), dtype=bool), deterministic=True)[0]

        z_mode = policy.to_env_scale(policy.latent_action(obs, True)[2]).numpy()
        np.testing.assert_allclose(predicted(), z_mode, atol=1e-5)  # nothing accepted: pi_z alone
        model.handover_windows.reference = 10.0  # as add_return sets it before the reference's verdict
        model.handover_decided(WindowVerdict(True, 10.0, 0.0, reference=True))
        assert float(policy.candidate("alpha")) == 1.0  # the next candidate: the gate as training plays it
        candidate = weights(policy.candidate("raw"))
        model.handover_decided(WindowVerdict(True, 12.0, 1.0, reference=False))
        assert float(policy.accepted_alpha) == 1.0 and th.equal(weights(policy.accepted_actor), candidate)
        a_raw = policy.raw_action(obs, True, accepted=True)[0]
        unanimous = (policy.critic(obs, a_raw) > policy.critic(obs, policy.latent_action(obs, True)[2])).all(0)
        expected = th.where(unanimous.unsqueeze(-1), a_raw, policy.latent_action(obs, True)[2])
        np.testing.assert_allclose(predicted(), policy.to_env_scale(expected).numpy(), atol=1e-5)
        next(policy.actor.parameters()).add_(0.5)  # pi_raw trains on
        training = weights(policy.actor)
        model.handover_decided(WindowVerdict(False, 2.0, 1.0, reference=False))
        assert th.equal(weights(policy.accepted_actor), candidate) and th.equal(weights(policy.actor), training)
    model.save(tmp_path / "guarded.zip")
    loaded = SPAARS.load(tmp_path / "guarded.zip", offline_data=data)
    assert loaded.handover_guard_scope == "predict" and float(loaded.policy.alpha) == 1.0
    with pytest.raises(ValueError, match="handover_guard_scope"):
        SPAARS.load(tmp_path / "guarded.zip", offline_data=data, handover_guard_scope="training")
    with pytest.raises(ValueError, match="variant='gate'"):
        check_settings(variant="schedule", handover_guard=True, handover_guard_scope="predict")
    with pytest.raises(ValueError, match="set handover_guard=True"):
        check_settings(variant="gate", handover_guard=False, handover_guard_scope="predict")
    # A model trained without the guard may start it at load, over predict alone.
    unguarded = SPAARS("MlpPolicy", "maze2d-umaze", skill_model=policy.skill_model, variant="gate", offline_data=data,
                       warmup_steps=20, learning_starts=10, batch_size=32, gate_exploration="thompson", seed=0,
                       policy_kwargs={"net_arch": [16], "n_critics": 2})  # fmt: skip
    unguarded.learn(40)
    unguarded.save(tmp_path / "unguarded.zip")
    started = SPAARS.load(tmp_path / "unguarded.zip", offline_data=data, handover_guard=True, handover_guard_scope="predict")
    assert started.handover_guard_scope == "predict" and float(started.policy.alpha) == 1.0
    assert float(started.policy.accepted_alpha) == 0.0 and not started.raw_holds_still


def test_start_kl_holds_pi_z_to_the_policy_it_inherited(tmp_path):
    import torch as th

    from sb3_spaars import SPAARS

    opal, data, _ = _opal_and_opal_iql(tmp_path)
    kwargs = dict(skill_model=opal, variant="gate", offline_data=data, policy_kwargs={"net_arch": [16]}, seed=0,
                  latent_divergence="start_kl", latent_target_kl=5.0)
    cold = SPAARS("MlpPolicy", "maze2d-umaze", **kwargs)
    warm = SPAARS("MlpPolicy", "maze2d-umaze", latent_init=str(tmp_path / "opal_iql.zip"), latent_init_steps=400, **kwargs)
    obs = th.as_tensor(data["observations"][:256], dtype=th.float32)
    actor = warm.policy.latent_actor
    with th.no_grad():
        start_mode = actor.mean_log_std(actor.start_trunk, obs)[0]
        cold_start = cold.policy.latent_actor.mean_log_std(cold.policy.latent_actor.start_trunk, obs)[0]
        assert warm.policy.latent_actor.sample(obs)[1].abs().max() == 0.0  # pi_z^0 is the inherited pi_z, not the cold one
    th.testing.assert_close(start_mode, actor.mean_log_std(actor.trunk, obs)[0])
    assert (start_mode - cold_start).abs().max() > 0.1


def test_goal_values_reads_the_critic_at_the_goal_and_braking_stops_the_mass_there(tmp_path, capsys):
    import torch as th

    from benchmarks import goal_values
    from sb3_spaars import SPAARS

    env = gym.make("maze2d-umaze")
    task = env.unwrapped
    obs, _ = env.reset(seed=0, options={"goal_cell": np.asarray(task.goal_cell), "reset_cell": np.asarray(task.goal_cell)})
    for _ in range(5):  # push it, then brake onto the goal: it stops there and stays
        obs, *_ = env.step(np.array([1.0, 1.0]))
    assert np.linalg.norm(obs[2:4]) > 1.0
    for _ in range(60):
        obs, reward, *_ = env.step(goal_values.brake_onto(task.goal_xy, obs[None])[0])
    assert reward == 1.0 and np.linalg.norm(obs[2:4]) < 0.05

    opal, data, _ = _opal_and_opal_iql(tmp_path)
    model = SPAARS("MlpPolicy", "maze2d-umaze", skill_model=opal, variant="gate", offline_data=data, gate_margin=0.5,
                   policy_kwargs={"net_arch": [16], "n_critics": 2}, seed=0)  # fmt: skip
    model.save(tmp_path / "gate.zip")
    states = np.asarray(data["observations"][:64], dtype=np.float64)
    reading = goal_values.critic_at_goal(model, task.goal_xy, states, 32, 0, np.asarray(data["actions"][:64]))
    policy, obs_t = model.policy, th.as_tensor(states, dtype=th.float32)
    with th.no_grad():
        q_raw = policy.critic(obs_t, policy.raw_action(obs_t, deterministic=True)[0]).mean(0)
        brake = policy.to_unit_scale(th.as_tensor(goal_values.brake_onto(task.goal_xy, states), dtype=th.float32))
        q_brake = policy.critic(obs_t, brake).mean(0)
    assert reading["q"]["raw"] == pytest.approx(float(q_raw.mean()), abs=2e-3)
    assert reading["share_raw_above_brake"] == pytest.approx(float((q_raw > q_brake).float().mean()), abs=1e-4)
    assert reading["q"]["worst_random"] <= reading["q"]["best_random"] and set(reading["q"]) >= {"zero", "pi_z", "data"}
    assert 0.0 <= reading["share_brake_clears_margin"] <= reading["share_any_action_clears_margin"] <= 1.0

    argv = ["maze2d-umaze", str(tmp_path / "gate.zip"), "--states", "200", "--candidates", "16", "--out", str(tmp_path),
            "--label", "g"]  # fmt: skip
    assert goal_values.main(argv) == 0
    record = json.loads((tmp_path / "maze2d-umaze_g.json").read_text())
    assert record["value_of_staying"] == pytest.approx(1.0 / (1.0 - model.gamma), abs=0.01) and "commit" in record
    assert record["still_at_goal"]["states"] == 200 and record["still_at_goal"]["mean_speed"] < 0.3
    assert 0 < record["dataset_rows_in_goal"]["states"] <= 200 and record["dataset_in_goal"]["rows"] >= record["dataset_rows_in_goal"]["states"]
    assert goal_values.main(argv) == 2 and "exists" in capsys.readouterr().err  # never overwritten without --overwrite
    assert goal_values.main(["hopper-medium", str(tmp_path / "gate.zip"), "--out", str(tmp_path)]) == 2
    assert "not a maze2d task" in capsys.readouterr().err


def test_latent_drift_reads_how_far_pi_z_moved_from_the_policy_it_inherited(tmp_path, capsys):
    import torch as th

    from benchmarks import latent_drift
    from sb3_spaars import SPAARS

    opal, data, _ = _opal_and_opal_iql(tmp_path)
    kwargs = dict(skill_model=opal, variant="gate", offline_data=data, policy_kwargs={"net_arch": [16]}, seed=0)
    warm = SPAARS("MlpPolicy", "maze2d-umaze", latent_init=str(tmp_path / "opal_iql.zip"), latent_init_steps=400, **kwargs)
    warm.save(tmp_path / "warm.zip")
    argv = ["maze2d-umaze", str(tmp_path / "warm.zip"), "--states", "1500", "--out", str(tmp_path), "--label", "w"]
    assert latent_drift.main(argv) == 0
    record = json.loads((tmp_path / "maze2d-umaze_w.json").read_text())
    # The distance is about the warm start's own final loss, well under the teacher's from the prior.
    assert record["mode_to_teacher"] == pytest.approx(warm.latent_init_report["loss_after"], rel=0.3)
    assert record["mode_to_teacher"] < 0.25 * record["teacher_to_prior_mean"] and "commit" in record
    ends = np.asarray(data["terminals"]) | np.asarray(data["timeouts"])
    rows = latent_drift.window_starts(data.episode_ends, opal.horizon, 1500, 0)  # the record's states: whole H-step windows
    assert not any(ends[rows + k].any() for k in range(opal.horizon - 1))
    obs = th.as_tensor(data["observations"][rows], dtype=th.float32)
    teacher = load_latent_teacher(str(tmp_path / "opal_iql.zip"), warm.policy.skill_model, warm.observation_space)
    with th.no_grad():
        policy = warm.policy
        z_teacher = th.as_tensor(teacher.predict(obs.numpy(), deterministic=True)[0], dtype=th.float32)
        z_prior = policy.skill_model.prior(obs)[0]
        q_prior, q_teacher = policy.critic(obs, policy.decode(z_prior, obs)), policy.critic(obs, policy.decode(z_teacher, obs))
        gap = (policy.decode(z_prior, obs) - policy.decode(z_teacher, obs)).norm(dim=-1).mean()
    assert record["q_at_prior_mean"] == pytest.approx(float(q_prior.mean()), abs=2e-3)
    assert record["q_std_at_prior_mean"] == pytest.approx(float(q_prior.std(0).mean()), abs=2e-3)
    # Per state, over the ensemble's mean: not per member over the states.
    share = float((q_prior.mean(0) > q_teacher.mean(0)).float().mean())
    assert record["share_prior_mean_above_teacher"] == pytest.approx(share, abs=1e-3)
    assert len(record["action_gap_by_step"]) == opal.horizon
    assert record["prior_mean_action_gap_by_step"][0] == pytest.approx(float(gap), abs=2e-3)
    # Whether each critic's value of the goal has reached the states: Q at the teacher's mode by path distance to it.
    distance = latent_drift.goal_distances("maze2d-umaze", obs.numpy())
    assert distance.min() == 0 and distance.max() >= 4  # the umaze's far arm is 4 moves from its goal cell
    by_goal = record["by_goal_distance"]
    assert set(by_goal) == {"bands_cells", "shared_q_at_teacher_mode", "teacher_q_at_teacher_mode"}
    near = distance < 1
    assert by_goal["shared_q_at_teacher_mode"]["mean_by_band"][0] == pytest.approx(float(q_teacher.mean(0)[near].mean()), abs=2e-3)
    q_iql = teacher.policy.critic(obs, z_teacher).mean(0).detach()
    assert by_goal["teacher_q_at_teacher_mode"]["mean_by_band"][0] == pytest.approx(float(q_iql[near].mean()), abs=2e-3)
    ranks = latent_drift.average_ranks(np.array([3.0, 1.0, 3.0, 2.0]))
    np.testing.assert_array_equal(ranks, [2.5, 0.0, 2.5, 1.0])  # ties share their mean rank
    reading = latent_drift.value_by_goal_distance(np.array([0.0, 1.0, 2.0, 5.0]), {"q": th.tensor([4.0, 3.0, 2.0, 1.0])})
    assert reading["q"] == {"spearman_vs_minus_distance": 1.0, "mean_by_band": [4.0, 2.5, 1.0, None, None]}
    assert latent_drift.main([*argv[:3], "100000", *argv[4:], "--overwrite"]) == 2  # more windows than the data hold
    assert "whole" in capsys.readouterr().err
    assert latent_drift.main(argv) == 2 and "exists" in capsys.readouterr().err  # never overwritten without --overwrite
    SPAARS("MlpPolicy", "maze2d-umaze", **kwargs).save(tmp_path / "cold.zip")
    assert latent_drift.main(["maze2d-umaze", str(tmp_path / "cold.zip"), "--out", str(tmp_path)]) == 2
    assert "--teacher" in capsys.readouterr().err
    # latent_critic="window": the same readings from the critic pi_z's loss reads, Q_H(s, z), beside the shared one's.
    assert "window_q_at_mode" not in record
    windowed = SPAARS("MlpPolicy", "maze2d-umaze", latent_init=str(tmp_path / "opal_iql.zip"), latent_init_steps=50,
                      latent_critic="window", **kwargs)  # fmt: skip
    windowed.save(tmp_path / "windowed.zip")
    assert latent_drift.main(["maze2d-umaze", str(tmp_path / "windowed.zip"), *argv[2:4], "--out", str(tmp_path), "--label", "wc"]) == 0
    by_window = json.loads((tmp_path / "maze2d-umaze_wc.json").read_text())
    with th.no_grad():
        q_h_prior = windowed.policy.window_critic(obs, z_prior)
    assert by_window["window_q_at_prior_mean"] == pytest.approx(float(q_h_prior.mean()), abs=2e-3)
    assert by_window["window_q_std_at_prior_mean"] == pytest.approx(float(q_h_prior.std(0).mean()), abs=2e-3)


def test_the_window_critic_inherits_the_critic_opal_iqls_policy_was_extracted_from(tmp_path):
    import torch as th

    from sb3_spaars import SPAARS

    opal, data, teacher = _opal_and_opal_iql(tmp_path)
    source = str(tmp_path / "opal_iql.zip")
    kwargs = dict(skill_model=opal, variant="gate", offline_data=data, seed=0, latent_init=source, latent_init_steps=10,
                  latent_critic="window", policy_kwargs={"net_arch": [16], "n_critics": 3})  # fmt: skip
    warm = SPAARS("MlpPolicy", "maze2d-umaze", latent_init_critic=True, **kwargs)
    fresh = SPAARS("MlpPolicy", "maze2d-umaze", **kwargs)
    obs = th.as_tensor(data["observations"][:200], dtype=th.float32)
    z = th.rand(200, opal.latent_dim) * 2 - 1
    with th.no_grad():
        q_teacher = teacher.policy.critic(obs, z)  # (2, B): OPAL-IQL's two members
        for critic in (warm.policy.window_critic, warm.policy.window_critic_target):
            th.testing.assert_close(critic(obs, z), q_teacher[[0, 1, 0]])  # member k from teacher member k mod 2
        assert not th.allclose(fresh.policy.window_critic(obs, z)[:2], q_teacher, atol=1e-3)
    assert warm.latent_init_report["window_critic"] == {"members_from": [0, 1, 0], "teacher_members": 2}
    assert "window_critic" not in fresh.latent_init_report
    warm.save(tmp_path / "warm.zip")
    loaded = SPAARS.load(tmp_path / "warm.zip", offline_data=data, latent_init_critic=True)  # inherited once, not redone
    with th.no_grad():
        th.testing.assert_close(loaded.policy.window_critic(obs, z), warm.policy.window_critic(obs, z))
    with pytest.raises(ValueError, match="net_arch"):  # the teacher's layers are 16 wide
        SPAARS("MlpPolicy", "maze2d-umaze", latent_init_critic=True, **{**kwargs, "policy_kwargs": {"net_arch": [8]}})
    with pytest.raises(ValueError, match="latent_critic='window'"):
        SPAARS("MlpPolicy", "maze2d-umaze", latent_init_critic=True, **{**kwargs, "latent_critic": "shared"})


def test_auto_inherit_starts_pi_zs_temperature_at_the_inherited_iqls_awr_temperature(tmp_path):
    from sb3_spaars import SPAARS

    opal, data, teacher = _opal_and_opal_iql(tmp_path)
    kwargs = dict(skill_model=opal, variant="gate", offline_data=data, policy_kwargs={"net_arch": [16]}, seed=0,
                  latent_divergence="prior_kl", latent_target_kl=3.0, latent_ent_coef="auto_inherit")
    model = SPAARS("MlpPolicy", "maze2d-umaze", latent_init=str(tmp_path / "opal_iql.zip"), latent_init_steps=10, **kwargs)
    assert teacher.beta == 3.0  # IQL's default: AWR fits pi_beta exp(3 A)
    assert float(model.log_latent_ent_coef.exp()) == pytest.approx(1 / 3) and model.latent_ent_coef_optimizer is not None
    assert model.latent_init_report["temperature"] == pytest.approx(1 / 3)
    model.save(tmp_path / "inherit.zip")
    loaded = SPAARS.load(tmp_path / "inherit.zip", env=gym.make("maze2d-umaze"), offline_data=data)
    assert float(loaded.log_latent_ent_coef.exp()) == pytest.approx(1 / 3)  # the saved temperature, not the 1.0 placeholder
    with pytest.raises(ValueError, match="give latent_init"):
        SPAARS("MlpPolicy", "maze2d-umaze", **kwargs)
    with pytest.raises(ValueError, match="latent_divergence='prior_kl'"):
        SPAARS("MlpPolicy", "maze2d-umaze", **{**kwargs, "latent_divergence": "entropy"}, latent_init=str(tmp_path / "opal_iql.zip"))
    held = SPAARS("MlpPolicy", "maze2d-umaze", latent_init=str(tmp_path / "opal_iql.zip"), latent_init_steps=10,
                  **{**kwargs, "latent_ent_coef": "inherit"}, learning_starts=0)  # "inherit": held at 1 / beta
    assert held.latent_ent_coef_optimizer is None and float(held.log_latent_ent_coef.exp()) == pytest.approx(1 / 3)
    held.learn(60)
    held.save(tmp_path / "held.zip")
    assert float(SPAARS.load(tmp_path / "held.zip", offline_data=data).log_latent_ent_coef.exp()) == pytest.approx(1 / 3)
    with pytest.raises(ValueError, match="give latent_init"):
        SPAARS("MlpPolicy", "maze2d-umaze", **{**kwargs, "latent_ent_coef": "inherit"})


def test_opal_iql_fine_tunes_on_the_latent_env_through_the_harness(tmp_path, harness_workspace):
    """OPAL-IQL fine-tuned (zoo algo and harness row `opal_iql`): given the task's raw dataset on a LatentActionWrapper
    env it fills its buffer with the very windows opal_iql trains on, refuses a gamma that is not the wrapper's ** H
    and an env without the wrapper, and runs through the harness in env steps with its offline score at step 0."""
    import csv
    import json

    import torch as th
    from stable_baselines3.common.env_util import make_vec_env

    from benchmarks import run as bench
    from sb3_spaars.skills import OPAL
    from sb3_spaars.supe import OPALIQL
    from sb3_spaars.supe.opal_iql import opal_iql
    from sb3_spaars.wrappers import LatentActionWrapper

    assert generate_main(["maze2d-umaze", "--n-steps", "2000"]) == 0
    data = load_dataset("maze2d-umaze", generate=False)
    space = gym.make("maze2d-umaze").action_space
    th.manual_seed(0)
    opal = OPAL(4, 2, 2, space.low, space.high, horizon=4, hidden=(16,), gru_hidden=8, gru_layers=1).freeze()
    env = make_vec_env("maze2d-umaze", wrapper_class=LatentActionWrapper, wrapper_kwargs={"skill_model": opal, "gamma": 0.99})
    model = OPALIQL("MlpPolicy", env, offline_data=data, gamma=0.99**4, reward_scale=1.0, buffer_size=5000, policy_kwargs={"net_arch": [16]})
    reference = opal_iql("maze2d-umaze", opal, dataset=data, policy_kwargs={"net_arch": [16]})
    n = reference.replay_buffer.size()
    assert model.replay_buffer.size() == n and model.replay_buffer.actions.shape[-1] == opal.latent_dim
    assert model.skill_model_fingerprint == reference.skill_model_fingerprint == opal.fingerprint()
    for field in ("observations", "actions", "rewards", "next_observations", "dones"):
        np.testing.assert_array_equal(getattr(model.replay_buffer, field)[:n], getattr(reference.replay_buffer, field)[:n])
    with pytest.raises(ValueError, match=r"set gamma=0\.96059601"):
        OPALIQL("MlpPolicy", env, offline_data=data, reward_scale=1.0, buffer_size=5000)
    with pytest.raises(TypeError, match="wrap the env in sb3_spaars.wrappers.LatentActionWrapper"):
        OPALIQL("MlpPolicy", "maze2d-umaze", offline_data=data, buffer_size=5000)

    harness_workspace(
        "maze2d-umaze", "opal_iql.yml",
        "maze2d-umaze:\n  n_timesteps: 100\n  policy: 'MlpPolicy'\n  offline_data: true\n  offline_steps: 50\n"
        "  reward_scale: 1.0\n  gamma: 0.96059601\n  buffer_size: 5000\n  batch_size: 32\n"
        "  policy_kwargs: 'dict(net_arch=[16])'\n  env_wrapper:\n    - sb3_spaars.wrappers.LatentActionWrapper:\n"
        "        skill_model: logs/skills/maze2d-umaze_opal4.pt\n        gamma: 0.99\n")
    opal.save("logs/skills/maze2d-umaze_opal4.pt")
    assert bench.main(["--tasks", "maze2d-umaze", "--methods", "opal_iql", "--seeds", "0", "--steps", "400", "--eval-every", "200",
                       "--eval-episodes", "1", "--out", str(tmp_path / "runs")]) == 0
    csv_path = tmp_path / "runs" / "maze2d-umaze" / "opal_iql" / "seed0.csv"
    assert [int(r["step"]) for r in csv.DictReader(csv_path.open())] == [0, 200, 400]  # env steps
    meta = json.loads(csv_path.with_suffix(".json").read_text())
    assert meta["status"] == "finished" and meta["algo"] == "opal_iql"
