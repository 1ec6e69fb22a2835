"""What the gate sees: the critic's Q scale, A_exploit and sigma_raw along a saved SPAARS model's own rollouts.

    python -m benchmarks.gate_stats walker2d-medium \
        logs/benchmarks/checkpoints/walker2d-medium/spaars_gate/seed0/step_30000/model.zip

Rolls the model out for ``--steps`` env steps (stochastic actions, as in training; ``--deterministic`` plays the
modes, ``--acts accepted`` what ``predict`` plays, ``--acts raw`` pi_raw alone) and records, at every state,
mean_k Q_k(s, Dec(pi_z(s), s)), A_exploit, sigma_raw and whether the gate fired (a schedule-variant model has no
gate: its statistics say what a gate would have seen with its critic and its pi_raw). Then it counts how often the gate
would fire under other margins: absolute ones, and ones relative to the Q scale (m = r |mean_k Q_k(s, a_z)|),
each with the model's sigma_max. This is the test of the hypothesis that m = 3 is too small for locomotion's Q.
It also compares the critic's Q of the executed action with the discounted return that followed it (Monte Carlo):
on the episodes that ended by a fall inside the rollout, where that return is exact, and on the states at least
``TAIL`` steps before a time-limit or rollout cut, where what the cut leaves out is under gamma^TAIL of the value.
Beside that return it sums, over the same steps, what else the critic's target pays: the soft target's entropy term
(``-sum_{k>=1} gamma^k charge(s_{t+k})``, the charge the phase's target subtracts for a fresh a' at each state) and,
for a model with SUPE's optimistic offline labels, the label R_phi(s, a) + c b(s, a) each executed step would get as an
offline row. Q minus (return + entropy term) is what neither the reward nor the soft target's own terms account for.
Writes ``benchmarks/results/gate_stats/<task>_<label>.json`` with the provenance.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

from benchmarks.checkpoints import open_or_report, saved_model_parser, saved_model_record, write_record
from sb3_spaars import SPAARS
from sb3_spaars.cli import positive_int
from sb3_spaars.common.offline_buffer import monte_carlo_returns
from sb3_spaars.spaars.equations import exploitation_advantage, gate_fires

OUT_DIR = Path("benchmarks/results/gate_stats")
ABSOLUTE_MARGINS = (0.0, 1.0, 3.0, 10.0, 30.0, 100.0)
RELATIVE_MARGINS = (0.01, 0.03, 0.1, 0.3)
QUANTILES = (5, 25, 50, 75, 95)
TAIL = 500  # 0.99^500 < 0.7%


def rollout_stats(
    model: SPAARS, env: gym.Env, steps: int, seed: int, acts: str = "behaviour", deterministic: bool = False
) -> dict[str, np.ndarray]:
    """Per state of ``steps`` env steps (seeded: the env's starts and the sampled actions): the observation, Q of the
    latent action (ensemble mean), A_exploit, sigma_raw, the gate's choice, Q of the executed action and the reward.

    The policy acts through :meth:`~sb3_spaars.spaars.policies.SPAARSPolicy.act`, so temporal skills (H > 1) hold z and
    the gate's choice for each H-step window as in training; A_exploit and sigma_raw are read at the window's skill.
    The rollout restarts the policy's windows: use it on a loaded model, not on one that goes on training.

    :param acts: who acts: ``"behaviour"`` (the phase's executed action, as in training), ``"accepted"`` (the same
        from the guard's accepted copies, what ``predict`` plays) or ``"raw"`` (the training pi_raw alone, what Phase 3
        would play); Q of the executed action and its Monte Carlo return are then that policy's own.
    :param deterministic: play the modes (as evaluation does) instead of samples.
    :raises ValueError: a gate model still in its warm-up lockout.
    """
    policy = model.policy
    if policy.variant == "gate" and int(policy.phase) < 2:
        raise ValueError("the gate model is still in its warm-up lockout (phase 1): the gate has not decided anything yet; "
                         "use a checkpoint from after warmup_steps")
    caller = "predict" if acts == "accepted" else "rollout"
    keys = ("obs", "q_z", "advantage", "sigma_raw", "fired", "q_executed", "reward", "episode", "charge", "label")
    rows: dict[str, list[Any]] = {key: [] for key in keys}
    model.set_random_seed(seed)
    obs, _ = env.reset(seed=seed)
    policy.end_windows(np.ones(1, dtype=bool), caller)
    episode, fell = 0, []
    for _ in range(steps):
        obs_t = th.as_tensor(obs, dtype=th.float32).unsqueeze(0)
        with th.no_grad():
            out = policy.act(obs_t, deterministic=deterministic, caller=caller)
            a_raw = out.a_raw if out.a_raw is not None else policy.raw_action(obs_t, deterministic)[0]
            q_z = policy.critic(obs_t, out.a_z)
            advantage, sigma = exploitation_advantage(policy.critic(obs_t, a_raw), q_z)
            action = a_raw if acts == "raw" else out.action
            q_executed = out.q_values if out.q_values is not None and acts != "raw" else policy.critic(obs_t, action)
            with th.random.fork_rng(devices=[]):  # the target's fresh a' must not move the rollout's own draws
                charge = float(model.next_behaviour(obs_t, policy.role)[1].mean())
            label = float(model.labeller.label(obs_t, action)[0, 0]) if model.labeller is not None else np.nan
        rows["obs"].append(np.asarray(obs, dtype=float))
        rows["q_z"].append(float(q_z.mean()))
        rows["advantage"].append(float(advantage[0]))
        rows["sigma_raw"].append(float(sigma[0]))
        rows["fired"].append(float(out.gate[0]) if out.gate is not None else np.nan)
        rows["q_executed"].append(float(q_executed.mean()))
        rows["charge"].append(charge)
        rows["label"].append(label)
        obs, reward, terminated, truncated, _ = env.step(policy.unscale_action(action.numpy())[0])
        rows["reward"].append(float(reward))
        rows["episode"].append(episode)
        if terminated or truncated:
            fell += [episode] if terminated else []
            episode += 1
            obs, _ = env.reset()
            policy.end_windows(np.ones(1, dtype=bool), caller)
    stats = {k: np.asarray(v) for k, v in rows.items()}
    stats["falls"] = np.asarray(len(fell))
    stats["mc_return"] = discounted_returns(stats["reward"], stats["episode"], model.gamma)
    stats["entropy_return"] = entropy_returns(stats["charge"], stats["episode"], model.gamma)
    stats["label_return"] = discounted_returns(stats["label"], stats["episode"], model.gamma)
    stats["fell"] = np.isin(stats["episode"], fell)
    stats["steps_to_cut"] = steps_to_cut(stats["episode"])
    return stats


def steps_to_cut(episodes: np.ndarray) -> np.ndarray:
    """Per step, how many steps its episode goes on for after it inside the recorded rollout."""
    last = {e: t for t, e in enumerate(episodes)}  # each episode's last step in the rollout
    return np.asarray([last[e] - t for t, e in enumerate(episodes)])


def discounted_returns(rewards: np.ndarray, episodes: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = sum_k gamma^k r_{t+k} within each episode (``episodes``: each step's episode index; exact for episodes
    that ended by termination)."""
    ends = np.append(episodes[1:] != episodes[:-1], True)
    return monte_carlo_returns(rewards, ends, gamma)


def entropy_returns(charges: np.ndarray, episodes: np.ndarray, gamma: float) -> np.ndarray:
    """The soft target's entropy term from each step on, ``-sum_{k>=1} gamma^k charge_{t+k}`` within each episode: the
    soft Q of (s_t, a_t) is the discounted reward plus this (the charge is paid at s', not at s)."""
    g = discounted_returns(charges, episodes, gamma)
    return -(g - charges)


def summarize(stats: dict[str, np.ndarray], margin: float, sigma_max: float, variant: str = "gate", phase: int = 2) -> dict[str, Any]:
    """Quantiles of each statistic and the fire rate under the configured and the alternative margins."""
    advantage, sigma = th.as_tensor(stats["advantage"]), th.as_tensor(stats["sigma_raw"])
    q_scale = th.as_tensor(np.abs(stats["q_z"]))

    def rate(m: float | th.Tensor) -> float:
        return float(gate_fires(advantage, sigma, m, sigma_max).double().mean())  # type: ignore[arg-type]

    def q_error(where: np.ndarray) -> dict[str, Any]:
        if not where.any():
            return {"states": 0}
        q, g, ent = stats["q_executed"][where], stats["mc_return"][where], stats["entropy_return"][where]
        error = {"states": int(where.sum()), "median": round(float(np.median(q - g)), 3), "mean_q": round(float(q.mean()), 3),
                 "mean_mc_return": round(float(g.mean()), 3), "mean_entropy_return": round(float(ent.mean()), 3),
                 "median_q_minus_soft_return": round(float(np.median(q - g - ent)), 3)}
        if np.isfinite(stats["label_return"][where]).all():
            error["mean_optimistic_label_return"] = round(float(stats["label_return"][where].mean()), 3)
        return error

    return {
        "states": int(len(stats["q_z"])),
        "falls": int(stats["falls"]),
        "q_minus_mc_return_on_falling_episodes": q_error(stats["fell"]),
        f"q_minus_mc_return_{TAIL}_steps_before_a_cut": q_error(~stats["fell"] & (stats["steps_to_cut"] >= TAIL)),
        "quantiles": {k: dict(zip(map(str, QUANTILES), np.percentile(stats[k], QUANTILES).round(3).tolist()))
                      for k in ("q_z", "advantage", "sigma_raw")},
        "variant": variant, "phase": phase,
        "fire_rate": float(stats["fired"].mean()) if variant == "gate" else None,
        "sigma_filter_pass_rate": float((sigma < sigma_max).double().mean()),
        "advantage_positive_rate": float((advantage > 0).double().mean()),
        "fire_rate_absolute_margin": {str(m): rate(m) for m in ABSOLUTE_MARGINS},
        "fire_rate_relative_margin": {str(r): rate(r * q_scale) for r in RELATIVE_MARGINS},
        "configured": {"gate_margin": margin, "gate_sigma_max": sigma_max},
    }


def main(argv: list[str] | None = None) -> int:
    parser = saved_model_parser("python -m benchmarks.gate_stats", __doc__, OUT_DIR, "walker2d-medium")
    parser.add_argument("--steps", type=positive_int, default=3000, help="env steps to roll out")
    parser.add_argument("--acts", choices=("behaviour", "accepted", "raw"), default="behaviour",
                        help="who acts: the phase's executed action (as in training), the guard's accepted one (as "
                             "predict plays) or pi_raw alone (Phase 3's policy)")
    parser.add_argument("--deterministic", action="store_true", help="play the modes, as evaluation does")
    args = parser.parse_args(argv)
    if (opened := open_or_report(args)) is None:
        return 2
    path, model = opened
    try:
        stats = rollout_stats(model, gym.make(args.task), args.steps, args.seed, args.acts, args.deterministic)
    except ValueError as exc:
        print(f"error: {args.model}: {exc}", file=sys.stderr)
        return 2
    summary = summarize(stats, model.policy.gate_margin, model.policy.gate_sigma_max, model.policy.variant, int(model.policy.phase))
    record = {**saved_model_record(parser.prog, args, model, argv), "rollout_steps": args.steps, "seed": args.seed,
              "acts": args.acts, "deterministic": args.deterministic,
              "alpha": round(float(model.policy.alpha), 4), **summary}  # the guarded gate blends its pick at alpha
    write_record(path, record)
    print(json.dumps({k: record[k] for k in ("fire_rate", "quantiles", "fire_rate_absolute_margin", "fire_rate_relative_margin",
                                              "q_minus_mc_return_on_falling_episodes", f"q_minus_mc_return_{TAIL}_steps_before_a_cut")}, indent=1))
    print(f"-> {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
