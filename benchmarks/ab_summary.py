"""One A/B of ``benchmarks.offline_seed`` runs summarised: per seed and on average, the dip, the mean and final scores.

    python -m benchmarks.ab_summary --what "prior_kl against the paper's entropy, hopper-medium, 15k steps" \
        --arm baseline 'benchmarks/results/offline_seed/critic_layer_norm/*entropy-prior{,_seed1,_seed2}.json' \
        --arm prior_kl 'benchmarks/results/offline_seed/prior_kl/*prior_kl*.json' \
        --out benchmarks/results/offline_seed/prior_kl/summary.json

Each ``--arm NAME FILES`` is one setting; FILES is a glob (with ``{a,b}`` alternatives) of result files, one per seed.
Dip: the lowest evaluation after step 0 minus step 0 (RESULTS.md's, on the A/B's shorter horizon). Where the files have
them, each run also lists the critic's Q over the Monte Carlo return and the training episodes' normalized score at
each evaluation (``train_normalized``: the stochastic policy's, about 10 episodes per 2.5k steps). The file records
the command, this commit, and each run's file, seed and commit.
"""

from __future__ import annotations

import argparse
import glob
import json
import re
import shlex
import sys
from pathlib import Path
from typing import Any

import numpy as np

import sb3_spaars
from sb3_spaars.provenance import provenance, result_path


def expand(pattern: str) -> list[str]:
    """``glob`` with shell-style ``{a,b}`` alternatives (the first group only, which is all an A/B needs)."""
    match = re.search(r"\{([^{}]*)\}", pattern)
    if match is None:
        return sorted(glob.glob(pattern))
    heads = [pattern[: match.start()] + option + pattern[match.end() :] for option in match.group(1).split(",")]
    return sorted({path for head in heads for path in expand(head)})


def run_summary(path: str) -> dict[str, Any]:
    """One run's curve and the numbers the A/B compares."""
    record = json.loads(Path(path).read_text())
    rows = record["evaluations"]
    scores = np.array([row["normalized"] for row in rows])
    if len(scores) < 2:
        raise ValueError(f"{path} holds {len(scores)} evaluation(s): a dip needs step 0 and at least one more")
    last = rows[-1]
    return {
        "seed": record.get("seed"),
        "file": path,
        "commit": record.get("commit"),
        "steps": [row["step"] for row in rows],
        "curve": scores.round(1).tolist(),
        "step0": float(scores[0]),
        "dip": float(scores[1:].min() - scores[0]),
        "mean_online": float(scores[1:].mean()),
        "final": float(scores[-1]),
        "phase_log": record.get("phase_log", []),
        "final_bc_loss_ema": last.get("bc_loss_ema"),
        "final_rnd_relative_change": last.get("rnd_relative_change"),
        "final_latent_ent_coef": last.get("latent_ent_coef"),
        # Recorded by offline_seed from 12efe2d / 1cb9c28 on (None in earlier files).
        "q_over_return": [None if row.get("q_over_return") is None else round(row["q_over_return"], 2) for row in rows],
        "train_normalized": [None if row.get("train_return_mean") is None or "task" not in record
                             else round(float(sb3_spaars.get_normalized_score(record["task"], row["train_return_mean"])), 1)
                             for row in rows],
    }


def train_curve(runs: list[dict[str, Any]]) -> list[float | None] | None:
    """The training episodes' normalized score at each evaluation, averaged over the runs that recorded it."""
    curves = [run["train_normalized"] for run in runs if any(v is not None for v in run["train_normalized"])]
    if not curves or len({len(c) for c in curves}) > 1:
        return None
    columns = [[v for v in column if v is not None] for column in zip(*curves, strict=True)]
    return [round(float(np.mean(c)), 1) if c else None for c in columns]


def arm_summary(paths: list[str]) -> dict[str, Any]:
    runs = [run_summary(path) for path in paths]
    runs.sort(key=lambda run: (run["seed"] is None, run["seed"]))

    def mean(key: str) -> float:
        return float(np.mean([run[key] for run in runs]))

    return {
        "seeds": [run["seed"] for run in runs],
        "dip_mean": mean("dip"),
        "dip_per_seed": [round(run["dip"], 1) for run in runs],
        "mean_online": mean("mean_online"),
        "final_mean": mean("final"),
        "train_normalized_mean": train_curve(runs),
        "runs": runs,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.ab_summary", description=__doc__.split("\n")[0])
    parser.add_argument("--what", required=True, help="what the A/B tests, in a sentence (written into the file)")
    parser.add_argument("--arm", nargs=2, action="append", required=True, metavar=("NAME", "FILES"))
    parser.add_argument("--finding", default="", help="the conclusion, in a sentence")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    try:
        out = result_path(args.out, args.overwrite)
        arms = {}
        for name, pattern in args.arm:
            paths = expand(pattern)
            if not paths:
                raise ValueError(f"--arm {name}: no file matches {pattern!r}")
            arms[name] = arm_summary(paths)
    except (ValueError, FileExistsError, KeyError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    command = "python -m benchmarks.ab_summary " + shlex.join(sys.argv[1:] if argv is None else argv)
    record = {**provenance(command=command), "what": args.what, "finding": args.finding,
              "dip": "min over the evaluations after step 0, minus step 0", **arms}
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=2))
    for name, arm in arms.items():
        print(f"{name:>24}: dip {arm['dip_mean']:6.1f} {arm['dip_per_seed']}  mean online {arm['mean_online']:5.1f}  "
              f"final {arm['final_mean']:5.1f}  seeds {arm['seeds']}  training episodes {arm['train_normalized_mean']}")
    print(f"-> {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
