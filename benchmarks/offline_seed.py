"""How SPAARS's first online steps go under its data and entropy choices: one run per choice, same seed.

    python -m benchmarks.offline_seed --task hopper-medium --skill-model logs/skills/hopper-medium_cvae.pt \
        --steps 15000 --eval-every 2500 --seed-buffer 1 --critic-pretrain-steps 5000 --latent-target-entropy prior

Evaluates the deterministic policy (5 episodes) at step 0 and every ``--eval-every`` steps (with the critic's Q of the
executed actions against the discounted return that followed, the BC loss and Definition 1's statistic) and writes
``<--out>/offline_seed_<task>_<tag>.json`` (after every evaluation; default ``--out`` is ``benchmarks/results``) with
the dataset's provenance and the commit. The tag names the choices (and ``--set`` / ``--label`` and the seed when not 0).
"""

from __future__ import annotations

import argparse
import json
import re
import shlex
import sys

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

import sb3_spaars
from sb3_spaars import SPAARS
from sb3_spaars.cli import positive_int
from sb3_spaars.data import load_dataset
from sb3_spaars.provenance import provenance, result_path

from benchmarks.gate_stats import TAIL, discounted_returns, steps_to_cut
from benchmarks.handover import parse_settings


def evaluation_episodes(model: SPAARS, env: gym.Env, episodes: int) -> dict[str, np.ndarray]:
    """``episodes`` deterministic episodes (as ``evaluate_policy``): per step the observation, the executed action
    ([-1, 1] scale), the reward, the episode index; and which episodes fell."""
    rows: dict[str, list] = {"obs": [], "action": [], "reward": [], "episode": []}
    fell = []
    for episode in range(episodes):
        obs, _ = env.reset()
        done = False
        model.policy.end_windows(np.ones(1, dtype=bool), caller="predict")
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            rows["obs"].append(obs)
            rows["action"].append(model.policy.scale_action(action))
            obs, reward, terminated, truncated, _ = env.step(action)
            rows["reward"].append(float(reward))
            rows["episode"].append(episode)
            done = terminated or truncated
            fell += [episode] if terminated else []
    out = {k: np.asarray(v) for k, v in rows.items()}
    out["fell"] = np.isin(out["episode"], fell)
    return out


def q_against_return(model: SPAARS, episodes: dict[str, np.ndarray]) -> dict[str, float | int | None]:
    """The critic's ensemble-mean Q of the executed actions against the discounted return that followed, on the states
    where that return is exact (a fall) or nearly (at least ``TAIL`` steps before the time limit)."""
    returns = discounted_returns(episodes["reward"], episodes["episode"], model.gamma)
    where = episodes["fell"] | (steps_to_cut(episodes["episode"]) >= TAIL)
    if not where.any():
        return {"q_states": 0, "mean_q": None, "mean_mc_return": None, "q_over_return": None}
    with th.no_grad():
        obs = th.as_tensor(episodes["obs"][where], dtype=th.float32)
        q = model.critic(obs, th.as_tensor(episodes["action"][where], dtype=th.float32)).mean(0).numpy()
    g = returns[where]
    return {"q_states": int(where.sum()), "mean_q": float(q.mean()), "mean_mc_return": float(g.mean()),
            "q_over_return": float(q.mean() / g.mean()) if g.mean() > 0 else None}


def latent_mean_saturation(model: SPAARS, obs: np.ndarray) -> float:
    """The share of pi_z's pre-tanh means with |tanh(u_mean)| > 0.95 at ``obs``: there the deterministic z sits at the
    edge of pi_z's reach while its samples need not."""
    with th.no_grad():
        u_mean = model.policy.latent_actor.trunk(th.as_tensor(obs, dtype=th.float32)).chunk(2, dim=-1)[0]
    return float((th.tanh(u_mean).abs() > 0.95).float().mean())


class Evaluator(BaseCallback):
    def __init__(self, task: str, every: int, episodes: int, on_eval=None) -> None:
        super().__init__()
        self.task, self.every, self.episodes, self.rows, self.on_eval = task, every, episodes, [], on_eval
        self.env = gym.make(task)
        self.episodes_since = 0

    def evaluate(self) -> None:
        model = self.model
        episodes = evaluation_episodes(model, self.env, self.episodes)
        returns = np.bincount(episodes["episode"], weights=episodes["reward"])
        mean, std = float(returns.mean()), float(returns.std())
        score = float(sb3_spaars.get_normalized_score(self.task, mean))
        self.rows.append({"step": self.num_timesteps, "return": mean, "return_std": std, "normalized": score,
                          "phase": model.phase, "alpha": model.alpha, "bc_loss_ema": model.bc_loss_ema,
                          "rnd_relative_change": model.plateau_detector.relative_change,
                          "latent_ent_coef": float(model.log_latent_ent_coef.detach().exp()),
                          "falls_in_evaluation": int(len(set(episodes["episode"][episodes["fell"]]))),
                          "latent_mean_saturation": latent_mean_saturation(model, episodes["obs"]),
                          **q_against_return(model, episodes), **self.training_side()})
        print(f"[offline_seed] step {self.num_timesteps}: return {mean:.1f} +/- {std:.1f}, normalized {score:.1f}", flush=True)
        if self.on_eval is not None:
            self.on_eval()

    def training_side(self) -> dict[str, float | int | None]:
        """What the stochastic training policy did since the last evaluation: its episodes' mean return."""
        episodes = [info["r"] for info in list(self.model.ep_info_buffer)[-self.episodes_since:]] if self.episodes_since else []
        self.episodes_since = 0
        return {"train_episodes": len(episodes), "train_return_mean": float(np.mean(episodes)) if episodes else None}

    def _on_step(self) -> bool:
        self.episodes_since += int(np.sum(self.locals.get("dones", 0)))
        if self.num_timesteps % self.every == 0:
            self.evaluate()
        return True

    def _on_training_start(self) -> None:
        self.evaluate()



def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="hopper-medium")
    parser.add_argument("--skill-model", required=True)
    parser.add_argument("--steps", type=positive_int, default=15_000)
    parser.add_argument("--eval-every", type=positive_int, default=2500)
    parser.add_argument("--eval-episodes", type=positive_int, default=5)
    parser.add_argument("--seed-buffer", type=int, choices=(0, 1), required=True)
    parser.add_argument("--critic-pretrain-steps", type=int, default=0)
    parser.add_argument("--latent-target-entropy", default="prior", help="prior, auto, or a number")
    parser.add_argument("--rnd-coef", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", nargs="*", default=[], metavar="NAME=VALUE",
                        help="other SPAARS settings, e.g. policy_kwargs=\"{'critic_layer_norm': True}\" (named in the file)")
    parser.add_argument("--label", help="names the --set settings in the file name (default: the settings themselves)")
    parser.add_argument("--out", default="benchmarks/results", help="folder for the result file")
    parser.add_argument("--overwrite", action="store_true", help="replace the output file if it exists")
    args = parser.parse_args()
    try:
        extra = parse_settings(args.set)
    except ValueError as exc:
        parser.error(str(exc))
    th.set_num_threads(1)
    tag = f"buffer{args.seed_buffer}_pretrain{args.critic_pretrain_steps}_entropy-{args.latent_target_entropy}"
    tag += f"_rnd{args.rnd_coef:g}" if args.rnd_coef != 0.1 else ""
    tag += f"_{args.label}" if args.label else re.sub(r"[^A-Za-z0-9_.=-]", "", "".join(f"_{item}" for item in args.set))
    tag += f"_seed{args.seed}" if args.seed != 0 else ""  # seed 0 keeps the earlier files' names
    try:
        out = result_path(f"{args.out}/offline_seed_{args.task}_{tag}.json", args.overwrite)
    except FileExistsError as exc:
        parser.error(str(exc))
    dataset = load_dataset(args.task)
    entropy = args.latent_target_entropy if args.latent_target_entropy in ("prior", "auto") else float(args.latent_target_entropy)
    model = SPAARS("MlpPolicy", args.task, skill_model=args.skill_model, seed=args.seed, device="cpu",
                   offline_data=dataset if args.seed_buffer else None, buffer_size=2_000_000,
                   critic_pretrain_steps=args.critic_pretrain_steps, latent_target_entropy=entropy, rnd_coef=args.rnd_coef,
                   **extra)
    out.parent.mkdir(parents=True, exist_ok=True)
    origin = provenance(
        command="python -m benchmarks.offline_seed " + shlex.join(sys.argv[1:]),
        settings=extra,
        task=args.task, seed=args.seed, steps=args.steps, seed_buffer=bool(args.seed_buffer),
        critic_pretrain_steps=args.critic_pretrain_steps, latent_target_entropy=args.latent_target_entropy, rnd_coef=args.rnd_coef,
        dataset={k: v for k, v in dataset.metadata.items() if k != "minari_metadata"},
        dataset_provenance=dataset.metadata.get("minari_metadata", {}).get("sb3_spaars", {}).get("protocol"),
    )

    def write() -> None:
        scores = np.array([r["normalized"] for r in evaluator.rows])
        record = dict(origin, phase_log=model.phase_log, evaluations=evaluator.rows,
                      mean_normalized=float(scores.mean()), min_normalized=float(scores.min()))
        out.write_text(json.dumps(record, indent=2))

    evaluator = Evaluator(args.task, args.eval_every, args.eval_episodes, on_eval=write)
    model.learn(args.steps, callback=evaluator)
    write()


if __name__ == "__main__":
    main()
