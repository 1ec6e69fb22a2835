"""Which buffer rows pi_z's AWR weighs, under the first step's advantage and under the H-step chunk's, on one checkpoint.

``python -m benchmarks.awr_weights maze2d-medium logs/benchmarks/checkpoints/maze2d-medium/<method>/seed0/step_<N>``
reads the checkpoint's model and replay buffer (dataset and online rows), draws batches as training does (the
model's ``offline_ratio``), and for each definition of ``latent_awr_advantage`` reports the advantages' spread, the
weights' effective sample size, the share of the weight on offline rows, and for the window the part of the
advantage that is the labeller's optimism (its labels minus the dataset's rewards, summed over the chunk). Nothing is
trained; the result goes to ``benchmarks/results/awr_weights/``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

from benchmarks.checkpoints import load_checkpoint
from sb3_spaars import SPAARS
from sb3_spaars.common.advantage_weights import awr_weights
from sb3_spaars.common.offline_buffer import batch_indices
from sb3_spaars.provenance import provenance, result_path
from sb3_spaars.spaars.equations import AWR_MAX_WEIGHT, window_advantage
from sb3_spaars.spaars.frozen_features import chunk_rows

OUT_DIR = Path("benchmarks/results/awr_weights")


def weight_stats(advantage: th.Tensor, temperature: float, offline: th.Tensor) -> dict[str, float]:
    """The spread of ``advantage`` and what ``exp(A / temperature)`` (capped) makes of it."""
    w = awr_weights(advantage, 1.0 / temperature, AWR_MAX_WEIGHT)
    return {
        "advantage_mean": float(advantage.mean()),
        "advantage_std": float(advantage.std()),
        "effective_sample_fraction": float(w.sum() ** 2 / (len(w) * (w**2).sum())),
        "capped_fraction": float((w >= AWR_MAX_WEIGHT).float().mean()),
        "offline_weight_share": float(w[offline].sum() / w.sum()),
    }


def rank_correlation(a: th.Tensor, b: th.Tensor) -> float:
    """Spearman's rank correlation (ties broken by order)."""
    ra, rb = a.argsort().argsort().double(), b.argsort().argsort().double()
    return float(th.corrcoef(th.stack([ra, rb]))[0, 1])


@th.no_grad()
def measure(model: SPAARS, batches: int, batch_size: int) -> dict[str, Any]:
    """Both advantages on ``batches`` training-like batches, pooled."""
    buffer, policy, critic = model.replay_buffer, model.policy, model.critic
    assert buffer is not None and model.offline_rows is not None
    sources, horizon = model.offline_rows, policy.skill_model.horizon
    pooled: dict[str, list[th.Tensor]] = {"step": [], "window": [], "optimism": [], "offline": []}
    for _ in range(batches):
        rows = batch_indices(buffer, batch_size, model.offline_rows, model.offline_ratio)
        obs = th.as_tensor(buffer.observations[rows, 0]).float()
        actions = th.as_tensor(buffer.actions[rows, 0])
        v_start = critic(obs, policy.latent_action(obs, deterministic=True)[2]).mean(0)
        pooled["step"].append(critic(obs, actions).mean(0) - v_start)
        index, lengths = chunk = chunk_rows(buffer, rows, horizon, sources)
        pooled["window"].append(model.chunk_advantage(chunk, v_start))
        lift = model.critic_rewards(index.reshape(-1)).view(index.shape) - th.as_tensor(buffer.rewards[index, 0]).float()
        zeros = th.zeros(len(rows))
        no_charge = th.zeros_like(lift)  # the labels' lift alone, summed over the chunk as its rewards are
        optimism = window_advantage(lift, no_charge, th.as_tensor(lengths), float(model.gamma), zeros, zeros, zeros)
        pooled["optimism"].append(optimism)
        pooled["offline"].append(th.as_tensor(model.offline_mask(rows)))
    step, window, optimism, offline = (th.cat(pooled[k]) for k in ("step", "window", "optimism", "offline"))
    temperature = float(model.log_latent_ent_coef.exp())
    return {
        "temperature": temperature,
        "rows": len(step),
        "step": weight_stats(step, temperature, offline),
        "window": weight_stats(window, temperature, offline),
        "weight_rank_correlation_step_window": rank_correlation(step, window),
        "window_optimism_mean": float(optimism.mean()),
        "window_optimism_correlation": float(th.corrcoef(th.stack([optimism, window]))[0, 1]),
        "window_without_optimism": weight_stats(window - optimism, temperature, offline),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.awr_weights", description=__doc__.split("\n")[0])
    parser.add_argument("task", help="task id the checkpoint was trained on, e.g. maze2d-medium")
    parser.add_argument("checkpoint", type=Path, help="a benchmark checkpoint folder (model.zip, replay_buffer.pkl)")
    parser.add_argument("--batches", type=int, default=20)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=OUT_DIR)
    parser.add_argument("--overwrite", action="store_true", help="replace the output file if it exists")
    args = parser.parse_args(argv)
    folder = args.checkpoint
    if not (folder / "model.zip").is_file() or not (folder / "replay_buffer.pkl").is_file():
        print(f"error: {folder} is not a checkpoint folder (it needs model.zip and replay_buffer.pkl)", file=sys.stderr)
        return 2
    label = "_".join(folder.parts[-3:])
    try:
        path = result_path(args.out / f"{args.task}_{label}.json", args.overwrite, "--out")
    except FileExistsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    th.set_num_threads(1)
    model = load_checkpoint(folder, SPAARS, gym.make(args.task), args.seed, offline_data=False)
    if getattr(model, "latent_actor_loss", "sac") != "awr" or model.offline_rows is None:
        print(f"error: {folder}'s model is not latent_actor_loss='awr' over offline data", file=sys.stderr)
        return 2
    np.random.seed(args.seed)
    record = {**provenance(), "task": args.task, "checkpoint": str(folder), "model_num_timesteps": int(model.num_timesteps),
              "latent_awr_advantage": getattr(model, "latent_awr_advantage", "step"),
              "command": "python -m benchmarks.awr_weights " + " ".join(sys.argv[1:] if argv is None else argv),
              **measure(model, args.batches, args.batch_size)}  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=2))
    print(json.dumps({k: record[k] for k in ("temperature", "step", "window", "weight_rank_correlation_step_window",
                                              "window_optimism_mean", "window_without_optimism")}, indent=1))  # fmt: skip
    print(f"-> {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
