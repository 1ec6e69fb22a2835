"""Where the gate hands control to pi_raw: a saved SPAARS gate model's fire rate, A_exploit and sigma_raw over a maze.

    python -m benchmarks.gate_map maze2d-medium \
        logs/benchmarks/checkpoints/maze2d-medium/spaars_supe/seed0/step_000050000/model.zip

Rolls the model out for ``--steps`` env steps as it trains (sampled actions, skills and the gate's choice held for each
H-step window; ``--deterministic`` plays the modes) and draws, over the maze's (x, y), the share of states where the
executed window was pi_raw's, the mean A_exploit and the mean sigma_raw (the paper's Figure 3 asks whether the gate
fires near the goal). Run it on several checkpoints of one run to see the map change. Writes
``benchmarks/results/gate_map/<task>_<label>.png`` and a ``.json`` with the provenance and the fire rate by distance
to the evaluation goal.
"""

from __future__ import annotations

import itertools
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from benchmarks.checkpoints import open_or_report, saved_model_parser, saved_model_record, write_record
from benchmarks.gate_stats import rollout_stats
from sb3_spaars.cli import positive_int
from sb3_spaars.plot import plot_maze_gate_map

OUT_DIR = Path("benchmarks/results/gate_map")
GOAL_DISTANCE_EDGES = (0.0, 1.0, 2.0, 4.0, np.inf)  # in maze cells


def fire_rate_by_goal_distance(xy: np.ndarray, fired: np.ndarray, goal_xy: np.ndarray) -> list[dict[str, Any]]:
    """The gate's fire rate among the states at each band of Euclidean distance (in cells) to the goal."""
    distance = np.linalg.norm(xy - np.asarray(goal_xy), axis=-1)
    bands = []
    for low, high in itertools.pairwise(GOAL_DISTANCE_EDGES):
        inside = (distance >= low) & (distance < high)
        rate = float(fired[inside].mean()) if inside.any() else None
        bands.append({"from": low, "to": None if np.isinf(high) else high, "states": int(inside.sum()), "fire_rate": rate})
    return bands


def main(argv: list[str] | None = None) -> int:
    parser = saved_model_parser("python -m benchmarks.gate_map", __doc__, OUT_DIR, "maze2d-medium")
    parser.add_argument("--steps", type=positive_int, default=5000, help="env steps to roll out")
    parser.add_argument("--deterministic", action="store_true", help="the training actors play their modes")
    args = parser.parse_args(argv)
    if not args.task.startswith("maze2d-"):
        print(f"error: the gate map draws a maze; {args.task} is not a maze2d task", file=sys.stderr)
        return 2
    refusal = "this is a {variant}-variant model; the gate map reads a gate model (variant='gate')"
    if (opened := open_or_report(args, "gate", refusal)) is None:
        return 2
    path, model = opened
    env = gym.make(args.task)
    try:
        stats = rollout_stats(model, env, args.steps, args.seed, deterministic=args.deterministic)
    except ValueError as exc:
        print(f"error: {args.model}: {exc}", file=sys.stderr)
        return 2
    xy = stats["obs"][:, :2]  # the point mass's position: the first two coordinates of a maze2d observation
    step = int(model.num_timesteps)
    image = plot_maze_gate_map(
        args.task, xy,
        {"gate fires (pi_raw's window)": stats["fired"], "A_exploit": stats["advantage"], "sigma_raw": stats["sigma_raw"]},
        path.with_suffix(".png"), title=f"{args.task}, {args.model} at step {step:,}: {args.steps:,} states",
    )  # fmt: skip
    record = {
        **saved_model_record(parser.prog, args, model, argv), "rollout_steps": args.steps, "seed": args.seed,
        "deterministic": args.deterministic, "horizon": model.policy.skill_model.horizon, "image": str(image),
        "fire_rate": float(stats["fired"].mean()), "advantage_mean": float(stats["advantage"].mean()),
        "sigma_raw_mean": float(stats["sigma_raw"].mean()),
        "fire_rate_by_goal_distance": fire_rate_by_goal_distance(xy, stats["fired"], env.unwrapped.goal_xy),
    }  # fmt: skip
    write_record(path, record)
    print(f"fire rate {record['fire_rate']:.3f} -> {image}, {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
