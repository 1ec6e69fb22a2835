"""What Phase 2's blend does: a saved schedule-variant SPAARS model evaluated with alpha frozen at several values.

    python -m benchmarks.blend_stats hopper-medium \
        logs/benchmarks/checkpoints/hopper-medium/spaars/seed2/step_000100000/model.zip

The model's actors and critic are frozen; only alpha is set. At each alpha it
runs ``--episodes`` deterministic episodes of a = (1 - alpha) Dec(pi_z(s), s) + alpha pi_raw(s) (the paper's Eq. of
Phase 2, :func:`sb3_spaars.spaars.equations.blend_action`) and records the normalized score, the falls, and along those
states the distance ||pi_raw(s) - Dec(pi_z(s), s)|| (in [-1, 1] action units) and the critic's ensemble-mean Q of the
blended action next to that of each endpoint. It separates the blend itself from Phase 2's training (in a benchmark run
both change at once): the paper's premise is that a BC-aligned pi_raw keeps every blend near the manifold.
Writes ``benchmarks/results/blend_stats/<task>_<label>.json`` with the provenance.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

import sb3_spaars
from benchmarks.checkpoints import open_or_report, saved_model_parser, saved_model_record, write_record
from sb3_spaars import SPAARS
from sb3_spaars.cli import positive_int
from sb3_spaars.spaars.equations import blend_action

OUT_DIR = Path("benchmarks/results/blend_stats")
ALPHAS = (0.0, 0.25, 0.5, 0.75, 1.0)


def blend_episodes(model: SPAARS, task: str, alpha: float, episodes: int, seed: int, accepted_raw: bool = False) -> dict[str, Any]:
    """Deterministic episodes acting with the blend at a fixed ``alpha``; score, falls, the actors' gap and Q along them.

    :param accepted_raw: blend with the hand-over guard's accepted pi_raw instead of the training one.
    """
    policy, env = model.policy, gym.make(task)
    returns, falls, gaps, q_blend, q_z, q_raw = [], 0, [], [], [], []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        total, done = 0.0, False
        while not done:
            obs_t = th.as_tensor(obs, dtype=th.float32).unsqueeze(0)
            with th.no_grad():
                _, _, a_z = policy.latent_action(obs_t, deterministic=True)
                a_raw, _ = policy.raw_action(obs_t, deterministic=True, accepted=accepted_raw)
                action = blend_action(a_z, a_raw, alpha)
                gaps.append(float(th.linalg.vector_norm(a_raw - a_z)))
                q = policy.critic(obs_t.expand(3, -1), th.cat([action, a_z, a_raw])).mean(dim=0)  # one pass, three actions
                for store, value in zip((q_blend, q_z, q_raw), q.tolist()):
                    store.append(float(value))
            obs, reward, terminated, truncated, _ = env.step(policy.unscale_action(action.numpy())[0])
            total += float(reward)
            falls += int(terminated)
            done = terminated or truncated
        returns.append(total)
    env.close()

    def median(x: list[float]) -> float:
        return round(float(np.median(x)), 3)

    return {"alpha": alpha, "return_mean": round(float(np.mean(returns)), 1),
            "normalized_mean": round(float(np.mean(sb3_spaars.get_normalized_score(task, np.asarray(returns)))), 1),
            "falls": falls, "episodes": episodes, "states": len(gaps), "median_gap_raw_to_decoded": median(gaps),
            "median_q_blend": median(q_blend), "median_q_z": median(q_z), "median_q_raw": median(q_raw)}


def main(argv: list[str] | None = None) -> int:
    parser = saved_model_parser("python -m benchmarks.blend_stats", __doc__, OUT_DIR)
    parser.add_argument("--episodes", type=positive_int, default=5, help="deterministic episodes per alpha")
    parser.add_argument("--alphas", type=float, nargs="+", default=list(ALPHAS))
    parser.add_argument("--accepted-raw", action="store_true",
                        help="blend with handover_guard's accepted pi_raw (the one predict plays) instead of the training one")
    args = parser.parse_args(argv)
    if any(not 0.0 <= a <= 1.0 for a in args.alphas):
        print(f"error: --alphas must lie in [0, 1], got {args.alphas}", file=sys.stderr)
        return 2
    if (opened := open_or_report(args, "schedule", "a {variant}-variant model; the blend is the schedule variant's")) is None:
        return 2
    path, model = opened
    if args.accepted_raw and model.policy.accepted_actor is None:
        print(f"error: {args.model} keeps no accepted pi_raw (it was trained without handover_guard)", file=sys.stderr)
        return 2
    rows = [blend_episodes(model, args.task, a, args.episodes, args.seed, args.accepted_raw) for a in args.alphas]
    record = {**saved_model_record(parser.prog, args, model, argv), "model_phase": int(model.policy.phase),
              "model_alpha": float(model.policy.alpha), "raw_actor": "accepted" if args.accepted_raw else "training",
              "by_alpha": rows}  # fmt: skip
    write_record(path, record)
    for row in rows:
        print(row)
    print(f"-> {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
