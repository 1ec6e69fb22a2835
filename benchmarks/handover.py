"""SPAARS's hand-over replayed: a benchmark checkpoint continued with other settings, in the harness's CSV format.

    python -m benchmarks.handover walker2d-medium logs/benchmarks/checkpoints/walker2d-medium/spaars/seed2/step_000100000 \
        --steps 50000 --set raw_anchor_coef=0.4 --label anchor0.4

Phase 2 starts from the same model, replay buffer and counters as the benchmark run did, so the CSV it writes
(``benchmarks/results/handover/<task>_<label>.csv``, the columns of :mod:`benchmarks.run`; falls keep counting from
the checkpoint's) compares row by row with that run's own CSV after the checkpoint's step. ``--set`` gives SPAARS
constructor settings (``raw_anchor_coef``, ``alpha_steps``, ``gate_margin``, ...), applied as ``SPAARS.load`` applies
them, so they are checked the same way; a name SPAARS does not take is an error. A JSON beside the CSV records the
checkpoint, the settings and the provenance; ``<label>_train/progress.csv`` holds the training internals (losses,
entropy coefficients, the anchor's penalty). ``--raw-alone N`` also plays the training pi_raw alone (alpha = 1) for N
deterministic episodes at every evaluation (``<label>_raw_alone.csv``): whether Phase 2 keeps the actor it hands over to.
``--checkpoints DIR`` checkpoints the replay after every evaluation (``DIR/<task>_<label>/step_<N>``, the latest kept),
so a replay cut short, or one to carry further, continues from there as a replay of its own checkpoint.
"""

from __future__ import annotations

import argparse
import ast
import csv
import json
import shutil
import sys
from pathlib import Path
from typing import Any

import inspect

import gymnasium as gym
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor

from benchmarks.blend_stats import blend_episodes
from benchmarks.checkpoints import STATE, checkpoint_step, latest_checkpoint, load_checkpoint
from benchmarks.run import COLUMNS, BenchmarkCallback, RunError, evaluation_env, resumable, skill_model_path
from sb3_spaars import SPAARS
from sb3_spaars.cli import positive_int
from sb3_spaars.provenance import provenance, result_path
from sb3_spaars.skills.base import SkillModel
from sb3_spaars.tasks import UnknownTaskError, get_task

OUT_DIR = Path("benchmarks/results/handover")
RAW_COLUMNS = ("step", "alpha", "raw_alone_normalized", "raw_alone_falls", "raw_alone_episodes")


class RawAloneProbe(BaseCallback):
    """Every ``every`` env steps, ``episodes`` deterministic episodes played by the *training* pi_raw alone (the blend
    at alpha = 1, :func:`benchmarks.blend_stats.blend_episodes`, whatever alpha the run stands at; the same start
    states each time): whether Phase 2's SAC keeps the actor it hands control to (Phase 1's BC pi_raw plays the
    behaviour policy's level), before alpha ever reaches it. Rows go to ``path``."""

    def __init__(self, task: str, path: Path, every: int, episodes: int, seed: int, keep_until: int | None = None) -> None:
        super().__init__()
        self.task, self.path, self.every, self.episodes, self.seed = task, path, every, episodes, seed + 20_000
        self.next_step: int | None = None
        # A resumed replay keeps the rows up to its checkpoint (``keep_until``) and redoes the rest.
        kept = [r for r in csv.reader(path.open())][1:] if keep_until is not None and path.is_file() else []
        with path.open("w", newline="") as f:
            csv.writer(f).writerows([RAW_COLUMNS, *(r for r in kept if keep_until is not None and int(r[0]) <= keep_until)])

    def _on_step(self) -> bool:
        if self.next_step is None:
            self.next_step = (self.num_timesteps // self.every + 1) * self.every
        if self.num_timesteps >= self.next_step:
            assert isinstance(self.model, SPAARS)
            alone = blend_episodes(self.model, self.task, 1.0, self.episodes, self.seed)
            row = [self.num_timesteps, float(self.model.policy.alpha), alone["normalized_mean"], alone["falls"]]
            with self.path.open("a", newline="") as f:
                csv.writer(f).writerow([*row, self.episodes])
            self.next_step += self.every
        return True


def parse_settings(items: list[str]) -> dict[str, Any]:
    """``["raw_anchor_coef=0.4", "alpha_kind='cosine'"]`` -> ``{"raw_anchor_coef": 0.4, "alpha_kind": "cosine"}``."""
    settings = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set {item!r}: give name=value, e.g. raw_anchor_coef=0.4")
        try:
            settings[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            settings[key] = value  # a bare word: a string
    return settings


def accepted_settings() -> set[str]:
    """What ``--set`` may name: SPAARS's and SB3 SAC's constructor arguments, less the ones that make a new model."""
    names = set(inspect.signature(SPAARS.__init__).parameters) | set(inspect.signature(SAC.__init__).parameters)
    return names - {"self", "policy", "env", "kwargs", "_init_setup_model", "skill_model", "skill_kwargs", "task_id", "offline_data",
                    "policy_kwargs", "seed", "device"}


OUTPUT_SUFFIXES = (".csv", ".json", "_episodes.csv", "_curriculum.csv", "_raw_alone.csv")  # a replay's files; and _train/


def resume_point(folder: Path, csv_path: Path, replay: dict[str, Any]) -> tuple[Path, dict[str, Any]]:
    """``--resume``'s checkpoint: the replay's latest under ``folder``, and its state, if it is the replay ``replay``
    describes (source checkpoint, settings, evaluation) and the CSV holds a row at its step; the CSV's rows after it
    are then dropped, to be redone. An empty ``settings`` in ``replay`` takes the recorded ones.

    :raises ValueError: no such checkpoint, or one made by another replay."""
    found = latest_checkpoint(folder)
    if found is None or "replay" not in found[1]:
        raise ValueError(f"{folder} holds no replay checkpoint: nothing to resume (start without --resume)")
    recorded = found[1]["replay"]
    for key in ("source", "settings", "eval_every", "eval_episodes", "raw_alone"):
        if (key == "settings" and not replay["settings"]) or key not in recorded:  # older replays did not record it
            continue
        if json.loads(json.dumps(replay[key], default=str)) != json.loads(json.dumps(recorded.get(key), default=str)):
            raise ValueError(f"the replay in {folder} was made with {key} {recorded.get(key)!r}, not {replay[key]!r}: "
                             "resume it as it was started, or start a new --label")
    rows = list(csv.reader(csv_path.open())) if csv_path.is_file() else []
    if len(rows) < 2 or (kept := resumable(folder, {}, csv_path)) is None:
        raise ValueError(f"{csv_path} has no row at {found[0].name}: nothing to resume (start anew with --overwrite)")
    return kept


def clear_outputs(csv_path: Path, folder: Path | None) -> None:
    """``--overwrite`` on a fresh replay: its earlier files, train logs and checkpoints go, so none of their rows or
    checkpoints stand in for the new replay's (the harness's callback keeps rows up to the start step otherwise)."""
    for suffix in OUTPUT_SUFFIXES:
        csv_path.with_name(csv_path.stem + suffix).unlink(missing_ok=True)
    for path in (csv_path.with_name(csv_path.stem + "_train"), folder):
        if path is not None and path.exists():
            shutil.rmtree(path)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.handover", description=__doc__.split("\n")[0])
    parser.add_argument("task", help="task id the checkpoint's run trained on, e.g. walker2d-medium")
    parser.add_argument("checkpoint", type=Path, help="a benchmark checkpoint folder (step_<N>, with model.zip and its replay buffer)")
    parser.add_argument("--steps", type=positive_int, default=50_000, help="env steps to train past the checkpoint")
    parser.add_argument("--set", nargs="*", default=[], metavar="NAME=VALUE", help="model attributes to change first")
    parser.add_argument("--seed", type=int, default=None, help="default: the checkpoint's run's seed (from its folder name)")
    parser.add_argument("--eval-every", type=positive_int, default=10_000)
    parser.add_argument("--eval-episodes", type=positive_int, default=10)
    parser.add_argument("--label", required=True, help="name of the output files")
    parser.add_argument("--raw-alone", type=int, default=0, metavar="EPISODES",
                        help="also play the training pi_raw alone for this many episodes at every evaluation")
    parser.add_argument("--out", type=Path, default=OUT_DIR)
    parser.add_argument("--checkpoints", type=Path, default=None, metavar="DIR",
                        help="checkpoint the replay after every evaluation under DIR/<task>_<label> (default: none)")
    parser.add_argument("--resume", action="store_true",
                        help="go on from the replay's latest checkpoint under --checkpoints, to --steps past CHECKPOINT")
    parser.add_argument("--overwrite", action="store_true", help="replace the output files (and checkpoints) if they exist")
    args = parser.parse_args(argv)
    try:
        get_task(args.task)
        settings = parse_settings(args.set)
        unknown = sorted(set(settings) - accepted_settings())
        if unknown:
            raise ValueError(f"SPAARS takes no setting {unknown} (see `help(sb3_spaars.SPAARS)`)")
        seed = args.seed if args.seed is not None else int(args.checkpoint.parent.name.removeprefix("seed"))
        folder = args.checkpoints / f"{args.task}_{args.label}" if args.checkpoints is not None else None
        csv_path = args.out / f"{args.task}_{args.label}.csv"
        replay: dict[str, Any] = {"source": str(args.checkpoint), "settings": settings, "seed": seed,
                                  "eval_every": args.eval_every, "eval_episodes": args.eval_episodes,
                                  "raw_alone": args.raw_alone}
        if args.resume:
            if folder is None:
                raise ValueError("--resume goes on from the replay's own checkpoints: give the --checkpoints DIR it wrote to")
            load_from, state = resume_point(folder, csv_path, replay)
            replay = {"seed": seed, "resumes": [], **state["replay"]}
            if args.seed is not None and args.seed != replay["seed"]:
                raise ValueError(f"the replay in {folder} runs seed {replay['seed']}, not --seed {args.seed}")
            settings, seed = replay["settings"], int(replay["seed"])
        else:
            if not (args.checkpoint / STATE).is_file() or not (args.checkpoint / "model.zip").is_file():
                raise ValueError(f"{args.checkpoint} is not a complete benchmark checkpoint (no {STATE} or model.zip)")
            result_path(csv_path, args.overwrite, "--label or --out")
            result_path(csv_path.with_suffix(".json"), args.overwrite, "--label or --out")
            if folder is not None and folder.exists() and not args.overwrite:
                raise FileExistsError(f"{folder} holds another replay's checkpoints: --resume it, pass --overwrite, or "
                                      "choose another --label")
            load_from, state = args.checkpoint, json.loads((args.checkpoint / STATE).read_text())
            replay["from_step"], replay["resumes"] = checkpoint_step(state), []
        now = checkpoint_step(state)
        start = int(replay["from_step"])
        if start + args.steps <= now:
            raise ValueError(f"--steps {args.steps} ends at step {start + args.steps}, and the replay is at {now} already")
    except (UnknownTaskError, ValueError, FileExistsError, RunError) as exc:
        hint = "; pass --seed (the checkpoint's folder is not seed<N>)" if "invalid literal" in str(exc) else ""
        print(f"error: {exc}{hint}", file=sys.stderr)
        return 2
    th.set_num_threads(1)
    try:  # the saved replay buffer already holds the dataset: nothing to re-attach
        model = load_checkpoint(load_from, SPAARS, Monitor(gym.make(args.task)), seed, offline_data=False, **settings)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    command = "python -m benchmarks.handover " + " ".join(sys.argv[1:] if argv is None else argv)
    started = provenance()  # the code this segment runs: HEAD may move before the record is written at its end
    if args.resume:
        replay = {**replay, "resumes": [*replay.get("resumes", []), {"from_step": now, "command": command, **started}]}
    else:
        replay["origin"], replay["command"] = started, command  # kept in its checkpoints: a resumed record names its start
        clear_outputs(csv_path, folder)
    train_dir = f"{args.task}_{args.label}_train" + (f"/from_{now}" if args.resume else "")  # SB3's CSV would start anew
    model.set_logger(configure(str(args.out / train_dir), ["csv"]))

    args.out.mkdir(parents=True, exist_ok=True)
    if not args.resume:
        with csv_path.open("w", newline="") as f:
            csv.writer(f).writerow(COLUMNS)
    skill_path = skill_model_path(args.task)
    eval_env = evaluation_env(gym.make(args.task), seed, now)
    callback = BenchmarkCallback(args.task, eval_env, csv_path, args.eval_every, args.eval_episodes, SkillModel.load(skill_path),
                                 folder, state["counters"], {**state, "replay": replay})  # the counters go on from there
    callbacks: list[BaseCallback] = [callback]
    if args.raw_alone > 0:
        raw_path = args.out / f"{args.task}_{args.label}_raw_alone.csv"
        keep_until = now if args.resume else None
        callbacks.append(RawAloneProbe(args.task, raw_path, args.eval_every, args.raw_alone, seed, keep_until))
    model.learn(total_timesteps=start + args.steps - now, callback=CallbackList(callbacks), reset_num_timesteps=False)
    if model.logger.name_to_value:  # SB3 dumps every few episodes only: the last train calls' internals would be lost
        model._dump_logs()
    callback.finish()
    record = provenance(
        **replay.get("origin", started),  # a replay checkpointed before origins were kept: this segment's
        command=replay.get("command", command),
        task=args.task, checkpoint=replay["source"], from_step=start, steps=callback.env_steps - start, seed=seed,
        settings=settings, eval_every=args.eval_every, eval_episodes=args.eval_episodes, phase_log=model.phase_log,
        checkpoint_segments=state.get("segments"), skill_model=str(skill_path),
        replay_checkpoints=str(folder) if folder is not None else None, resumes=replay["resumes"],
    )
    csv_path.with_suffix(".json").write_text(json.dumps(record, indent=2, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
