"""``benchmarks.peer``: this project's IQL beside d3rlpy's on the same data, evaluated by the same code."""

import argparse
import csv
import json
import os
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from benchmarks import peer
from sb3_spaars.data import OfflineDataset
from sb3_spaars.iql import IQL


def episodes_dataset(lengths=(5, 7, 4), seed=0, close_last=False, falls=1):
    """Hopper-shaped episodes of the given lengths: the first ``falls`` fall (terminal), the rest time out, the last
    maybe open."""
    rng = np.random.default_rng(seed)
    n = sum(lengths)
    terminals, timeouts = np.zeros(n, dtype=bool), np.zeros(n, dtype=bool)
    ends = np.cumsum(lengths) - 1
    terminals[ends[:falls]] = True
    timeouts[ends[falls:-1]] = True
    timeouts[ends[-1]] = close_last
    return OfflineDataset(
        rng.normal(size=(n, 11)).astype(np.float32),
        rng.uniform(-1, 1, (n, 3)).astype(np.float32),
        rng.normal(size=n).astype(np.float32),
        rng.normal(size=(n, 11)).astype(np.float32),
        terminals,
        timeouts,
        metadata={"source": "test"},
    )


def test_export_keeps_the_transitions_and_closes_an_open_last_episode(tmp_path):
    dataset = episodes_dataset()
    data = np.load(peer.export_dataset(dataset, tmp_path / "d.npz"))
    for key in ("observations", "actions", "rewards", "terminals"):
        np.testing.assert_array_equal(data[key], dataset[key])
    assert data["timeouts"].tolist() == [*dataset["timeouts"][:-1].tolist(), True]  # d3rlpy needs every episode ended
    closed = episodes_dataset(close_last=True)
    np.testing.assert_array_equal(np.load(peer.export_dataset(closed, tmp_path / "c.npz"))["timeouts"], closed["timeouts"])


def test_export_keeps_a_fall_on_the_time_limits_last_step_terminal_only(tmp_path):
    dataset = episodes_dataset(close_last=True)
    both = dataset.episode_ends[0] - 1  # the first episode falls on its last step, which is also its time limit
    dataset["timeouts"][both] = True
    data = np.load(peer.export_dataset(dataset, tmp_path / "d.npz"))
    assert data["terminals"][both] and not data["timeouts"][both]  # d3rlpy refuses both at once
    assert not np.any(data["terminals"] & data["timeouts"]) and data["timeouts"].sum() == dataset["timeouts"].sum() - 1


class Linear(th.nn.Module):
    def forward(self, obs: th.Tensor) -> th.Tensor:
        return th.tanh(obs[:, :3])


def test_a_torchscript_policy_is_evaluated_on_the_seeded_starts_as_by_hand(tmp_path):
    from benchmarks.run import evaluation_env

    path = tmp_path / "policy.pt"
    th.jit.trace(Linear(), th.zeros(1, 11)).save(str(path))
    policy = peer.TorchScriptPolicy(path)
    score = peer.evaluate(policy, "hopper-medium", evaluation_env(gym.make("hopper-medium"), 3, 0), episodes=2)

    env = evaluation_env(gym.make("hopper-medium"), 3, 0)  # the same starts, played here step by step
    returns = []
    for _ in range(2):
        obs, _ = env.reset()
        total, done = 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(np.tanh(obs[:3]))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    assert score["return"] == pytest.approx(np.mean(returns), rel=1e-5)
    assert score["return_std"] == pytest.approx(np.std(returns), rel=1e-4, abs=1e-4)


def args_for(tmp_path, steps=20, overwrite=False):
    return argparse.Namespace(steps=steps, eval_every=10, eval_episodes=1, out=tmp_path / "out", overwrite=overwrite)


def test_project_iql_run_writes_each_evaluation_and_keeps_a_finished_run(tmp_path, capsys):
    dataset = episodes_dataset(lengths=(300, 200))
    csv_path = peer.run_one("sb3_spaars", "hopper-medium", 0, args_for(tmp_path), dataset, None, None)
    rows = list(csv.DictReader(csv_path.open()))
    assert [int(r["step"]) for r in rows] == [10, 20] and tuple(rows[0]) == peer.COLUMNS
    record = json.loads(csv_path.with_suffix(".json").read_text())
    assert (record["status"], record["implementation"], record["steps"], record["n_transitions"]) == (
        "finished",
        "sb3_spaars",
        20,
        500,
    )
    assert "--impl sb3_spaars" in record["command"] and record["commit"]
    before = csv_path.stat().st_mtime_ns
    peer.run_one("sb3_spaars", "hopper-medium", 0, args_for(tmp_path), dataset, None, None)
    assert csv_path.stat().st_mtime_ns == before and "kept" in capsys.readouterr().out
    with pytest.raises(FileExistsError, match="--overwrite"):  # other settings never replace a finished run silently
        peer.run_one("sb3_spaars", "hopper-medium", 0, args_for(tmp_path, steps=30), dataset, None, None)
    peer.run_one("sb3_spaars", "hopper-medium", 0, args_for(tmp_path, steps=30, overwrite=True), dataset, None, None)
    assert [int(r["step"]) for r in csv.DictReader(csv_path.open())] == [10, 20, 30]
    cosine = peer.run_one("sb3_spaars_cosine", "hopper-medium", 0, args_for(tmp_path), dataset, None, None)
    assert cosine.name == "iql_sb3_spaars_cosine_seed0.csv"  # its own files, beside the constant-rate run's
    details = json.loads(cosine.with_suffix(".json").read_text())["details"]["hyperparams"]
    assert details["offline_actor_schedule"] == "'cosine'" and details["offline_steps"] == "20"
    sigmoid = peer.run_one("sb3_spaars_sigmoid_std", "hopper-medium", 0, args_for(tmp_path), dataset, None, None)
    details = json.loads(sigmoid.with_suffix(".json").read_text())["details"]["hyperparams"]
    assert "'log_std_form': 'sigmoid'" in details["policy_kwargs"] and "offline_actor_schedule" not in details
    both = peer.run_one("sb3_spaars_d3rlpy_actor", "hopper-medium", 0, args_for(tmp_path), dataset, None, None)
    details = json.loads(both.with_suffix(".json").read_text())["details"]["hyperparams"]
    assert "'log_std_form': 'sigmoid'" in details["policy_kwargs"] and details["offline_actor_schedule"] == "'cosine'"
    v_before = peer.run_one("sb3_spaars_v_before", "hopper-medium", 0, args_for(tmp_path), dataset, None, None)
    assert json.loads(v_before.with_suffix(".json").read_text())["details"]["hyperparams"]["q_target_value"] == "'pre_update'"
    matched = peer.run_one("sb3_spaars_d3rlpy_settings", "hopper-medium", 0, args_for(tmp_path), dataset, None, None)
    details = json.loads(matched.with_suffix(".json").read_text())["details"]["hyperparams"]
    assert details["q_target_value"] == "'pre_update'" and details["offline_actor_schedule"] == "'cosine'"
    assert "'log_std_form': 'sigmoid'" in details["policy_kwargs"]


def test_the_float_order_arm_trains_the_matched_arm_with_d3rlpys_rounding_only_while_it_trains():
    dataset = episodes_dataset(lengths=(300, 200), falls=1)
    original, weights, patched = IQL.td_target, {}, {}

    def keep(arm):
        def evaluate_at(model, step):
            patched[arm] = IQL.td_target is not original  # the patch is on while the arm trains and evaluates
            weights[arm] = [p.detach().clone() for p in model.policy.parameters()]

        return evaluate_at

    for arm in ("sb3_spaars_d3rlpy_settings", "sb3_spaars_d3rlpy_float_order"):
        peer.train_project_iql("hopper-medium", 0, 30, 30, dataset, keep(arm), arm)
        assert IQL.td_target is original  # ... and off again after
    assert patched == {"sb3_spaars_d3rlpy_settings": False, "sb3_spaars_d3rlpy_float_order": True}
    pairs = list(zip(weights["sb3_spaars_d3rlpy_settings"], weights["sb3_spaars_d3rlpy_float_order"], strict=True))
    assert any(not th.equal(a, b) for a, b in pairs)  # the rounding differs ...
    # ... and little else: Adam's epsilon meets the critic loss's missing 0.5 on the first step (8e-4 of a weight's scale)
    assert all(float((a - b).abs().max() / b.abs().max()) < 1e-2 for a, b in pairs)


def test_a_runs_record_names_the_commit_it_started_from_when_head_moves_during_it(tmp_path, monkeypatch):
    import sb3_spaars.provenance as prov

    heads = iter(["started-here", "moved-on", "moved-on", "moved-on", "moved-on"])  # a commit lands while it trains
    monkeypatch.setattr(prov, "git_commit", lambda: next(heads))
    dataset = episodes_dataset(lengths=(300, 200))
    csv_path = peer.run_one("sb3_spaars", "hopper-medium", 0, args_for(tmp_path), dataset, None, None)
    record = json.loads(csv_path.with_suffix(".json").read_text())
    assert record["status"] == "finished" and record["commit"] == "started-here"


def test_a_run_cut_off_keeps_its_provenance_and_is_not_overwritten_without_asking(tmp_path, monkeypatch):
    dataset = episodes_dataset(lengths=(300, 200))
    real_evaluate, calls = peer.evaluate, []

    def interrupted_at_the_second(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # what a person's Ctrl-C or an environment restart leaves behind
        return real_evaluate(*a, **k)

    monkeypatch.setattr(peer, "evaluate", interrupted_at_the_second)
    with pytest.raises(KeyboardInterrupt):
        peer.run_one("sb3_spaars", "hopper-medium", 0, args_for(tmp_path), dataset, None, None)
    monkeypatch.setattr(peer, "evaluate", real_evaluate)
    csv_path = tmp_path / "out" / "hopper-medium" / "iql_sb3_spaars_seed0.csv"
    record = json.loads(csv_path.with_suffix(".json").read_text())
    assert (record["status"], record["last_step"], record["steps"]) == ("running", 10, 20) and record["commit"]
    assert [int(r["step"]) for r in csv.DictReader(csv_path.open())] == [10]
    with pytest.raises(FileExistsError, match=r"unfinished run .*step 10 of 20.*--overwrite"):
        peer.run_one("sb3_spaars", "hopper-medium", 0, args_for(tmp_path), dataset, None, None)
    assert peer.summarize(tmp_path / "out") == {}  # an unfinished run is not averaged as if it were one
    csv_path.with_suffix(".json").unlink()
    with pytest.raises(FileExistsError, match="no record beside it"):
        peer.run_one("sb3_spaars", "hopper-medium", 0, args_for(tmp_path), dataset, None, None)
    peer.run_one("sb3_spaars", "hopper-medium", 0, args_for(tmp_path, overwrite=True), dataset, None, None)
    record = json.loads(csv_path.with_suffix(".json").read_text())
    assert (record["status"], record["last_step"]) == ("finished", 20)
    assert [int(r["step"]) for r in csv.DictReader(csv_path.open())] == [10, 20]


def test_summary_takes_each_seeds_last_five_and_a_t_interval_over_seeds(tmp_path):
    folder = tmp_path / "hopper-medium"
    folder.mkdir()
    for seed, curve in ((0, [0, 0, 10, 20, 30, 40, 50]), (1, [0, 0, 20, 30, 40, 50, 60]), (2, [9] * 7)):
        peer.write_csv(
            folder / f"iql_d3rlpy_seed{seed}.csv",
            [{"step": 10 * (i + 1), "normalized": v, "return": v, "return_std": 0, "wall_s": 0} for i, v in enumerate(curve)],
        )
        status = "finished" if seed < 2 else "running"  # an unfinished run does not count
        (folder / f"iql_d3rlpy_seed{seed}.json").write_text(json.dumps({"status": status, "seed": seed}))
    (tmp_path / "walker2d-medium").mkdir()  # a task with no finished run yet: no row
    summary = peer.summarize(tmp_path)
    row = summary["hopper-medium"]["d3rlpy"]
    assert row["seeds"] == [0, 1] and row["last5_per_seed"] == [30.0, 40.0] and row["mean"] == pytest.approx(35.0)
    assert row["ci95"] == pytest.approx(12.706 * np.std([30, 40], ddof=1) / np.sqrt(2), rel=1e-3)
    assert "sb3_spaars" not in summary["hopper-medium"] and list(summary) == ["hopper-medium"]
    assert "| hopper-medium | 35.0 ± 63.5 (n=2) | - | - | - | - | - | - | - | 0, 1 |" in (tmp_path / "summary.md").read_text()

    # one finished seed has no interval: the table says so instead of printing a zero-width one
    peer.write_csv(
        folder / "iql_sb3_spaars_seed1.csv", [{"step": 10, "normalized": 12.0, "return": 0, "return_std": 0, "wall_s": 0}]
    )
    (folder / "iql_sb3_spaars_seed1.json").write_text(json.dumps({"status": "finished", "seed": 1}))
    assert peer.summarize(tmp_path)["hopper-medium"]["sb3_spaars"]["ci95"] is None
    assert (
        "| hopper-medium | 35.0 ± 63.5 (n=2) | 12.0 (seed 1 only) | - | - | - | - | - | - | 0, 1 |"
        in (tmp_path / "summary.md").read_text()
    )


def test_paired_differences_take_only_the_seeds_both_finished_and_tighten_a_consistent_gap(tmp_path):
    folder = tmp_path / "hopper-medium"
    folder.mkdir()

    def finished(impl, seed, score):
        rows = [{"step": 10 * (i + 1), "normalized": score, "return": 0, "return_std": 0, "wall_s": 0} for i in range(5)]
        peer.write_csv(folder / f"iql_{impl}_seed{seed}.csv", rows)
        (folder / f"iql_{impl}_seed{seed}.json").write_text(json.dumps({"status": "finished", "seed": seed}))

    for seed, score in ((0, 50.0), (1, 70.0), (2, 60.0)):
        finished("d3rlpy", seed, score)
    for seed, score in ((0, 40.0), (1, 61.0), (3, 99.0)):  # seed 3 has no d3rlpy run to pair with
        finished("sb3_spaars", seed, score)
    summary = peer.summarize(tmp_path)
    paired = json.loads((tmp_path / "summary.json").read_text())["paired"]["hopper-medium"]
    assert list(paired) == ["sb3_spaars"]  # an arm with no run has no row
    row = paired["sb3_spaars"]
    assert row["seeds"] == [0, 1] and row["differences"] == [-10.0, -9.0] and row["mean"] == pytest.approx(-9.5)
    assert row["ci95"] == pytest.approx(12.706 * np.std([-10, -9], ddof=1) / np.sqrt(2), rel=1e-3)
    # the unpaired intervals overlap widely; the paired one excludes 0
    unpaired = summary["hopper-medium"]
    assert unpaired["d3rlpy"]["ci95"] > 20 and row["mean"] + row["ci95"] < 0
    assert "| hopper-medium | sb3_spaars IQL | 0, 1 | -10.0, -9.0 | -9.5 ± 6.4 |" in (tmp_path / "summary.md").read_text()

    # the unpaired test takes every seed of each side, seed 3 included: (40 + 61 + 99) / 3 - 60, and its p counts the
    # splits of the six scores whose means differ at least as much (of C(6, 3) = 20)
    row = json.loads((tmp_path / "summary.json").read_text())["unpaired"]["hopper-medium"]["sb3_spaars"]
    assert (row["seeds"], row["reference_seeds"]) == ([0, 1, 3], [0, 1, 2])
    assert row["difference"] == pytest.approx(200 / 3 - 60)
    assert row["p"] == pytest.approx(16 / 20)  # the three-score sums >= 200 or <= 180
    assert row["p_floor"] == pytest.approx(2 / 20)
    assert (
        "| hopper-medium | sb3_spaars IQL | 0, 1, 3 | 0, 1, 2 | +6.7 | 0.800 | 0.100 |"
        in (tmp_path / "summary.md").read_text()
    )


def test_permutation_p_is_exact_and_smallest_where_the_groups_do_not_overlap():
    # four against four, every score of one side above the other's: 2 of the C(8, 4) = 70 splits are as extreme
    assert peer.permutation_p([54.3, 71.4, 60.9, 49.5], [45.1, 47.3, 28.8, 38.0]) == pytest.approx(2 / 70)
    assert peer.permutation_p([1.0, 2.0, 3.0], [1.0, 2.0, 3.0]) == 1.0  # no difference: every split at least as extreme
    # one overlap: the observed split, the more extreme one with 47.0 and 49.5 swapped, and their mirrors: 4 of 70
    assert peer.permutation_p([54.3, 71.4, 60.9, 47.0], [49.5, 46.0, 28.8, 38.0]) == pytest.approx(4 / 70)
    # groups of different sizes have no mirror split: the floor is the observed split alone
    assert peer.permutation_p([10.0, 11.0], [0.0, 1.0, 2.0]) == pytest.approx(1 / 10) == peer.permutation_floor(2, 3)
    assert peer.permutation_floor(4, 4) == pytest.approx(2 / 70)
    with pytest.raises(ValueError, match="both sides"):
        peer.permutation_p([], [1.0])


def test_unknown_task_and_steps_off_the_evaluation_grid_are_refused(capsys):
    with pytest.raises(SystemExit):
        peer.main(["iql", "hoper-medium", "--impl", "sb3_spaars"])
    assert "unknown task 'hoper-medium'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        peer.main(["iql", "hopper-medium", "--steps", "15", "--eval-every", "10"])
    assert "not a multiple" in capsys.readouterr().err


VENV = Path(os.environ.get("SB3_SPAARS_PEER_VENV", Path(__file__).resolve().parents[1] / peer.DEFAULT_VENV))


@pytest.mark.skipif(
    not (VENV / "bin" / "python").exists(), reason=f"d3rlpy's venv {VENV} is not made (benchmarks.peer makes it)"
)
def test_d3rlpy_trains_in_its_venv_and_its_policies_play_here(tmp_path, monkeypatch):
    monkeypatch.setattr(peer, "POLICY_DIR", tmp_path / "policies")
    dataset = episodes_dataset(lengths=(300, 200))
    data = peer.export_dataset(dataset, tmp_path / "d.npz")
    csv_path = peer.run_one("d3rlpy", "hopper-medium", 0, args_for(tmp_path), dataset, VENV / "bin" / "python", data)
    rows = list(csv.DictReader(csv_path.open()))
    assert [int(r["step"]) for r in rows] == [10, 20] and all(float(r["return"]) > 0 for r in rows)
    record = json.loads(csv_path.with_suffix(".json").read_text())
    assert record["details"]["d3rlpy"] == "2.8.1" and record["details"]["settings"]["expectile"] == 0.7
