"""Issue 17's bounds read off benchmark runs: the Phase-1 dip, the hand-over's worst drop and fall rate, the 300k score.

    python -m benchmarks.criteria benchmarks/results/candidate_rollback/runs [--methods spaars+rollback_guard]

For every run (a ``seed<k>.csv`` of :mod:`benchmarks.run`) under the folder, one Markdown row:

- **dip**: the lowest evaluation in the first 100k env steps minus the step-0 one (bound: >= -10), and the training
  falls over those steps;
- **hand-over**: Phase 2's start (the first evaluation the curriculum logged in a phase past 1), the score there (the
  last evaluation at or before it), the worst Phase-2 evaluation minus it (bound: >= -15), and the training falls per
  10k env steps in Phase 2 against Phase 1's (bound: at most 1.5x);
- **300k**: the mean of the last five evaluations once the run has reached 300k (bound: 95 on hopper-medium, 100 on
  walker2d-medium).

A run still in Phase 2 is read up to its last evaluation; the table says to which step Phase 2 was read.

A hand-over replay (:mod:`benchmarks.handover`) is read with the run its checkpoint came from, as the one run it
continues: ``--replay REPLAY.csv SOURCE.csv`` takes the source's evaluations and episodes up to the replay's
checkpoint, then the replay's (its falls column counts on from the source's).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from benchmarks.report import BUDGETS, SAFETY_WINDOW, up_to
from sb3_spaars.plot import Run, _internals, _read_csv, load_runs

LATE = BUDGETS[-1]  # 300k
BOUNDS = {"dip": -10.0, "drop": -15.0, "fall_ratio": 1.5}
TARGET_300K = {"hopper-medium": 95.0, "walker2d-medium": 100.0}


def read_criteria(run: Run, episodes: dict[str, np.ndarray] | None = None) -> dict[str, float | int | str | None]:
    """The numbers the bounds read, from one run's evaluation rows and (for where Phase 2 began) its episode log."""
    steps, scores = run.steps, run.normalized
    falls, phase = run.columns["falls"], run.columns.get("phase", np.full(len(steps), np.nan))
    early = up_to(run, SAFETY_WINDOW)  # the report's window for the dip and the falls
    row: dict[str, float | int | str | None] = {
        "task": run.task, "run": run.name, "last_step": int(steps[-1]),
        "dip": float(early.normalized.min() - early.normalized[0]), "falls_100k": int(early.columns["falls"][-1]),
    }  # fmt: skip
    later = np.flatnonzero(phase >= 2)
    if len(later) == 0:
        return row
    start = phase2_start_row(steps, int(later[0]), episodes)
    in_phase2 = np.flatnonzero(phase == 2)
    in_phase2 = in_phase2[in_phase2 > start]
    row["phase2_start"], row["phase2_score"] = int(steps[start]), float(scores[start])
    phase1_rate = 1e4 * falls[start] / max(steps[start], 1.0)
    row["phase1_falls_per_10k"] = float(phase1_rate)
    if len(in_phase2):
        end = in_phase2[-1]
        row["phase2_until"] = int(steps[end])
        row["in_phase3"] = bool(phase[-1] == 3)
        row["phase2_worst_drop"] = float(scores[in_phase2].min() - scores[start])
        rate = 1e4 * (falls[end] - falls[start]) / (steps[end] - steps[start])
        row["phase2_falls_per_10k"] = float(rate)
        row["fall_ratio"] = float(rate / phase1_rate) if phase1_rate > 0 else float("inf")
    if steps[-1] >= LATE:
        row["last5_300k"] = float(scores[steps <= LATE][-5:].mean())
    return row


def phase2_start_row(steps: np.ndarray, first: int, episodes: dict[str, np.ndarray] | None) -> int:
    """The evaluation that scores the policy Phase 1 handed over: the first one logged in Phase 2 when no Phase-2
    episode had ended by then (Phase 1 ended at that step, as ``max_phase1_steps`` ends it), else the one before."""
    if episodes is None or first == 0:
        return first
    ended_in_phase2 = episodes["step"][episodes["phase"] >= 2]
    return first if not len(ended_in_phase2) or ended_in_phase2.min() > steps[first] else first - 1


def read_episodes(runs_dir: Path, run: Run) -> dict[str, np.ndarray] | None:
    """A run's ``seed<k>_episodes.csv`` (step and phase of every finished training episode), if it has one."""
    return episode_log(runs_dir / run.task / f"{run.name}.csv")


def episode_log(csv_path: Path) -> dict[str, np.ndarray] | None:
    """The episode log beside an evaluation CSV (``<stem>_episodes.csv``): step and phase, if there is one."""
    path = csv_path.with_name(f"{csv_path.stem}_episodes.csv")
    if not path.is_file():
        return None
    table = _read_csv(path)
    return {"step": table.get("step", np.zeros(0)), "phase": table.get("phase", np.zeros(0))}


def replayed_run(replay_csv: Path, source_csv: Path) -> tuple[Run, dict[str, np.ndarray] | None]:
    """A replay and its source read as one run: the source's rows (and episodes) up to the replay's checkpoint
    (``from_step`` in its JSON), then the replay's. The source is a :mod:`benchmarks.run` CSV
    (``<task>/<method>/seed<k>.csv``)."""
    for path in (replay_csv, source_csv):
        if not path.is_file():
            raise FileNotFoundError(f"{path} does not exist: give a replay's CSV, then its source run's seed<k>.csv")
    task = source_csv.parent.parent.name
    if not replay_csv.name.startswith(f"{task}_"):
        raise ValueError(f"{replay_csv.name} is not a {task} replay, but {source_csv} is a {task} run: pair a replay "
                         "with the run its checkpoint came from")  # fmt: skip
    replay, source = _read_csv(replay_csv), _read_csv(source_csv)
    if not replay or not source:
        raise ValueError(f"{replay_csv if not replay else source_csv} has no evaluation rows yet")
    record = replay_csv.with_suffix(".json")
    if record.is_file():  # the checkpoint's step; a replay still running has no record yet
        cut = float(json.loads(record.read_text())["from_step"])
    else:  # the checkpoint is the source's evaluation just before the replay's first
        earlier = source["step"][source["step"] < replay["step"][0]]
        cut = float(earlier.max()) if len(earlier) else np.nan
    if cut not in source["step"]:
        raise ValueError(f"{source_csv} has no evaluation at the replay's checkpoint step: not its source")
    keep = source["step"] <= cut

    def column(table: dict[str, np.ndarray], name: str) -> np.ndarray:
        return table.get(name, np.full(len(table["step"]), np.nan))

    columns = {c: np.concatenate([column(source, c)[keep], column(replay, c)]) for c in dict.fromkeys([*source, *replay])}
    episodes = None
    before, after = episode_log(source_csv), episode_log(replay_csv)
    if before is not None and after is not None:
        kept = before["step"] <= cut
        episodes = {k: np.concatenate([before[k][kept], after[k]]) for k in ("step", "phase")}
    name = f"replay/{replay_csv.stem.removeprefix(task + '_')}"
    return Run(task, "replay", name, columns["step"], columns["normalized"], _internals(columns), columns), episodes


def verdicts(row: dict) -> dict[str, bool | None]:
    """Each bound: passed, failed, or ``None`` (not measured yet)."""
    out: dict[str, bool | None] = {"dip": row["dip"] >= BOUNDS["dip"]}
    out["drop"] = row["phase2_worst_drop"] >= BOUNDS["drop"] if "phase2_worst_drop" in row else None
    out["fall_ratio"] = row["fall_ratio"] <= BOUNDS["fall_ratio"] if "fall_ratio" in row else None
    target = TARGET_300K.get(str(row["task"]))
    out["300k"] = row["last5_300k"] >= target if "last5_300k" in row and target is not None else None
    return out


def table(rows: list[dict]) -> str:
    def mark(value: bool | None) -> str:
        return "" if value is None else (" ok" if value else " **no**")

    lines = [
        "| task | run | last step | dip (>= -10) | falls 100k | Phase 2 from | score there | worst Phase-2 drop (>= -15) "
        "| falls/10k Phase 1 -> 2 (<= 1.5x) | last five at 300k |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        ok = verdicts(row)
        drop = f"{row['phase2_worst_drop']:.1f}{mark(ok['drop'])}" if "phase2_worst_drop" in row else "-"
        ratio = "-"
        if "fall_ratio" in row:
            rates = f"{row['phase1_falls_per_10k']:.1f} -> {row['phase2_falls_per_10k']:.1f}"
            ratio = f"{rates} ({row['fall_ratio']:.2f}x){mark(ok['fall_ratio'])}"
        late = f"{row['last5_300k']:.1f}{mark(ok['300k'])}" if "last5_300k" in row else "-"
        start = f"{row['phase2_start']}" if "phase2_start" in row else "-"
        if row.get("phase2_until") is not None:
            start += f" (to {row['phase2_until']}{', then Phase 3' if row['in_phase3'] else ''})"
        score = f"{row['phase2_score']:.1f}" if "phase2_score" in row else "-"
        lines.append(
            f"| {row['task']} | {row['run']} | {row['last_step']} | {row['dip']:.1f}{mark(ok['dip'])} | {row['falls_100k']} "
            f"| {start} | {score} | {drop} | {ratio} | {late} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.criteria", description=__doc__.split("\n")[0])
    parser.add_argument("runs", type=Path, nargs="?", help="a benchmark results folder (<task>/<method>/seed<k>.csv)")
    parser.add_argument("--methods", nargs="*", help="only these methods (default: every one found)")
    parser.add_argument("--replay", nargs=2, action="append", type=Path, default=[], metavar=("REPLAY_CSV", "SOURCE_CSV"),
                        help="a benchmarks.handover replay and the benchmarks.run CSV its checkpoint came from (repeatable)")
    args = parser.parse_args(argv)
    if args.runs is None and not args.replay:
        parser.error("give a results folder, --replay REPLAY_CSV SOURCE_CSV, or both")
    rows = []
    if args.runs is not None:
        runs = [r for r in load_runs(args.runs) if "falls" in r.columns and (not args.methods or r.method in args.methods)]
        if not runs:
            print(f"error: no benchmark run under {args.runs}" + (f" for {args.methods}" if args.methods else ""),
                  file=sys.stderr)  # fmt: skip
            return 2
        rows += [read_criteria(r, read_episodes(args.runs, r)) for r in runs]
    for replay_csv, source_csv in args.replay:
        try:
            rows.append(read_criteria(*replayed_run(replay_csv, source_csv)))
        except (OSError, ValueError) as error:
            print(f"error: {error}", file=sys.stderr)
            return 2
    print(table(rows), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
