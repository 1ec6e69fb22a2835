"""What the gate's picks cost a saved gate model: deterministic evaluation episodes as trained, with the gate held
shut (the model's pi_z alone, as ``predict`` plays it) and with it held open (every window handed to pi_raw, as
``predict`` plays it: the accepted blend where ``handover_guard`` keeps one), from the same starts:

    python -m benchmarks.gate_cost maze2d-medium \
        logs/benchmarks/checkpoints/maze2d-medium/spaars_supe/seed0/step_000020000/model.zip

Where shutting the gate scores higher, the gate handed windows to a pi_raw its critic overrates; the open arm says
whether that pi_raw can play at all, i.e. whether the gate chose badly between two policies or had only one. With
``handover_guard`` the open arm plays the accepted blend, so a guarded model also gets ``raw_alone``: pi_raw's current
weights by their mode at every step (what the guard's next candidates draw on, not what ``predict`` plays). The
``unanimous`` arm plays ``predict`` with ``gate_rule="unanimous"`` (pi_raw's window where every ensemble member rates
it above pi_z's; the shut and open arms use the paper's rule). Writes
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
import torch as th

import sb3_spaars
from benchmarks.checkpoints import open_or_report, saved_model_parser, saved_model_record, write_record
from benchmarks.run import evaluate_episodes
from sb3_spaars.cli import positive_int
from sb3_spaars.spaars.spaars import SPAARS

OUT_DIR = Path("benchmarks/results/gate_cost")


# Each arm's gate: (margin, sigma_max, gate_rule), None for the model's own. Shut: no advantage exceeds inf. Open:
# every finite advantage exceeds -inf and every finite ensemble std is below inf. Unanimous: the margin is unread.
ARMS: dict[str, tuple[float, float, str] | None] = {
    "as_trained": None,
    "gate_shut": (float("inf"), float("inf"), "margin"),
    "gate_open": (-float("inf"), float("inf"), "margin"),
    "unanimous": (float("inf"), float("inf"), "unanimous"),
}


class RawAlone:
    """A gate model's pi_raw, its current weights by their mode at every step, behind SB3's ``predict``."""

    def __init__(self, model: SPAARS) -> None:
        self.policy = model.policy

    def predict(self, observation: np.ndarray, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[np.ndarray, None]:  # fmt: skip
        obs, _ = self.policy.obs_to_tensor(observation)
        with th.no_grad():
            action = self.policy.to_env_scale(self.policy.raw_action(obs, deterministic=True)[0])
        return action.cpu().numpy(), None


def evaluate_arm(
    model: SPAARS,
    task: str,
    episodes: int,
    seed: int,
    gate_margin: float,
    gate_sigma_max: float | None = None,
    raw_alone: bool = False,
    gate_rule: str | None = None,
) -> dict[str, Any]:
    """``episodes`` deterministic episodes with the gate's margin set to ``gate_margin`` (``inf``: it never fires),
    its ``gate_sigma_max`` and ``gate_rule`` (the model's own when None), or of pi_raw alone (``raw_alone``,
    :class:`RawAlone`), on a fresh env reset with ``seed``, so every arm starts from the same states. The model's gate
    settings are restored."""
    policy = model.policy
    saved = policy.gate_margin, policy.gate_sigma_max, policy.gate_rule
    env = gym.make(task)
    env.reset(seed=seed)
    try:
        policy.gate_margin = gate_margin
        policy.gate_sigma_max = saved[1] if gate_sigma_max is None else gate_sigma_max
        policy.gate_rule = saved[2] if gate_rule is None else gate_rule
        returns, success = evaluate_episodes(RawAlone(model) if raw_alone else model, env, episodes)  # type: ignore[arg-type]
    finally:
        policy.gate_margin, policy.gate_sigma_max, policy.gate_rule = saved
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
    own = float(model.policy.gate_margin), float(model.policy.gate_sigma_max), str(model.policy.gate_rule)
    arms = {}
    for name, gate in ARMS.items():
        margin, sigma_max, rule = gate or own
        arms[name] = evaluate_arm(model, args.task, args.episodes, args.seed, margin, sigma_max, gate_rule=rule)
    record = {**saved_model_record(parser.prog, args, model, argv), "episodes": args.episodes, "gate_margin": own[0],
              "gate_sigma_max": own[1], "gate_rule": own[2], "phase": int(model.phase), **arms}  # fmt: skip
    if model.policy.keep_accepted_raw:  # the guarded gate: the open arm plays the blend at this alpha
        record["accepted_alpha"] = float(model.policy.accepted_alpha)
        arms["raw_alone"] = record["raw_alone"] = evaluate_arm(
            model, args.task, args.episodes, args.seed, *own[:2], raw_alone=True
        )
    write_record(path, record)
    print(json.dumps({name: {k: arm[k] for k in ("normalized", "success")} for name, arm in arms.items()}))
    print(f"-> {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
