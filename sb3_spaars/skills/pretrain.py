"""Phase 0 from the command line: fit a CVAE or OPAL on a task's dataset and save it, frozen.

python -m sb3_spaars.skills.pretrain hopper-medium --model cvae [--latent-dim K] [--steps N] [-o PATH]
python -m sb3_spaars.skills.pretrain kitchen-mixed --model opal --horizon 10 --latent-dim 8
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch as th
from gymnasium import spaces
from stable_baselines3.common.logger import configure
from stable_baselines3.common.preprocessing import get_action_dim, get_flattened_obs_dim

import sb3_spaars  # noqa: F401  (registers the task ids)
from sb3_spaars.cli import positive_int
from sb3_spaars.data import DatasetError, OfflineDataset, load_dataset
from sb3_spaars.provenance import provenance
from sb3_spaars.skills.base import SkillModel, SkillShapeError, default_latent_dim
from sb3_spaars.skills.cvae import CVAE
from sb3_spaars.skills.opal import OPAL, OPAL_KL_WEIGHT
from sb3_spaars.skills.train import SkillTrainReport, train_skill_model
from sb3_spaars.skills.training_data import ChunkData, PairData
from sb3_spaars.tasks import UnknownTaskError, get_task

OPAL_DEFAULT_LATENT, OPAL_DEFAULT_HORIZON = 8, 10


def build_skill_model(kind: str, env: gym.Env, latent_dim: int | None, horizon: int | None, **kwargs: Any) -> SkillModel:
    """A fresh CVAE or OPAL sized for ``env``; ``latent_dim`` defaults to :func:`default_latent_dim` / 8."""
    if not isinstance(env.action_space, spaces.Box):
        raise SkillShapeError(f"Skill models decode into a Box action space; {env} has {env.action_space}.")
    obs_dim, action_dim = get_flattened_obs_dim(env.observation_space), get_action_dim(env.action_space)
    low, high = env.action_space.low, env.action_space.high
    if kind == "cvae":
        if horizon not in (None, 1):
            raise SkillShapeError(f"The CVAE works on single steps; --horizon {horizon} applies to OPAL only.")
        if {"gru_hidden", "gru_layers"} & set(kwargs):
            raise SkillShapeError("--gru-hidden / --gru-layers size OPAL's encoder; the CVAE has no GRU.")
        return CVAE(obs_dim, action_dim, latent_dim or default_latent_dim(action_dim), low, high, **kwargs)
    if kind == "opal":
        kwargs.pop("mu_batchnorm_gamma", None)
        return OPAL(
            obs_dim,
            action_dim,
            latent_dim or OPAL_DEFAULT_LATENT,
            low,
            high,
            horizon=horizon or OPAL_DEFAULT_HORIZON,
            **kwargs,
        )
    raise ValueError(f"Unknown skill model '{kind}'; choose cvae or opal.")


def training_data(model: SkillModel, dataset: OfflineDataset) -> PairData | ChunkData:
    """Unordered pairs for the CVAE (order and episodes are dropped), episode chunks for OPAL."""
    if model.horizon == 1:
        return PairData(dataset["observations"], dataset["actions"])
    return ChunkData.from_dataset(dataset, model.horizon)


def pretrain(
    task_id: str,
    kind: str = "cvae",
    latent_dim: int | None = None,
    horizon: int | None = None,
    steps: int = 10_000,
    batch_size: int = 1024,
    seed: int = 0,
    beta: float | None = None,
    free_bits: float = 0.0,
    decoder_std: float = 0.1,
    anchor_prior: bool = True,
    fit_latent_bound: bool = True,
    hidden: tuple[int, ...] = (256, 256),
    mu_batchnorm_gamma: float = 0.0,
    allow_large_latent: bool = False,
    gru_hidden: int | None = None,
    gru_layers: int | None = None,
    dataset: OfflineDataset | None = None,
    log_dir: str | None = None,
    progress_bar: bool = True,
) -> tuple[SkillModel, SkillTrainReport]:
    """Build and train a skill model on ``task_id``'s dataset (see :func:`sb3_spaars.data.load_dataset`).

    ``gru_hidden`` / ``gru_layers``: OPAL's encoder size (``None``: OPAL's, 200 x 2 layers per direction).
    """
    get_task(task_id)  # an unknown id fails with the closest known ones, not with gymnasium's NameNotFound
    env = gym.make(task_id)
    gru = {k: v for k, v in (("gru_hidden", gru_hidden), ("gru_layers", gru_layers)) if v is not None}
    model = build_skill_model(
        kind,
        env,
        latent_dim,
        horizon,
        hidden=hidden,
        mu_batchnorm_gamma=mu_batchnorm_gamma,
        allow_large_latent=allow_large_latent,
        **gru,
    )
    dataset = dataset if dataset is not None else load_dataset(task_id)
    dataset.check_spaces(env.observation_space, env.action_space, what=f"env '{task_id}'")
    logger = configure(log_dir, ["stdout", "csv"] if log_dir else ["stdout"]) if progress_bar or log_dir else None
    report = train_skill_model(
        model,
        training_data(model, dataset),
        steps=steps,
        batch_size=batch_size,
        beta=beta if beta is not None else (OPAL_KL_WEIGHT if kind == "opal" else 1.0),
        decoder_std=decoder_std,
        free_bits=free_bits,
        anchor_prior=anchor_prior,
        fit_latent_bound=fit_latent_bound,
        seed=seed,
        logger=logger,
        progress_bar=progress_bar,
    )
    model.train_report["dataset"] = {k: v for k, v in dataset.metadata.items() if k != "minari_metadata"}
    model.train_report["task_id"] = task_id
    return model, report


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m sb3_spaars.skills.pretrain", description=__doc__.split("\n")[0])
    parser.add_argument("task", help="task id, e.g. hopper-medium")
    parser.add_argument("--model", choices=("cvae", "opal"), default="cvae")
    parser.add_argument("--latent-dim", type=positive_int, help="k (CVAE default: half the action dim, rounded up; OPAL: 8)")
    parser.add_argument("--horizon", type=positive_int, help="OPAL's chunk length H (default 10)")
    parser.add_argument("--steps", type=positive_int, default=10_000, help="gradient steps")
    parser.add_argument("--batch-size", type=positive_int, default=1024)
    parser.add_argument("--hidden", type=positive_int, nargs="+", default=[256, 256])
    parser.add_argument("--gru-hidden", type=positive_int, help="OPAL: hidden size of each GRU direction (OPAL's: 200)")
    parser.add_argument("--gru-layers", type=positive_int, help="OPAL: stacked GRU layers (OPAL's: 2)")
    parser.add_argument("--beta", type=float, help="KL weight after annealing (CVAE 1.0, OPAL 0.1)")
    parser.add_argument("--free-bits", type=float, default=0.0, help="nats per latent dim free of KL penalty")
    parser.add_argument("--decoder-std", type=float, default=0.1, help="decoder noise scale (action units)")
    parser.add_argument(
        "--no-anchor-prior",
        dest="anchor_prior",
        action="store_false",
        help="leave the learned prior's coordinates free (fits made before the anchor existed)",
    )
    parser.add_argument(
        "--keep-latent-bound",
        dest="fit_latent_bound",
        action="store_false",
        help="keep the latent box [-2, 2]^k even where the fitted latents leave it (fits made before it widened)",
    )
    parser.add_argument("--mu-batchnorm", type=float, default=0.0, help="CVAE: batch-norm mu_z scaled by this gamma")
    parser.add_argument("--allow-large-latent", action="store_true", help="accept a latent dim >= the action dim")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("-o", "--output", help="where to save (default logs/skills/<task>_<model>.pt)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    parser.add_argument("--log-dir", help="folder for the SB3 logger's CSV")
    parser.add_argument("--plot", help="maze2d tasks: also draw skills decoded from a few start states into this PNG")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    output = Path(args.output or f"logs/skills/{args.task}_{args.model}.pt")
    if output.exists() and not args.overwrite:
        print(f"error: {output} exists; pass --overwrite to replace it or -o to write elsewhere.", file=sys.stderr)
        return 2
    th.manual_seed(args.seed)
    origin = provenance()  # before training, so it names the code that trained
    try:
        model, report = pretrain(
            args.task,
            args.model,
            latent_dim=args.latent_dim,
            horizon=args.horizon,
            steps=args.steps,
            batch_size=args.batch_size,
            seed=args.seed,
            beta=args.beta,
            free_bits=args.free_bits,
            decoder_std=args.decoder_std,
            anchor_prior=args.anchor_prior,
            fit_latent_bound=args.fit_latent_bound,
            hidden=tuple(args.hidden),
            mu_batchnorm_gamma=args.mu_batchnorm,
            allow_large_latent=args.allow_large_latent,
            gru_hidden=args.gru_hidden,
            gru_layers=args.gru_layers,
            log_dir=args.log_dir,
        )
    except (SkillShapeError, DatasetError, UnknownTaskError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    output.parent.mkdir(parents=True, exist_ok=True)
    model.save(output)
    if args.plot:
        from sb3_spaars.plot import plot_maze_skills

        if not args.task.startswith("maze2d-"):
            print("warning: --plot draws skills in a maze; this task has none, so no plot.", file=sys.stderr)
        else:
            print(f"[pretrain] decoded skills -> {plot_maze_skills(args.task, model, args.plot)[0]}")
    summary = {k: v for k, v in report.to_dict().items() if k != "history"}
    record = dict(
        origin,
        command="python -m sb3_spaars.skills.pretrain " + " ".join(argv if argv is not None else sys.argv[1:]),
        task_id=args.task,
        model=args.model,
        seed=args.seed,
        dataset=model.train_report["dataset"],
        report=summary,
    )
    output.with_suffix(".json").write_text(json.dumps(record, indent=2))
    print(
        f"[pretrain] {args.model} on {args.task}: eps_rec {report.epsilon_rec:.4f} "
        f"(prior mean: {report.epsilon_rec_prior:.4f}), "
        f"KL/dim {[round(k, 3) for k in report.kl_per_dim]}, active dims {report.active_dims}/{model.latent_dim}, "
        f"{report.outside_latent_bound:.1%} of latents outside the latent box [-{report.latent_bound:.3g}, "
        f"{report.latent_bound:.3g}]^{model.latent_dim} ({report.outside_initial_bound:.1%} outside the initial one), "
        f"{report.wall_time_s:.0f} s -> {output}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
