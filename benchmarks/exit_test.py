"""Why Phase 1's exit test does not pass: the floor under each of its two halves, measured on a saved model.

    python -m benchmarks.exit_test hopper-medium \
        logs/benchmarks/checkpoints/hopper-medium/spaars/seed0/step_000100000/model.zip

- **BC half** (L_BC < epsilon_BC): the dataset's actions were *sampled* from a stochastic behaviour policy, so no
  pi_raw can bring ``E ||pi_raw(s) - a||^2`` under the behaviour policy's own spread ``E_s sum_d Var(a_d | s)``.
  The script estimates that floor by sampling the task's packaged behaviour policy ``--samples`` times at
  ``--states`` dataset states, beside the saved pi_raw's BC loss on the same states, against the dataset's actions
  and against Dec(pi_z(s), s) (``bc_target="latent_actor"``'s target).
- **RND half** (Definition 1): the model is rolled out in Phase 1's way (a = Dec(z, s), z ~ pi_z) with every network
  frozen, so the intrinsic reward is stationary: a true plateau. Each episode's mean RND error goes to a fresh
  detector with the model's tau, W and EMA weight, as in training. If the statistic
  ``|r(T) - r(T - W)| / |r(T - W)|`` sits around tau on a stationary signal, the test passes or fails by chance.

Writes ``benchmarks/results/exit_test/<task>_<label>.json`` with the provenance.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3 import SAC

from benchmarks.checkpoints import open_saved_model, saved_model_parser
from sb3_spaars import SPAARS
from sb3_spaars.cli import positive_int
from sb3_spaars.data import load_dataset
from sb3_spaars.data.behavior import packaged_policy
from sb3_spaars.provenance import provenance
from sb3_spaars.spaars.curriculum import RNDPlateauDetector
from sb3_spaars.spaars.equations import bc_loss

OUT_DIR = Path("benchmarks/results/exit_test")
QUANTILES = (5, 25, 50, 75, 95)


def bc_floor(model: SPAARS, task: str, states: int, samples: int, seed: int) -> dict[str, Any]:
    """The behaviour policy's own action spread at dataset states (BC's floor) and the model's BC losses there."""
    path = packaged_policy(task)
    if path is None:
        raise ValueError(f"{task} has no packaged behaviour policy: its dataset's action noise cannot be measured here")
    behaviour = SAC.load(path, device="cpu")
    data = load_dataset(task)
    rows = np.random.default_rng(seed).choice(len(data["observations"]), size=states, replace=False)
    obs, actions = data["observations"][rows], data["actions"][rows]
    policy = model.policy
    drawn = behaviour.predict(np.repeat(obs, samples, axis=0), deterministic=False)[0]
    unit = policy.scale_action(drawn).reshape(states, samples, -1)
    floor = float(unit.var(axis=1, ddof=1).sum(-1).mean())
    with th.no_grad():
        obs_t = th.as_tensor(obs, dtype=th.float32)
        mean = th.tanh(policy.actor.get_action_dist_params(obs_t)[0])
        buffer_loss = float(bc_loss(mean, th.as_tensor(policy.scale_action(actions), dtype=th.float32)))
        latent_loss = float(bc_loss(mean, policy.latent_action(obs_t, deterministic=True)[2]))
    return {"bc_floor": floor, "bc_loss_on_dataset": buffer_loss, "bc_loss_to_latent_actor": latent_loss,
            "epsilon_bc": model.epsilon_bc, "bc_states": states, "bc_samples_per_state": samples,
            "behaviour_policy": path.name,
            "dataset": {k: data.metadata.get(k) for k in ("source", "dataset_id", "path")}}


def episodic_rnd(model: SPAARS, env: gym.Env, episodes: int, seed: int) -> list[float]:
    """Each episode's mean per-step RND error under pi_z's sampled latents, with the model frozen."""
    policy = model.policy
    values = []
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        total, length, done = 0.0, 0, False
        while not done:
            obs_t = th.as_tensor(obs, dtype=th.float32).unsqueeze(0)
            with th.no_grad():
                _, _, a_z = policy.latent_action(obs_t)
                total += float(policy.rnd.prediction_error(policy.rnd_input(obs_t, a_z))[0])
            obs, _, terminated, truncated, _ = env.step(policy.to_env_scale(a_z)[0].numpy())
            length, done = length + 1, terminated or truncated
        values.append(total / length)
    return values


def plateau_statistics(values: list[float], tau: float, window: int, ema_coef: float) -> dict[str, Any]:
    """Definition 1's statistic after each episode (a fresh detector fed ``values``) and how often it passed."""
    detector = RNDPlateauDetector(tau=tau, window=window, ema_coef=ema_coef)
    changes, passed = [], []
    for value in values:
        detector.add_episode(value)
        if detector.relative_change is not None:
            changes.append(detector.relative_change)
            passed.append(detector.plateaued)
    if not changes:
        raise ValueError(f"{len(values)} episodes give no check of Definition 1 over W = {window}: roll out more")
    quantiles = np.percentile(changes, QUANTILES).tolist()
    return {"checks": len(changes), "relative_change_quantiles": dict(zip(map(str, QUANTILES), quantiles, strict=True)),
            "share_passed": float(np.mean(passed)), "episodic_rnd_cv": float(np.std(values) / np.mean(values)),
            "tau": tau, "window": window, "ema_coef": ema_coef}


def main(argv: list[str] | None = None) -> int:
    parser = saved_model_parser("python -m benchmarks.exit_test", __doc__, OUT_DIR)
    parser.add_argument("--episodes", type=positive_int, default=150, help="episodes to roll out for the RND half")
    parser.add_argument("--states", type=positive_int, default=2000, help="dataset states for the BC half")
    parser.add_argument("--samples", type=positive_int, default=64, help="behaviour-policy draws per state")
    args = parser.parse_args(argv)
    th.manual_seed(args.seed)  # pi_z's latent draws
    try:
        out, model = open_saved_model(args)
        bc = bc_floor(model, args.task, args.states, args.samples, args.seed)
        detector = model.plateau_detector
        values = episodic_rnd(model, gym.make(args.task), args.episodes, args.seed)
        rnd = plateau_statistics(values, detector.tau, detector.window, detector.ema_coef)
    except (ValueError, FileExistsError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out.parent.mkdir(parents=True, exist_ok=True)
    record = {
        "what": "the floors under Phase 1's exit test: the behaviour policy's action spread (BC) and Definition 1's "
                "statistic on a stationary intrinsic reward (RND, every network frozen)",
        "task": args.task, "model": str(args.model), "num_timesteps": int(model.num_timesteps),
        "episodes": args.episodes, **bc, **rnd, "episodic_rnd": values,
        "command": "python -m benchmarks.exit_test " + " ".join(sys.argv[1:] if argv is None else argv),
        **provenance(),
    }
    out.write_text(json.dumps(record, indent=1))
    print(json.dumps({k: v for k, v in record.items() if k not in ("episodic_rnd", "versions")}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
