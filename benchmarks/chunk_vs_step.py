"""How well one step's own posterior stands for the latent of the H-step chunk it starts, on a task's dataset.

    python -m benchmarks.chunk_vs_step maze2d-medium --skill-model logs/skills/maze2d-medium_opal4.pt

For random whole chunks of the dataset: the reconstruction error of Dec(z, s) over the chunk (and at its first step)
with z the chunk's posterior mean, the first step's own posterior mean (``embed_step``) and the prior's mean, and the
distances between those latents in prior standard deviations. Writes
``benchmarks/results/skills/<task>_chunk_vs_step.json`` with provenance.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch as th

from sb3_spaars.data import load_dataset
from sb3_spaars.provenance import provenance, result_path
from sb3_spaars.skills import SkillModel
from sb3_spaars.skills.training_data import chunk_starts


@th.no_grad()
def compare(model: SkillModel, observations: np.ndarray, actions: np.ndarray, starts: np.ndarray) -> dict[str, float]:
    """The errors and distances above for the chunks starting at ``starts``."""
    index = starts[:, None] + np.arange(model.horizon)
    obs, act = th.as_tensor(observations[index]).float(), th.as_tensor(actions[index]).float()
    chunk = model.encode(obs, act)[0]
    step = model.embed_step(obs[:, 0], act[:, 0])
    prior_mean, prior_log_std = model.prior(obs[:, 0])
    out: dict[str, float] = {}
    for name, z in (("chunk", chunk), ("step", step), ("prior_mean", prior_mean)):
        error = ((model.decode(z, obs) - act) ** 2).sum(-1)
        out[f"{name}_error_chunk"], out[f"{name}_error_first_step"] = float(error.mean()), float(error[:, 0].mean())
    sd = prior_log_std.exp()
    out["step_to_chunk_prior_sd"] = float(((step - chunk) / sd).norm(dim=-1).mean())
    out["prior_mean_to_chunk_prior_sd"] = float(((prior_mean - chunk) / sd).norm(dim=-1).mean())
    out["action_sq_norm"] = float((act**2).sum(-1).mean())
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.chunk_vs_step", description=__doc__.split("\n")[0])
    parser.add_argument("task")
    parser.add_argument("--skill-model", type=Path, required=True, help="a temporal skill model (OPAL), e.g. logs/skills/maze2d-medium_opal4.pt")
    parser.add_argument("--chunks", type=int, default=5000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/skills"))
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    try:
        path = result_path(args.out / f"{args.task}_chunk_vs_step.json", args.overwrite, "--out")
    except FileExistsError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    th.set_num_threads(1)
    model = SkillModel.load(args.skill_model)
    data = load_dataset(args.task)
    starts = chunk_starts(data.episode_ends, model.horizon)
    starts = np.random.default_rng(args.seed).choice(starts, min(args.chunks, len(starts)), replace=False)
    record = {**provenance(), "task": args.task, "skill_model": str(args.skill_model), "horizon": model.horizon,
              "chunks": len(starts), "seed": args.seed, "dataset": data.metadata,
              "command": "python -m benchmarks.chunk_vs_step " + " ".join(sys.argv[1:] if argv is None else argv),
              **compare(model, data["observations"], data["actions"], starts)}  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=2, default=str))
    print(json.dumps({k: v for k, v in record.items() if isinstance(v, float)}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
