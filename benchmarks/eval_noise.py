"""How much one evaluation of a fixed policy swings: a saved model's deployed policy over many evaluation episodes.

    python -m benchmarks.eval_noise walker2d-medium \
        logs/benchmarks/checkpoints/walker2d-medium/spaars/seed2/step_000030000/model.zip --seed 2 --evaluations 10

Plays ``predict`` (deterministic: what :mod:`benchmarks.run` evaluates) for ``--evaluations`` evaluations of
``--group`` episodes, made as the harness makes them, on the evaluation env it gives a run of seed ``--seed`` started at
``--from-step`` (:func:`benchmarks.run.evaluation_env`): the first evaluation is that run's first after
``--from-step``, the second its second, and so on, so where the run's policy stayed the same they read what the run's
CSV reads. Reports the normalized mean over all episodes with its 95% Student-t interval, and each evaluation's mean,
the unit one benchmark row reads: their spread is how far apart two evaluations of one policy can be, which the dip
and hand-over bounds (10 points, 15 points) must be read against; ``null_bounds`` says how often this policy, never
changing, would fail each bound over ten later evaluations by that noise alone (a bootstrap over its episodes). Writes
``benchmarks/results/eval_noise/<task>_<label>.json`` with the provenance.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.evaluation import evaluate_policy

import sb3_spaars
from benchmarks.checkpoints import open_or_report, saved_model_parser, saved_model_record, write_record
from benchmarks.criteria import BOUNDS
from benchmarks.run import evaluation_env
from sb3_spaars.cli import positive_int
from sb3_spaars.plot import confidence_band

OUT_DIR = Path("benchmarks/results/eval_noise")


def null_bound_failures(
    normalized: np.ndarray, group: int, later: int = 10, draws: int = 20_000, seed: int = 0
) -> dict[str, float]:
    """How often a policy that never changes fails the bounds by evaluation noise alone: ``draws`` bootstrap runs of
    one first evaluation and ``later`` more, each of ``group`` episodes resampled from this policy's ``normalized``
    scores; the share whose lowest later evaluation falls below the first by more than :data:`benchmarks.criteria.BOUNDS`
    allows (the dip's 10 points, the hand-over's 15)."""
    rng = np.random.default_rng(seed)
    evaluations = rng.choice(normalized, size=(draws, later + 1, group)).mean(axis=2)
    worst = (evaluations[:, 1:] - evaluations[:, :1]).min(axis=1)
    return {
        "later_evaluations": later,
        "share_failing_dip_bound": round(float((worst < BOUNDS["dip"]).mean()), 3),
        "share_failing_drop_bound": round(float((worst < BOUNDS["drop"]).mean()), 3),
        "median_worst_minus_first": round(float(np.median(np.minimum(worst, 0.0))), 1),
    }


def evaluation_spread(model: Any, task: str, seed: int, from_step: int, evaluations: int, group: int) -> dict[str, Any]:
    """``evaluations`` evaluations of ``group`` deterministic episodes each, made as the harness makes its own: one
    ``evaluate_policy`` call per evaluation on the one evaluation env (each call's reset draws a start state, so
    ``group * evaluations`` episodes in a single call would not meet the harness's starts); their mean, interval and
    the per-evaluation means."""
    env = evaluation_env(gym.make(task), seed, from_step)
    horizon = env.spec.max_episode_steps if env.spec is not None else None
    returns: list[float] = []
    lengths: list[int] = []
    for _ in range(evaluations):
        r, n = evaluate_policy(model, env, n_eval_episodes=group, deterministic=True, return_episode_rewards=True)
        returns += [float(x) for x in r]
        lengths += [int(x) for x in n]
    env.close()
    normalized = np.asarray(sb3_spaars.get_normalized_score(task, np.asarray(returns)), dtype=float)
    mean, half = confidence_band(normalized)
    groups = [round(float(m), 1) for m in normalized.reshape(evaluations, group).mean(axis=1)]
    return {
        "evaluations": evaluations,
        "group": group,
        "normalized_mean": round(float(mean), 1),
        "ci95": round(float(half), 1),
        "falls": int(sum(n < horizon for n in lengths)) if horizon else None,  # ended before the time limit
        "group_means": groups,
        "group_min": min(groups),
        "group_max": max(groups),
        "group_std": round(float(np.std(groups, ddof=1)), 1) if len(groups) > 1 else None,
        "null_bounds": null_bound_failures(normalized, group),
        "returns": [round(x, 3) for x in returns],
    }


def main(argv: list[str] | None = None) -> int:
    parser = saved_model_parser("python -m benchmarks.eval_noise", __doc__, OUT_DIR)
    parser.add_argument("--evaluations", type=positive_int, default=10)
    parser.add_argument(
        "--group", type=positive_int, default=10, help="episodes per evaluation (the harness's --eval-episodes)"
    )
    parser.add_argument("--from-step", type=int, default=0, help="the step the run (or its segment) started at")
    args = parser.parse_args(argv)
    if (opened := open_or_report(args)) is None:
        return 2
    path, model = opened
    spread = evaluation_spread(model, args.task, args.seed, args.from_step, args.evaluations, args.group)
    record = {**saved_model_record(parser.prog, args, model, argv), "seed": args.seed, "from_step": args.from_step,
              "model_phase": int(model.policy.phase), **spread}  # fmt: skip
    write_record(path, record)
    print({k: v for k, v in record.items() if k not in ("returns", "versions")})
    print(f"-> {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
