"""Benchmark-run checkpoints: the model, its replay buffer and the harness's counters after every evaluation.

A killed run resumes from its last evaluation, and a finished 100k-step run extends to 300k without starting over.
Each checkpoint is a folder ``step_<N>/`` whose ``state.json`` is written last, so a folder without one (a kill
mid-write) is ignored; older folders are deleted once a newer one is complete. The folders hold the replay buffer
(the dataset included, for methods that seed it), hundreds of MB each: they live under ``logs/``, not in git.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm

from sb3_spaars import SPAARS
from sb3_spaars.provenance import provenance, result_path
from sb3_spaars.tasks import UnknownTaskError, get_task

CHECKPOINTS_DIR = Path("logs/benchmarks/checkpoints")
STATE = "state.json"


def checkpoint_dir(root: Path, task: str, method: str, seed: int) -> Path:
    return root / task / method / f"seed{seed}"


def checkpoint_step(state: dict[str, Any]) -> int:
    """The env step a checkpoint was taken at (the harness's own counter, saved with it)."""
    return int(state["counters"]["env_steps"])


def save_checkpoint(folder: Path, model: BaseAlgorithm, state: dict[str, Any]) -> Path:
    """Write ``model``, its replay buffer and ``state`` to ``folder/step_<N>``; drop older checkpoints."""
    target = folder / f"step_{checkpoint_step(state):09d}"
    if target.exists():
        shutil.rmtree(target)
    target.mkdir(parents=True)
    model.save(target / "model.zip")
    if getattr(model, "replay_buffer", None) is not None:
        model.save_replay_buffer(target / "replay_buffer.pkl")  # type: ignore[attr-defined]
    (target / STATE).write_text(json.dumps(state, indent=2, default=str))  # last: marks the checkpoint complete
    for old in folder.glob("step_*"):
        if old != target:
            shutil.rmtree(old)
    return target


def latest_checkpoint(folder: Path) -> tuple[Path, dict[str, Any]] | None:
    """The newest complete checkpoint in ``folder`` and its state, or ``None``."""
    complete = sorted(p for p in folder.glob("step_*") if (p / STATE).is_file())
    if not complete:
        return None
    return complete[-1], json.loads((complete[-1] / STATE).read_text())


def load_checkpoint(path: Path, algo: type[BaseAlgorithm], env: Any, seed: int, **load_kwargs: Any) -> BaseAlgorithm:
    """The checkpointed model with its replay buffer, reseeded from ``seed`` and the step so a resumed run is repeatable.

    ``load_kwargs`` (``offline_data`` for the package's algorithms) re-attach data kept outside the replay buffer; a
    buffer that held the dataset is then replaced by the saved one, dataset and online transitions together.
    """
    model = algo.load(path / "model.zip", env=env, device="cpu", **load_kwargs)
    if (path / "replay_buffer.pkl").is_file():
        model.load_replay_buffer(path / "replay_buffer.pkl")  # type: ignore[attr-defined]
    model.set_random_seed(seed + model.num_timesteps)
    return model


def load_saved_spaars(task: str, path: Path) -> SPAARS:
    """A saved SPAARS model to read its actors and critic (``benchmarks.gate_stats`` / ``blend_stats``): loaded without
    the dataset and with a one-transition buffer, so it is cheap; torch on one thread.

    :raises ValueError: ``task`` is not a known task id, or there is no file at ``path``.
    """
    try:
        get_task(task)
    except UnknownTaskError as exc:
        raise ValueError(str(exc)) from exc
    if not path.is_file():
        raise ValueError(f"no model at {path}")
    th.set_num_threads(1)
    return SPAARS.load(path, env=gym.make(task), device="cpu", offline_data=False, buffer_size=1)


def saved_model_parser(prog: str, doc: str, out_dir: Path, example_task: str = "hopper-medium") -> argparse.ArgumentParser:
    """The arguments every script that reads a saved SPAARS model takes: the task, the model, ``--seed``, and where
    the result goes (``--label``, ``--out``, ``--overwrite``); the caller adds its own."""
    parser = argparse.ArgumentParser(prog=prog, description=doc.split("\n")[0])
    parser.add_argument("task", help=f"task id the model was trained on, e.g. {example_task}")
    parser.add_argument("model", type=Path, help="a saved SPAARS model (.zip), e.g. a benchmark checkpoint's model.zip")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--label", help="name of the output file (default: <method>_<seed dir>_<step dir> from the path)")
    parser.add_argument("--out", type=Path, default=out_dir)
    parser.add_argument("--overwrite", action="store_true", help="replace the output file if it exists")
    return parser


def open_saved_model(args: argparse.Namespace) -> tuple[Path, SPAARS]:
    """The result's path (checked before anything runs) and the model, for :func:`saved_model_parser`'s arguments.

    :raises FileExistsError: the result exists and ``--overwrite`` is off.
    :raises ValueError: unknown task or no model file.
    """
    label = args.label or "_".join(args.model.parts[-4:-1])
    path = result_path(args.out / f"{args.task}_{label}.json", args.overwrite, "--label or --out")
    return path, load_saved_spaars(args.task, args.model)


def open_or_report(args: argparse.Namespace, variant: str | None = None, refusal: str = "") -> tuple[Path, SPAARS] | None:
    """:func:`open_saved_model` for a script's ``main``: on bad input, the error on stderr and ``None``. With
    ``variant``, a model of the other variant is bad input too: ``refusal`` says why (``{variant}``: the model's)."""
    try:
        path, model = open_saved_model(args)
    except (ValueError, FileExistsError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return None
    if variant is not None and model.policy.variant != variant:
        print(f"error: {args.model}: {refusal.format(variant=model.policy.variant)}", file=sys.stderr)
        return None
    return path, model


def saved_model_record(prog: str, args: argparse.Namespace, model: SPAARS, argv: list[str] | None) -> dict[str, Any]:
    """The head of a saved-model script's result: provenance, the task, the model file and its step, the command."""
    command = f"{prog} " + " ".join(sys.argv[1:] if argv is None else argv)
    return {**provenance(), "task": args.task, "model": str(args.model), "model_num_timesteps": int(model.num_timesteps),
            "command": command}  # fmt: skip


def write_record(path: Path, record: dict[str, Any]) -> None:
    """Write a saved-model script's result (its folder made if needed)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=2))
