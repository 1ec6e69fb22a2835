"""How far a saved SPAARS model's pi_z has moved from the latent policy it inherited (``latent_init``) and from the
skill prior, at the dataset's states:

    python -m benchmarks.latent_drift maze2d-medium logs/keep/maze2d-medium_spaars_supe_seed1_step_000010000.zip

Reports the mean squared z-space distance of pi_z's mode from the teacher's mode (the warm start's own loss, so 0.056
just after ``latent_init`` on maze2d-medium), from the prior's mean, and the teacher's from the prior's mean; what
pi_z's SAC charges on average (``log pi_z`` for ``latent_divergence="entropy"``, so minus its entropy; the log-ratio to
the prior or to pi_z's start for the KL divergences), its temperature, and the critic's Q at pi_z's mode, at the
teacher's and at the prior's mean. With temporal skills (H > 1) it also decodes pi_z's and the teacher's latent along the
dataset's own H-step windows, as a held skill is executed (Dec(z, s_{t+k}) for the z chosen at s_t), and reports their
mean action distance at each step k of the window: the critic Q(s, a) pi_z ascends sees only step 0. On maze2d it
also reads whether each critic's value of the goal has reached the states (``by_goal_distance``): its Q at the
teacher's mode against the state's shortest-path distance to the evaluation goal in cells (Spearman's rank
correlation with minus the distance, and the mean per band), beside the teacher's own critic, which IQL fitted
in-sample. Writes
``benchmarks/results/latent_drift/<task>_<label>.json`` with the provenance.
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
from sb3_spaars.data.maze2d import cells_to_goal
from sb3_spaars.skills.training_data import chunk_starts
from sb3_spaars.spaars.warm_start import distillation_loss, load_latent_teacher

OUT_DIR = Path("benchmarks/results/latent_drift")


def window_starts(episode_ends: np.ndarray, horizon: int, count: int, seed: int) -> np.ndarray:
    """``count`` dataset rows t whose H-step window t .. t+H-1 lies in one episode (the skills' own chunks)."""
    candidates = chunk_starts(episode_ends, horizon)
    if len(candidates) < count:
        raise ValueError(f"only {len(candidates)} dataset rows start a whole {horizon}-step window; ask for fewer --states")
    return np.random.default_rng(seed).choice(candidates, count, replace=False)


def critic_readings(members: dict[str, th.Tensor], prefix: str = "") -> dict[str, float]:
    """What a critic says about pi_z's move, from every member's values ``(K, B)`` at its mode, at the teacher's mode
    and at the prior's mean: the mean Q at each, how often the ensemble's mean ranks the prior's mean and pi_z's mode
    above the teacher's (pi_z's SAC ascends that ranking), and the members' spread at each (std over members, mean over
    states), against which a pessimistic actor (mean - std) would not move. Keys start with ``prefix``."""
    q_mode, q_teacher, q_prior = (members[name].mean(0) for name in ("mode", "teacher_mode", "prior_mean"))
    readings = {
        "q_at_mode": float(q_mode.mean()),
        "q_at_teacher_mode": float(q_teacher.mean()),
        "q_at_prior_mean": float(q_prior.mean()),
        "share_prior_mean_above_teacher": float((q_prior > q_teacher).float().mean()),
        **{f"q_std_at_{name}": float(q.std(0).mean()) for name, q in members.items()},
        "share_mode_above_teacher": float((q_mode > q_teacher).float().mean()),
    }
    return {f"{prefix}{key}": round(value, 4) for key, value in readings.items()}


GOAL_BANDS = ((0, 1), (1, 3), (3, 6), (6, 10), (10, None))  # shortest-path cells to the goal, [low, high)


def goal_distances(task: str, observations: np.ndarray) -> np.ndarray | None:
    """Each maze2d state's shortest-path distance to the task's evaluation goal, in cells; ``None`` off maze2d."""
    if not task.startswith("maze2d-"):
        return None
    env = gym.make(task).unwrapped
    to_goal = cells_to_goal(env.task.env_kwargs["maze_map"], tuple(env.goal_cell))  # type: ignore[attr-defined]
    cells = (tuple(int(v) for v in env.inner_env.maze.cell_xy_to_rowcol(xy)) for xy in observations[:, :2])  # type: ignore[attr-defined]
    return np.array([to_goal[cell] for cell in cells], dtype=np.float64)


def average_ranks(x: np.ndarray) -> np.ndarray:
    """Ranks 0 .. n-1, tied values sharing their mean rank (Spearman's convention)."""
    ranks = np.empty(len(x))
    ranks[np.argsort(x, kind="stable")] = np.arange(len(x))
    _, tie, counts = np.unique(x, return_inverse=True, return_counts=True)
    return (np.bincount(tie, ranks) / counts)[tie]


def value_by_goal_distance(distance: np.ndarray, values: dict[str, th.Tensor]) -> dict[str, object]:
    """For each named value (one per state): Spearman's correlation with minus the goal distance (near 1: the goal's
    value has reached the states, the nearer the higher) and its mean in each of :data:`GOAL_BANDS`."""
    readings: dict[str, object] = {"bands_cells": [list(band) for band in GOAL_BANDS]}
    for name, value in values.items():
        v = value.detach().cpu().numpy().astype(np.float64)
        rho = np.corrcoef(average_ranks(v), average_ranks(-distance))[0, 1]
        means = []
        for low, high in GOAL_BANDS:
            inside = (distance >= low) & (distance < (np.inf if high is None else high))
            means.append(round(float(v[inside].mean()), 3) if inside.any() else None)
        readings[name] = {"spearman_vs_minus_distance": round(float(rho), 4), "mean_by_band": means}
    return readings


def main(argv: list[str] | None = None) -> int:
    parser = saved_model_parser("python -m benchmarks.latent_drift", __doc__, OUT_DIR, "maze2d-medium")
    parser.add_argument("--teacher", type=Path, help="the inherited latent policy (default: the model's latent_init)")
    parser.add_argument("--states", type=positive_int, default=5000, help="dataset states to read pi_z at")
    args = parser.parse_args(argv)
    if (opened := open_or_report(args)) is None:
        return 2
    path, model = opened
    source = args.teacher or (model.latent_init_report or {}).get("source")
    if source is None:
        print(f"error: {args.model} inherited no latent policy (latent_init); give --teacher", file=sys.stderr)
        return 2
    policy = model.policy
    try:
        teacher = load_latent_teacher(str(source), policy.skill_model, model.observation_space)
    except (FileNotFoundError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    data = load_dataset(args.task, generate=False)
    horizon = policy.skill_model.horizon
    observations = np.asarray(data["observations"])
    try:
        rows = window_starts(data.episode_ends, horizon, args.states, args.seed)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    obs = observations[rows]
    obs_t = th.as_tensor(obs, dtype=th.float32)
    th.manual_seed(args.seed)
    with th.no_grad():
        teacher_mode = th.as_tensor(teacher.predict(obs, deterministic=True)[0], dtype=th.float32)
        mode = policy.latent_actor.sample(obs_t, deterministic=True)[0]
        charge = policy.latent_actor.sample(obs_t)[1]
        prior_mean = policy.skill_model.prior(obs_t)[0]

        def q_at(z: th.Tensor) -> th.Tensor:  # every member's Q of the first action z decodes to, (K, B)
            return policy.critic(obs_t, policy.decode(z, obs_t))

        latents = {"mode": mode, "teacher_mode": teacher_mode, "prior_mean": prior_mean}
        shared = critic_readings({name: q_at(z) for name, z in latents.items()})
        window = policy.window_critic  # latent_critic="window": the critic pi_z's loss reads, Q_H(s, z)
        by_window = critic_readings({name: window(obs_t, z) for name, z in latents.items()}, "window_") if window else {}
        # The held skill along the data's window: step k decodes the z chosen at s_t at s_{t+k}.
        gaps = {"mode": [], "prior_mean": []}
        for k in range(horizon):
            obs_k = th.as_tensor(observations[rows + k], dtype=th.float32)
            teacher_k = policy.decode(teacher_mode, obs_k)
            for name, z in (("mode", mode), ("prior_mean", prior_mean)):
                gaps[name].append(round(float((policy.decode(z, obs_k) - teacher_k).norm(dim=-1).mean()), 4))
        distance = goal_distances(args.task, obs)
        if distance is not None:
            values = {"shared_q_at_teacher_mode": q_at(teacher_mode).mean(0)}
            if window is not None:
                values["window_q_at_teacher_mode"] = window(obs_t, teacher_mode).mean(0)
            if isinstance(critic := getattr(teacher.policy, "critic", None), th.nn.Module):  # an IQL: its in-sample Q
                values["teacher_q_at_teacher_mode"] = critic(obs_t, teacher_mode).mean(0)
            by_goal = value_by_goal_distance(distance, values)
    record = {
        **saved_model_record(parser.prog, args, model, argv),
        "teacher": str(source),
        "states": args.states,
        "latent_divergence": model.latent_divergence,
        "mode_to_teacher": round(float(distillation_loss(mode, teacher_mode)), 4),
        "mode_to_prior_mean": round(float(distillation_loss(mode, prior_mean)), 4),
        "teacher_to_prior_mean": round(float(distillation_loss(teacher_mode, prior_mean)), 4),
        "mean_charged_log_prob": round(float(charge.mean()), 4),
        "latent_temperature": round(float(model.log_latent_ent_coef.detach().exp()), 5),
        **shared,  # the shared critic's Q(s, Dec(z, s)) at the three latents (critic_readings)
        **by_window,  # with latent_critic="window", the same from Q_H(s, z)
        # Mean |Dec(z, s_{t+k}) - Dec(z_teacher, s_{t+k})| in SB3's action scale at each step k of the held window.
        "action_gap_by_step": gaps["mode"],
        "prior_mean_action_gap_by_step": gaps["prior_mean"],
        "latent_init_report": model.latent_init_report,
        **({"by_goal_distance": by_goal} if distance is not None else {}),
    }
    write_record(path, record)
    shown = ("mode_to_teacher", "mode_to_prior_mean", "teacher_to_prior_mean", "mean_charged_log_prob",
             "latent_temperature", *shared, *by_window, "action_gap_by_step", "prior_mean_action_gap_by_step",
             *(("by_goal_distance",) if distance is not None else ()))  # fmt: skip
    print(json.dumps({k: record[k] for k in shown}))
    print(f"-> {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
