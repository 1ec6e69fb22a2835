"""The rl-zoo3 front end end to end: train.py's evaluation and run records, YAML checks, enjoy.py's video, -optimize, plots."""

import json
import re
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import optuna
import pytest
import yaml

import sb3_spaars
from sb3_spaars import rendering
from sb3_spaars.data.generate import main as generate_main
from sb3_spaars.plot import Run, aggregate, confidence_band, difference_band, load_runs, plot_logdir
from sb3_spaars.skills import CVAE
from sb3_spaars.zoo import HYPERPARAMS_DIR, HyperparameterError, load_hyperparams

ROOT = Path(__file__).resolve().parent.parent

TINY_SPAARS = (
    "  policy: 'MlpPolicy'\n"
    "  learning_starts: 50\n"
    "  batch_size: 64\n"
    "  max_phase1_steps: 150\n"
    "  alpha_steps: 100\n"
    "  policy_kwargs: 'dict(net_arch=[16])'\n"
)


def tiny_spaars_conf(tmp_path, n_timesteps, extra=""):
    space = gym.make("hopper-medium").action_space
    CVAE(11, 3, 2, space.low, space.high, hidden=(16,)).save(tmp_path / "cvae.pt")
    conf = tmp_path / "spaars_sac.yml"
    conf.write_text(f"hopper-medium:\n  n_timesteps: {n_timesteps}\n  skill_model: '{tmp_path / 'cvae.pt'}'\n" + TINY_SPAARS + extra)
    return conf


def zoo(script, *args, cwd, check=True):
    out = subprocess.run([sys.executable, str(ROOT / script), *args], cwd=cwd, capture_output=True, text=True, timeout=600)
    if check and out.returncode != 0:
        raise AssertionError(f"{script} failed:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}")
    return out


def test_every_shipped_yaml_entry_passes_the_key_check():
    checked = set()
    algo_of = {"latent_sac": "sac", "spaars_gate": "spaars_sac", "spaars_gate_unguarded": "spaars_sac", "spaars_paper": "spaars_sac",
               "spaars_unguarded": "spaars_sac"}
    for conf in HYPERPARAMS_DIR.glob("*.yml"):
        algo = algo_of.get(conf.stem, conf.stem)
        for task in yaml.safe_load(conf.read_text()):
            if task in sb3_spaars.TASKS:
                hyperparams = load_hyperparams(algo, task, conf)  # raises HyperparameterError on a wrong key
                assert hyperparams["policy"] == "MlpPolicy" and hyperparams["n_timesteps"] > 0
                checked.add((conf.stem, task))
    # Every file the benchmark harness uses has its two tasks, and SPAARS has the OPAL tasks too.
    for stem in ("sac", "latent_sac", "rlpd", "iql", "spaars_sac", "spaars_unguarded", "spaars_gate", "spaars_gate_unguarded",
                 "spaars_paper"):
        assert {(stem, "hopper-medium"), (stem, "walker2d-medium")} <= checked
    assert {("spaars_sac", t) for t in ("kitchen-mixed", "antmaze-medium-play", "antmaze-large-play")} <= checked
    mazes = ("maze2d-umaze", "maze2d-medium", "maze2d-large")  # SPAARS-SUPE's, schedule and gate, beside SUPE's
    assert {(stem, t) for stem in ("spaars_sac", "spaars_gate", "supe") for t in mazes} <= checked


def test_yaml_typo_fails_with_the_keys_name(tmp_path):
    conf = tiny_spaars_conf(tmp_path, 100, extra="  plateau_taus: 0.01\n")
    with pytest.raises(HyperparameterError, match="unknown hyperparameter 'plateau_taus'.*Did you mean 'plateau_tau'"):
        load_hyperparams("spaars_sac", "hopper-medium", conf)
    out = zoo("train.py", "--algo", "spaars_sac", "--env", "hopper-medium", "-conf", str(conf), "-f", str(tmp_path / "logs"),
              cwd=tmp_path, check=False)
    assert out.returncode != 0
    assert "unknown hyperparameter 'plateau_taus'" in out.stderr and "TypeError" not in out.stderr
    assert not (tmp_path / "logs" / "spaars_sac" / "hopper-medium_1" / "hopper-medium.zip").exists()


def test_train_reports_normalized_score_records_the_dataset_and_plots(tmp_path):
    # A tiny dataset generated with D4RL's protocol, which SPAARS seeds its buffer with (offline_data: true).
    assert generate_main(["hopper-medium", "--n-steps", "1000", "--n-envs", "2", "--train-steps", "300", "--learning-starts", "100",
                          "--eval-freq", "300", "--eval-episodes", "1", "--net-arch", "8"]) == 0
    conf = tiny_spaars_conf(tmp_path, 400, extra="  offline_data: true\n")
    logs = tmp_path / "logs"
    out = zoo("train.py", "--algo", "spaars_sac", "--env", "hopper-medium", "-conf", str(conf), "-f", str(logs),
              "--eval-freq", "200", "--eval-episodes", "2", "--seed", "1", "--save-freq", "200", "--tensorboard-log", str(tmp_path / "tb"),
              "--device", "cpu", "--progress", cwd=tmp_path).stdout
    run = logs / "spaars_sac" / "hopper-medium_1"
    assert (run / "hopper-medium.zip").is_file() and (run / "hopper-medium" / "config.yml").is_file()
    assert sorted(p.name for p in run.glob("rl_model_*_steps.zip")) == ["rl_model_200_steps.zip", "rl_model_400_steps.zip"]
    events = list((tmp_path / "tb").rglob("events.out.tfevents.*"))
    assert events and any(b"eval/normalized_score" in e.read_bytes() for e in events)
    # The normalized score printed is D4RL's formula applied to the evaluation's mean return.
    evaluations = np.load(run / "evaluations.npz")
    expected = sb3_spaars.get_normalized_score("hopper-medium", evaluations["results"].mean(axis=1))
    assert list(evaluations["timesteps"]) == [200, 400]
    for score in expected:
        assert f"normalized score={score:.2f}" in out
    record = json.loads((run / "hopper-medium" / "dataset.json").read_text())
    assert record["replay_buffer_dataset"]["dataset_id"] == "sb3_spaars/hopper/medium-v0"
    assert "NOT D4RL's data" in record["provenance"]["protocol"]
    internals = np.genfromtxt(run / "internals.csv", delimiter=",", names=True)
    assert list(internals["phase"]) == sorted(internals["phase"]) and internals["phase"][-1] == 3  # phases 1 -> 2 -> 3 by 400 steps
    # The plot reads the run folder back: one curve, one internals figure, both non-blank.
    runs = load_runs(logs)
    assert [(r.task, r.method) for r in runs] == [("hopper-medium", "spaars_sac")]
    np.testing.assert_allclose(runs[0].normalized, expected)
    pngs = plot_logdir(logs, tmp_path / "plots")
    assert sorted(p.name for p in pngs) == ["curves_hopper-medium.png", "internals_hopper-medium.png"]
    import matplotlib.image

    assert all(matplotlib.image.imread(p).std() > 0.01 for p in pngs)
    rollout = zoo("enjoy.py", "--algo", "spaars_sac", "--env", "hopper-medium", "-f", str(logs), "-n", "300", "--no-render",
                  "--deterministic", cwd=tmp_path).stdout
    assert_rollout_score(rollout, "hopper-medium")


def assert_rollout_score(out: str, task: str) -> None:
    """enjoy.py's last line gives the rollout's mean return and that return's D4RL normalized score."""
    match = re.search(r"return (-?[0-9.]+)(?: \+/- [0-9.]+)?, normalized score (-?[0-9.]+) \(D4RL scale\)", out)
    assert match, out[-500:]
    mean_return, score = map(float, match.groups())
    assert mean_return != 0.0 and score == pytest.approx(float(sb3_spaars.get_normalized_score(task, mean_return)), abs=0.011)


def test_enjoy_records_a_video_whose_frames_change(tmp_path):
    logs = tmp_path / "logs"
    zoo("train.py", "--algo", "sac", "--env", "hopper-medium", "-n", "200", "-f", str(logs), "--eval-freq", "-1",
        "-params", "learning_starts:100", "policy_kwargs:dict(net_arch=[8])", cwd=tmp_path)
    out = zoo("enjoy.py", "--algo", "sac", "--env", "hopper-medium", "-f", str(logs), "-n", "60", "--record", cwd=tmp_path).stdout
    videos = list((logs / "sac" / "hopper-medium_1" / "videos").glob("*.mp4"))
    assert len(videos) == 1
    import imageio.v2 as imageio

    frames = np.stack([frame for frame in imageio.get_reader(videos[0], format="ffmpeg")])  # list() would ask len(): inf
    assert frames.shape[0] >= 30 and frames.shape[-1] == 3
    assert np.abs(np.diff(frames.astype(np.int16), axis=0)).max() > 0  # the hopper moves: not one frame repeated
    assert_rollout_score(out, "hopper-medium")


def test_optimize_two_trials_share_a_sqlite_study(tmp_path):
    conf = tiny_spaars_conf(tmp_path, 200)
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    zoo("train.py", "--algo", "spaars_sac", "--env", "hopper-medium", "-conf", str(conf), "-f", str(tmp_path / "logs"),
        "-optimize", "--n-trials", "2", "--n-jobs", "1", "--storage", storage, "--study-name", "tiny", "--eval-episodes", "1",
        "--no-optim-plots", "--sampler", "random", "--pruner", "none", cwd=tmp_path)
    study = optuna.load_study(study_name="tiny", storage=storage)
    assert len(study.trials) == 2
    assert all(t.state == optuna.trial.TrialState.COMPLETE for t in study.trials)
    assert {"rnd_coef", "epsilon_bc", "plateau_tau", "gate_margin"} <= set(study.trials[0].params)


def test_confidence_band_is_the_student_t_interval():
    mean, half = confidence_band([[0.0, 10.0], [2.0, 10.0]])
    np.testing.assert_allclose(mean, [1.0, 10.0])
    np.testing.assert_allclose(half, [12.706, 0.0])  # t(0.975, 1) * sd / sqrt(2) with sd = sqrt(2)
    assert confidence_band([[3.0, 4.0]])[1].tolist() == [0.0, 0.0]


def test_difference_band_is_welchs_interval():
    diff, half = difference_band([1.0, 2.0, 3.0], [4.0, 5.0, 6.0])
    assert diff == -3.0
    assert abs(half - 2.776 * np.sqrt(2 / 3)) < 1e-9  # equal variances 1, n = 3 each: Welch's dof is exactly 4
    diff, half = difference_band([10.0, 12.0], [20.0, 30.0])  # dof 1.08, rounded down to 1: the interval errs wide
    assert abs(half - 12.706 * np.sqrt(1 + 25)) < 1e-9
    assert difference_band([1.0], [4.0, 5.0]) is None  # one seed: no interval
    assert difference_band([100.0, 100.0], [90.0, 90.0]) == (10.0, 0.0)


def test_curves_keep_a_run_extended_past_the_others():
    short = Run("hopper-medium", "spaars", "spaars/seed0", np.array([0.0, 10.0]), np.array([0.0, 20.0]))
    long = Run("hopper-medium", "spaars", "spaars/seed1", np.array([0.0, 10.0, 20.0]), np.array([2.0, 30.0, 50.0]))
    steps, mean, half, counts = aggregate([short, long])
    assert steps.tolist() == [0.0, 10.0, 20.0] and counts.tolist() == [2, 2, 1]
    np.testing.assert_allclose(mean, [1.0, 25.0, 50.0])  # past the short run's end, the long run alone
    assert half[-1] == 0.0 and half[1] > 0.0


def test_rendering_picks_a_working_backend_or_names_the_package(monkeypatch):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    # Earlier tests may have rendered in this process; enjoy.py chooses before any OpenGL import, as if fresh.
    monkeypatch.delitem(sys.modules, "OpenGL", raising=False)
    assert rendering.choose_mujoco_gl() in rendering.BACKENDS
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.setattr(rendering, "BACKENDS", {"no-such-backend": "libegl1"})
    with pytest.raises(rendering.RenderingError, match="libegl1"):
        rendering.choose_mujoco_gl()


def test_enjoy_takes_its_recording_flags_out_and_lists_them_in_its_help(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(sys, "argv", list(sys.argv))  # enjoy_main hands rl-zoo3 its argv through sys.argv
    from sb3_spaars.recording import enjoy_main, run_folder, split_recording_args

    ours, rest = split_recording_args(["--algo", "sac", "--env", "hopper-medium", "--video-folder", "v", "-n", "5", "--record"])
    assert ours.record and ours.video_folder == "v" and rest == ["--algo", "sac", "--env", "hopper-medium", "-n", "5"]
    (tmp_path / "sac" / "hopper-medium_2").mkdir(parents=True)
    assert run_folder(str(tmp_path), "sac", "hopper-medium", 0) == tmp_path / "sac" / "hopper-medium_2"  # the latest run
    assert run_folder(str(tmp_path), "sac", "hopper-medium", -1) == tmp_path / "sac"  # rl-zoo3's "saved in <folder>/<algo>"
    with pytest.raises(SystemExit) as exc:
        enjoy_main(["--help"])
    assert exc.value.code == 0  # help, not an argument error
    out = capsys.readouterr().out
    assert "--record" in out and "--video-folder" in out and "--load-best" in out  # ours, then rl-zoo3's
