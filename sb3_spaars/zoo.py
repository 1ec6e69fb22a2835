"""Running rl-zoo3's own command lines with this package's tasks, algorithms and hyperparameter files.

rl-zoo3 has no plugin hook: ``train.py`` and ``enjoy.py`` import this module, which registers the task ids,
adds this package's algorithms to ``rl_zoo3.ALGOS`` (and their ``-optimize`` samplers, the pattern SBX uses)
and patches three of ``ExperimentManager``'s steps: YAML entries are checked key by key, evaluations also
report the D4RL normalized score, and the run folder records the dataset the run used.
"""

from __future__ import annotations

import argparse
import difflib
import inspect
import json
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from rl_zoo3 import ALGOS
from rl_zoo3 import exp_manager as zoo_exp_manager
from rl_zoo3.exp_manager import ExperimentManager
from rl_zoo3.hyperparams_opt import HYPERPARAMS_CONVERTER, HYPERPARAMS_SAMPLER
from rl_zoo3.utils import get_wrapper_class
from stable_baselines3.common.callbacks import EvalCallback

import sb3_spaars
from sb3_spaars.callbacks import InternalsCSVCallback
from sb3_spaars.cli import positive_int
from sb3_spaars.hyperparams_opt import convert_spaars_params, sample_spaars_params
from sb3_spaars.iql import IQL
from sb3_spaars.rlpd import RLPD
from sb3_spaars.spaars import SPAARS, SPAARSTQC, SPAARSCrossQ
from sb3_spaars.supe import OPALIQL, SUPE

HYPERPARAMS_DIR = Path(__file__).resolve().parent.parent / "hyperparams"
ALGOS["spaars_sac"] = SPAARS
ALGOS["spaars_tqc"] = SPAARSTQC
ALGOS["spaars_crossq"] = SPAARSCrossQ
ALGOS["rlpd"] = RLPD
ALGOS["iql"] = IQL
ALGOS["supe"] = SUPE
ALGOS["opal_iql"] = OPALIQL
for _algo in ("spaars_sac", "spaars_tqc", "spaars_crossq"):  # the same search space: the paper's knobs, whichever critic
    HYPERPARAMS_SAMPLER[_algo] = sample_spaars_params
    HYPERPARAMS_CONVERTER[_algo] = convert_spaars_params  # type: ignore[assignment]  # its argument name differs

# Keys rl-zoo3 consumes itself before the rest goes to the algorithm's constructor.
ZOO_KEYS = frozenset(
    {
        "n_timesteps",
        "n_envs",
        "normalize",
        "normalize_kwargs",
        "env_wrapper",
        "vec_env_wrapper",
        "frame_stack",
        "callback",
        "env_kwargs",
        "monitor_kwargs",
        "noise_type",
        "noise_std",
    }
)


class HyperparameterError(ValueError):
    """A hyperparameter file names a key the algorithm does not take, or has no entry for the task."""


def check_train_argv(argv: list[str]) -> None:
    """Exit with an argument error (status 2) on an explicit ``-n`` below 1: rl-zoo3 would train nothing and save."""
    parser = argparse.ArgumentParser(prog="train.py", add_help=False)
    parser.add_argument("-n", "--n-timesteps", type=positive_int)
    parser.parse_known_args(argv)


def with_progress_bar(argv: list[str]) -> list[str]:
    """``argv`` with rl-zoo3's ``--progress`` on unless ``--no-progress`` (ours, removed here) asks for none."""
    if "--no-progress" in argv:
        return [arg for arg in argv if arg != "--no-progress"]
    return argv if "--progress" in argv else [*argv, "--progress"]


def with_default_conf_file(argv: list[str]) -> list[str]:
    """``argv`` plus ``--conf-file hyperparams/<algo>.yml`` when the user gave none and the file exists."""
    if any(arg in ("-conf", "--conf-file") or arg.startswith(("-conf=", "--conf-file=")) for arg in argv):
        return argv
    algo = None
    for i, arg in enumerate(argv):
        if arg == "--algo" and i + 1 < len(argv):
            algo = argv[i + 1]
        elif arg.startswith("--algo="):
            algo = arg.split("=", 1)[1]
    conf = HYPERPARAMS_DIR / f"{algo}.yml"
    return [*argv, "--conf-file", str(conf)] if algo and conf.is_file() else argv


def constructor_keys(algo_class: type) -> set[str]:
    """Every keyword the class's constructor accepts, following ``**kwargs`` up the MRO as SB3 passes them on."""
    keys: set[str] = set()
    for cls in algo_class.__mro__:
        if "__init__" not in vars(cls):
            continue
        params = inspect.signature(vars(cls)["__init__"]).parameters
        keys |= {name for name, p in params.items() if p.kind not in (p.VAR_KEYWORD, p.VAR_POSITIONAL) and name != "self"}
        if not any(p.kind == p.VAR_KEYWORD for p in params.values()):
            break
    return keys - {"env", "_init_setup_model"}


def check_hyperparams(algo: str, hyperparams: dict[str, Any], where: str) -> None:
    """Raise :class:`HyperparameterError` naming the first key ``ALGOS[algo]`` would not accept, with a suggestion."""
    valid = constructor_keys(ALGOS[algo]) | ZOO_KEYS
    for key in hyperparams:
        if key not in valid:
            close = difflib.get_close_matches(key, sorted(valid), n=1)
            hint = f" Did you mean '{close[0]}'?" if close else ""
            raise HyperparameterError(
                f"{where}: unknown hyperparameter '{key}' for {algo} ({ALGOS[algo].__name__}).{hint} "
                f"Valid keys: {', '.join(sorted(valid))}."
            )


def load_hyperparams(algo: str, task: str, conf_file: str | Path | None = None) -> dict[str, Any]:
    """The checked YAML entry for ``task`` in ``conf_file`` (default ``hyperparams/<algo>.yml``), as rl-zoo3 reads it."""
    path = Path(conf_file) if conf_file is not None else HYPERPARAMS_DIR / f"{algo}.yml"
    if not path.is_file():
        raise HyperparameterError(f"No hyperparameter file {path}; pass an existing -conf file.")
    entries = yaml.safe_load(path.read_text()) or {}
    if task not in entries:
        raise HyperparameterError(f"{path} has no entry for '{task}' (it has: {', '.join(k for k in entries)}).")
    hyperparams = dict(entries[task])
    check_hyperparams(algo, hyperparams, f"{path}, entry '{task}'")
    return hyperparams


def constructor_kwargs(hyperparams: dict[str, Any]) -> tuple[dict[str, Any], Any]:
    """Split a checked entry into the algorithm's keyword arguments and its env wrapper, as ``ExperimentManager`` does."""
    kwargs = {k: v for k, v in hyperparams.items() if k not in ZOO_KEYS}
    unsupported = {
        "normalize",
        "normalize_kwargs",
        "frame_stack",
        "vec_env_wrapper",
        "callback",
        "env_kwargs",
        "n_envs",
        "noise_type",
        "noise_std",
        "monitor_kwargs",
    } & set(hyperparams)
    if unsupported:
        raise HyperparameterError(
            f"Keys {sorted(unsupported)} need rl-zoo3's train.py; the benchmark harness does not apply them."
        )
    for key in ("policy_kwargs", "replay_buffer_kwargs"):
        if isinstance(kwargs.get(key), str):
            kwargs[key] = eval(kwargs[key])  # rl-zoo3's own convention for these two keys
    return kwargs, get_wrapper_class(hyperparams)


def dataset_record(model: Any, task: str) -> dict[str, Any]:
    """The run folder's ``dataset.json``: the offline data in the replay buffer and the data the skill model was fit on."""
    metadata = getattr(model, "dataset_metadata", None)
    skill_model = getattr(getattr(model, "policy", None), "skill_model", None)
    record: dict[str, Any] = {"task": task, "algorithm": type(model).__name__}
    if metadata is not None:
        record["replay_buffer_dataset"] = {k: v for k, v in metadata.items() if k != "minari_metadata"}
        record["provenance"] = metadata.get("minari_metadata", {}).get("sb3_spaars") or metadata.get("source")
    if skill_model is not None:
        record["skill_model_dataset"] = skill_model.train_report.get("dataset", "not recorded by the skill model")
    if len(record) == 2:
        record["note"] = "no offline data: trained on online experience only"
    return record


class NormalizedEvalCallback(EvalCallback):
    """rl-zoo3's evaluation, plus the D4RL normalized score of the mean return (stdout and ``eval/normalized_score``)."""

    def __init__(self, *args: Any, task_id: str | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.task_id = task_id

    def _on_step(self) -> bool:
        evaluating = self.eval_freq > 0 and self.n_calls % self.eval_freq == 0
        keep_going = super()._on_step()
        if evaluating and self.task_id in sb3_spaars.TASKS:
            score = float(sb3_spaars.get_normalized_score(self.task_id, self.last_mean_reward))
            self.logger.record("eval/normalized_score", score)
            self.logger.dump(self.num_timesteps)
            print(f"Eval num_timesteps={self.num_timesteps}, normalized score={score:.2f} (D4RL scale, {self.task_id})")
        return keep_going


def _patch_experiment_manager() -> None:
    read, create_callbacks, learn = (
        ExperimentManager.read_hyperparameters,
        ExperimentManager.create_callbacks,
        ExperimentManager.learn,
    )

    def read_hyperparameters(self: ExperimentManager) -> tuple[dict[str, Any], dict[str, Any]]:
        hyperparams, saved = read(self)
        check_hyperparams(self.algo, hyperparams, f"{self.config}, entry '{self.env_name.gym_id}'")
        return hyperparams, saved

    def create_callbacks_with_score(self: ExperimentManager) -> None:
        task = self.env_name.gym_id
        original = zoo_exp_manager.EvalCallback
        zoo_exp_manager.EvalCallback = lambda *a, **kw: NormalizedEvalCallback(*a, task_id=task, **kw)  # type: ignore[misc, assignment]
        try:
            create_callbacks(self)
        finally:
            zoo_exp_manager.EvalCallback = original  # type: ignore[misc]

    def learn_recording_dataset(self: ExperimentManager, model: Any) -> None:
        record = dataset_record(model, self.env_name.gym_id)
        Path(self.params_path).mkdir(parents=True, exist_ok=True)
        (Path(self.params_path) / "dataset.json").write_text(json.dumps(record, indent=2, default=_jsonable))
        if isinstance(model, SPAARS):
            every = max(1, min(1000, self.n_timesteps // 100))  # ~100 rows per run, at most one per 1000 steps
            self.callbacks.append(InternalsCSVCallback(str(Path(self.save_path) / "internals.csv"), every=every))
        learn(self, model)

    # rl-zoo3 has no hook for these steps: its methods are replaced (type checkers reject assigning to methods).
    ExperimentManager.read_hyperparameters = read_hyperparameters  # type: ignore[method-assign]
    ExperimentManager.create_callbacks = create_callbacks_with_score  # type: ignore[method-assign]
    ExperimentManager.learn = learn_recording_dataset  # type: ignore[method-assign]


def _jsonable(value: Any) -> Any:
    return value.tolist() if isinstance(value, np.ndarray) else str(value)


_patch_experiment_manager()
