"""Benchmark harness: every method on the same tasks, seeds and step budget, one CSV per run.

    python -m benchmarks.run --tasks hopper-medium walker2d-medium --methods sac rlpd latent_sac iql spaars spaars_gate \
        --seeds 0 1 --steps 100000 --eval-every 10000 --jobs 2

Each method is an rl-zoo3 algorithm plus a YAML file in ``hyperparams/`` (:data:`METHODS`), so the harness trains
exactly what ``train.py`` would. Runs write ``benchmarks/results/runs/<task>/<method>/seed<k>.csv`` (after every
evaluation) and, when finished, ``seed<k>.json`` with the provenance (commit, command, dataset, hyperparameters,
wall time). A run whose JSON says it finished with at least the requested steps is skipped; an unfinished one
(killed) starts again from step 0, so every CSV comes from one uninterrupted run. One torch thread per job.

CSV columns: ``step`` (env steps), ``normalized`` / ``return`` (deterministic evaluation, mean over episodes),
``falls`` (training episodes ended by termination so far), ``worst_train_return`` (lowest training-episode return
so far), ``manifold_distance`` (mean ||a - Dec(mu_z(s, a), s)|| of the executed training actions since the last
evaluation, measured with the task's frozen CVAE for every method), ``steps_per_s`` (training env steps per second
since the last evaluation, evaluation time excluded), ``phase`` / ``alpha`` / ``gate_fire_rate`` (SPAARS only).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

import sb3_spaars
from sb3_spaars.callbacks import GateRate
from sb3_spaars.provenance import provenance
from sb3_spaars.skills.base import SkillModel
from sb3_spaars.zoo import ALGOS, HYPERPARAMS_DIR, constructor_kwargs, load_hyperparams

RESULTS_DIR = Path("benchmarks/results/runs")
SKILLS_DIR = Path("logs/skills")
COLUMNS = ("step", "normalized", "return", "return_std", "falls", "worst_train_return", "manifold_distance",
           "steps_per_s", "phase", "alpha", "gate_fire_rate")


@dataclass(frozen=True)
class Method:
    """A benchmarked method: an rl-zoo3 algorithm name and its hyperparameter file."""

    algo: str
    conf: str
    uses_skill_model: bool = False

    def hyperparams(self, task: str) -> dict[str, Any]:
        return load_hyperparams(self.algo, task, HYPERPARAMS_DIR / self.conf)


METHODS = {
    "sac": Method("sac", "sac.yml"),
    "rlpd": Method("rlpd", "rlpd.yml"),
    "iql": Method("iql", "iql.yml"),
    "latent_sac": Method("sac", "latent_sac.yml", uses_skill_model=True),
    "spaars": Method("spaars_sac", "spaars_sac.yml", uses_skill_model=True),
    "spaars_gate": Method("spaars_sac", "spaars_gate.yml", uses_skill_model=True),
}


def skill_model_path(task: str) -> Path:
    """The task's frozen CVAE, shared by every method that decodes latents and by the manifold-distance column."""
    path = SKILLS_DIR / f"{task}_cvae.pt"
    if not path.is_file():
        from sb3_spaars.skills.pretrain import pretrain

        skill_kwargs = load_hyperparams("spaars_sac", task).get("skill_kwargs", {})
        print(f"[benchmarks] pretraining the CVAE for {task} -> {path}", flush=True)
        model, _ = pretrain(task, "cvae", progress_bar=False, **skill_kwargs)
        path.parent.mkdir(parents=True, exist_ok=True)
        model.save(path)
    return path


class BenchmarkCallback(BaseCallback):
    """Evaluates every ``eval_every`` env steps (and at step 0) and appends a row to the run's CSV."""

    def __init__(self, task: str, eval_env: gym.Env, csv_path: Path, eval_every: int, eval_episodes: int, skill_model: SkillModel | None) -> None:
        super().__init__()
        self.task, self.eval_env, self.csv_path = task, eval_env, csv_path
        self.eval_every, self.eval_episodes, self.skill_model = eval_every, eval_episodes, skill_model
        self.env_steps, self.next_eval, self.falls, self.worst_return = 0, 0, 0, float("inf")
        self.executed: list[tuple[np.ndarray, np.ndarray]] = []
        self.clock, self.steps_at_clock = time.perf_counter(), 0
        self.gate_rate = GateRate()
        self.action_dim = eval_env.unwrapped.action_space.shape[0]  # raw actions, also under a latent wrapper

    def _on_training_start(self) -> None:
        with self.csv_path.open("w", newline="") as f:
            csv.writer(f).writerow(COLUMNS)
        self.evaluate()

    def _on_step(self) -> bool:
        obs = self.model._last_obs  # the observation the actions were taken at (updated after this callback)
        actions = self.locals["actions"]
        for i, info in enumerate(self.locals["infos"]):
            self.env_steps += int(info.get("env_steps", 1))
            raw = info.get("raw_actions", actions[i])
            self.executed.append((np.asarray(obs[i]), np.asarray(raw).reshape(-1, self.action_dim)[0]))
            if self.locals["dones"][i]:
                self.falls += int(not info.get("TimeLimit.truncated", False))
                if "episode" in info:
                    self.worst_return = min(self.worst_return, float(info["episode"]["r"]))
        if self.env_steps >= self.next_eval:
            self.evaluate()
        return True

    def manifold_distance(self) -> float:
        if self.skill_model is None or not self.executed:
            return float("nan")
        obs = th.as_tensor(np.stack([o for o, _ in self.executed]), dtype=th.float32)
        actions = th.as_tensor(np.stack([a for _, a in self.executed]), dtype=th.float32)
        with th.no_grad():
            z, _ = self.skill_model.encode(obs, actions)
            distance = (self.skill_model.decode(z, obs) - actions).norm(dim=-1)
        return float(distance.mean())

    def evaluate(self) -> None:
        elapsed = time.perf_counter() - self.clock
        speed = (self.env_steps - self.steps_at_clock) / elapsed if self.env_steps > self.steps_at_clock else float("nan")
        mean, std = evaluate_policy(self.model, self.eval_env, n_eval_episodes=self.eval_episodes, deterministic=True)
        model = self.model
        row = {
            "step": self.env_steps,
            "normalized": float(sb3_spaars.get_normalized_score(self.task, mean)),
            "return": float(mean),
            "return_std": float(std),
            "falls": self.falls,
            "worst_train_return": self.worst_return if np.isfinite(self.worst_return) else float("nan"),
            "manifold_distance": self.manifold_distance(),
            "steps_per_s": speed,
            "phase": getattr(model, "phase", ""),
            "alpha": getattr(model, "alpha", ""),
            "gate_fire_rate": self.gate_rate.read(model),
        }
        with self.csv_path.open("a", newline="") as f:
            csv.writer(f).writerow([row[c] for c in COLUMNS])
        print(f"[benchmarks] {self.csv_path}: step {row['step']} normalized {row['normalized']:.1f} falls {row['falls']} "
              f"{speed:.1f} steps/s", flush=True)
        self.executed.clear()
        self.next_eval = (self.env_steps // self.eval_every + 1) * self.eval_every
        self.clock, self.steps_at_clock = time.perf_counter(), self.env_steps


def dataset_provenance(dataset: dict[str, Any] | None) -> dict[str, Any] | None:
    """The generator's provenance record of a dataset (from its Minari metadata on disk), or what is known without it."""
    if not dataset:
        return None
    metadata = Path(str(dataset.get("path", ""))) / "data" / "metadata.json"
    if metadata.is_file():
        record = json.loads(metadata.read_text()).get("sb3_spaars")
        if record:
            return record
    return {"source": dataset.get("source"), "dataset_id": dataset.get("dataset_id")}


def run_paths(out: Path, task: str, method: str, seed: int) -> tuple[Path, Path]:
    folder = out / task / method
    return folder / f"seed{seed}.csv", folder / f"seed{seed}.json"


def is_finished(out: Path, task: str, method: str, seed: int, steps: int) -> bool:
    _, meta_path = run_paths(out, task, method, seed)
    if not meta_path.is_file():
        return False
    meta = json.loads(meta_path.read_text())
    return meta.get("status") == "finished" and meta.get("steps", 0) >= steps


def run_one(out: Path, task: str, method_name: str, seed: int, steps: int, eval_every: int, eval_episodes: int) -> Path:
    """Train one method on one task and seed from scratch, writing its CSV and (at the end) its JSON."""
    th.set_num_threads(1)
    method = METHODS[method_name]
    csv_path, meta_path = run_paths(out, task, method_name, seed)
    csv_path.parent.mkdir(parents=True, exist_ok=True)
    meta_path.unlink(missing_ok=True)  # an old record must not vouch for the new CSV
    skill_path = skill_model_path(task)
    hyperparams = method.hyperparams(task)
    kwargs, wrapper = constructor_kwargs(hyperparams)
    if method.uses_skill_model and method.algo == "spaars_sac":
        kwargs["skill_model"] = str(skill_path)

    def make_env() -> gym.Env:
        env = gym.make(task)
        return wrapper(env) if wrapper is not None else env

    origin = provenance()  # the code this run starts from (HEAD may move while it runs)
    model = ALGOS[method.algo](env=Monitor(make_env()), seed=seed, device="cpu", verbose=0, **kwargs)
    skill_model = SkillModel.load(skill_path)
    eval_env = Monitor(make_env())
    eval_env.reset(seed=seed + 10_000)  # evaluation episodes repeat when the run is repeated
    callback = BenchmarkCallback(task, eval_env, csv_path, eval_every, eval_episodes, skill_model)
    start = time.perf_counter()
    try:
        horizon = int(model.get_env().get_attr("horizon")[0])  # agent steps are H-step windows under a latent wrapper
    except AttributeError:
        horizon = 1
    model.learn(total_timesteps=-(-steps // horizon), callback=callback)
    if callback.env_steps > callback.steps_at_clock:
        callback.evaluate()
    dataset = getattr(model, "dataset_metadata", None)
    record = dict(
        origin,
        status="finished", task=task, method=method_name, algo=method.algo, conf=f"hyperparams/{method.conf}", seed=seed,
        steps=callback.env_steps, eval_every=eval_every, eval_episodes=eval_episodes, wall_s=round(time.perf_counter() - start, 1),
        command=f"python -m benchmarks.run --tasks {task} --methods {method_name} --seeds {seed} --steps {steps} "
                f"--eval-every {eval_every} --eval-episodes {eval_episodes}",
        hyperparams={k: repr(v) for k, v in hyperparams.items()}, skill_model=str(skill_path),
        skill_model_dataset=skill_model.train_report.get("dataset"),
        dataset_provenance=dataset_provenance(dataset or skill_model.train_report.get("dataset")),
        replay_buffer_dataset={k: v for k, v in dataset.items() if k != "minari_metadata"} if dataset else None,
        phase_log=getattr(model, "phase_log", None),
    )
    meta_path.write_text(json.dumps(record, indent=2, default=str))
    return csv_path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.run", description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", nargs="+", default=["hopper-medium", "walker2d-medium"])
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--eval-every", type=int, default=10_000)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--out", type=Path, default=RESULTS_DIR, help="results folder")
    parser.add_argument("--jobs", type=int, default=1, help="runs in parallel, one process and one torch thread each")
    args = parser.parse_args(argv)
    for task in args.tasks:
        sb3_spaars.get_task(task)  # unknown ids fail here, before anything runs
        skill_model_path(task)  # pretrain once, not once per job
    todo = [(t, m, s) for s in args.seeds for t in args.tasks for m in args.methods if not is_finished(args.out, t, m, s, args.steps)]
    print(f"[benchmarks] {len(todo)} runs to do", flush=True)
    if args.jobs <= 1:
        for task, method, seed in todo:
            run_one(args.out, task, method, seed, args.steps, args.eval_every, args.eval_episodes)
        return 0
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    running: list[subprocess.Popen] = []
    failed = 0
    for task, method, seed in todo:
        while len(running) >= args.jobs:
            time.sleep(5)
            failed += sum(p.returncode != 0 for p in running if p.poll() is not None)
            running = [p for p in running if p.returncode is None]
        cmd = [sys.executable, "-m", "benchmarks.run", "--tasks", task, "--methods", method, "--seeds", str(seed), "--out", str(args.out),
               "--steps", str(args.steps), "--eval-every", str(args.eval_every), "--eval-episodes", str(args.eval_episodes)]
        running.append(subprocess.Popen(cmd, env=env))
    failed += sum(p.wait() != 0 for p in running)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
