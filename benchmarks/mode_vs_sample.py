"""A saved SPAARS model played by its mode (what evaluation scores) and by samples (what training plays), side by side.

    python -m benchmarks.mode_vs_sample hopper-medium \
        logs/ab17/checkpoints/hopper-medium/spaars+kl_trust2se/seed1/step_000040000/model.zip --episodes 10

Both arms run the same ``--episodes`` start states (the env seeded with ``--seed``) with every network frozen, and
record return, D4RL-normalized score, length and falls. A trust region that reads training returns sees the sampled
arm; the benchmark tables see the mode. Each arm also records the critic's view along its own trajectories (``critic``):
the ensemble-mean Q at the decoded mode and over ``SAMPLES`` decoded samples of pi_z at every visited state, and the
discounted return that followed, on the episodes that fell. Writes ``benchmarks/results/mode_vs_sample/<task>_<label>.json``.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

import sb3_spaars
from benchmarks.checkpoints import open_or_report, saved_model_parser, saved_model_record, write_record
from benchmarks.gate_stats import discounted_returns
from sb3_spaars import SPAARS
from sb3_spaars.cli import positive_int

OUT_DIR = Path("benchmarks/results/mode_vs_sample")


SAMPLES = 32  # draws of pi_z per state for the critic's value of the sampled policy


@th.no_grad()
def critic_view(model: SPAARS, obs: np.ndarray, rewards: np.ndarray, episode: np.ndarray, fell: np.ndarray) -> dict[str, Any]:
    """Along visited states: Q at Dec(mode(s), s) against Q at decoded samples (ensemble means), and Q against the
    discounted return that followed on the episodes that fell (where that return is exact)."""
    policy = model.policy
    accepted = policy.plays_accepted("predict", policy.role)  # the pi_z that predict plays
    obs_t = th.as_tensor(obs, dtype=th.float32)
    q_mode = policy.critic(obs_t, policy.latent_action(obs_t, True, accepted)[2]).mean(0)
    repeated = obs_t.repeat_interleave(SAMPLES, dim=0)
    q_sampled = policy.critic(repeated, policy.latent_action(repeated, False, accepted)[2]).mean(0).view(-1, SAMPLES).mean(1)
    returns = discounted_returns(rewards, episode, model.gamma)
    on_falls = fell[episode]
    return {
        "q_at_mode": float(q_mode.mean()),
        "q_at_samples": float(q_sampled.mean()),
        "q_mode_minus_samples": float((q_mode - q_sampled).mean()),
        "share_of_states_mode_above_samples": float((q_mode > q_sampled).float().mean()),
        "q_at_mode_on_falls": float(q_mode.numpy()[on_falls].mean()) if on_falls.any() else None,
        "return_that_followed_on_falls": float(returns[on_falls].mean()) if on_falls.any() else None,
    }


def play(model: SPAARS, task: str, deterministic: bool, episodes: int, seed: int) -> dict[str, Any]:
    """``episodes`` episodes of the model acting by its mode (``deterministic``) or by sampling, by SB3's
    ``evaluate_policy`` (the harness's evaluation); the env is seeded once, so both arms get the same start states.
    An episode shorter than the time limit fell."""
    env = Monitor(gym.make(task))  # evaluate_policy reads the returns the Monitor saw
    env.reset(seed=seed)
    steps: list[tuple[np.ndarray, float]] = []
    ends: list[int] = []

    def record(local: dict[str, Any], _: dict[str, Any]) -> None:  # called after every step of the (single) env
        steps.append((np.asarray(local["observations"][0]).copy(), float(local["rewards"][0])))
        if local["done"]:
            ends.append(len(steps))

    returns, lengths = evaluate_policy(model, env, n_eval_episodes=episodes, deterministic=deterministic,
                                       return_episode_rewards=True, callback=record)  # fmt: skip
    assert env.spec is not None and env.spec.max_episode_steps is not None
    fell = np.array([length < env.spec.max_episode_steps for length in lengths])
    episode = np.searchsorted(np.array(ends), np.arange(len(steps)), side="right")
    obs, rewards = np.stack([o for o, _ in steps]), np.array([r for _, r in steps])
    return {
        "return_mean": float(np.mean(returns)),
        "normalized": float(sb3_spaars.get_normalized_score(task, np.mean(returns))),
        "length_mean": float(np.mean(lengths)),
        "falls": int(fell.sum()),
        "returns": [float(r) for r in returns],
        "critic": critic_view(model, obs, rewards, episode, fell),
    }


def main(argv: list[str] | None = None) -> int:
    parser = saved_model_parser("python -m benchmarks.mode_vs_sample", __doc__, OUT_DIR)
    parser.add_argument("--episodes", type=positive_int, default=10)
    args = parser.parse_args(argv)
    if (opened := open_or_report(args)) is None:
        return 2
    path, model = opened
    record = {**saved_model_record(parser.prog, args, model, argv), "episodes": args.episodes, "seed": args.seed,
              "mode": play(model, args.task, True, args.episodes, args.seed),
              "sampled": play(model, args.task, False, args.episodes, args.seed)}  # fmt: skip
    write_record(path, record)
    for arm in ("mode", "sampled"):
        result = record[arm]
        critic = result["critic"]
        print(f"{arm:>8}: normalized {result['normalized']:.1f}, length {result['length_mean']:.0f}, falls {result['falls']}; "
              f"Q at mode - at samples {critic['q_mode_minus_samples']:+.2f} (Q {critic['q_at_mode']:.1f}); on falls Q "
              f"{critic['q_at_mode_on_falls']} vs return {critic['return_that_followed_on_falls']}")
    print(f"-> {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
