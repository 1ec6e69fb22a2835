"""Summarize the benchmark runs into ``benchmarks/RESULTS.md`` and learning-curve PNGs:

    python -m benchmarks.report [--runs benchmarks/results/runs] [--out benchmarks/RESULTS.md]

Per task and method: normalized score at 50k / 100k / 300k env steps (mean and 95% Student-t CI over seeds), the
offline-to-online dip (lowest evaluation minus the first), training falls and env-steps/s (these three over the
first 100k steps, so that a run extended to 300k compares with the others), and how many seeds reached each budget;
on tasks that report a success rate (maze2d) also the evaluation success rate at each budget, with its own curves,
and, where SUPE ran, the steps each method needs to hold SUPE's final success rate (every later evaluation at or
above it) and to reach its final score (the paper's sample-efficiency claim); there the falls column counts wall
strikes, the maze's own unsafe events.
Under each table, the methods below SAC from scratch's mean at 100k, and on the maze tasks below SUPE's, each mean with
its seed count.
Cells no finished run reaches are left as "not run". Curves go to ``results/curves_<task>.png`` beside the report (drawn by :mod:`sb3_spaars.plot`).
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from benchmarks.run import METHODS, RESULTS_DIR, dataset_provenance
from sb3_spaars.plot import confidence_band, difference_band, load_runs, plot_curves
from sb3_spaars.tasks import get_task

BUDGETS = (50_000, 100_000, 300_000)
SAFETY_WINDOW = 100_000  # dip, falls and speed are read over the first this many env steps of every run


def value_at(run, step: int, column: str = "normalized") -> float:
    """The evaluation at ``step`` (the last one at or before it, if the run evaluated in between); NaN if not reached.
    ``column``: another of the run's CSV columns (``"success"``)."""
    if run.steps.max() < step:
        return float("nan")
    values = run.normalized if column == "normalized" else run.columns.get(column, np.full(len(run.steps), np.nan))
    return float(values[run.steps <= step][-1])


def scores_success(runs: list) -> bool:
    """Whether the task reports a success rate (maze2d): some run's ``success`` column has a value."""
    return any(np.isfinite(r.columns.get("success", np.array([np.nan]))).any() for r in runs)


def success_runs(runs: list) -> list:
    """The runs with their success rate, in percent, as the curve ``plot_curves`` draws."""
    return [replace(r, normalized=100.0 * r.columns["success"]) for r in runs if "success" in r.columns]


# issue 20's table on the maze2d tasks; its "iql" is OPAL-IQL fine-tuned, as SUPE's paper compares
NAVIGATION_ROWS = ("sac", "rlpd", "opal_iql", "supe", "spaars", "spaars_supe")
SKILL_ONLY_ROWS = ("opal_iql", "supe", "spaars_supe")  # need an OPAL over H-step windows: planned on the maze2d tasks only


def is_navigation(task: str) -> bool:
    """The maze2d tasks: SUPE's rows, wall strikes for falls, and none of issue 17's locomotion ablation (there
    ``spaars`` is the schedule over OPAL, not the locomotion entry the ablation builds up to)."""
    return get_task(task).family == "maze2d"


def table_methods(task: str, runs: list) -> list[str]:
    """The rows of ``task``'s table: every method that ran on it, and the ones still to run there (shown as "not run"):
    on the maze2d tasks the navigation rows, elsewhere every method but the skill-only ones."""
    ran = {r.method for r in runs}
    navigation = is_navigation(task)
    skill_only = {m for m in METHODS if m.split("+")[0] in SKILL_ONLY_ROWS}  # their A/B rows too
    planned = set(NAVIGATION_ROWS) if navigation else set(METHODS) - skill_only
    return [m for m in METHODS if m in ran or m in planned]


def supe_final(runs: list, column: str = "success") -> float | None:
    """SUPE's final ``column`` on a task (``"success"``, 0-1, or ``"normalized"``): the mean over its runs of their last
    evaluation's; None without SUPE."""
    finals = [float(r.columns[column][-1]) for r in runs if r.method == "supe" and column in r.columns]
    return float(np.mean(finals)) if finals else None


def steps_to_reach(run, target: float, column: str = "success", hold: bool = False) -> float:
    """The first evaluation step whose ``column`` is at least ``target`` (issue 20's sample-efficiency reading), or with
    ``hold`` the first from which every later evaluation of the run is too; NaN if the run never reached (or ends
    below) it. A run whose warm start is at the target at step 0 and then dips reaches it at 0k but holds it only
    from where it recovers."""
    at_target = run.columns[column] >= target - 1e-9
    if hold:  # at the target here and at every later evaluation
        at_target = np.logical_and.accumulate(at_target[::-1])[::-1]
    reached = run.steps[at_target]
    return float(reached[0]) if len(reached) else float("nan")


def reach_cell(members: list, target: float, column: str = "success", hold: bool = False) -> str:
    """Steps to ``target`` of ``column`` (``hold``: to hold it) over the seeds that did, and how many did."""
    steps = [steps_to_reach(r, target, column, hold) for r in members]
    reached = np.asarray([v / 1000.0 for v in steps if np.isfinite(v)])
    if not len(reached):
        return f"not reached (0/{len(steps)} seeds)"
    mean, half = confidence_band(reached[:, None])
    spread = f" +/- {half[0]:.0f}k" if len(reached) > 1 else ""
    return f"{mean[0]:.0f}k{spread} ({len(reached)}/{len(steps)} seeds)"


def cell(values: list[float], digits: int = 1) -> str:
    values = [v for v in values if np.isfinite(v)]
    if not values:
        return "not run"
    mean, half = confidence_band(np.array(values)[:, None])
    shown = round(float(mean[0]), digits) + 0.0  # + 0.0: a tiny negative mean prints as 0.0, not -0.0
    if len(values) == 1:
        return f"{shown:.{digits}f} (n=1)"
    return f"{shown:.{digits}f} +/- {half[0]:.{digits}f} (n={len(values)})"


def against(runs: list, reference: str = "sac", name: str = "SAC", label: str = "SAC from scratch",
            budget: int = 100_000) -> str:
    """One line naming the methods whose mean score at ``budget`` is below ``reference``'s, by how much, and over how
    many seeds each mean is, then the plain verdict: which differences the seeds' 95% Welch interval separates from 0
    (one seed against two is a reading, not a verdict).

    :param reference: the harness row to compare against (``"sac"``; ``"supe"`` on the maze tasks, issue 20)
    :param name: how the line names it
    :param label: how the line's head names it
    """
    scores: dict[str, list[float]] = {}
    for method in METHODS:
        values = [v for v in (value_at(r, budget) for r in runs if r.method == method) if np.isfinite(v)]
        if values:
            scores[method] = values
    head = f"Against {label} at {budget // 1000}k (means over seeds"
    if reference not in scores:
        return head + f"): {name} has no run that reached {budget // 1000}k here yet."
    base = scores.pop(reference)
    base_mean = float(np.mean(base))
    others = {m: (float(np.mean(v)) - base_mean, len(v)) for m, v in scores.items()}
    below = [f"**{m}** ({d:+.1f}, n={n})" for m, (d, n) in others.items() if d < 0]
    above = [f"{m} ({d:+.1f}, n={n})" for m, (d, n) in others.items() if d >= 0]
    separated = []
    for method, values in scores.items():
        band = difference_band(values, base)
        if band is not None and abs(band[0]) > band[1]:
            separated.append(f"{method} {'above' if band[0] > 0 else 'below'} ({band[0]:+.1f} +/- {band[1]:.1f})")
    welch = "by the 95% Welch interval of the difference"
    verdict = (f"Separated from {name} {welch}: {', '.join(separated)}; every other" if separated
               else f"No row is separated from {name} {welch}: every")
    return (f"{head}, {name} {base_mean:.1f}, n={len(base)}): loses to {name}: {', '.join(below) or 'none'}; "
            f"at or above {name}: {', '.join(above) or 'none'}. {verdict} row's interval contains 0 or has one seed.")


def run_meta(runs_dir: Path, task: str, method: str, seed_name: str) -> dict:
    path = runs_dir / task / method / f"{seed_name}.json"
    return json.loads(path.read_text()) if path.is_file() else {}


def draw_key(record: dict) -> tuple:
    """What tells one generated draw of a dataset from another (regenerating gives a new one unless the seed fixes it)."""
    return record.get("created_utc"), record.get("dataset_episodes"), record.get("dataset_episode_return_mean")


def task_datasets(task: str, runs: list, metas: dict[str, dict]) -> list[tuple[dict, list[str]]]:
    """Each distinct dataset record the task's runs carry (``metas``: each run's JSON by name), with the runs that
    used it; else the generated dataset's own."""
    draws: dict[tuple, tuple[dict, list[str]]] = {}
    for r in runs:
        record = metas[r.name].get("dataset_provenance")
        if record:
            draws.setdefault(draw_key(record), (record, []))[1].append(r.name)
    if draws:
        return list(draws.values())
    from sb3_spaars.data.minari_source import minari_dataset_path

    record = dataset_provenance({"path": str(minari_dataset_path(get_task(task).local_minari_id))})
    return [(record, [r.name for r in runs])] if record else []


def dataset_line(record: dict, task: str, names: list[str] | None) -> str:
    if "protocol" not in record:
        return f"Dataset: {record}."
    used_by = f" Used by: {', '.join(names)}." if names else ""

    def number(key: str) -> str:  # maze2d's data have no evaluation episodes, hence no return or score: None
        value = record.get(key)
        return "n/a" if value is None else f"{value:.1f}"

    if record.get("dataset_goal_step_fraction") is not None:  # maze2d: a waypoint controller toward random goals
        collected = (f"a waypoint controller's stretches toward random goals, {100 * record['dataset_goal_step_fraction']:.2f}% "
                     f"of steps at the evaluation goal")
    else:
        collected = (f"mean episode return {number('dataset_episode_return_mean')} = {number('dataset_normalized_score')} "
                     f"normalized; behaviour policy stochastic return {number('behavior_stochastic_return_mean')} = "
                     f"{number('behavior_normalized_score')} normalized")
    return (f"Dataset: `{record.get('task_id', task)}` {record['protocol']} ({record.get('dataset_transitions')} "
            f"transitions, {record.get('dataset_episodes')} episodes, {collected}; generated {record.get('created_utc', '?')} "
            f"at commit {str(record.get('commit'))[:7]}, `{record.get('command')}`).{used_by}")


def task_section(task: str, runs: list, metas: dict[str, dict], draws: list[tuple[dict, list[str]]], curves_link: str,
                 success_link: str | None = None) -> list[str]:
    lines = [f"## {task}", ""]
    finished = [m for m in metas.values() if m.get("status") == "finished"]
    for record, names in draws:  # runs are named only when they did not all use the same draw
        lines += [dataset_line(record, task, names if len(draws) > 1 else None), ""]
    commits = sorted({str(seg.get("commit"))[:12] for m in finished for seg in (m.get("segments") or [m])})
    lines += [f"Runs' commits: {', '.join(commits) or 'none finished'}. Deterministic evaluation, "
                  f"{finished[0].get('eval_episodes') if finished else '?'} episodes every "
                  f"{finished[0].get('eval_every') if finished else '?'} env steps; D4RL normalized scores.", ""]
    shapes = sorted({re.sub(r"--methods \S+ --seeds \S+", "--methods <method> --seeds <seed>", str(m.get("command"))) for m in finished})
    lines += [f"Command for each run: {', '.join(f'`{c}`' for c in shapes)}; then `python -m benchmarks.report`.", ""]
    window = f"first {SAFETY_WINDOW // 1000}k"
    success = scores_success(runs)
    target = supe_final(runs) if success else None
    # A run that starts at SUPE's final success rate (pi_z inheriting OPAL-IQL's) would reach it at 0k whatever came
    # after, so the success column counts the steps to hold it; the score's, the steps to reach it.
    score_target = supe_final(runs, "normalized") if success else None
    rates = " success % at 50k | 100k | 300k |" if success else ""
    reach = target is not None and score_target is not None
    if reach:
        rates += (f" steps to hold SUPE's final success rate ({100 * target:.0f}%) | steps to SUPE's final score "
                  f"({score_target:.1f}) |")
    unsafe = "wall strikes" if is_navigation(task) else "falls"  # the CSV's falls column counts either
    header = (f"| method | step 0 | 50k | 100k | 300k |{rates} dip (min - first), {window} | {unsafe}, {window} | "
              f"env-steps/s, {window} | seeds |")
    lines += [header, "|---" * (header.count("|") - 1) + "|"]
    for method in table_methods(task, runs):
        members = [r for r in runs if r.method == method]
        if not members:
            rest = (" - | - | - |" if success else "") + (" - | - |" if reach else "")
            lines.append(f"| {method} | not run | not run | not run | not run |{rest} - | - | - | 0 |")
            continue
        dips, falls, speeds = first_window(members)
        done = [r for r in members if metas[r.name].get("status") == "finished"]
        row = [method, cell([value_at(r, 0) for r in members])]
        row += [cell([value_at(r, b) for r in members]) for b in BUDGETS]
        if success:
            row += [cell([100.0 * value_at(r, b, "success") for r in members], digits=0) for b in BUDGETS]
        if reach:
            assert target is not None and score_target is not None
            row += [reach_cell(members, target, hold=True), reach_cell(members, score_target, "normalized")]
        row.append(cell(dips))
        row.append(cell(falls, digits=0))
        row.append(cell(speeds))
        row.append(str(len(done)))
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", against(runs), ""]
    if reach:  # the navigation tasks: issue 20's question is SPAARS-SUPE against SUPE
        lines += [against(runs, "supe", "SUPE", "SUPE"), ""]
    lines += [f"![{task}]({curves_link})", ""]
    if success_link:
        lines += [f"![{task}: success rate]({success_link})", ""]
    return lines


def first_window(members: list) -> tuple[list[float], list[float], list[float]]:
    """Each run's dip (lowest evaluation minus the first), training falls and env-steps/s over the first
    :data:`SAFETY_WINDOW` env steps (falls NaN for a run that has not reached it)."""
    dips, falls, speeds = [], [], []
    for r in (up_to(r, SAFETY_WINDOW) for r in members):
        steps, fall = r.steps, r.columns["falls"]
        falls.append(float(fall[-1]) if steps.max() >= SAFETY_WINDOW else float("nan"))
        dips.append(float(r.normalized.min() - r.normalized[0]))
        speed, gaps = r.columns["steps_per_s"][1:], np.diff(steps)
        keep = np.isfinite(speed) & (speed > 0)
        # Total steps over total training time, so a fast uniform warm-up does not dominate a mean of rates.
        speeds.append(float(gaps[keep].sum() / (gaps[keep] / speed[keep]).sum()) if keep.any() else float("nan"))
    return dips, falls, speeds


# Issue 17's ablation: from the paper's Algorithm 1 to spaars_sac.yml, one fix per row, each row the one above it
# with that fix on. Read over the first SAFETY_WINDOW steps, which Phase 1 fills on every run so far (checked per
# run below), so the hand-over's fixes (the guard, the anchor: they act from Phase 2 on) are not in these rows.
ABLATION = {
    "spaars_paper": "Algorithm 1 as written (`spaars_paper.yml`)",
    "spaars_unguarded": "+ the dataset in the buffer, 5k critic pretraining steps, pi_z's target entropy at the "
                        "prior's, pi_raw's std fitted by BC (`spaars_unguarded.yml`, the `spaars+<fix>` rows' base)",
    "spaars+kl_trust_mode": "+ pi_z's KL to the prior budgeted, the budget grown or shrunk on windows of mode probes' "
                            "returns (`latent_divergence='prior_kl'`, `latent_kl_ramp='returns'`, `latent_kl_tolerance=2.0`, "
                            "`latent_kl_evidence='mode'`)",
    "spaars": "+ a failed window restores the last accepted pi_z (`latent_kl_rollback`); = `spaars_sac.yml`, whose "
              "guard, its ratchet and the anchor leave Phase 1 bit for bit as it was "
              "(`test_the_hand_over_fixes_leave_phase_1_bit_for_bit_as_it_was`)",
}


def ablation_section(task: str, runs: list) -> list[str]:
    """The ablation rows with runs on ``task`` at the first SAFETY_WINDOW steps, then every other ``spaars+<fix>``
    row with runs there (fixes tried and not adopted), each named by the settings it changes."""
    default = METHODS["spaars"].hyperparams(task)
    rows = list(ABLATION.items())
    for m in (m for m in METHODS if m.startswith("spaars+") and m not in ABLATION):
        changed = METHODS[m].overrides
        kept = "its settings are the default's" if all(default.get(k) == v for k, v in changed) else "not in the default"
        rows.append((m, "+ " + ", ".join(f"`{k}={v!r}`" for k, v in changed) + f" ({kept})"))
    end = f"{SAFETY_WINDOW // 1000}k"
    lines = [f"### Ablation on {task}, first {end} (issue 17)", "",
             f"| row | what it adds | step 0 | 50k | {end} | dip, first {end} | falls, first {end} | "
             "in Phase 1 throughout | runs |", "|---|---|---|---|---|---|---|---|---|"]
    for method, adds in rows:
        members = [up_to(r, SAFETY_WINDOW) for r in runs if r.method == method]
        members = [r for r in members if r.steps.max() >= SAFETY_WINDOW]
        if not members and method not in ABLATION:
            continue
        dips, falls, _ = first_window(members)
        # A run read here as Phase 1's fixes alone must not have reached Phase 2 before the last evaluation read.
        phase1 = [bool(np.all(r.columns.get("phase", np.ones(1))[r.steps < SAFETY_WINDOW] <= 1)) for r in members]
        held = f"{sum(phase1)} of {len(members)}" if members else "-"
        cells = [cell([value_at(r, b) for r in members]) for b in (0, 50_000, SAFETY_WINDOW)]
        lines.append(f"| {method} | {adds} | {' | '.join(cells)} | {cell(dips)} | {cell(falls, digits=0)} | {held} | "
                     f"{len(members)} |")
    return [*lines, ""]


def up_to(run, steps: int | None):
    """``run``'s rows up to ``steps`` (all if None): a finished run's up to the steps its JSON records (a run being
    extended has more rows, not yet vouched for), or any run's first ``SAFETY_WINDOW`` steps."""
    keep = run.steps <= steps if steps is not None else np.ones(len(run.steps), bool)
    if keep.all():
        return run
    internals = {k: (x[x <= steps], y[x <= steps]) for k, (x, y) in run.internals.items()}
    return replace(run, steps=run.steps[keep], normalized=run.normalized[keep], internals=internals,
                   columns={k: v[keep] for k, v in run.columns.items()})


def unfinished_section(runs_dir: Path, runs: list) -> list[str]:
    """Runs still going (or killed): where they are, kept out of the tables and curves above."""
    lines = ["## Unfinished runs (not in the tables or curves)", "", "| task | run | last step | normalized there | lowest so far | falls so far |",
             "|---|---|---|---|---|---|"]
    for r in runs:
        falls = r.columns["falls"]
        lines.append(f"| {r.task} | {r.name} | {int(r.steps[-1])} | {r.normalized[-1]:.1f} | {r.normalized.min():.1f} | {int(falls[-1])} |")
    return [*lines, ""]


def method_colors() -> dict[str, str]:
    """A colour per method, the same in every figure and no two alike: matplotlib's 10-colour cycle ("C<i>") repeats
    every 10 methods, so sac and supe drew in one colour on the maze figures."""
    from matplotlib import colormaps
    from matplotlib.colors import to_hex

    names = ("tab20", "tab20b", "tab20c", "Dark2", "Set1", "Set2", "Accent")  # qualitative maps, tab20's first
    palette = list(dict.fromkeys(to_hex(c) for name in names for c in colormaps[name].colors))  # type: ignore[attr-defined]
    assert len(METHODS) <= len(palette), "more methods than distinct colours: extend the palette"
    return {method: palette[i] for i, method in enumerate(METHODS)}


def write_report(runs_dir: Path, out: Path, preamble: str = "") -> Path:
    everything = [(r, run_meta(runs_dir, r.task, r.method, r.name.split("/")[1])) for r in load_runs(runs_dir)]
    runs = [up_to(r, meta.get("steps")) for r, meta in everything if meta.get("status") == "finished"]
    unfinished = [r for r, meta in everything if meta.get("status") != "finished"]
    colors = method_colors()
    (out.parent / "results").mkdir(parents=True, exist_ok=True)
    tasks = sorted({r.task for r in runs})
    lines = ["# Benchmark results", "", preamble, ""] if preamble else ["# Benchmark results", ""]
    for task in tasks:
        task_runs = [r for r in runs if r.task == task]
        metas = {r.name: meta for r, meta in everything if r.task == task}
        draws = task_datasets(task, task_runs, metas)
        references = {f"dataset ({record['dataset_normalized_score']:.1f})": record["dataset_normalized_score"]
                      for record, _ in draws if record.get("dataset_normalized_score") is not None} or None
        png = plot_curves(task_runs, task, out.parent / "results" / f"curves_{task}.png", references, colors)
        success_png = None
        if scores_success(task_runs):
            success_png = plot_curves(success_runs(task_runs), task, out.parent / "results" / f"success_{task}.png",
                                      colors=colors, ylabel="evaluation success rate (%)")
        lines += task_section(task, task_runs, metas, draws, png.relative_to(out.parent).as_posix(),
                              success_png.relative_to(out.parent).as_posix() if success_png else None)
        if not is_navigation(task) and any(r.method in ABLATION for r in task_runs):
            lines += ablation_section(task, task_runs)
    if unfinished:
        lines += unfinished_section(runs_dir, unfinished)
    out.write_text("\n".join(lines) + "\n")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.report", description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=Path, default=RESULTS_DIR)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/RESULTS.md"))
    parser.add_argument("--preamble", type=Path, default=Path("benchmarks/results/preamble.md"),
                        help="markdown put above the tables (method settings, what was tuned, findings)")
    args = parser.parse_args(argv)
    preamble = args.preamble.read_text().strip() if args.preamble.is_file() else ""
    print(write_report(args.runs, args.out, preamble))
    return 0


if __name__ == "__main__":
    sys.exit(main())
