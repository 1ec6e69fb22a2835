"""OPAL-IQL: IQL over a frozen skill model's latent actions, trained offline on the dataset's H-step windows.

SPAARS-SUPE's latent policy starts from it (the paper's OPAL-IQL warm start). The env is the task under
:class:`~sb3_spaars.wrappers.LatentActionWrapper` (one step = one skill held for H env steps, rewards summed with
``gamma``), the offline data :func:`~sb3_spaars.skills.relabel.latent_transitions`, and IQL bootstraps with
``gamma ** H``, so offline training and online fine-tuning see the same latent MDP::

    python -m sb3_spaars.supe.opal_iql maze2d-medium --skill-model logs/skills/maze2d-medium_opal.pt \
        --offline-steps 100000 --eval-episodes 20 -o benchmarks/results/opal_iql/maze2d-medium.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.monitor import Monitor

import sb3_spaars
from sb3_spaars.cli import positive_int
from sb3_spaars.data import load_dataset
from sb3_spaars.data.dataset import OfflineDataset
from sb3_spaars.iql.iql import IQL
from sb3_spaars.provenance import provenance
from sb3_spaars.skills.base import SkillModel
from sb3_spaars.skills.relabel import as_latent_transitions, latent_transitions
from sb3_spaars.wrappers import LatentActionWrapper, wrapped_latent_env


class OPALIQL(IQL):
    """IQL over a frozen skill model's latent actions (zoo algo ``opal_iql``): the env is the task under
    :class:`~sb3_spaars.wrappers.LatentActionWrapper`, and a dataset of raw actions is relabelled into the skill
    model's H-step latent transitions, summed with the wrapper's in-window gamma, before it fills the buffer. IQL's
    own ``gamma`` must be that gamma ** H, one bootstrap per window. Fine-tuned online it is issue 20's OPAL-IQL row;
    ``skill_model_fingerprint`` lets a SPAARS pi_z inheriting it (``latent_init``) check its skill model.
    """

    def _setup_model(self) -> None:
        super()._setup_model()
        if self.env is None:  # loaded without an env (to predict only): the saved gamma and fingerprint stand
            return
        skill_model, step_gamma = wrapped_latent_env(self.env, "OPAL-IQL")
        window_gamma = step_gamma**skill_model.horizon
        if abs(self.gamma - window_gamma) > 1e-9:
            raise ValueError(
                f"OPAL-IQL on a {skill_model.horizon}-step latent env bootstraps once per skill window: set "
                f"gamma={window_gamma!r} (the LatentActionWrapper's gamma {step_gamma} ** {skill_model.horizon}), "
                f"not {self.gamma}."
            )
        self.skill_model_fingerprint = skill_model.fingerprint()  # saved with it: SPAARS(latent_init=) checks it

    def add_offline_data(self, dataset: OfflineDataset) -> None:
        skill_model, step_gamma = wrapped_latent_env(self.env, "OPAL-IQL")
        super().add_offline_data(as_latent_transitions(dataset, skill_model, step_gamma))


def opal_iql(
    task_id: str,
    skill_model: SkillModel,
    gamma: float = 0.99,
    dataset: OfflineDataset | None = None,
    reward_scale: float = 1.0,
    **iql_kwargs: Any,
) -> IQL:
    """An IQL whose actions are ``skill_model``'s latents, its buffer seeded with ``task_id``'s data as H-step latent
    transitions (``dataset``, default the task's). ``reward_scale`` 1: maze2d's sparse rewards need none. The model
    records ``skill_model_fingerprint``, so that pi_z inheriting it (``SPAARS(latent_init=)``) can check its skill model.
    Without a ``buffer_size`` the buffer holds exactly the windows (maze2d-large's are 3.9M, over IQL's 2M default);
    pass one with room for the online steps to fine-tune it online."""
    env = Monitor(LatentActionWrapper(gym.make(task_id), skill_model, gamma=gamma))
    windows = latent_transitions(dataset if dataset is not None else load_dataset(task_id), skill_model, gamma)
    iql_kwargs.setdefault("buffer_size", windows.n_transitions)
    return OPALIQL(
        "MlpPolicy", env, offline_data=windows, gamma=gamma**skill_model.horizon, reward_scale=reward_scale, **iql_kwargs
    )


def evaluate(model: IQL, task_id: str, episodes: int, seed: int) -> dict[str, Any]:
    """Deterministic episodes of ``model`` on its latent env: return, D4RL-normalized score and, where the task says,
    the share of episodes that reached the goal (``info["success"]`` at the episode's end)."""
    env = model.get_env()
    assert env is not None
    inner = env.envs[0]  # type: ignore[attr-defined]
    returns, successes = [], []
    for episode in range(episodes):
        obs, _ = inner.reset(seed=seed + episode)
        done, total, info = False, 0.0, {}
        while not done:
            z, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, info = inner.step(z)
            total, done = total + float(reward), terminated or truncated
        returns.append(total)
        successes.append(bool(info.get("success", False)))
    mean = float(np.mean(returns))
    return {
        "episodes": episodes,
        "return_mean": mean,
        "return_std": float(np.std(returns)),
        "normalized": float(sb3_spaars.get_normalized_score(task_id, mean)),
        "success_rate": float(np.mean(successes)),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m sb3_spaars.supe.opal_iql", description=__doc__.split("\n")[0])
    parser.add_argument("task")
    parser.add_argument("--skill-model", required=True, help="a saved OPAL (or CVAE) from sb3_spaars.skills.pretrain")
    parser.add_argument("--offline-steps", type=positive_int, default=100_000)
    parser.add_argument("--gamma", type=float, default=0.99, help="per env step; IQL bootstraps with gamma ** H")
    parser.add_argument("--eval-episodes", type=positive_int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("-o", "--output", help="result JSON (default benchmarks/results/opal_iql/<task>_seed<k>.json)")
    parser.add_argument("--save", help="also save the trained IQL here (.zip): SPAARS-SUPE's latent_init")
    args = parser.parse_args(argv)
    output = Path(args.output or f"benchmarks/results/opal_iql/{args.task}_seed{args.seed}.json")
    if output.exists():
        print(f"error: {output} exists; remove it or pass -o to write elsewhere.", file=sys.stderr)
        return 2
    origin, start = provenance(), time.time()
    skill_model = SkillModel.load(args.skill_model)
    model = opal_iql(args.task, skill_model, args.gamma, offline_steps=args.offline_steps, seed=args.seed)
    model.learn(0)  # the offline phase only
    result = {
        **origin,
        "command": "python -m sb3_spaars.supe.opal_iql " + " ".join(argv if argv is not None else sys.argv[1:]),
        "task_id": args.task,
        "skill_model": str(args.skill_model),
        "skill_model_report": skill_model.train_report,
        "horizon": skill_model.horizon,
        "offline_steps": args.offline_steps,
        "seed": args.seed,
        "dataset": model.dataset_metadata,
        "evaluation": evaluate(model, args.task, args.eval_episodes, seed=args.seed + 10_000),
        "wall_s": round(time.time() - start, 1),
    }
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(result, indent=2, default=str))
    if args.save:
        model.save(args.save)
    print(f"[opal_iql] {args.task}: {result['evaluation']} -> {output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
