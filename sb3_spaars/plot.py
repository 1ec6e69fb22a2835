"""Learning curves and SPAARS internals from training logs, as PNG:

    python -m sb3_spaars.plot LOGDIR [-o OUTDIR]

LOGDIR may hold rl-zoo3 run folders (``<algo>/<task>_<id>/evaluations.npz``, plus ``internals.csv`` for SPAARS
runs) and/or benchmark CSVs (``<task>/<method>/seed<k>.csv`` from ``python -m benchmarks.run``). Runs are grouped
by (task, method); each group is drawn as its mean normalized score against env steps with a 95% confidence band
(Student t over runs, on the steps all its runs share). Writes ``<OUTDIR>/curves_<task>.png`` and, where SPAARS
runs are found, ``<OUTDIR>/internals_<task>.png`` (alpha, phase, gate firing rate).
"""

from __future__ import annotations

import argparse
import csv
import re
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import sb3_spaars

INTERNAL_KEYS = ("alpha", "phase", "gate_fire_rate")


@dataclass
class Run:
    """One training run's evaluation curve (normalized score at env steps) and its SPAARS internals over time."""

    task: str
    method: str
    name: str
    steps: np.ndarray
    normalized: np.ndarray
    internals: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    columns: dict[str, np.ndarray] = field(default_factory=dict)  # every column of a benchmark CSV


def _read_csv(path: Path) -> dict[str, np.ndarray]:
    with path.open() as f:
        rows = list(csv.DictReader(f))
    columns = rows[0].keys() if rows else []
    return {c: np.array([float(r[c]) if r[c] not in ("", None) else np.nan for r in rows]) for c in columns}


def _internals(table: dict[str, np.ndarray]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    out = {}
    for key in INTERNAL_KEYS:
        if key in table and np.isfinite(table[key]).any():
            keep = np.isfinite(table[key])
            out[key] = (table["step"][keep], table[key][keep])
    return out


def load_runs(logdir: str | Path) -> list[Run]:
    """Every run found under ``logdir`` (benchmark CSVs and rl-zoo3 run folders)."""
    logdir = Path(logdir)
    runs = []
    for path in sorted(logdir.rglob("*.csv")):
        if path.name == "internals.csv" or len(path.parts) < 3:
            continue
        with path.open() as f:
            header = f.readline().strip().split(",")
        if "step" not in header or "normalized" not in header:
            continue
        table = _read_csv(path)
        if not table:  # header only: the run is at its first evaluation
            continue
        task, method = path.parent.parent.name, path.parent.name
        runs.append(Run(task, method, f"{method}/{path.stem}", table["step"], table["normalized"], _internals(table), table))
    for path in sorted(logdir.rglob("evaluations.npz")):
        folder = path.parent
        task = re.sub(r"_\d+$", "", folder.name)
        if task not in sb3_spaars.TASKS:
            continue
        data = np.load(path)
        returns = data["results"].mean(axis=1)
        internals_path = folder / "internals.csv"
        internals = _internals(_read_csv(internals_path)) if internals_path.is_file() else {}
        runs.append(
            Run(
                task,
                folder.parent.name,
                folder.name,
                data["timesteps"].astype(float),
                np.asarray(sb3_spaars.get_normalized_score(task, returns), dtype=float),
                internals,
            )
        )
    return runs


# Student t's 97.5% quantile by degrees of freedom (two-sided 95%); 1.96 beyond the table.
T_975 = (
    12.706,
    4.303,
    3.182,
    2.776,
    2.571,
    2.447,
    2.365,
    2.306,
    2.262,
    2.228,
    2.201,
    2.179,
    2.160,
    2.145,
    2.131,
    2.120,
    2.110,
    2.101,
    2.093,
    2.086,
    2.080,
    2.074,
    2.069,
    2.064,
    2.060,
    2.056,
    2.052,
    2.048,
    2.045,
    2.042,
)


def t_975(dof: int) -> float:
    """Student t's 97.5% quantile at ``dof`` degrees of freedom (at least 1): the table's, 1.96 beyond it."""
    return T_975[dof - 1] if dof <= len(T_975) else 1.96


def confidence_band(curves: list[np.ndarray] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean over runs (axis 0) and the half-width of its 95% Student-t interval (0 for a single run)."""
    values = np.asarray(curves, dtype=float)
    mean = values.mean(axis=0)
    n = values.shape[0]
    if n < 2:
        return mean, np.zeros_like(mean)
    return mean, t_975(n - 1) * values.std(axis=0, ddof=1) / np.sqrt(n)


def difference_band(a: list[float], b: list[float]) -> tuple[float, float] | None:
    """Mean of ``a`` minus mean of ``b`` and the half-width of its 95% Welch interval (unequal variances, the
    Welch-Satterthwaite degrees of freedom rounded down, so the interval errs wide); None when a side has one value."""
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if len(x) < 2 or len(y) < 2:
        return None
    vx, vy = x.var(ddof=1) / len(x), y.var(ddof=1) / len(y)
    diff = float(x.mean() - y.mean())
    if vx + vy == 0.0:
        return diff, 0.0
    dof = (vx + vy) ** 2 / (vx**2 / (len(x) - 1) + vy**2 / (len(y) - 1))
    return diff, float(t_975(max(int(dof), 1)) * np.sqrt(vx + vy))


def aggregate(runs: list[Run]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(steps, mean, 95% half-width, runs counted) of runs' normalized scores at every step any run evaluated.

    A run counts at the steps up to its last evaluation, so a run extended past the others (e.g. one seed taken to
    300k) shows beyond their end as a mean over fewer runs instead of being cut at the shortest one.
    """
    steps = np.unique(np.concatenate([run.steps for run in runs]))
    mean, half, counts = (np.full(len(steps), np.nan) for _ in range(3))
    for i, step in enumerate(steps):
        values = [np.interp(step, run.steps, run.normalized) for run in runs if run.steps[0] <= step <= run.steps[-1]]
        m, h = confidence_band(np.array(values)[:, None])
        mean[i], half[i], counts[i] = m[0], h[0], len(values)
    return steps, mean, half, counts


def plot_curves(
    runs: list[Run],
    task: str,
    path: Path,
    references: dict[str, float] | None = None,
    colors: dict[str, str] | None = None,
    ylabel: str = "D4RL normalized score",
) -> Path:
    """Mean normalized score per method with its 95% band; ``references`` adds labelled horizontal lines (the data's score).

    :param colors: a colour per method, so one method looks the same in every task's figure (default: matplotlib's cycle).
    :param ylabel: what the runs' ``normalized`` holds (another score, such as a success rate in percent).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[str, list[Run]] = defaultdict(list)
    for run in runs:
        groups[run.method].append(run)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    low, high = 0.0, 100.0
    for method, members in sorted(groups.items()):
        steps, mean, half, counts = aggregate(members)
        full = counts == len(members)
        end = int(np.flatnonzero(full)[-1]) + 1 if full.any() else 0  # where the first run stops, the rest goes dashed
        fewer = f"; fewer after {steps[end - 1] / 1000:g}k, dashed" if 0 < end < len(steps) else ""
        (line,) = ax.plot(
            steps[:end], mean[:end], label=f"{method} (n={len(members)}{fewer})", color=(colors or {}).get(method)
        )
        ax.plot(steps[max(end - 1, 0) :], mean[max(end - 1, 0) :], linestyle="--", color=line.get_color())
        ax.fill_between(steps, mean - half, mean + half, alpha=0.12, color=line.get_color())
        low, high = min(low, float(np.nanmin(mean))), max(high, float(np.nanmax(mean)))
    for label, value in (references or {}).items():
        ax.axhline(value, color="gray", linestyle="--", linewidth=1)
        ax.annotate(label, (0, value), textcoords="offset points", xytext=(2, 3), fontsize=7, color="gray")
    # The view follows the means: with two seeds a 95% t band is +/- 12.7 sd wide and would flatten every curve.
    ax.set_ylim(low - 5.0, high + 10.0)
    ax.set(xlabel="environment steps", ylabel=ylabel, title=f"{task}: mean and 95% CI over runs (bands clipped)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_internals(runs: list[Run], task: str, path: Path) -> Path | None:
    runs = [r for r in runs if r.internals]
    if not runs:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(INTERNAL_KEYS), 1, figsize=(7, 7), sharex=True)
    for ax, key in zip(axes, INTERNAL_KEYS, strict=True):
        for run in runs:
            if key in run.internals:
                ax.plot(*run.internals[key], label=run.name, drawstyle="steps-post" if key == "phase" else "default")
        ax.set_ylabel(key.replace("_", " "))
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[0].set_title(f"{task}: SPAARS internals")
    axes[-1].set_xlabel("environment steps")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_logdir(logdir: str | Path, outdir: str | Path | None = None) -> list[Path]:
    """Draw every task found under ``logdir``; returns the PNGs written."""
    runs = load_runs(logdir)
    if not runs:
        raise FileNotFoundError(
            f"No runs under {logdir}: expected rl-zoo3 run folders with evaluations.npz (train.py with --eval-freq > 0) "
            "or benchmark CSVs from `python -m benchmarks.run`."
        )
    outdir = Path(outdir) if outdir is not None else Path(logdir)
    outdir.mkdir(parents=True, exist_ok=True)
    written = []
    for task in sorted({r.task for r in runs}):
        task_runs = [r for r in runs if r.task == task]
        written.append(plot_curves(task_runs, task, outdir / f"curves_{task}.png"))
        internals = plot_internals(task_runs, task, outdir / f"internals_{task}.png")
        if internals is not None:
            written.append(internals)
    return written


def _maze_axes(task_id: str, width_per_cell: float = 0.6) -> tuple[Any, Any, tuple[float, float, float, float]]:
    """A figure with the task's maze drawn (:func:`_draw_maze`); returns ``(fig, ax, extent)``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, cols = np.asarray(sb3_spaars.get_task(task_id).env_kwargs["maze_map"]).shape
    fig, ax = plt.subplots(figsize=(1.0 + width_per_cell * cols, width_per_cell * rows + 0.6))
    return fig, ax, _draw_maze(ax, task_id)


def _draw_maze(ax: Any, task_id: str) -> tuple[float, float, float, float]:
    """The task's walls in grey on ``ax`` (unit cells centred on the origin, row 0 on top) and the evaluation goal as a
    red star; returns the maze's ``extent`` (x from, x to, y from, y to)."""
    from sb3_spaars.tasks.maze2d_maps import EVAL_GOAL_CELLS

    maze_map = np.asarray(sb3_spaars.get_task(task_id).env_kwargs["maze_map"])
    rows, cols = maze_map.shape
    extent = (-cols / 2, cols / 2, -rows / 2, rows / 2)
    ax.imshow(
        np.ma.masked_equal(maze_map, 0), extent=extent, cmap="Greys", vmin=0, vmax=1.5, interpolation="nearest", zorder=2
    )
    gi, gj = EVAL_GOAL_CELLS[task_id.split("-", 1)[1]]
    ax.plot(
        gj + 0.5 - cols / 2, rows / 2 - gi - 0.5, marker="*", color="red", markersize=14, label="evaluation goal", zorder=4
    )
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    return extent


def _save(fig: Any, path: str | Path) -> Path:
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_maze_coverage(task_id: str, xy: np.ndarray, path: str | Path, title: str | None = None) -> Path:
    """Where a maze2d dataset's (or a policy's) positions lie: a 2-D histogram of ``xy`` over the maze, walls in grey
    and the evaluation goal marked, so a reader sees at a glance which corridors the data covers.

    :param task_id: a ``maze2d-*`` task (its map and goal).
    :param xy: ``(N, 2)`` positions in the task's (gymnasium-robotics) frame.
    """
    fig, ax, extent = _maze_axes(task_id)
    rows, cols = int(extent[3] * 2), int(extent[1] * 2)
    counts, _, _ = np.histogram2d(xy[:, 0], xy[:, 1], bins=(cols * 10, rows * 10), range=[extent[:2], extent[2:]])
    shown = np.ma.masked_equal(counts.T[::-1], 0)
    image = ax.imshow(np.ma.log10(shown), extent=extent, cmap="viridis", interpolation="nearest", zorder=1)
    ax.set_title(title or f"{task_id}: {len(xy):,} positions", fontsize=9)  # wider would run under the colorbar
    ax.legend(loc="upper right", fontsize=7)
    fig.colorbar(image, ax=ax, label="log10 count per 0.1 x 0.1 cell")
    return _save(fig, path)


def binned_mean(xy: np.ndarray, values: np.ndarray, extent: tuple[float, float, float, float], per_cell: int) -> np.ndarray:
    """The mean of ``values`` over the positions ``xy`` in each of ``per_cell`` x ``per_cell`` bins per maze cell, as an
    image (row 0 on top; NaN where no position fell)."""
    cols, rows = round(extent[1] - extent[0]), round(extent[3] - extent[2])
    bins, ranges = (cols * per_cell, rows * per_cell), [extent[:2], extent[2:]]
    counts, _, _ = np.histogram2d(xy[:, 0], xy[:, 1], bins=bins, range=ranges)
    sums, _, _ = np.histogram2d(xy[:, 0], xy[:, 1], bins=bins, range=ranges, weights=values)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, sums / counts, np.nan).T[::-1]


def plot_maze_gate_map(
    task_id: str, xy: np.ndarray, panels: dict[str, np.ndarray], path: str | Path, title: str = "", per_cell: int = 3
) -> Path:
    """One maze per panel, each coloured by a per-state statistic's mean where the policy went (the gate's fire rate,
    A_exploit, sigma_raw), walls in grey, the evaluation goal starred: where the gate hands control to pi_raw, at a
    glance. Bins no state reached stay blank.

    :param xy: ``(N, 2)`` positions of the rollout's states.
    :param panels: a title and ``(N,)`` values per panel.
    :param per_cell: bins per maze cell along each axis.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, cols = np.asarray(sb3_spaars.get_task(task_id).env_kwargs["maze_map"]).shape
    fig, axes = plt.subplots(1, len(panels), figsize=(len(panels) * (1.6 + 0.55 * cols), 0.55 * rows + 1.0), squeeze=False)
    for ax, (name, values) in zip(axes[0], panels.items(), strict=True):
        extent = _draw_maze(ax, task_id)
        image = ax.imshow(binned_mean(xy, np.asarray(values, dtype=float), extent, per_cell), extent=extent,
                          cmap="viridis", interpolation="nearest", zorder=1)  # fmt: skip
        ax.set_title(name, fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
        fig.colorbar(image, ax=ax, fraction=0.046, pad=0.02)
    if title:
        fig.suptitle(title, fontsize=9)
    return _save(fig, path)


def maze_skill_rollouts(
    task_id: str, skill_model: Any, starts: int = 4, samples: int = 8, steps: int | None = None, seed: int = 0
) -> np.ndarray:
    """What a skill model's skills do in a maze: from ``starts`` random start states, ``samples`` skills z ~ p(z | s_1)
    each, every one held for ``steps`` env steps (default: the model's horizon H, at least 10) with a_t = Dec(z, s_t).

    :return: the point mass's positions, ``(starts, samples, steps + 1, 2)``.
    """
    import gymnasium as gym
    import torch as th

    env = gym.make(task_id).unwrapped
    steps = steps or max(10, int(skill_model.horizon))
    rng = np.random.default_rng(seed)
    out = np.zeros((starts, samples, steps + 1, 2))
    for i in range(starts):
        start_seed = int(rng.integers(2**31))
        for j in range(samples):
            obs, _ = env.reset(seed=start_seed)  # the same start state for every skill of this row
            with th.no_grad():
                mean, log_std = skill_model.prior(th.as_tensor(obs, dtype=th.float32)[None])
                z = mean + log_std.exp() * th.as_tensor(rng.standard_normal(mean.shape), dtype=th.float32)
            out[i, j, 0] = obs[:2]
            for t in range(steps):
                with th.no_grad():
                    action = skill_model.decode(z, th.as_tensor(obs, dtype=th.float32)[None])[0].numpy()
                obs, *_ = env.step(action)
                out[i, j, t + 1] = obs[:2]
    env.close()
    return out


def plot_maze_skills(task_id: str, skill_model: Any, path: str | Path, **kwargs: Any) -> tuple[Path, np.ndarray]:
    """:func:`maze_skill_rollouts` drawn over the maze, one colour per start state (a dot marks each start), so a
    reader sees whether the skills are movements along corridors rather than noise. Returns the PNG and the rollouts."""
    rollouts = maze_skill_rollouts(task_id, skill_model, **kwargs)
    fig, ax, _ = _maze_axes(task_id, width_per_cell=0.8)
    colours = ["tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink", "tab:cyan", "tab:olive"]
    for i, paths in enumerate(rollouts):
        colour = colours[i % len(colours)]
        for xy in paths:
            ax.plot(xy[:, 0], xy[:, 1], color=colour, linewidth=1.0, alpha=0.8, zorder=3)
        ax.plot(*paths[0, 0], marker="o", color=colour, markersize=5, zorder=5)
    steps = rollouts.shape[2] - 1
    title = f"{task_id}: {rollouts.shape[1]} skills z ~ p(z | s)\nfrom each of {rollouts.shape[0]} starts, {steps} steps"
    ax.set_title(title, fontsize=9)
    ax.legend(loc="upper right", fontsize=7)
    return _save(fig, path), rollouts


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sb3_spaars.plot", description=__doc__.split("\n")[0])
    parser.add_argument("logdir")
    parser.add_argument("-o", "--outdir", default=None, help="where the PNGs go (default: LOGDIR)")
    args = parser.parse_args(argv)
    try:
        paths = plot_logdir(args.logdir, args.outdir)
    except FileNotFoundError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    for path in paths:
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
