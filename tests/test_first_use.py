"""A fresh clone needs nothing beside it: packaged behaviour policies, datasets made on first use, clear bad-input errors."""

import hashlib
import json
import os
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from sb3_spaars.data import DatasetError, behavior, generate, load_dataset
from sb3_spaars.data.generate import main as generate_main
from sb3_spaars.data.minari_source import minari_dataset_path, minari_root
from sb3_spaars.skills.pretrain import main as pretrain_main
from sb3_spaars.tasks import get_task
from sb3_spaars.zoo import check_train_argv, with_progress_bar

LOCOMOTION_MEDIUM = ["halfcheetah-medium", "hopper-medium", "walker2d-medium"]
TINY_FIRST_USE = ("--n-steps", "400", "--eval-episodes", "1")


@pytest.mark.parametrize("task_id", LOCOMOTION_MEDIUM)
def test_each_packaged_policy_matches_its_provenance_file(task_id):
    assert task_id in behavior.packaged_tasks()
    info = behavior.packaged_policy_info(task_id)
    path = behavior.packaged_policy(task_id)
    assert path is not None and behavior.sha256(path) == info["sha256"]
    assert info["task_id"] == task_id and info["env"].endswith("-v5")
    assert 20 < info["normalized_score"] < 75  # medium: far from random (0) and from expert (100)


def test_a_changed_packaged_zip_is_refused(tmp_path, monkeypatch):
    copy = tmp_path / "policies"
    shutil.copytree(behavior.PACKAGED_DIR, copy)
    with open(copy / "hopper-medium.zip", "ab") as f:
        f.write(b"x")
    monkeypatch.setattr(behavior, "PACKAGED_DIR", copy)
    with pytest.raises(behavior.PackagedPolicyError, match="does not match its provenance file"):
        behavior.packaged_policy("hopper-medium")
    assert behavior.packaged_policy("hopper-expert") is None  # no policy packaged for it: train one


def test_generator_defaults_to_the_packaged_policy():
    assert generate_main(["hopper-medium", "--n-steps", "300", "--eval-episodes", "1"]) == 0
    ds = load_dataset("hopper-medium")
    info = ds.metadata["minari_metadata"]["sb3_spaars"]
    assert info["behavior_policy"].startswith("packaged")
    assert info["behavior_policy_sha256"] == behavior.packaged_policy_info("hopper-medium")["sha256"]
    assert info["behavior_policy_provenance"]["env_steps_trained"] == 170_000
    assert "behavior_train_steps" not in info  # nothing was trained
    assert ds.n_transitions == 300
    # A medium policy, not a random one: its stochastic return is far above a uniform policy's (about 0 normalized).
    assert info["behavior_normalized_score"] > 15


def test_dataset_is_generated_on_first_use(monkeypatch, capsys):
    monkeypatch.delenv("SB3_SPAARS_NO_GENERATE")
    monkeypatch.setattr(generate, "FIRST_USE_ARGS", TINY_FIRST_USE)
    ds = load_dataset("hopper-medium")
    out = capsys.readouterr().out
    assert "no dataset on disk; generating it now" in out and str(minari_dataset_path("sb3_spaars/hopper/medium-v0")) in out
    assert ds.metadata["source"] == "generated" and ds.n_transitions == 400
    assert ds.metadata["minari_metadata"]["sb3_spaars"]["behavior_policy"].startswith("packaged")
    again = load_dataset("hopper-medium")  # on disk now: read, not generated again
    assert "generating" not in capsys.readouterr().out
    np.testing.assert_array_equal(again["actions"], ds["actions"])
    assert not list(minari_root().glob(".staging-*"))  # the staging folder is gone


def test_opting_out_names_the_command(monkeypatch):
    with pytest.raises(DatasetError, match=r"SB3_SPAARS_NO_GENERATE.*python -m sb3_spaars\.data\.generate hopper-medium"):
        load_dataset("hopper-medium")  # conftest sets SB3_SPAARS_NO_GENERATE=1
    monkeypatch.delenv("SB3_SPAARS_NO_GENERATE")
    with pytest.raises(DatasetError, match=r"generate=False.*python -m sb3_spaars\.data\.generate walker2d-medium"):
        load_dataset("walker2d-medium", generate=False)
    assert not minari_dataset_path("sb3_spaars/walker2d/medium-v0").exists()


def test_a_task_without_a_packaged_policy_keeps_the_clear_error(monkeypatch):
    monkeypatch.delenv("SB3_SPAARS_NO_GENERATE")
    with pytest.raises(DatasetError, match="D4RL/kitchen/mixed-v2"):
        load_dataset("kitchen-mixed")
    with pytest.raises(DatasetError, match="python -m sb3_spaars.data.generate hopper-expert"):
        load_dataset("hopper-expert")  # generatable, but it needs a behaviour training: the user runs it


def test_two_concurrent_first_uses_make_one_dataset():
    """This process holds the generation lock; a second asks for the dataset, waits, and reuses the one made here."""
    script = textwrap.dedent(
        f"""
        import hashlib
        import sb3_spaars.data.generate as generate
        from sb3_spaars.data import load_dataset
        generate.FIRST_USE_ARGS = {TINY_FIRST_USE!r}
        ds = load_dataset("hopper-medium")
        print("ACTIONS", hashlib.sha256(ds["actions"].tobytes()).hexdigest(), flush=True)
        """
    )
    env = {k: v for k, v in os.environ.items() if k != "SB3_SPAARS_NO_GENERATE"}
    task = get_task("hopper-medium")
    with generate.generation_lock(task):
        other = subprocess.Popen([sys.executable, "-c", script], env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        seen = []
        while not any("waiting for it" in line for line in seen):
            line = other.stdout.readline()
            assert line, f"the second process ended without waiting: {seen}"
            seen.append(line)
        generate.generate(generate.parse_args(["hopper-medium", *TINY_FIRST_USE]))  # the first use, under the lock
    rest = other.communicate(timeout=300)[0]
    assert other.returncode == 0 and "generating it now" not in rest
    ours = load_dataset("hopper-medium", verbose=0)
    assert f"ACTIONS {hashlib.sha256(ours['actions'].tobytes()).hexdigest()}" in rest  # it read the dataset made here
    assert not list(minari_root().glob(".staging-*"))


def test_a_failed_generation_leaves_the_existing_dataset_alone():
    assert generate_main(["hopper-random", "--n-steps", "200", "--n-envs", "2"]) == 0
    path = minari_dataset_path("sb3_spaars/hopper/random-v0")
    before = load_dataset("hopper-random")["actions"].copy()
    with pytest.raises(RuntimeError, match="interrupted"), generate.staged_dataset("sb3_spaars/hopper/random-v0") as staged:
        staged.mkdir(parents=True)
        (staged / "half-written").write_text("")
        raise RuntimeError("interrupted")
    assert not (path / "half-written").exists() and not list(minari_root().glob(".staging-*"))
    np.testing.assert_array_equal(load_dataset("hopper-random")["actions"], before)


def test_overwrite_replaces_only_once_the_new_dataset_is_written():
    assert generate_main(["hopper-random", "--n-steps", "200", "--n-envs", "2"]) == 0
    first = load_dataset("hopper-random")
    assert generate_main(["hopper-random", "--n-steps", "300", "--n-envs", "2", "--seed", "1", "--overwrite"]) == 0
    second = load_dataset("hopper-random")
    assert second.n_transitions == 300 and first.n_transitions == 200
    meta = json.loads((minari_dataset_path("sb3_spaars/hopper/random-v0") / "data" / "metadata.json").read_text())
    assert meta["dataset_id"] == "sb3_spaars/hopper/random-v0"


def test_missing_behavior_policy_names_the_path_as_given(capsys):
    assert generate_main(["hopper-medium", "--behavior-policy", "nope.zip", "--n-steps", "10"]) == 2
    err = capsys.readouterr().err
    assert "--behavior-policy nope.zip: no such file" in err and "nope.zip.zip" not in err


@pytest.mark.parametrize(
    "run, argv",
    [
        (pretrain_main, ["hopper-medium", "--steps", "-5"]),
        (pretrain_main, ["hopper-medium", "--steps", "0"]),
        (generate_main, ["hopper-medium", "--n-steps", "0"]),
        (check_train_argv, ["--algo", "spaars_sac", "--env", "hopper-medium", "-n", "-5"]),
        (check_train_argv, ["--algo", "spaars_sac", "--env", "hopper-medium", "--n-timesteps=0"]),
    ],
)
def test_non_positive_step_counts_are_argument_errors(run, argv, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exc:
        run(argv)
    assert exc.value.code == 2
    assert "must be a positive integer" in capsys.readouterr().err
    assert not (tmp_path / "logs").exists()  # nothing trained, nothing written


def test_train_shows_a_progress_bar_unless_told_not_to():
    assert with_progress_bar(["--algo", "sac"]) == ["--algo", "sac", "--progress"]
    assert with_progress_bar(["--algo", "sac", "--no-progress"]) == ["--algo", "sac"]
    assert with_progress_bar(["--progress"]) == ["--progress"]
    check_train_argv(["--algo", "sac", "-n", "3000"])  # a positive count passes
