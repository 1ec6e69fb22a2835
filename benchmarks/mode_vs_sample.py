"""A saved SPAARS model played by its mode (what evaluation scores) and by samples (what training plays), side by side.

    python -m benchmarks.mode_vs_sample hopper-medium \
        logs/ab17/checkpoints/hopper-medium/spaars+kl_trust2se/seed1/step_000040000/model.zip --episodes 10

Both arms run the same ``--episodes`` start states (seeds ``seed``, ``seed + 1``, ...) with every network frozen, and
record return, D4RL-normalized score, length and falls. A trust region that reads training returns sees the sampled
arm; the benchmark tables see the mode. Writes ``benchmarks/results/mode_vs_sample/<task>_<label>.json``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import sb3_spaars
from benchmarks.checkpoints import open_saved_model, saved_model_parser
from sb3_spaars import SPAARS
from sb3_spaars.cli import positive_int
from sb3_spaars.provenance import provenance

OUT_DIR = Path("benchmarks/results/mode_vs_sample")


def play(model: SPAARS, task: str, deterministic: bool, episodes: int, seed: int) -> dict[str, Any]:
    """``episodes`` episodes of the model acting by its mode (``deterministic``) or by sampling."""
    env = gym.make(task)
    returns, lengths, falls = [], [], 0
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        total, length, done = 0.0, 0, False
        while not done:
            action, _ = model.predict(obs, deterministic=deterministic)
            obs, reward, terminated, truncated, _ = env.step(action)
            total, length, done = total + float(reward), length + 1, terminated or truncated
        returns.append(total)
        lengths.append(length)
        falls += int(terminated)
    return {
        "return_mean": float(np.mean(returns)),
        "normalized": float(sb3_spaars.get_normalized_score(task, np.mean(returns))),
        "length_mean": float(np.mean(lengths)),
        "falls": falls,
        "returns": returns,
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
    record = {**provenance(), "task": args.task, "model": str(args.model), "model_num_timesteps": int(model.num_timesteps),
              "command": "python -m benchmarks.mode_vs_sample " + " ".join(sys.argv[1:] if argv is None else argv),
              "episodes": args.episodes, "seed": args.seed,
              "mode": play(model, args.task, True, args.episodes, args.seed),
              "sampled": play(model, args.task, False, args.episodes, args.seed)}  # fmt: skip
    args.out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=2))
    for arm in ("mode", "sampled"):
        result = record[arm]
        print(f"{arm:>8}: normalized {result['normalized']:.1f}, length {result['length_mean']:.0f}, falls {result['falls']}")
    print(f"-> {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
