"""What a saved maze2d SPAARS model's shared critic says about the actions at the evaluation goal, where the
score is made (reward 1 for every step that ends within 0.5 of it, and the episode never ends early):

    python -m benchmarks.goal_values maze2d-medium logs/keep/maze2d-medium_<row>_seed0_step_000060000.zip

On two sets of states, the dataset's own rows inside the goal and still states at the goal (position within 0.2 of
it, speed about 0.1), it reads the ensemble-mean Q(s, a) of pi_raw's mode, of braking onto the goal (the dataset's
waypoint controller's PD law aimed at the goal), of no force, of pi_z's first action Dec(mode, s), and the best and
worst of ``--candidates`` uniform random actions; how often pi_raw's mode outranks braking; and how often braking,
or any action at all, clears the gate's margin over pi_z's action (the gate can hand a window to pi_raw only where
A = Q(s, a_raw) - Q(s, a_z) > m). Beside them: the discounted value of staying for good, 1 / (1 - gamma), and the
dataset's speed inside the goal. Writes ``benchmarks/results/goal_values/<task>_<label>.json`` with the provenance.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th

from benchmarks.checkpoints import open_or_report, saved_model_parser, saved_model_record, write_record
from sb3_spaars.cli import positive_int
from sb3_spaars.data import load_dataset
from sb3_spaars.data.maze2d import D_GAIN, P_GAIN
from sb3_spaars.spaars.spaars import SPAARS
from sb3_spaars.tasks.specs import MAZE2D_GOAL_RADIUS

OUT_DIR = Path("benchmarks/results/goal_values")


def brake_onto(goal: np.ndarray, observations: np.ndarray) -> np.ndarray:
    """The waypoint controller's PD law with the goal as its waypoint: the force that stops the point mass on it."""
    return np.clip(P_GAIN * (goal - observations[:, :2]) - D_GAIN * observations[:, 2:4], -1.0, 1.0)


def critic_at_goal(model: SPAARS, goal: np.ndarray, observations: np.ndarray, candidates: int, seed: int,
                   data_actions: np.ndarray | None = None) -> dict[str, object]:  # fmt: skip
    """The shared critic's readings at ``observations`` (see the module's docstring); ``data_actions`` (env scale) adds
    the dataset's own action's Q."""
    policy = model.policy
    obs = th.as_tensor(observations, dtype=th.float32)
    env_scale = {"brake": brake_onto(goal, observations), "zero": np.zeros((len(obs), 2))}
    if data_actions is not None:
        env_scale["data"] = data_actions
    generator = th.Generator().manual_seed(seed)
    with th.no_grad():
        actions = {"raw": policy.raw_action(obs, deterministic=True)[0],
                   "pi_z": policy.decode(policy.latent_actor.sample(obs, deterministic=True)[0], obs),
                   **{k: policy.to_unit_scale(th.as_tensor(a, dtype=th.float32)) for k, a in env_scale.items()}}  # fmt: skip
        q = {name: policy.critic(obs, a).mean(0) for name, a in actions.items()}
        random_q = th.stack([
            policy.critic(obs, th.rand(obs.shape[0], actions["raw"].shape[1], generator=generator) * 2 - 1).mean(0)
            for _ in range(candidates)
        ])  # fmt: skip
    best, worst = random_q.max(0).values, random_q.min(0).values
    velocity = obs[:, 2:4]
    margin = float(policy.gate_margin)
    return {
        "states": int(len(obs)),
        "mean_speed": round(float(velocity.norm(dim=-1).mean()), 3),
        "q": {**{name: round(float(v.mean()), 3) for name, v in q.items()},
              "best_random": round(float(best.mean()), 3), "worst_random": round(float(worst.mean()), 3)},  # fmt: skip
        "q_range_over_actions": round(float((best - worst).mean()), 3),
        "share_raw_above_brake": round(float((q["raw"] > q["brake"]).float().mean()), 4),
        # cosine of pi_raw's mode with minus the velocity: 1 brakes, 0 ignores the motion
        "raw_cos_against_velocity": round(float(th.nn.functional.cosine_similarity(actions["raw"], -velocity, dim=-1).mean()), 3),
        "share_brake_clears_margin": round(float((q["brake"] - q["pi_z"] > margin).float().mean()), 4),
        "share_any_action_clears_margin": round(float((best - q["pi_z"] > margin).float().mean()), 4),
    }


def main(argv: list[str] | None = None) -> int:
    parser = saved_model_parser("python -m benchmarks.goal_values", __doc__, OUT_DIR, "maze2d-medium")
    parser.add_argument("--states", type=positive_int, default=2000, help="states in each set")
    parser.add_argument("--candidates", type=positive_int, default=256, help="random actions per state")
    args = parser.parse_args(argv)
    if not args.task.startswith("maze2d-"):
        print(f"error: {args.task} is not a maze2d task: goal_values reads the critic at a maze's goal", file=sys.stderr)
        return 2
    if (opened := open_or_report(args)) is None:
        return 2
    path, model = opened
    goal = np.asarray(gym.make(args.task).unwrapped.goal_xy, dtype=np.float64)  # type: ignore[attr-defined]
    data = load_dataset(args.task, generate=False)
    observations = np.asarray(data["observations"], dtype=np.float64)
    inside = np.flatnonzero(np.linalg.norm(observations[:, :2] - goal, axis=1) <= MAZE2D_GOAL_RADIUS)
    if not len(inside):
        print(f"error: the {args.task} dataset has no row inside its goal", file=sys.stderr)
        return 2
    rng = np.random.default_rng(args.seed)
    rows = rng.choice(inside, min(args.states, len(inside)), replace=False)
    still = np.concatenate([goal + rng.uniform(-0.2, 0.2, (args.states, 2)), rng.normal(0.0, 0.1, (args.states, 2))], axis=1)
    speed = np.linalg.norm(observations[inside, 2:4], axis=1)
    th.manual_seed(args.seed)
    record = {
        **saved_model_record(parser.prog, args, model, argv),
        "gamma": float(model.gamma),
        "value_of_staying": round(1.0 / (1.0 - float(model.gamma)), 2),
        "gate_margin": float(model.policy.gate_margin),
        "dataset_in_goal": {"rows": int(len(inside)),
                            "speed_quantiles_10_50_90": [round(float(v), 3) for v in np.quantile(speed, [0.1, 0.5, 0.9])],
                            "share_slower_than_0.5": round(float((speed < 0.5).mean()), 4)},  # fmt: skip
        "dataset_rows_in_goal": critic_at_goal(model, goal, observations[rows], args.candidates, args.seed,
                                               np.asarray(data["actions"])[rows]),  # fmt: skip
        "still_at_goal": critic_at_goal(model, goal, still, args.candidates, args.seed),
    }
    write_record(path, record)
    print(json.dumps({k: record[k] for k in ("value_of_staying", "dataset_in_goal", "dataset_rows_in_goal", "still_at_goal")}))
    print(f"-> {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
