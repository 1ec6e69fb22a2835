"""The benchmark's peers as real SB3 algorithms: RLPD and IQL on a small dataset the tests make, and the harness."""

import csv
import hashlib
import json
import shutil

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from benchmarks import run as bench
from benchmarks.report import method_colors, up_to, write_report
from sb3_spaars import IQL, RLPD
from sb3_spaars.common import EnsembleCritic
from sb3_spaars.data import OfflineDataset
from sb3_spaars.iql import awr_weights, expectile_loss
from sb3_spaars.plot import load_runs
from sb3_spaars.skills import CVAE


def two_action_dataset(n=2000, seed=0):
    """One-step episodes on hopper's spaces: action +0.5 earns 1, action -0.5 earns 0."""
    rng = np.random.default_rng(seed)
    good = rng.random(n) < 0.5
    actions = np.where(good[:, None], 0.5, -0.5).repeat(3, axis=1).astype(np.float32)
    obs = rng.normal(size=(n, 11)).astype(np.float32)
    return OfflineDataset(obs, actions, good.astype(np.float32), rng.normal(size=(n, 11)).astype(np.float32),
                          np.ones(n, dtype=bool), np.zeros(n, dtype=bool), metadata={"source": "test"})


def test_expectile_loss_and_awr_weights():
    assert float(expectile_loss(th.tensor([1.0]), 0.7)) == pytest.approx(0.7)
    assert float(expectile_loss(th.tensor([-1.0]), 0.7)) == pytest.approx(0.3)
    np.testing.assert_allclose(awr_weights(th.tensor([0.0, 1.0, 10.0]), 3.0, 100.0), [1.0, np.exp(3.0), 100.0], rtol=1e-6)


def test_layer_norm_ensemble_normalizes_each_member_and_subsets_match():
    critic = EnsembleCritic(5, 2, 4, [8, 8], layer_norm=True)
    obs, act = th.randn(16, 5), th.randn(16, 2)
    full = critic(obs, act)
    members = th.tensor([3, 1])
    th.testing.assert_close(critic(obs, act, members), full[members])
    assert len(critic.norm_scales) == 2 and critic.norm_scales[0].shape == (4, 1, 8)


def test_rlpd_critic_uses_the_requested_activation():
    model = RLPD("MlpPolicy", "hopper-medium", offline_data=None, policy_kwargs={"net_arch": [8], "activation_fn": th.nn.Tanh}, device="cpu")
    critic = model.critic
    assert isinstance(critic.activation, th.nn.Tanh)
    relu = EnsembleCritic(11, 3, critic.n_critics, [8], layer_norm=True)
    relu.load_state_dict(critic.state_dict())
    obs, act = th.randn(32, 11) * 5, th.rand(32, 3) * 2 - 1
    assert not th.allclose(relu(obs, act), critic(obs, act))  # the activation is applied, not silently ReLU


def test_iql_learns_the_better_action_offline_and_fine_tunes_online():
    data = two_action_dataset()
    model = IQL("MlpPolicy", "hopper-medium", offline_data=data, offline_steps=600, batch_size=128,
                policy_kwargs=dict(net_arch=[32, 32]), seed=0, device="cpu")
    assert model.replay_buffer.size() == data.n_transitions
    assert model.reward_scale == pytest.approx(1000.0)  # one-step returns span [0, 1]
    model.learn(100)
    assert model.offline_steps_done == 600 and model.num_timesteps == 100
    assert model.replay_buffer.size() == data.n_transitions + 100
    with th.no_grad():
        mean = model.policy.actor(th.as_tensor(data["observations"][:200]), deterministic=True)
    assert float(mean.mean()) > 0.25  # advantage weighting picked +0.5 over the equally common -0.5


def test_iql_save_load_keeps_the_policy_and_the_offline_progress(tmp_path):
    model = IQL("MlpPolicy", "hopper-medium", offline_data=two_action_dataset(400), offline_steps=50, batch_size=64,
                policy_kwargs=dict(net_arch=[16]), seed=1, device="cpu")
    model.learn(20)
    model.save(tmp_path / "iql")
    loaded = IQL.load(tmp_path / "iql", device="cpu", reward_scale="normalize", offline_data=None)
    obs = np.random.default_rng(0).normal(size=(5, 11)).astype(np.float32)
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0], rtol=1e-6)
    assert loaded.offline_steps_done == 50 and loaded.reward_scale == model.reward_scale
    resumed = IQL.load(tmp_path / "iql", env=gym.make("hopper-medium"), device="cpu", offline_data=two_action_dataset(400))
    assert resumed.replay_buffer.size() == 400 and resumed.dataset_metadata == {"source": "test"}
    resumed.learn(10, reset_num_timesteps=False)
    assert resumed.offline_steps_done == 50  # offline training is not repeated


def test_iql_cosine_actor_schedule_decays_over_the_offline_steps_and_not_online():
    from sb3_spaars.iql.iql import cosine_lr

    assert cosine_lr(3e-4, 0, 100) == pytest.approx(3e-4) and cosine_lr(3e-4, 50, 100) == pytest.approx(1.5e-4)
    assert cosine_lr(3e-4, 150, 100) == 0.0
    model = IQL("MlpPolicy", "hopper-medium", offline_data=two_action_dataset(400), offline_steps=40, batch_size=64,
                policy_kwargs=dict(net_arch=[16]), seed=0, device="cpu", offline_actor_schedule="cosine")  # fmt: skip
    model.offline_steps = 20  # trained a chunk at a time, as benchmarks.peer does: the horizon stays 40
    model.learn(0)
    lr = lambda opt: opt.param_groups[0]["lr"]  # noqa: E731
    assert lr(model.actor.optimizer) == pytest.approx(cosine_lr(3e-4, 19, 40))
    assert lr(model.critic.optimizer) == pytest.approx(3e-4) and lr(model.value.optimizer) == pytest.approx(3e-4)
    model.offline_steps = 40
    model.learn(0, reset_num_timesteps=False)
    assert lr(model.actor.optimizer) == pytest.approx(cosine_lr(3e-4, 39, 40)) and lr(model.actor.optimizer) < 1e-6
    model.learn(5, reset_num_timesteps=False)  # online fine-tuning: IQL's fine-tuning configuration does not decay
    assert lr(model.actor.optimizer) == pytest.approx(3e-4)
    model.offline_steps = 60
    with pytest.raises(ValueError, match="runs past the cosine actor schedule's horizon 40"):
        model.learn(0, reset_num_timesteps=False)
    with pytest.raises(ValueError, match="Unknown offline_actor_schedule 'linear'"):
        IQL("MlpPolicy", "hopper-medium", offline_data=None, offline_actor_schedule="linear")


def test_iql_q_target_reads_v_from_before_or_after_the_value_step_as_set():
    import copy

    from sb3_spaars.common.ensemble import critic_regression_loss

    one_step = two_action_dataset(400)
    no_end = np.zeros(400, dtype=bool)  # transitions that bootstrap, so V(s') enters the Q target
    data = OfflineDataset(one_step["observations"], one_step["actions"], one_step["rewards"],
                          one_step["next_observations"], no_end, no_end, metadata={"source": "test"})  # fmt: skip
    # SGD with a large rate: a step proportional to the gradient (Adam's first step is ~ lr sign(g), blind to the
    # target's size), and a value step big enough that V before and after it give clearly different targets
    kwargs = dict(net_arch=[16], optimizer_class=th.optim.SGD)
    def make(which):
        return IQL("MlpPolicy", "hopper-medium", offline_data=data, offline_steps=0, batch_size=64, learning_rate=0.1,
                   policy_kwargs=kwargs, seed=0, device="cpu", q_target_value=which)  # fmt: skip

    models = {which: make(which) for which in ("pre_update", "updated")}
    for model in models.values():
        model.learn(0)  # sets the logger up; no offline step, no env step
    pre, post = models["pre_update"], models["updated"]
    value_before, critic = copy.deepcopy(pre.value), copy.deepcopy(pre.critic)
    for model in (pre, post):
        np.random.seed(3)  # the same batch for both (SB3's buffer samples with numpy's global generator)
        model.train(1, 64)
    np.random.seed(3)
    batch = pre.replay_buffer.sample(64)
    # by hand: one Adam step of the critic toward r + gamma V(s') with V as it was before the value step
    with th.no_grad():
        v_next = value_before(batch.next_observations.float()).squeeze(-1)
        target = batch.rewards.reshape(-1) * pre.reward_scale + (1 - batch.dones.reshape(-1)) * pre.gamma * v_next
    optimizer = th.optim.SGD(critic.parameters(), lr=0.1)
    critic_regression_loss(critic(batch.observations.float(), batch.actions), target).backward()
    optimizer.step()
    for mine, theirs in zip(critic.parameters(), pre.critic.parameters(), strict=True):
        th.testing.assert_close(mine, theirs)
    for a, b in zip(pre.value.parameters(), post.value.parameters(), strict=True):
        th.testing.assert_close(a, b)  # the setting changes the Q target only, not the value step
    gap = max(float((a - b).abs().max()) for a, b in zip(pre.critic.parameters(), post.critic.parameters(), strict=True))
    assert gap > 1e-4  # V after its step gives another target, so another critic
    with pytest.raises(ValueError, match="Unknown q_target_value 'stale'"):
        IQL("MlpPolicy", "hopper-medium", offline_data=None, q_target_value="stale")


def test_iql_sigmoid_log_std_starts_at_d3rlpys_sigma_stays_in_bounds_and_survives_save_load(tmp_path):
    from sb3_spaars.iql.policies import IQLActor

    obs = th.randn(4, 11)
    clamp, sigmoid = IQLActor(11, 3, [8]), IQLActor(11, 3, [8], log_std_form="sigmoid")
    assert th.allclose(clamp.distribution(obs).stddev, th.ones(4, 3))  # IQL's: sigma 1 at the start
    assert th.allclose(sigmoid.distribution(obs).stddev, th.full((4, 3), float(np.exp(-1.5))))  # d3rlpy's: -5 + 7 / 2
    with th.no_grad():
        sigmoid.log_std.fill_(50.0)
        clamp.log_std.fill_(50.0)
    assert float(sigmoid.distribution(obs).stddev.detach().max()) <= float(np.exp(2.0)) + 1e-4
    sigmoid.log_prob(obs, th.zeros(4, 3)).sum().backward()
    clamp.log_prob(obs, th.zeros(4, 3)).sum().backward()
    assert sigmoid.log_std.grad is not None and clamp.log_std.grad is not None
    assert float(clamp.log_std.grad.abs().max()) == 0.0  # the hard clamp stops the gradient at its bound ...
    with th.no_grad():
        sigmoid.log_std.fill_(0.0)
        sigmoid.log_std.grad = None
    sigmoid.log_prob(obs, th.zeros(4, 3)).sum().backward()
    assert float(sigmoid.log_std.grad.abs().min()) > 0.0  # ... the sigmoid's has one everywhere
    with pytest.raises(ValueError, match="log_std_form 'exp'"):
        IQLActor(11, 3, [8], log_std_form="exp")
    model = IQL("MlpPolicy", "hopper-medium", offline_data=two_action_dataset(200), offline_steps=10, batch_size=32,
                policy_kwargs=dict(net_arch=[16], log_std_form="sigmoid"), seed=0, device="cpu")  # fmt: skip
    model.learn(0)
    model.save(tmp_path / "iql")
    loaded = IQL.load(tmp_path / "iql", device="cpu", offline_data=None)
    assert loaded.policy.actor.log_std_form == "sigmoid"
    th.testing.assert_close(loaded.policy.actor.distribution(obs).stddev, model.policy.actor.distribution(obs).stddev)


def test_rlpd_batches_are_half_offline_and_the_critic_is_a_layer_norm_ensemble(tmp_path):
    data = two_action_dataset(500)
    model = RLPD("MlpPolicy", "hopper-medium", offline_data=data, learning_starts=50, batch_size=64,
                 policy_kwargs=dict(net_arch=[16], n_critics=5), seed=0, device="cpu")
    assert model.target_entropy == pytest.approx(-1.5)
    assert model.replay_buffer.size() == 0 and model.offline_buffer.size() == 500  # the dataset stays out of the online buffer
    model.learn(120)
    batch = model._sample(64)
    distance = np.abs(batch.observations.numpy()[:, None, :] - data["observations"][None]).max(-1).min(-1)
    from_offline = list(distance < 1e-5)
    assert sum(from_offline) == 32 and all(from_offline[32:])  # online half first, then the offline half
    assert model.critic.n_critics == 5 and model.critic.layer_norm
    model.save(tmp_path / "rlpd")
    bare = RLPD.load(tmp_path / "rlpd", device="cpu")
    assert bare.critic.layer_norm and bare.offline_buffer is None and bare.dataset_metadata is None
    # As rl-zoo3's --trained-agent calls it: the YAML's construction keys come along and the dataset is re-attached.
    loaded = RLPD.load(tmp_path / "rlpd", env=gym.make("hopper-medium"), device="cpu", offline_data=data, target_entropy="half",
                       offline_ratio=0.5)
    assert loaded.offline_buffer.size() == 500 and loaded.target_entropy == pytest.approx(-1.5)
    loaded.learn(10, reset_num_timesteps=False)


def test_harness_writes_the_columns_and_skips_finished_runs(tmp_path, harness_workspace):
    conf = harness_workspace(
        "hopper-medium", "latent_sac.yml",
        "hopper-medium:\n  n_timesteps: 300\n  policy: 'MlpPolicy'\n  learning_starts: 50\n  batch_size: 32\n"
        "  policy_kwargs: 'dict(net_arch=[8])'\n  env_wrapper:\n    - sb3_spaars.wrappers.LatentActionWrapper:\n"
        "        skill_model: logs/skills/hopper-medium_cvae.pt\n")
    argv = ["--tasks", "hopper-medium", "--methods", "latent_sac", "--seeds", "0", "--steps", "300", "--eval-every", "100",
            "--eval-episodes", "1", "--out", str(tmp_path / "runs")]
    assert bench.main(argv) == 0
    csv_path = tmp_path / "runs" / "hopper-medium" / "latent_sac" / "seed0.csv"
    rows = list(csv.DictReader(csv_path.open()))
    assert [int(r["step"]) for r in rows] == [0, 100, 200, 300]
    assert tuple(rows[0]) == bench.COLUMNS
    # Measured with the task's CVAE: decoded actions re-encode close to, but not exactly onto, themselves.
    assert all(0 < float(r["manifold_distance"]) < 2 * np.sqrt(3) for r in rows[1:])
    assert all(np.isnan(float(r["success"])) for r in rows)  # hopper reports no success
    assert [int(r["falls"]) for r in rows] == sorted(int(r["falls"]) for r in rows)
    episodes_path = csv_path.with_name("seed0_episodes.csv")

    def read_episodes() -> list[dict[str, str]]:  # every training episode once, the falls column's count
        episodes = list(csv.DictReader(episodes_path.open()))
        steps = [int(e["step"]) for e in episodes]
        assert steps == sorted(steps) and len(set(steps)) == len(steps) and 0 < steps[0]
        return episodes

    episodes = read_episodes()
    assert sum(int(e["fell"]) for e in episodes) == int(rows[-1]["falls"]) > 0 and int(episodes[-1]["step"]) <= 300
    assert all(int(e["length"]) > 0 and e["latent_target_kl"] == "" for e in episodes)  # latent_sac has no KL budget
    meta = json.loads(csv_path.with_suffix(".json").read_text())
    assert meta["status"] == "finished" and meta["steps"] == 300 and meta["seed"] == 0 and "commit" in meta
    cvae_bytes = (tmp_path / "logs" / "skills" / "hopper-medium_cvae.pt").read_bytes()
    assert meta["skill_model_sha256"] == hashlib.sha256(cvae_bytes).hexdigest()  # names the CVAE this run used
    mtime = csv_path.stat().st_mtime_ns
    assert bench.main(argv) == 0 and csv_path.stat().st_mtime_ns == mtime  # finished: skipped, not rerun

    report = write_report(tmp_path / "runs", tmp_path / "RESULTS.md").read_text()
    row = next(line for line in report.splitlines() if line.startswith("| latent_sac |"))
    assert f"{float(rows[0]['normalized']):.1f} (n=1)" in row and row.endswith("| 1 |")
    assert "| sac | not run" in report and (tmp_path / "results" / "curves_hopper-medium.png").is_file()
    assert "| spaars_supe" not in report and "| supe |" not in report and "| opal_iql |" not in report  # skill-only: mazes

    # Extending the finished run resumes from its last checkpoint: earlier rows stay, the JSON lists both segments.
    assert bench.main([*argv[:6], "--steps", "400", *argv[8:]]) == 0
    extended = list(csv.DictReader(csv_path.open()))
    assert extended[:4] == rows and [int(r["step"]) for r in extended] == [0, 100, 200, 300, 400]
    meta = json.loads(csv_path.with_suffix(".json").read_text())
    assert meta["steps"] == 400 and [s["from_step"] for s in meta["segments"]] == [0, 300]
    assert int(extended[-1]["falls"]) >= int(extended[3]["falls"])

    # A killed run (no JSON) resumes too; a row written after its last checkpoint is dropped and redone.
    csv_path.with_suffix(".json").unlink()
    with csv_path.open("a") as f:
        f.write("450,1,1,0,99,1,0,1,,,,\n")
    assert bench.main([*argv[:6], "--steps", "500", *argv[8:]]) == 0
    assert [int(r["step"]) for r in csv.DictReader(csv_path.open())] == [0, 100, 200, 300, 400, 500]
    episodes = read_episodes()  # the episodes after the 400 checkpoint are redone, not duplicated
    assert sum(int(e["fell"]) for e in episodes) == int(list(csv.DictReader(csv_path.open()))[-1]["falls"])
    assert [s["from_step"] for s in json.loads(csv_path.with_suffix(".json").read_text())["segments"]] == [0, 300, 400]

    # The report only counts rows the JSON vouches for (an extension still running has more).
    meta = json.loads(csv_path.with_suffix(".json").read_text())
    csv_path.with_suffix(".json").write_text(json.dumps({**meta, "steps": 300}))
    report = write_report(tmp_path / "runs", tmp_path / "RESULTS.md").read_text()
    assert up_to(load_runs(tmp_path / "runs")[0], 300).steps.max() == 300
    assert "## Unfinished" not in report  # a run being extended stays in the tables

    # A checkpoint made with other hyperparameters is not discarded without asking: the run stops, nothing changes.
    yml, meta_text = conf / "latent_sac.yml", csv_path.with_suffix(".json").read_text()
    original = yml.read_text()
    yml.write_text(original.replace("batch_size: 32", "batch_size: 16"))
    csv_path.with_suffix(".json").unlink()  # an unfinished run
    before, saved = csv_path.read_bytes(), sorted((tmp_path / "logs" / "benchmarks").rglob("step_*"))
    assert bench.main([*argv[:6], "--steps", "600", *argv[8:]]) == 2
    assert csv_path.read_bytes() == before and sorted((tmp_path / "logs" / "benchmarks").rglob("step_*")) == saved and saved
    yml.write_text(original)
    csv_path.with_suffix(".json").write_text(meta_text)

    # Without a checkpoint a finished run is not replaced unless asked (--restart).
    shutil.rmtree(tmp_path / "logs" / "benchmarks")
    before = csv_path.read_bytes()
    assert bench.main([*argv[:6], "--steps", "600", *argv[8:]]) == 2 and csv_path.read_bytes() == before
    assert bench.main([*argv[:6], "--steps", "600", *argv[8:], "--restart"]) == 0
    meta = json.loads(csv_path.with_suffix(".json").read_text())
    assert [int(r["step"]) for r in csv.DictReader(csv_path.open())] == list(range(0, 700, 100)) and meta["segments"] is None


def test_harness_scores_the_maze_success_rate_and_resumes_a_csv_written_without_it(tmp_path, monkeypatch, harness_workspace):
    harness_workspace("maze2d-umaze", "sac.yml", "maze2d-umaze:\n  n_timesteps: 600\n  policy: 'MlpPolicy'\n"
                      "  learning_starts: 100\n  batch_size: 32\n  policy_kwargs: 'dict(net_arch=[8])'\n")
    argv = ["--tasks", "maze2d-umaze", "--methods", "sac", "--seeds", "0", "--steps", "600", "--eval-every", "300",
            "--eval-episodes", "2", "--out", str(tmp_path / "runs")]
    assert bench.main(argv) == 0
    csv_path = tmp_path / "runs" / "maze2d-umaze" / "sac" / "seed0.csv"
    rows = list(csv.DictReader(csv_path.open()))
    assert [int(r["step"]) for r in rows] == [0, 300, 600]
    for r in rows:  # the return counts steps at the goal, so an episode that scores reached it
        assert float(r["success"]) in (0.0, 0.5, 1.0) and (float(r["success"]) > 0) == (float(r["return"]) > 0)
    # A CSV an older harness wrote, without the success column, resumes: its rows get nan, the new rows a rate.
    with csv_path.open("w", newline="") as f:
        csv.writer(f).writerows([bench.COLUMNS[:-1], *([r[c] for c in bench.COLUMNS[:-1]] for r in rows)])
    csv_path.with_suffix(".json").unlink()
    assert bench.main([*argv[:6], "--steps", "900", *argv[8:]]) == 0
    resumed = list(csv.DictReader(csv_path.open()))
    assert tuple(resumed[0]) == bench.COLUMNS and [int(r["step"]) for r in resumed] == [0, 300, 600, 900]
    assert [np.isnan(float(r["success"])) for r in resumed] == [True, True, True, False]
    assert [r["return"] for r in resumed[:3]] == [r["return"] for r in rows]
    import benchmarks.report

    monkeypatch.setattr(benchmarks.report, "BUDGETS", (300, 600, 900))  # the table's budgets, scaled to this run
    report = write_report(tmp_path / "runs", tmp_path / "RESULTS.md").read_text()
    header = next(line for line in report.splitlines() if line.startswith("| method |"))
    row = next(line for line in report.splitlines() if line.startswith("| sac |")).split(" | ")
    assert "success % at 50k" in header and header.count("|") == len(row) + 1
    assert row[5:8] == ["not run", "not run", f"{100 * float(resumed[-1]['success']):.0f} (n=1)"]  # nan before 900
    assert (tmp_path / "results" / "success_maze2d-umaze.png").is_file()


def test_report_names_the_methods_that_lose_to_sac(tmp_path):
    finals = {"sac": [20.0, 30.0], "rlpd": [60.0, 70.0], "latent_sac": [10.0, 12.0]}
    for method, scores in finals.items():
        for seed, final in enumerate(scores):
            folder = tmp_path / "runs" / "hopper-medium" / method
            folder.mkdir(parents=True, exist_ok=True)
            with (folder / f"seed{seed}.csv").open("w", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=bench.COLUMNS, restval="nan")
                for step, score in ((0, 1.0), (50_000, final / 2), (100_000, final)):
                    writer.writeheader() if step == 0 else None
                    writer.writerow({"step": step, "normalized": score, "return": score, "falls": step // 1000, "steps_per_s": 50.0})
            draw = {"task_id": "hopper-medium", "protocol": "generated", "created_utc": f"day {seed}", "dataset_normalized_score": 30.0 + seed}
            (folder / f"seed{seed}.json").write_text(json.dumps({"status": "finished", "commit": "abc", "dataset_provenance": draw,
                                                               "command": f"python -m benchmarks.run --methods {method} --seeds {seed} --steps 9"}))
    report = write_report(tmp_path / "runs", tmp_path / "RESULTS.md").read_text()
    line = next(x for x in report.splitlines() if x.startswith("Against SAC"))
    assert "SAC 25.0, n=2" in line and "loses to SAC: **latent_sac** (-14.0, n=2)" in line and "rlpd (+40.0, n=2)" in line
    # 40 +/- t(2) * sqrt(25 + 25) separates RLPD; latent_sac's -14 with one seed's worth of dof does not
    assert line.endswith("Separated from SAC by the 95% Welch interval of the difference: rlpd above (+40.0 +/- 30.4); "
                         "every other row's interval contains 0 or has one seed.")
    assert not any(x.startswith("Against SUPE") for x in report.splitlines())  # a locomotion task: no SUPE to read
    assert "Command for each run: `python -m benchmarks.run --methods <method> --seeds <seed> --steps 9`;" in report
    assert "| rlpd | 1.0 +/- 0.0 (n=2) | 32.5 +/- 31.8 (n=2) | 65.0 +/- 63.5 (n=2) |" in report
    # seed 1 ran on a regenerated dataset: each draw gets its own line, naming the runs that used it
    draws = [x for x in report.splitlines() if x.startswith("Dataset:")]
    assert len(draws) == 2 and "generated day 0" in draws[0] and draws[0].endswith("Used by: latent_sac/seed0, rlpd/seed0, sac/seed0.")


def test_report_reads_safety_over_the_first_100k_when_a_run_goes_on(tmp_path):
    folder = tmp_path / "runs" / "hopper-medium" / "spaars"
    folder.mkdir(parents=True)
    rows = {0: [(0, 40.0), (50_000, 30.0), (100_000, 90.0)],
            1: [(0, 40.0), (50_000, 20.0), (100_000, 80.0), (200_000, 5.0), (300_000, 100.0)]}  # seed 1 extended
    for seed, curve in rows.items():
        with (folder / f"seed{seed}.csv").open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=bench.COLUMNS, restval="nan")
            writer.writeheader()
            for step, score in curve:
                writer.writerow({"step": step, "normalized": score, "return": score, "falls": step // 1000,
                                 "steps_per_s": 50.0 if step <= 100_000 else 200.0})
        (folder / f"seed{seed}.json").write_text(json.dumps({"status": "finished", "steps": curve[-1][0], "commit": "abc"}))
    report = write_report(tmp_path / "runs", tmp_path / "RESULTS.md").read_text()
    row = next(x for x in report.splitlines() if x.startswith("| spaars |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[3:5] == ["85.0 +/- 63.5 (n=2)", "100.0 (n=1)"]  # 100k over both seeds, 300k from the extended one
    # dip (-10, -20), falls (100, 100) and speed are the first 100k's: seed 1's 5.0 at 200k and its 200/s later are not
    assert cells[5].startswith("-15.0 ") and cells[6].startswith("100 ") and cells[7].startswith("50.0 ")


def test_report_ablation_reads_the_first_100k_and_says_which_runs_stayed_in_phase_1(tmp_path):
    curves = {"spaars_paper": [(0, 40.0, 1), (50_000, 20.0, 1), (100_000, 60.0, 2), (200_000, 5.0, 3)],
              "spaars": [(0, 40.0, 1), (50_000, 45.0, 2), (100_000, 50.0, 2)],  # left Phase 1 early
              "spaars+kl0.2": [(0, 40.0, 1), (50_000, 41.0, 1), (100_000, 42.0, 1)]}
    for method, curve in curves.items():
        folder = tmp_path / "runs" / "hopper-medium" / method
        folder.mkdir(parents=True)
        with (folder / "seed0.csv").open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=bench.COLUMNS, restval="nan")
            writer.writeheader()
            for step, score, phase in curve:
                writer.writerow({"step": step, "normalized": score, "return": score, "falls": step // 1000,
                                 "steps_per_s": 50.0, "phase": phase})
        (folder / "seed0.json").write_text(json.dumps({"status": "finished", "steps": curve[-1][0], "commit": "abc"}))
    report = write_report(tmp_path / "runs", tmp_path / "RESULTS.md").read_text()
    section = report[report.index("### Ablation on hopper-medium"):]
    rows = {line.split(" | ")[0].strip("| "): [c.strip() for c in line.strip("|").split("|")]
            for line in section.splitlines() if line.startswith("| spaars")}
    assert rows["spaars_paper"][2:] == ["40.0 (n=1)", "20.0 (n=1)", "60.0 (n=1)", "-20.0 (n=1)", "100 (n=1)", "1 of 1", "1"]
    assert rows["spaars"][-2] == "0 of 1"  # its Phase 2 began before 100k: not Phase 1's fixes alone
    assert rows["spaars+kl_trust_mode"][2] == "not run" and rows["spaars+kl_trust_mode"][-1] == "0"
    assert "`latent_target_kl=0.2` (not in the default)" in rows["spaars+kl0.2"][1]
    assert "spaars+mc_floor" not in rows  # a fix off the chain is listed only where it has runs


def test_offline_data_that_does_not_fit_the_buffer_fails_clearly():
    from stable_baselines3.common.buffers import ReplayBuffer

    from sb3_spaars.common import fill_replay_buffer

    data = two_action_dataset(300)
    env = gym.make("hopper-medium")
    small = ReplayBuffer(200, env.observation_space, env.action_space, n_envs=1)
    with pytest.raises(ValueError, match="room for 200 transitions but the offline dataset holds 300: set buffer_size"):
        fill_replay_buffer(small, data, env.action_space)
    compact = ReplayBuffer(1000, env.observation_space, env.action_space, n_envs=1, optimize_memory_usage=True,
                           handle_timeout_termination=False)
    with pytest.raises(ValueError, match="optimize_memory_usage: false"):
        fill_replay_buffer(compact, data, env.action_space)
    fits = ReplayBuffer(300, env.observation_space, env.action_space, n_envs=1)
    assert fill_replay_buffer(fits, data, env.action_space) == 300 and fits.full


def tiny_hopper_cvae():
    """A seeded, untrained 16-unit CVAE for hopper-medium: enough for the saved-model scripts to load a SPAARS model."""
    space = gym.make("hopper-medium").action_space
    th.manual_seed(0)
    return CVAE(11, 3, 2, space.low, space.high, hidden=(16,))


def test_gate_stats_reproduce_the_gates_own_choices_and_count_other_margins(tmp_path, capsys):
    from benchmarks import gate_stats
    from sb3_spaars import SPAARS

    cvae = tiny_hopper_cvae()
    model = SPAARS("MlpPolicy", "hopper-medium", skill_model=cvae, variant="gate", warmup_steps=100, learning_starts=50,
                   gate_margin=0.0, gate_sigma_max=1e6, policy_kwargs={"net_arch": [16], "n_critics": 5}, seed=0)
    model.save(tmp_path / "phase1.zip")
    assert gate_stats.main(["hopper-medium", str(tmp_path / "phase1.zip"), "--steps", "5", "--out", str(tmp_path)]) == 2
    assert "warm-up lockout" in capsys.readouterr().err  # still locked out: nothing to measure
    assert gate_stats.main(["hopper-mediun", str(tmp_path / "phase1.zip")]) == 2
    assert "hopper-medium" in capsys.readouterr().err  # the unknown id's error names the closest one
    schedule = SPAARS("MlpPolicy", "hopper-medium", skill_model=cvae, policy_kwargs={"net_arch": [16]}, seed=0)
    schedule.save(tmp_path / "schedule.zip")  # no gate: what one would have seen with its critic and pi_raw
    assert gate_stats.main(["hopper-medium", str(tmp_path / "schedule.zip"), "--steps", "50", "--label", "s", "--out", str(tmp_path)]) == 0
    record = json.loads((tmp_path / "hopper-medium_s.json").read_text())
    assert record["fire_rate"] is None and record["variant"] == "schedule" and record["phase"] == 1
    # What the gate would have done at m = 0: fire where A_exploit > 0 and the sigma filter passes.
    at_zero, positive = record["fire_rate_absolute_margin"]["0.0"], record["advantage_positive_rate"]
    assert at_zero == positive if record["sigma_filter_pass_rate"] == 1.0 else at_zero < positive
    model.learn(300)
    model.save(tmp_path / "gate.zip")
    assert gate_stats.main(["hopper-medium", str(tmp_path / "gate.zip"), "--steps", "200", "--label", "t", "--out", str(tmp_path)]) == 0
    record = json.loads((tmp_path / "hopper-medium_t.json").read_text())
    # Re-deciding with the rollout's own statistics gives the gate's own decisions (margin 0, no sigma filter here).
    assert record["fire_rate"] == record["fire_rate_absolute_margin"]["0.0"] == record["advantage_positive_rate"]
    assert 0.0 < record["fire_rate"] < 1.0
    rates = list(record["fire_rate_absolute_margin"].values())
    assert rates == sorted(rates, reverse=True)  # a bigger margin never fires more
    assert record["states"] == 200 and record["model_num_timesteps"] == 300 and "commit" in record
    assert record["alpha"] == 0.0  # the paper's gate never moves alpha (the guarded gate's blends its pick at it)
    falling = record["q_minus_mc_return_on_falling_episodes"]
    assert 0 < falling["states"] <= 200 and record["falls"] > 0  # an untrained hopper falls within 200 steps
    assert np.isfinite(falling["median"]) and falling["mean_mc_return"] > 0
    # The soft target's entropy term beside the return; no optimistic label on a model without SUPE's labeller.
    assert np.isfinite(falling["mean_entropy_return"]) and falling["mean_entropy_return"] != 0.0
    assert "mean_optimistic_label_return" not in falling
    assert record["q_minus_mc_return_500_steps_before_a_cut"] == {"states": 0}  # 200 steps leave no state that far from a cut
    # pi_raw alone, by its mode (what Phase 3 would play): its own states and Q, the same on a rerun.
    raw = []
    for label in ("r1", "r2"):
        argv = ["hopper-medium", str(tmp_path / "gate.zip"), "--steps", "200", "--acts", "raw", "--deterministic"]
        assert gate_stats.main([*argv, "--label", label, "--out", str(tmp_path)]) == 0
        raw.append(json.loads((tmp_path / f"hopper-medium_{label}.json").read_text()))
    assert raw[0]["acts"] == "raw" and raw[0]["deterministic"] and record["acts"] == "behaviour"
    keys = ("falls", "quantiles", "q_minus_mc_return_on_falling_episodes")
    assert all(raw[0][key] == raw[1][key] for key in keys)
    assert any(raw[0][key] != record[key] for key in keys)  # the gate's sampled picks are another policy
    assert gate_stats.main(["hopper-medium", str(tmp_path / "gate.zip"), "--steps", "200", "--label", "t2", "--out", str(tmp_path)]) == 0
    again = json.loads((tmp_path / "hopper-medium_t2.json").read_text())
    assert all(again[key] == record[key] for key in (*keys, "fire_rate"))  # seeded: the sampled actions repeat too


def test_blend_stats_freeze_alpha_and_read_the_blend_between_the_actors(tmp_path, capsys):
    from benchmarks import blend_stats
    from sb3_spaars import SPAARS

    cvae = tiny_hopper_cvae()
    schedule = SPAARS("MlpPolicy", "hopper-medium", skill_model=cvae, policy_kwargs={"net_arch": [16]}, seed=0)
    schedule.save(tmp_path / "schedule.zip")
    argv = ["hopper-medium", str(tmp_path / "schedule.zip"), "--episodes", "2", "--label", "s", "--out", str(tmp_path)]
    assert blend_stats.main([*argv, "--alphas", "0", "1.5"]) == 2 and "[0, 1]" in capsys.readouterr().err
    assert blend_stats.main([*argv, "--alphas", "0", "1"]) == 0
    record = json.loads((tmp_path / "hopper-medium_s.json").read_text())
    at_z, at_raw = record["by_alpha"]
    # The blend's endpoints are the two actors: alpha 0 acts with Dec(pi_z(s), s), alpha 1 with pi_raw(s).
    assert at_z["median_q_blend"] == at_z["median_q_z"] and at_raw["median_q_blend"] == at_raw["median_q_raw"]
    assert at_z["median_gap_raw_to_decoded"] > 0.0 and at_z["falls"] == 2  # an untrained hopper falls every episode
    assert record["model_phase"] == 1 and "commit" in record
    written = (tmp_path / "hopper-medium_s.json").read_bytes()  # a result is not replaced without --overwrite
    assert blend_stats.main([*argv, "--alphas", "0"]) == 2 and "--overwrite" in capsys.readouterr().err
    assert (tmp_path / "hopper-medium_s.json").read_bytes() == written
    assert blend_stats.main([*argv, "--alphas", "0", "--overwrite"]) == 0
    assert len(json.loads((tmp_path / "hopper-medium_s.json").read_text())["by_alpha"]) == 1
    gate = SPAARS("MlpPolicy", "hopper-medium", skill_model=cvae, variant="gate", policy_kwargs={"net_arch": [16], "n_critics": 5}, seed=0)
    gate.save(tmp_path / "gate.zip")
    assert blend_stats.main(["hopper-medium", str(tmp_path / "gate.zip"), "--out", str(tmp_path)]) == 2
    assert "schedule variant" in capsys.readouterr().err


def test_mode_vs_sample_plays_the_same_starts_by_the_mode_and_by_samples(tmp_path):
    """The mode arm is deterministic (a replay gives the same returns); the sampled arm is not the mode's."""
    from benchmarks import mode_vs_sample
    from sb3_spaars import SPAARS

    cvae = tiny_hopper_cvae()
    SPAARS("MlpPolicy", "hopper-medium", skill_model=cvae, policy_kwargs={"net_arch": [16]}, seed=0).save(tmp_path / "m.zip")
    argv = ["hopper-medium", str(tmp_path / "m.zip"), "--episodes", "3", "--out", str(tmp_path)]
    assert mode_vs_sample.main([*argv, "--label", "a"]) == 0 and mode_vs_sample.main([*argv, "--label", "b"]) == 0
    first, again = (json.loads((tmp_path / f"hopper-medium_{k}.json").read_text()) for k in "ab")
    assert first["mode"]["returns"] == again["mode"]["returns"] and len(first["mode"]["returns"]) == 3
    assert first["sampled"]["returns"] != first["mode"]["returns"]
    assert first["mode"]["falls"] == 3 and "commit" in first  # an untrained hopper falls every episode
    critic = first["mode"]["critic"]  # every episode fell: the fallen episodes' states are all the states
    assert critic["q_at_mode_on_falls"] == pytest.approx(critic["q_at_mode"]) and 0 <= critic["share_of_states_mode_above_samples"] <= 1
    assert critic["return_that_followed_on_falls"] > 0  # hopper's alive bonus: every step's reward is positive until it falls


def test_eval_noise_replays_the_harness_evaluations_of_one_policy_in_order(tmp_path, capsys):
    """Its first groups are the evaluations a run of that seed made, in order, while its policy stayed the same."""
    from stable_baselines3.common.evaluation import evaluate_policy

    from benchmarks import eval_noise
    from sb3_spaars import SPAARS, get_normalized_score

    cvae = tiny_hopper_cvae()
    model = SPAARS("MlpPolicy", "hopper-medium", skill_model=cvae, policy_kwargs={"net_arch": [16]}, seed=0)
    model.save(tmp_path / "m.zip")
    argv = ["hopper-medium", str(tmp_path / "m.zip"), "--seed", "3", "--from-step", "500", "--label", "n",
            "--out", str(tmp_path)]
    assert eval_noise.main([*argv, "--evaluations", "3", "--group", "2"]) == 0
    record = json.loads((tmp_path / "hopper-medium_n.json").read_text())

    def by_hand(calls, episodes):  # the harness's evaluations: calls in a row on the env it seeds for the run
        env = bench.evaluation_env(gym.make("hopper-medium"), 3, 500)
        runs = [evaluate_policy(model, env, n_eval_episodes=episodes, deterministic=True, return_episode_rewards=True)[0]
                for _ in range(calls)]
        return [round(float(r), 3) for returns in runs for r in returns]

    assert record["returns"] == by_hand(3, 2) != by_hand(1, 6)  # one long call would meet other start states
    means = get_normalized_score("hopper-medium", np.asarray(record["returns"])).reshape(3, 2).mean(axis=1)
    assert record["group_means"] == [round(float(m), 1) for m in means] and record["group_min"] == min(record["group_means"])
    assert record["falls"] == 6 and record["model_phase"] == 1  # an untrained hopper falls
    assert set(record["null_bounds"]) >= {"share_failing_dip_bound", "share_failing_drop_bound"}
    assert eval_noise.main([*argv, "--evaluations", "1"]) == 2 and "--overwrite" in capsys.readouterr().err


def test_null_bounds_count_what_noise_alone_fails():
    from benchmarks.eval_noise import null_bound_failures

    steady = null_bound_failures(np.full(50, 80.0), 10)
    assert steady["share_failing_dip_bound"] == steady["share_failing_drop_bound"] == 0.0
    # A policy that falls half-way (score 40) in a third of its episodes and walks (90) otherwise.
    falling = null_bound_failures(np.array([40.0] * 33 + [90.0] * 67), 10, draws=5000)
    dip, drop = falling["share_failing_dip_bound"], falling["share_failing_drop_bound"]
    assert 0.3 < dip < 0.7 and 0 < drop < dip
    assert falling["median_worst_minus_first"] < -5


def test_discounted_returns_restart_at_each_episode():
    from benchmarks.gate_stats import discounted_returns

    g = discounted_returns(np.array([1.0, 1.0, 1.0, 2.0]), np.array([0, 0, 0, 1]), 0.5)
    np.testing.assert_allclose(g, [1.75, 1.5, 1.0, 2.0])


def test_entropy_returns_charge_from_the_next_state_on_within_each_episode():
    from benchmarks.gate_stats import entropy_returns

    # Q(s_t, a_t) pays -gamma^k charge(s_{t+k}) for k >= 1 only: nothing at an episode's last step.
    ent = entropy_returns(np.array([1.0, 1.0, 1.0, 2.0]), np.array([0, 0, 0, 1]), 0.5)
    np.testing.assert_allclose(ent, [-0.75, -0.5, 0.0, 0.0])


def test_handover_continues_a_checkpoint_with_other_settings(tmp_path, monkeypatch, capsys):
    from benchmarks import handover
    from benchmarks.checkpoints import save_checkpoint
    from sb3_spaars import SPAARS

    monkeypatch.chdir(tmp_path)
    space = gym.make("hopper-medium").action_space
    cvae = CVAE(11, 3, 2, space.low, space.high, hidden=(16,))
    (tmp_path / "logs" / "skills").mkdir(parents=True)
    cvae.save(tmp_path / "logs" / "skills" / "hopper-medium_cvae.pt")
    model = SPAARS("MlpPolicy", "hopper-medium", skill_model=cvae, max_phase1_steps=200, alpha_steps=1000, learning_starts=50,
                   policy_kwargs={"net_arch": [16]}, seed=0)
    model.learn(200)
    checkpoint = save_checkpoint(tmp_path / "ck" / "seed3", model, {"counters": {"env_steps": 200, "next_eval": 300, "falls": 7,
                                                                              "worst_return": 1.0}})
    argv = ["hopper-medium", str(checkpoint), "--steps", "200", "--eval-every", "100", "--eval-episodes", "1", "--label", "a",
            "--out", str(tmp_path / "out")]
    assert handover.main([*argv, "--set", "raw_anchor_coef=0.4"]) == 0
    rows = list(csv.DictReader((tmp_path / "out" / "hopper-medium_a.csv").open()))
    assert tuple(rows[0]) == bench.COLUMNS and [int(r["step"]) for r in rows] == [300, 400]  # the checkpoint's counters go on
    assert int(rows[0]["falls"]) >= 7 and rows[-1]["phase"] == "2" and float(rows[-1]["alpha"]) == pytest.approx(0.2)
    meta = json.loads((tmp_path / "out" / "hopper-medium_a.json").read_text())
    assert meta["settings"] == {"raw_anchor_coef": 0.4} and (meta["from_step"], meta["steps"], meta["seed"]) == (200, 200, 3)
    train = list(csv.DictReader((tmp_path / "out" / "hopper-medium_a_train" / "progress.csv").open()))
    assert any(float(r["train/anchor_penalty"] or 0) > 0 for r in train)  # the setting reached pi_raw's Phase-2 loss
    assert int(train[-1]["time/total_timesteps"]) == 400  # the internals up to the replay's last step, not its last dump
    assert handover.main([*argv, "--set", "raw_anchor_coef=0.4"]) == 2 and "--overwrite" in capsys.readouterr().err
    assert handover.main([*argv, "--set", "raw_anchr_coef=0.4", "--overwrite"]) == 2
    assert "takes no setting ['raw_anchr_coef']" in capsys.readouterr().err
    assert handover.main([*argv, "--set", "variant=gate", "--overwrite"]) == 2  # checked as SPAARS.load checks it
    assert "loading cannot make it 'gate'" in capsys.readouterr().err
    # The hand-over guard turned on for a replay from a Phase-1 checkpoint: alpha waits for the probes' verdicts.
    assert handover.main([*argv[:-4], "--label", "guard", "--out", str(tmp_path / "out"), "--set", "handover_guard=True",
                          "latent_kl_window=50", "--raw-alone", "1"]) == 0
    raw = list(csv.DictReader((tmp_path / "out" / "hopper-medium_guard_raw_alone.csv").open()))
    assert [int(r["step"]) for r in raw] == [300, 400] and all(r["raw_alone_episodes"] == "1" for r in raw)
    assert all(float(r["alpha"]) == 0.0 for r in raw)  # pi_raw alone is played whatever alpha the run is at
    guarded = list(csv.DictReader((tmp_path / "out" / "hopper-medium_guard.csv").open()))
    assert [r["phase"] for r in guarded] == ["2", "2"] and float(guarded[-1]["alpha"]) == 0.0  # still measuring the reference
    # Each Phase-2 episode is logged as the guard's probe or not: they alternate, the first one sampled.
    episodes = list(csv.DictReader((tmp_path / "out" / "hopper-medium_guard_episodes.csv").open()))
    kinds = [int(r["probe"]) for r in episodes if r["phase"] == "2"]
    assert len(kinds) >= 2 and kinds == [i % 2 for i in range(len(kinds))]  # at least one of each
    monkeypatch.setattr("sb3_spaars.provenance.git_commit", lambda: "c0-start")
    # The trailing anchor on a checkpoint saved without pi_bar: the replay adds it, and it pays the anchor in Phase 2.
    assert handover.main([*argv[:-4], "--label", "trailing", "--out", str(tmp_path / "out"), "--set", "raw_anchor_coef=0.4",
                          "raw_anchor_target=trailing", "--checkpoints", str(tmp_path / "replays"), "--raw-alone", "1"]) == 0
    train = list(csv.DictReader((tmp_path / "out" / "hopper-medium_trailing_train" / "progress.csv").open()))
    assert any(float(r["train/anchor_penalty"] or 0) > 0 for r in train)
    # --checkpoints keeps the replay's latest checkpoint, from which it goes on as a replay of its own.
    kept = sorted((tmp_path / "replays" / "hopper-medium_trailing").glob("step_*"))
    assert [p.name for p in kept] == ["step_000000400"]
    assert handover.main(["hopper-medium", str(kept[0]), "--seed", "3", "--steps", "100", "--eval-every", "100",
                          "--eval-episodes", "1", "--label", "trailing_on", "--out", str(tmp_path / "out")]) == 0
    rows = list(csv.DictReader((tmp_path / "out" / "hopper-medium_trailing_on.csv").open()))
    assert [int(r["step"]) for r in rows] == [500] and int(rows[0]["falls"]) >= 7
    train = list(csv.DictReader((tmp_path / "out" / "hopper-medium_trailing_on_train" / "progress.csv").open()))
    assert any(float(r["train/anchor_penalty"] or 0) > 0 for r in train)  # the saved model kept its trailing anchor
    # --resume goes on in the same files, to --steps past the original checkpoint, with the replay's own settings.
    resume = [*argv[:-4], "--label", "trailing", "--out", str(tmp_path / "out"), "--checkpoints", str(tmp_path / "replays"),
              "--resume", "--raw-alone", "1"]
    resume[resume.index("--steps") + 1] = "300"
    capsys.readouterr()
    assert handover.main([*resume, "--set", "raw_anchor_coef=0.5"]) == 2
    assert "made with settings" in capsys.readouterr().err
    assert handover.main([*resume[:-2], "--raw-alone", "2"]) == 2 and "raw_alone 1" in capsys.readouterr().err
    out = tmp_path / "out"
    with (out / "hopper-medium_trailing.csv").open("a") as f:  # a row past the checkpoint (a replay killed mid-way)
        f.write("450" + ",0" * (len(bench.COLUMNS) - 1) + "\n")
    monkeypatch.setattr("sb3_spaars.provenance.git_commit", lambda: "c1-resume")
    assert handover.main(resume) == 0
    rows = list(csv.DictReader((out / "hopper-medium_trailing.csv").open()))
    assert [int(r["step"]) for r in rows] == [300, 400, 500]  # the rows up to the checkpoint kept, the rest redone
    raw = list(csv.DictReader((out / "hopper-medium_trailing_raw_alone.csv").open()))
    assert [int(r["step"]) for r in raw] == [300, 400, 500]
    meta = json.loads((out / "hopper-medium_trailing.json").read_text())
    assert (meta["from_step"], meta["steps"], meta["checkpoint"], meta["seed"]) == (200, 300, str(checkpoint), 3)
    assert meta["settings"] == {"raw_anchor_coef": 0.4, "raw_anchor_target": "trailing"}
    assert [r["from_step"] for r in meta["resumes"]] == [400]
    # The record names the commit its replay started from, each resume its own (HEAD moved between them).
    assert meta["commit"] == "c0-start" and [r["commit"] for r in meta["resumes"]] == ["c1-resume"]
    assert "--resume" not in meta["command"] and "--resume" in meta["resumes"][0]["command"]
    assert [p.name for p in (tmp_path / "replays" / "hopper-medium_trailing").glob("step_*")] == ["step_000000500"]
    assert handover.main(resume) == 2 and "is at 500 already" in capsys.readouterr().err
    assert handover.main([*argv[:-4], "--label", "none", "--out", str(out), "--resume"]) == 2
    assert "give the --checkpoints DIR" in capsys.readouterr().err
    # A fresh replay never takes over another's checkpoints; --overwrite clears them with the old files.
    fresh = [*argv[:-4], "--label", "trailing", "--out", str(out), "--checkpoints", str(tmp_path / "replays"), "--set",
             "raw_anchor_coef=0.4"]
    assert handover.main(fresh) == 2 and "--overwrite" in capsys.readouterr().err  # the CSV is there
    (out / "hopper-medium_trailing.csv").unlink()
    (out / "hopper-medium_trailing.json").unlink()
    assert handover.main(fresh) == 2 and "another replay's checkpoints" in capsys.readouterr().err
    assert handover.main([*fresh, "--overwrite"]) == 0
    assert not (out / "hopper-medium_trailing_raw_alone.csv").exists()  # the old replay's probes went with it
    assert not (out / "hopper-medium_trailing_train" / "from_400").exists()
    assert [p.name for p in (tmp_path / "replays" / "hopper-medium_trailing").glob("step_*")] == ["step_000000400"]


def test_ab_summary_reads_offline_seed_files_and_computes_each_arms_dip(tmp_path):
    from benchmarks import ab_summary

    def write(name, seed, curve):
        rows = [{"step": 2500 * i, "normalized": v, "bc_loss_ema": 0.1, "rnd_relative_change": None, "latent_ent_coef": 0.5}
                for i, v in enumerate(curve)]
        (tmp_path / name).write_text(json.dumps({"seed": seed, "commit": "abc", "evaluations": rows, "phase_log": []}))

    write("a.json", 0, [40.0, 30.0, 35.0])
    write("a_seed1.json", 1, [42.0, 20.0, 45.0])
    write("b.json", 0, [40.0, 38.0, 41.0])
    out = tmp_path / "summary.json"
    code = ab_summary.main(["--what", "t", "--arm", "base", str(tmp_path / "a{.json,_seed1.json}"),
                            "--arm", "new", str(tmp_path / "b.json"), "--out", str(out)])
    assert code == 0
    record = json.loads(out.read_text())
    assert record["base"]["dip_per_seed"] == [-10.0, -22.0] and record["base"]["seeds"] == [0, 1]
    assert record["new"]["dip_mean"] == pytest.approx(-2.0) and record["new"]["final_mean"] == pytest.approx(41.0)
    assert "ab_summary" in record["command"]
    assert ab_summary.main(["--what", "t", "--arm", "x", str(tmp_path / "a.json"), "--out", str(out)]) == 2  # exists
    assert ab_summary.main(["--what", "t", "--arm", "x", str(tmp_path / "none*.json"), "--out", str(tmp_path / "o.json")]) == 2


def test_ablation_methods_are_the_first_tables_spaars_entry_with_one_setting_changed():
    """Each ablation changes one setting of the first table's entry (spaars_unguarded.yml), or adds one to another
    ablation (a fix that builds on an earlier one, e.g. the trust region's refinements on top of prior_kl)."""
    base = bench.METHODS["spaars_unguarded"].hyperparams("hopper-medium")
    ablations = {name: set(m.overrides) for name, m in bench.METHODS.items() if name.startswith("spaars+")}
    for name, method in bench.METHODS.items():
        if not name.startswith("spaars+"):
            continue
        changed = method.hyperparams("hopper-medium")
        own = ablations[name]
        assert method.conf == "spaars_unguarded.yml" and len(own) == len(method.overrides) >= 1
        assert len(own) == 1 or any(own - {setting} in ablations.values() for setting in own), name
        keys = {key for key, _ in method.overrides}
        assert all(changed[key] == value and base.get(key) != value for key, value in method.overrides)
        assert {k: v for k, v in changed.items() if k not in keys} == {k: v for k, v in base.items() if k not in keys}


def test_rlpd_utd5_and_spaars_utd5_are_their_entries_with_five_updates_per_env_step():
    for base in ("rlpd", "spaars"):
        for task in ("hopper-medium", "walker2d-medium"):
            entry, utd5 = bench.METHODS[base].hyperparams(task), bench.METHODS[f"{base}_utd5"].hyperparams(task)
            assert (entry.pop("gradient_steps", 1), utd5.pop("gradient_steps")) == (1, 5)  # SB3's default: 1
            assert utd5 == entry


def test_spaars_supe_window_bonus_is_its_entry_with_supes_bonus_spread_over_the_window():
    for task in ("maze2d-medium", "maze2d-large"):
        entry, spread = bench.METHODS["spaars_supe"].hyperparams(task), bench.METHODS["spaars_supe+window_bonus"].hyperparams(task)
        assert (entry.pop("optimistic_rnd_coef"), spread.pop("optimistic_rnd_coef")) == (1.0, 0.25)  # 1 / H, H = 4
        assert spread == entry and "opal4" in entry["skill_model"]


def test_spaars_supe_charge_per_decision_is_its_entry_with_that_one_setting():
    for task in ("maze2d-medium", "maze2d-large"):
        entry, row = bench.METHODS["spaars_supe"].hyperparams(task), bench.METHODS["spaars_supe+charge_per_decision"].hyperparams(task)
        assert row.pop("latent_charge_per_decision") is True and "latent_charge_per_decision" not in entry
        assert row == entry



def test_spaars_supe_start_kl_is_its_entry_charging_pi_zs_kl_to_its_start():
    for task in ("maze2d-medium", "maze2d-large"):
        entry, row = bench.METHODS["spaars_supe"].hyperparams(task), bench.METHODS["spaars_supe+start_kl"].hyperparams(task)
        assert (entry.pop("latent_divergence", "entropy"), row.pop("latent_divergence")) == ("entropy", "start_kl")
        assert row == entry and "latent_init" in entry


def test_spaars_supe_safe_latent_is_its_entry_with_the_locomotion_gates_lockout():
    settings = ("latent_divergence", "latent_kl_ramp", "latent_kl_tolerance", "latent_kl_evidence", "latent_kl_rollback")
    locomotion = bench.METHODS["spaars_gate"].hyperparams("hopper-medium")
    for task in ("maze2d-medium", "maze2d-large"):
        entry, row = bench.METHODS["spaars_supe"].hyperparams(task), bench.METHODS["spaars_supe+safe_latent"].hyperparams(task)
        assert {k: row.pop(k) for k in settings} == {k: locomotion[k] for k in settings}
        assert row == entry and entry.get("gate_latent", "train") == "train"  # pi_z goes on training after the lockout
        guarded = bench.METHODS["spaars_supe+guarded_latent"].hyperparams(task)
        assert guarded.pop("gate_latent") == "guarded" and guarded == bench.METHODS["spaars_supe+safe_latent"].hyperparams(task)
        awr = bench.METHODS["spaars_supe+awr_latent"].hyperparams(task)
        assert awr.pop("latent_actor_loss") == "awr" and awr == bench.METHODS["spaars_supe+guarded_latent"].hyperparams(task)
        held = bench.METHODS["spaars_supe+awr_latent_inherit"].hyperparams(task)
        assert held.pop("latent_ent_coef") == "inherit" and held == bench.METHODS["spaars_supe+awr_latent"].hyperparams(task)
        window = bench.METHODS["spaars_supe+awr_window"].hyperparams(task)
        assert window.pop("latent_awr_advantage") == "window"
        assert window == bench.METHODS["spaars_supe+awr_latent_inherit"].hyperparams(task)
        plain = bench.METHODS["spaars_supe+no_novelty"].hyperparams(task)
        assert plain.pop("offline_reward") == "dataset" and plain.pop("rnd_coef") == 0.0
        assert entry.pop("offline_reward") == "optimistic" and entry.pop("rnd_coef") > 0 and plain == entry
        critic = bench.METHODS["spaars_supe+awr_window_critic"].hyperparams(task)
        assert critic.pop("latent_critic") == "window"
        assert critic == bench.METHODS["spaars_supe+awr_latent_inherit"].hyperparams(task)
        inherited = bench.METHODS["spaars_supe+inherited_critic"].hyperparams(task)
        assert inherited.pop("latent_init_critic") is True
        assert {inherited.pop("offline_reward"), inherited.pop("rnd_coef")} == {"dataset", 0.0}
        critic = bench.METHODS["spaars_supe+awr_window_critic"].hyperparams(task)
        assert {critic.pop("offline_reward"), critic.pop("rnd_coef")} == {"optimistic", 0.1} and inherited == critic
        gate = bench.METHODS["spaars_supe+guarded_gate"].hyperparams(task)
        handover = (gate.pop("gate_latent"), gate.pop("handover_guard"))  # the locomotion gate entry's, as its lockout
        assert handover == ("frozen", True) == (locomotion["gate_latent"], locomotion["handover_guard"])
        assert gate == bench.METHODS["spaars_supe+safe_latent"].hyperparams(task)
        uncharged = bench.METHODS["spaars_supe+guarded_gate_raw_charge"].hyperparams(task)
        assert uncharged.pop("latent_charge_training_only") is True
        assert uncharged == bench.METHODS["spaars_supe+guarded_gate"].hyperparams(task)
        plain_gate = bench.METHODS["spaars_supe+raw_charge_no_novelty"].hyperparams(task)
        assert plain_gate.pop("latent_charge_training_only") is True
        assert {plain_gate.pop("offline_reward"), plain_gate.pop("rnd_coef")} == {"dataset", 0.0}
        assert {uncharged.pop("offline_reward"), uncharged.pop("rnd_coef")} == {"optimistic", 0.1} and plain_gate == uncharged
        greedy = bench.METHODS["spaars_supe+greedy_target"].hyperparams(task)
        assert greedy.pop("gate_target") == "greedy"
        assert greedy == bench.METHODS["spaars_supe+raw_charge_no_novelty"].hyperparams(task)
        thompson = bench.METHODS["spaars_supe+thompson_gate"].hyperparams(task)
        popped = (thompson.pop("gate_exploration"), thompson.pop("gate_target"), greedy.pop("handover_guard"))
        assert popped == ("thompson", "greedy", True)
        assert thompson == greedy  # the greedy row without the hand-over guard, pi_raw's windows its own
        unanimous = bench.METHODS["spaars_supe+thompson_unanimous"].hyperparams(task)
        assert unanimous.pop("gate_rule") == "unanimous"
        assert unanimous == bench.METHODS["spaars_supe+thompson_gate"].hyperparams(task)  # training is the Thompson row's
        guarded = bench.METHODS["spaars_supe+guarded_unanimous"].hyperparams(task)
        assert (guarded.pop("handover_guard"), guarded.pop("handover_guard_scope")) == (True, "predict")
        assert guarded == bench.METHODS["spaars_supe+thompson_unanimous"].hyperparams(task)
        early = bench.METHODS["spaars_supe+guarded_early"].hyperparams(task)
        assert early.pop("handover_early_pass") is True
        assert early == bench.METHODS["spaars_supe+guarded_unanimous"].hyperparams(task)


def test_the_default_spaars_entry_is_the_measured_ratcheted_arm():
    """spaars_sac.yml's locomotion entries are the first table's with the ratcheted hand-over's settings on, exactly the
    harness row they were measured as, so `train.py --algo spaars_sac` trains what RESULTS.md reports for it."""
    for task in ("hopper-medium", "walker2d-medium"):
        default = bench.METHODS["spaars"].hyperparams(task)
        assert default == bench.METHODS["spaars+accepted_reference"].hyperparams(task)
        assert default != bench.METHODS["spaars+rollback_guard_accepted"].hyperparams(task)  # the default before it
        assert default != bench.METHODS["spaars_unguarded"].hyperparams(task)
        assert default["handover_guard"] is True and default["raw_anchor_target"] == "accepted"
        assert default["handover_reference"] == "accepted"


def test_the_default_gate_entry_is_the_measured_frozen_latent_arm():
    """spaars_gate.yml's locomotion entries are the first table's gate with the safe pieces and pi_z frozen after the
    lockout, exactly the harness row they were measured as (spaars_gate+frozen_latent)."""
    for task in ("hopper-medium", "walker2d-medium"):
        default = bench.METHODS["spaars_gate"].hyperparams(task)
        assert default == bench.METHODS["spaars_gate+frozen_latent"].hyperparams(task)
        assert default != bench.METHODS["spaars_gate_unguarded"].hyperparams(task)
        assert default["variant"] == "gate" and default["gate_latent"] == "frozen" and default["handover_guard"] is True


def test_the_default_maze_gate_entry_is_the_measured_guarded_early_row():
    """spaars_gate.yml's maze2d entries are the paper's SPAARS-SUPE (spaars_gate_unguarded.yml, row spaars_supe) with
    the guarded row's settings, so `train.py -conf hyperparams/spaars_gate.yml` trains what RESULTS.md reports as
    spaars_supe+guarded_early; the paper's entry keeps the settings its finished runs were made with."""
    for task in ("maze2d-medium", "maze2d-large"):
        default = bench.METHODS["spaars_gate"].hyperparams(task)
        row = bench.METHODS["spaars_supe+guarded_early"].hyperparams(task)
        assert row.pop("optimistic_rnd_coef") == 1.0 and default["offline_reward"] == "dataset"  # unread without it
        assert default == row
        paper = bench.METHODS["spaars_supe"].hyperparams(task)
        assert paper["offline_reward"] == "optimistic" and paper["rnd_coef"] == 0.1 and "handover_guard" not in paper
        assert paper["variant"] == "gate" and paper["policy_kwargs"] == "dict(n_critics=5)" and paper["gate_margin"] == 3.0


def test_harness_records_spaars_exit_test_inputs_beside_the_run(tmp_path):
    from sb3_spaars import SPAARS

    space = gym.make("hopper-medium").action_space
    th.manual_seed(0)
    model = SPAARS("MlpPolicy", "hopper-medium", skill_model=CVAE(11, 3, 2, space.low, space.high, hidden=(16,)),
                   learning_starts=50, seed=0, policy_kwargs={"net_arch": [16]})
    model.learn(200)
    callback = bench.BenchmarkCallback.__new__(bench.BenchmarkCallback)  # only the fields write_curriculum reads
    callback.csv_path = tmp_path / "seed0.csv"
    for step in (100, 200, 300, 200):  # the last: a resumed run redoing step 200
        callback.env_steps = step
        callback.write_curriculum(model)
    rows = list(csv.DictReader((tmp_path / "seed0_curriculum.csv").open()))
    assert [int(r["step"]) for r in rows] == [100, 200]
    assert float(rows[-1]["bc_loss_ema"]) == pytest.approx(model.bc_loss_ema) and rows[-1]["epsilon_bc"] == "0.05"


def test_exit_test_plateau_statistics_tell_a_plateau_from_a_trend():
    """benchmarks.exit_test's RND half: a constant signal always passes Definition 1, a signal falling 1% per episode
    never does, and a stationary noisy one (CV 0.1, the hopper model's) passes only part of the time: the test is
    then deciding by chance."""
    from benchmarks.exit_test import plateau_statistics

    constant = plateau_statistics([1.0] * 60, tau=0.01, window=20, ema_coef=0.9)
    assert constant["share_passed"] == 1.0 and constant["checks"] == 40
    falling = plateau_statistics([0.99**i for i in range(60)], tau=0.01, window=20, ema_coef=0.9)
    assert falling["share_passed"] == 0.0
    noisy = plateau_statistics(list(1.0 + 0.1 * np.random.default_rng(0).normal(size=400)), 0.01, 20, 0.9)
    assert 0.05 < noisy["share_passed"] < 0.6 and noisy["relative_change_quantiles"]["50"] > 0.01
    with pytest.raises(ValueError, match="roll out more"):
        plateau_statistics([1.0] * 20, tau=0.01, window=20, ema_coef=0.9)


def test_every_method_draws_in_its_own_colour():
    colors = method_colors()
    assert set(colors) == set(bench.METHODS) and len(set(colors.values())) == len(colors)
