"""Baselines against their reference implementations: this project's IQL and d3rlpy's, same data and evaluation.

    python -m benchmarks.peer iql hopper-medium walker2d-medium --seeds 0 1 2 --steps 100000

For each task and seed, trains d3rlpy 2.8.1's IQL with its own D4RL locomotion settings (in a venv of its own, since
d3rlpy pins gymnasium 1.0.0: ``--venv``, default ``.venv-d3rlpy``, made on first use and reused after, which the
script says) and this project's IQL (``hyperparams/iql.yml``; ``--impl sb3_spaars_cosine`` /
``sb3_spaars_sigmoid_std`` / ``sb3_spaars_d3rlpy_actor`` / ``sb3_spaars_v_before`` / ``sb3_spaars_d3rlpy_settings`` /
``sb3_spaars_d3rlpy_float_order``: the same with d3rlpy's cosine actor schedule / its log sigma parametrisation /
both / its Q target from V before the step's V update / all three, which ``benchmarks.peer_lockstep`` shows is
d3rlpy's update step for step / all three with the operations in d3rlpy's floating-point order, d3rlpy's update bit
for bit, :data:`PROJECT_ARMS`) offline on the dataset ``load_dataset(TASK)`` returns, the same number of gradient steps, batch
256, 256x256 networks, one torch thread. All are evaluated here, by the same code: every ``--eval-every`` gradient
steps, ``--eval-episodes`` deterministic episodes on an evaluation env seeded as ``benchmarks.run`` seeds its own
(seed + 10000), so both implementations meet the same start states.

Writes ``<--out>/<task>/iql_<impl>_seed<k>.csv`` (step, normalized, return, return_std, wall_s) with a JSON beside it
(dataset provenance, settings, versions, commit, command), and ``<--out>/summary.json`` and ``summary.md``: per task
and implementation the mean of each seed's last five evaluations, with a 95% Student-t interval over seeds, and each
project arm's difference from d3rlpy, paired by seed (:func:`paired_differences`) and unpaired with an exact
permutation p (:func:`unpaired_differences`). A finished run with the same
settings is kept; anything else already there (another setting, a run cut off, whose JSON says ``"status":
"running"`` and its last step) is refused unless ``--overwrite``; d3rlpy's saved policies go to ``logs/peer/``.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import itertools
import json
import math
import shlex
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

import sb3_spaars
from benchmarks.peer_float_order import d3rlpy_float_order
from benchmarks.run import METHODS, dataset_provenance, evaluation_env
from sb3_spaars.cli import positive_int
from sb3_spaars.data import OfflineDataset, load_dataset
from sb3_spaars.iql import IQL
from sb3_spaars.plot import confidence_band
from sb3_spaars.provenance import provenance
from sb3_spaars.zoo import constructor_kwargs

OUT_DIR = Path("benchmarks/results/peer")
POLICY_DIR = Path("logs/peer")
DEFAULT_VENV = Path(".venv-d3rlpy")
D3RLPY = "d3rlpy==2.8.1"
WORKER = Path(__file__).with_name("peer_d3rlpy.py")
COLUMNS = ("step", "normalized", "return", "return_std", "wall_s")
# The settings where this IQL and d3rlpy's differ, set to d3rlpy's.
D3RLPY_SETTINGS: dict[str, Any] = {
    "offline_actor_schedule": "cosine",
    "q_target_value": "pre_update",
    "policy_kwargs": {"log_std_form": "sigmoid"},
}
# This project's IQL arms, each its summary column's label and its settings on top of iql.yml (its own files).
PROJECT_ARMS: dict[str, tuple[str, dict[str, Any]]] = {
    "sb3_spaars": ("sb3_spaars IQL", {}),
    "sb3_spaars_cosine": ("sb3_spaars IQL, cosine actor schedule", {"offline_actor_schedule": "cosine"}),  # d3rlpy's, IQL's
    "sb3_spaars_sigmoid_std": ("sb3_spaars IQL, d3rlpy's log sigma", {"policy_kwargs": {"log_std_form": "sigmoid"}}),
    "sb3_spaars_d3rlpy_actor": (  # both of d3rlpy's actor settings at once: their interaction, not each alone
        "sb3_spaars IQL, d3rlpy's log sigma and cosine schedule",
        {"offline_actor_schedule": "cosine", "policy_kwargs": {"log_std_form": "sigmoid"}},
    ),
    "sb3_spaars_v_before": ("sb3_spaars IQL, Q target from V before its update", {"q_target_value": "pre_update"}),
    # every setting where this IQL and d3rlpy's differ: the same update (peer_lockstep)
    "sb3_spaars_d3rlpy_settings": ("sb3_spaars IQL, all of d3rlpy's settings", D3RLPY_SETTINGS),
    # ... trained under peer_float_order: d3rlpy's update bit for bit on equal inputs
    "sb3_spaars_d3rlpy_float_order": ("sb3_spaars IQL, all of d3rlpy's settings, d3rlpy's float order", D3RLPY_SETTINGS),
}
# Arms trained with their floating-point operations in d3rlpy's order (peer_float_order.d3rlpy_float_order).
FLOAT_ORDER_ARMS = frozenset({"sb3_spaars_d3rlpy_float_order"})
IMPLEMENTATIONS = {"d3rlpy": "d3rlpy IQL", **{arm: label for arm, (label, _) in PROJECT_ARMS.items()}}
LAST = 5  # evaluations averaged per seed


class TorchScriptPolicy:
    """A greedy policy saved as TorchScript (d3rlpy's ``save_policy``), with the ``predict`` SB3's ``evaluate_policy``
    calls: observations in, env-scale actions out."""

    def __init__(self, path: Path) -> None:
        self.module = th.jit.load(str(path), map_location="cpu")
        self.module.eval()

    def predict(
        self, observation: np.ndarray, state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[np.ndarray, None]:
        with th.no_grad():
            action = self.module(th.as_tensor(np.asarray(observation), dtype=th.float32))
        return action.numpy(), None


def export_dataset(dataset: OfflineDataset, path: Path) -> Path:
    """The dataset's ``(s, a, r, terminal, timeout)`` as an ``.npz`` d3rlpy's ``MDPDataset`` reads; an episode the
    data leaves open at its end is closed by a timeout (d3rlpy needs every episode ended), and one that fell on its
    time limit's last step (gymnasium reports both flags) keeps only the terminal: d3rlpy wants the two exclusive,
    and the state is terminal, so its value must not be bootstrapped."""
    timeouts = dataset["timeouts"] & ~dataset["terminals"]
    if len(timeouts) and not (timeouts[-1] or dataset["terminals"][-1]):
        timeouts[-1] = True
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(
        path,
        observations=dataset["observations"],
        actions=dataset["actions"],
        rewards=dataset["rewards"],
        terminals=dataset["terminals"],
        timeouts=timeouts,
    )
    return path


def ensure_venv(venv: Path) -> Path:
    """The peer venv's Python: reused when it already has d3rlpy, else made (``python -m venv``, then d3rlpy and this
    environment's torch version, so a cached CPU build serves both)."""
    python = venv / "bin" / "python"
    check = [str(python), "-c", "import d3rlpy; print(d3rlpy.__version__)"]
    found = subprocess.run(check, capture_output=True, text=True) if python.is_file() else None
    if found is not None and found.returncode == 0:
        print(f"[peer] reusing {venv} (d3rlpy {found.stdout.strip()})", flush=True)
        return python
    torch_pin = "torch==" + th.__version__.split("+")[0]
    print(f"[peer] making {venv}: {D3RLPY} {torch_pin} (d3rlpy pins gymnasium 1.0.0, so it has a venv of its own)", flush=True)
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    subprocess.run([str(python), "-m", "pip", "install", "-q", torch_pin, D3RLPY], check=True)
    return python


def evaluate(policy: Any, task: str, env: gym.Env, episodes: int) -> dict[str, float]:
    mean, std = evaluate_policy(policy, env, n_eval_episodes=episodes, deterministic=True, return_episode_rewards=False)
    assert isinstance(mean, float) and isinstance(std, float)
    return {"normalized": float(sb3_spaars.get_normalized_score(task, mean)), "return": float(mean), "return_std": float(std)}


def write_csv(path: Path, rows: Sequence[dict[str, float]]) -> None:
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)


def train_project_iql(
    task: str,
    seed: int,
    steps: int,
    eval_every: int,
    dataset: OfflineDataset,
    evaluate_at: Callable[[Any, int], None],
    arm: str = "sb3_spaars",
) -> dict[str, Any]:
    """This project's IQL (``hyperparams/iql.yml``) offline on ``dataset`` for ``steps`` gradient steps, evaluated every
    ``eval_every``, with the settings of :data:`PROJECT_ARMS` ``[arm]`` on top."""
    kwargs, _ = constructor_kwargs(METHODS["iql"].hyperparams(task))
    kwargs.update(offline_data=dataset, offline_steps=steps)  # the cosine schedule's horizon; trained a chunk at a time
    for key, value in PROJECT_ARMS[arm][1].items():  # a dict setting (policy_kwargs) adds to iql.yml's, not replaces it
        kwargs[key] = {**kwargs.get(key, {}), **value} if isinstance(value, dict) else value
    model = IQL(env=Monitor(gym.make(task)), seed=seed, device="cpu", verbose=0, **kwargs)
    with d3rlpy_float_order() if arm in FLOAT_ORDER_ARMS else contextlib.nullcontext():
        for done in range(eval_every, steps + 1, eval_every):
            model.offline_steps = done
            model.learn(0, reset_num_timesteps=False)  # trains offline up to ``offline_steps``, takes no env step
            evaluate_at(model, done)
    return {"hyperparams": {k: repr(v) for k, v in kwargs.items() if k != "offline_data"}, "reward_scale": model.reward_scale}


def train_d3rlpy_iql(
    python: Path, data: Path, folder: Path, seed: int, steps: int, eval_every: int, evaluate_at: Callable[[Any, int], None]
) -> dict[str, Any]:
    """d3rlpy's IQL in the peer venv (``peer_d3rlpy.py``), then each saved policy evaluated here."""
    command = [
        str(python),
        str(WORKER),
        str(data),
        str(folder),
        "--seed",
        str(seed),
        "--steps",
        str(steps),
        "--save-every",
        str(eval_every),
    ]
    for stale in folder.glob("policy_*.pt"):  # an earlier run's policies must not stand in for this one's
        stale.unlink()
    subprocess.run(command, check=True)
    for done in range(eval_every, steps + 1, eval_every):
        policy = folder / f"policy_{done:07d}.pt"
        if not policy.is_file():
            raise RuntimeError(f"d3rlpy's run in {folder} saved no {policy.name}; see its output above.")
        evaluate_at(TorchScriptPolicy(policy), done)
    return json.loads((folder / "settings.json").read_text())


def existing_run(meta_path: Path, csv_path: Path, settings: dict[str, int], overwrite: bool) -> bool:
    """Whether a finished run with these settings is already on disk (kept). Refuses, unless ``overwrite``, to replace
    anything else there: a finished run with other settings, an unfinished one (stopped, or still running), or a CSV
    with no record beside it."""
    if overwrite:
        return False
    if not meta_path.is_file():
        if csv_path.is_file():
            raise FileExistsError(f"{csv_path} has no record beside it; pass --overwrite to replace it.")
        return False
    record = json.loads(meta_path.read_text())
    theirs = {k: record.get(k) for k in settings}
    if record.get("status") != "finished":
        raise FileExistsError(
            f"{meta_path} holds an unfinished run (last evaluation at step {record.get('last_step', 0)} of "
            f"{record.get('steps')}: stopped, or still running); pass --overwrite to rerun it from step 0."
        )
    if theirs != settings:
        raise FileExistsError(
            f"{meta_path} holds a finished run with other settings ({theirs}); pass --overwrite to replace it."
        )
    print(f"[peer] {csv_path} is finished with these settings; kept (--overwrite reruns it)", flush=True)
    return True


def run_one(
    impl: str, task: str, seed: int, args: argparse.Namespace, dataset: OfflineDataset, python: Path | None, data: Path | None
) -> Path:
    """One implementation on one task and seed: its CSV and JSON (kept if already finished with these settings). The
    JSON is written first with ``status: "running"`` and updated at each evaluation, so a run cut off keeps its
    provenance and is never overwritten by the next call without ``--overwrite``."""
    csv_path = args.out / task / f"iql_{impl}_seed{seed}.csv"
    meta_path = csv_path.with_suffix(".json")
    settings = {"steps": args.steps, "eval_every": args.eval_every, "eval_episodes": args.eval_episodes}
    if existing_run(meta_path, csv_path, settings, args.overwrite):
        return csv_path
    csv_path.parent.mkdir(parents=True, exist_ok=True)
    th.set_num_threads(1)
    env = evaluation_env(gym.make(task), seed, 0)
    rows: list[dict[str, float]] = []
    start = time.perf_counter()
    origin = provenance()  # the code the run starts from: HEAD may move before its last record is written

    def write_record(status: str, details: dict[str, Any] | None = None) -> None:
        record = dict(
            **origin,
            status=status,
            implementation=impl,
            task=task,
            seed=seed,
            **settings,
            last_step=rows[-1]["step"] if rows else 0,
            wall_s=round(time.perf_counter() - start, 1),
            command=f"python -m benchmarks.peer iql {task} --seeds {seed} --steps {args.steps} --eval-every "
            f"{args.eval_every} --eval-episodes {args.eval_episodes} --impl {impl}",
            dataset_provenance=dataset_provenance(dataset.metadata),
            n_transitions=dataset.n_transitions,
            details=details,
        )
        meta_path.write_text(json.dumps(record, indent=2, default=str))

    def evaluate_at(policy: Any, step: int) -> None:
        rows.append(
            {"step": step, **evaluate(policy, task, env, args.eval_episodes), "wall_s": round(time.perf_counter() - start, 1)}
        )
        write_csv(csv_path, rows)
        write_record("running")
        print(f"[peer] {csv_path}: step {step} normalized {rows[-1]['normalized']:.1f}", flush=True)

    write_record("running")  # replaces an old record at once: it must not vouch for the new CSV
    csv_path.unlink(missing_ok=True)
    if impl in PROJECT_ARMS:
        details = train_project_iql(task, seed, args.steps, args.eval_every, dataset, evaluate_at, impl)
    else:
        assert python is not None and data is not None
        details = train_d3rlpy_iql(
            python, data, POLICY_DIR / task / f"seed{seed}", seed, args.steps, args.eval_every, evaluate_at
        )
    write_record("finished", details)
    return csv_path


def last_evaluations(csv_path: Path, last: int = LAST) -> list[float]:
    rows = list(csv.DictReader(csv_path.open()))
    return [float(r["normalized"]) for r in rows[-last:]]


def mean_and_interval(values: Sequence[float]) -> dict[str, float | None]:
    """The mean of ``values`` and its 95% Student-t half-width, ``None`` for one value (no interval, not a zero one)."""
    mean, half = confidence_band(np.array(values))
    return {"mean": float(mean), "ci95": float(half) if len(values) > 1 else None}


def summary_cell(row: dict[str, Any]) -> str:
    """``mean ± half-width (n=k)`` over seeds (the row's seed column is the union, so each cell says its own n), or the
    single seed's mean marked as such."""
    if row["ci95"] is None:
        return f"{row['mean']:.1f} (seed {row['seeds'][0]} only)"
    return f"{row['mean']:.1f} ± {row['ci95']:.1f} (n={len(row['seeds'])})"


def summarize(out: Path) -> dict[str, Any]:
    """Per task (every folder under ``out``) and implementation, over the finished seeds: each seed's mean of its last
    five evaluations, their mean and 95% Student-t half-width, and the differences from d3rlpy, paired and unpaired;
    writes ``summary.json`` and Markdown tables of all three, ``summary.md``."""
    summary: dict[str, Any] = {}
    for task in sorted(p.name for p in out.iterdir() if p.is_dir()):
        for impl in IMPLEMENTATIONS:
            seeds, means = [], []
            for meta in sorted((out / task).glob(f"iql_{impl}_seed*.json")):
                record = json.loads(meta.read_text())
                if record.get("status") != "finished":
                    continue
                seeds.append(int(record["seed"]))
                means.append(float(np.mean(last_evaluations(meta.with_suffix(".csv")))))
            if means:
                summary.setdefault(task, {})[impl] = {"seeds": seeds, "last5_per_seed": means, **mean_and_interval(means)}
    lines = [f"| task | {' | '.join(IMPLEMENTATIONS.values())} | seeds |", "|---" * (len(IMPLEMENTATIONS) + 2) + "|"]
    for task, impls in summary.items():
        cells = [summary_cell(impls[i]) if i in impls else "-" for i in IMPLEMENTATIONS]
        seeds = sorted({s for i in impls.values() for s in i["seeds"]})
        lines.append(f"| {task} | {' | '.join(cells)} | {', '.join(map(str, seeds))} |")
    paired = paired_differences(summary)
    if paired:
        lines += [
            "",
            "| task | arm minus d3rlpy, paired by seed | seeds | per seed | mean ± 95% CI |",
            "|---|---|---|---|---|",
        ]
        for task, arms in paired.items():
            for arm, row in arms.items():
                per_seed = ", ".join(f"{d:+.1f}" for d in row["differences"])
                cell = f"{row['mean']:+.1f} ± {row['ci95']:.1f}" if row["ci95"] is not None else f"{row['mean']:+.1f}"
                lines.append(
                    f"| {task} | {IMPLEMENTATIONS[arm]} | {', '.join(map(str, row['seeds']))} | {per_seed} | {cell} |"
                )
    unpaired = unpaired_differences(summary)
    if unpaired:
        lines += [
            "",
            "| task | arm minus d3rlpy, unpaired | arm's seeds | d3rlpy's seeds | difference of means "
            "| exact two-sided permutation p | smallest p possible |",
            "|---|---|---|---|---|---|---|",
        ]
        for task, arms in unpaired.items():
            for arm, row in arms.items():
                lines.append(
                    f"| {task} | {IMPLEMENTATIONS[arm]} | {', '.join(map(str, row['seeds']))} | "
                    f"{', '.join(map(str, row['reference_seeds']))} | {row['difference']:+.1f} | {row['p']:.3f} | "
                    f"{row['p_floor']:.3f} |"
                )
    (out / "summary.json").write_text(
        json.dumps(provenance(last=LAST, tasks=summary, paired=paired, unpaired=unpaired), indent=2)
    )
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    return summary


def paired_differences(summary: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Per task and project arm, its last-five mean minus d3rlpy's on each seed both finished, with the mean difference
    and its 95% Student-t half-width. The two runs of a seed share only the evaluation's starts, so pairing removes
    just the spread those starts cause; :func:`unpaired_differences` is the test that assumes no pairing."""
    paired: dict[str, dict[str, Any]] = {}
    for task, impls in summary.items():
        if "d3rlpy" not in impls:
            continue
        reference = dict(zip(impls["d3rlpy"]["seeds"], impls["d3rlpy"]["last5_per_seed"], strict=True))
        for arm in PROJECT_ARMS:
            if arm not in impls:
                continue
            own = dict(zip(impls[arm]["seeds"], impls[arm]["last5_per_seed"], strict=True))
            seeds = sorted(set(own) & set(reference))
            if not seeds:
                continue
            differences = [own[s] - reference[s] for s in seeds]
            paired.setdefault(task, {})[arm] = {"seeds": seeds, "differences": differences, **mean_and_interval(differences)}
    return paired


def permutation_p(a: Sequence[float], b: Sequence[float]) -> float:
    """Exact two-sided permutation p-value of ``mean(a) - mean(b)``: the share of all ways to split the pooled values
    into groups of ``len(a)`` and ``len(b)`` whose difference is at least as large in magnitude. It assumes only that,
    if the two implementations are the same, the seeds' scores are exchangeable between them; its smallest value is
    :func:`permutation_floor`. Exact enumeration: fine for the handful of seeds here (8 against 8 takes 5 ms)."""
    if not a or not b:
        raise ValueError(f"permutation_p needs scores on both sides; got {len(a)} and {len(b)}.")
    pooled = [*map(float, a), *map(float, b)]
    n, k, whole = len(pooled), len(a), sum(pooled)
    gap = lambda part: abs(part / k - (whole - part) / (n - k))  # noqa: E731  # a split's |mean difference| from its sum
    observed = gap(sum(pooled[:k]))
    hits = sum(gap(sum(split)) >= observed - 1e-9 for split in itertools.combinations(pooled, k))
    return hits / math.comb(n, k)


def permutation_floor(n_a: int, n_b: int) -> float:
    """The smallest :func:`permutation_p` ``n_a`` scores against ``n_b`` can give: the observed split alone, with its
    mirror image when the groups are the same size (2 / C(8, 4) = 0.029 for four seeds against four, 1 / C(7, 3) =
    0.029 for three against four). A p at the floor is as far apart as so few seeds can show."""
    return (2 if n_a == n_b else 1) / math.comb(n_a + n_b, n_a)


def unpaired_differences(summary: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """Per task and project arm, its mean over seeds minus d3rlpy's over all of d3rlpy's seeds, with
    :func:`permutation_p`. The two sides' runs of one seed share the evaluation's starts but draw their batches from
    different random streams, so a seed is a weak pair: this test needs no pairing and takes every finished seed of each
    side, also those only one side ran."""
    unpaired: dict[str, dict[str, Any]] = {}
    for task, impls in summary.items():
        if "d3rlpy" not in impls:
            continue
        reference = impls["d3rlpy"]
        for arm in PROJECT_ARMS:
            if arm not in impls or len(impls[arm]["seeds"]) + len(reference["seeds"]) < 3:
                continue
            own = impls[arm]
            unpaired.setdefault(task, {})[arm] = {
                "seeds": own["seeds"],
                "reference_seeds": reference["seeds"],
                "difference": own["mean"] - reference["mean"],
                "p": permutation_p(own["last5_per_seed"], reference["last5_per_seed"]),
                "p_floor": permutation_floor(len(own["seeds"]), len(reference["seeds"])),
            }
    return unpaired


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.peer", description=__doc__.split("\n")[0])
    parser.add_argument("algo", choices=["iql"], help="the baseline to compare with its reference implementation")
    parser.add_argument("tasks", nargs="+")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--steps", type=positive_int, default=100_000, help="offline gradient steps")
    parser.add_argument("--eval-every", type=positive_int, default=10_000)
    parser.add_argument("--eval-episodes", type=positive_int, default=10)
    parser.add_argument("--impl", choices=[*IMPLEMENTATIONS, "all"], default="all")
    parser.add_argument("--venv", type=Path, default=DEFAULT_VENV, help="d3rlpy's venv (made if missing)")
    parser.add_argument("--out", type=Path, default=OUT_DIR)
    parser.add_argument("--overwrite", action="store_true", help="rerun finished runs and replace their files")
    args = parser.parse_args(argv)
    if args.steps % args.eval_every:
        parser.error(f"--steps {args.steps} is not a multiple of --eval-every {args.eval_every}.")
    for task in args.tasks:
        if task not in sb3_spaars.TASKS:
            parser.error(f"unknown task {task!r}; known: {', '.join(sorted(sb3_spaars.TASKS))}.")
    impls = tuple(IMPLEMENTATIONS) if args.impl == "all" else (args.impl,)
    print(f"[peer] {shlex.join(['python', '-m', 'benchmarks.peer', *(argv or sys.argv[1:])])}", flush=True)
    python = ensure_venv(args.venv) if "d3rlpy" in impls else None
    try:
        for task in args.tasks:
            dataset = load_dataset(task)
            data = export_dataset(dataset, POLICY_DIR / task / "dataset.npz") if python is not None else None
            for seed in args.seeds:
                for impl in impls:
                    run_one(impl, task, seed, args, dataset, python, data)
    except (FileExistsError, RuntimeError, subprocess.CalledProcessError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    summary = summarize(args.out)
    print((args.out / "summary.md").read_text(), end="")
    return 0 if summary else 1


if __name__ == "__main__":
    sys.exit(main())
