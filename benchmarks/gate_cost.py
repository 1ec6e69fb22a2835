"""What the gate's picks cost a saved gate model: deterministic evaluation episodes as trained and with the gate held
shut (the model's pi_z alone, as ``predict`` plays it), from the same starts:

    python -m benchmarks.gate_cost maze2d-medium \
        logs/benchmarks/checkpoints/maze2d-medium/spaars_supe/seed0/step_000020000/model.zip

Where shutting the gate scores higher, the gate handed windows to a pi_raw its critic overrates. Writes
``benchmarks/results/gate_cost/<task>_<label>.json`` with the provenance: each arm's episode returns, mean, D4RL
normalized score and success rate (the maze2d tasks' ``info["success"]`` at the episode's end).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import sb3_spaars
from benchmarks.checkpoints import open_or_report, saved_model_parser, saved_model_record, write_record
from benchmarks.run import evaluate_episodes
from sb3_spaars.cli import positive_int
from sb3_spaars.spaars.spaars import SPAARS

OUT_DIR = Path("benchmarks/results/gate_cost")


def evaluate_arm(model: SPAARS, task: str, episodes: int, seed: int, gate_margin: float) -> dict[str, Any]:
    """``episodes`` deterministic episodes with the gate's margin set to ``gate_margin`` (``inf``: it never fires),
    on a fresh env reset with ``seed``, so every arm starts from the same states. The model's margin is restored."""
    saved = model.policy.gate_margin
    env = gym.make(task)
    env.reset(seed=seed)
    try:
        model.policy.gate_margin = gate_margin
        returns, success = evaluate_episodes(model, env, episodes)
    finally:
        model.policy.gate_margin = saved
    mean = float(np.mean(returns))
    return {"returns": returns, "mean_return": round(mean, 3),
            "normalized": round(float(sb3_spaars.get_normalized_score(task, mean)), 3), "success": success}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = saved_model_parser("python -m benchmarks.gate_cost", __doc__, OUT_DIR, "maze2d-medium")
    parser.add_argument("--episodes", type=positive_int, default=10, help="evaluation episodes per arm")
    args = parser.parse_args(argv)
    if (opened := open_or_report(args, "gate", "a {variant}-variant model has no gate to shut; give a gate model")) is None:
        return 2
    path, model = opened
    margin = float(model.policy.gate_margin)
    arms = {name: evaluate_arm(model, args.task, args.episodes, args.seed, m)
            for name, m in (("as_trained", margin), ("gate_shut", float("inf")))}  # fmt: skip
    record = {**saved_model_record(parser.prog, args, model, argv), "episodes": args.episodes, "gate_margin": margin,
              "phase": int(model.phase), **arms}  # fmt: skip
    write_record(path, record)
    print(json.dumps({name: {k: arm[k] for k in ("normalized", "success")} for name, arm in arms.items()}))
    print(f"-> {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
