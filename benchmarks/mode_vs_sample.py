"""A saved SPAARS model played by its mode (what evaluation scores) and by samples (what training plays), side by side.

    python -m benchmarks.mode_vs_sample hopper-medium \
        logs/ab17/checkpoints/hopper-medium/spaars+kl_trust2se/seed1/step_000040000/model.zip --episodes 10

Both arms run the same ``--episodes`` start states (the env seeded with ``--seed``) with every network frozen, and
record return, D4RL-normalized score, length and falls. A trust region that reads training returns sees the sampled
arm; the benchmark tables see the mode. Writes ``benchmarks/results/mode_vs_sample/<task>_<label>.json``.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

import sb3_spaars
from benchmarks.checkpoints import open_saved_model, saved_model_parser, saved_model_record, write_record
from sb3_spaars import SPAARS
from sb3_spaars.cli import positive_int

OUT_DIR = Path("benchmarks/results/mode_vs_sample")


def play(model: SPAARS, task: str, deterministic: bool, episodes: int, seed: int) -> dict[str, Any]:
    """``episodes`` episodes of the model acting by its mode (``deterministic``) or by sampling, by SB3's
    ``evaluate_policy`` (the harness's evaluation); the env is seeded once, so both arms get the same start states.
    An episode shorter than the time limit fell."""
    env = Monitor(gym.make(task))  # evaluate_policy reads the returns the Monitor saw
    env.reset(seed=seed)
    returns, lengths = evaluate_policy(model, env, n_eval_episodes=episodes, deterministic=deterministic, return_episode_rewards=True)
    assert env.spec is not None and env.spec.max_episode_steps is not None
    return {
        "return_mean": float(np.mean(returns)),
        "normalized": float(sb3_spaars.get_normalized_score(task, np.mean(returns))),
        "length_mean": float(np.mean(lengths)),
        "falls": int(sum(length < env.spec.max_episode_steps for length in lengths)),
        "returns": [float(r) for r in returns],
    }


def main(argv: list[str] | None = None) -> int:
    parser = saved_model_parser("python -m benchmarks.mode_vs_sample", __doc__, OUT_DIR)
    parser.add_argument("--episodes", type=positive_int, default=10)
    args = parser.parse_args(argv)
    try:
        path, model = open_saved_model(args)
    except (ValueError, FileExistsError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    record = {**saved_model_record(parser.prog, args, model, argv), "episodes": args.episodes, "seed": args.seed,
              "mode": play(model, args.task, True, args.episodes, args.seed),
              "sampled": play(model, args.task, False, args.episodes, args.seed)}  # fmt: skip
    write_record(path, record)
    for arm in ("mode", "sampled"):
        result = record[arm]
        print(f"{arm:>8}: normalized {result['normalized']:.1f}, length {result['length_mean']:.0f}, falls {result['falls']}")
    print(f"-> {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
