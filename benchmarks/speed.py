"""Env-steps/s of SPAARS against its backend (SB3 SAC, sb3-contrib TQC, CrossQ) with the same ensemble size, in one run.

    python -m benchmarks.speed --steps 3000 --skill-model logs/skills/hopper-medium_cvae.pt --backends sac tqc crossq

Every configuration trains on ``Hopper-v5`` with its class's default sizes (SAC and TQC 256x256; CrossQ's critic
1024x1024; batch 256, one gradient step per env step) and one torch thread; the clock runs from ``learning_starts``
to the end, so only steps that train are timed. SPAARS runs are pinned to one phase (``--phases``), because each
phase does different work; each is divided by its own backend's class (``SPAARSTQC`` by ``TQC``, ...), and the gate
(K = 10) by SB3 SAC with K = 10. This machine's speed drifts by up to 1.5x between identical back-to-back runs
(measured 2026-12-16: SB3 SAC 31 then 49 steps/s), so ``--repeats`` runs the whole list that many times, in order,
and each ratio is the median over repeats of the configuration against its baseline *of the same repeat*.
``--without-cache`` adds each SPAARS configuration that reads the frozen skill model again with
``frozen_feature_cache=False`` (what the cache saves). Writes ``benchmarks/results/speed.json`` with the ratios, each
repeat's, and the provenance.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from typing import Any

import gymnasium as gym
import torch as th
from sb3_contrib import TQC, CrossQ
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from torch.utils.flop_counter import FlopCounterMode

import sb3_spaars  # noqa: F401
from sb3_spaars import SPAARS, SPAARSTQC, SPAARSCrossQ
from sb3_spaars.cli import positive_int
from sb3_spaars.provenance import provenance, result_path
from sb3_spaars.skills import SkillModel


class StepClock(BaseCallback):
    """Wall time between ``start_step`` and the last step."""

    def __init__(self, start_step: int) -> None:
        super().__init__()
        self.start_step, self.t0, self.t1, self.steps = start_step, None, None, 0

    def _on_step(self) -> bool:
        if self.num_timesteps == self.start_step:
            self.t0 = time.perf_counter()
        elif self.num_timesteps > self.start_step:
            self.t1, self.steps = time.perf_counter(), self.num_timesteps - self.start_step
        return True

    @property
    def steps_per_second(self) -> float:
        return self.steps / (self.t1 - self.t0)


# backend -> (its own class, SPAARS over it)
BACKENDS: dict[str, tuple[type, type[SPAARS]]] = {"sac": (SAC, SPAARS), "tqc": (TQC, SPAARSTQC), "crossq": (CrossQ, SPAARSCrossQ)}


def run_one(name: str, n_critics: int, args: argparse.Namespace, skill: SkillModel | None, phase: int | None, variant: str = "schedule",
            backend: str = "sac", cache: bool = True) -> dict[str, Any]:
    env = gym.make("Hopper-v5")
    common = dict(learning_starts=args.learning_starts, seed=args.seed, device="cpu", policy_kwargs={"n_critics": n_critics})
    base_class, spaars_class = BACKENDS[backend]
    if skill is None:
        model = base_class("MlpPolicy", env, **common)
    else:
        model = spaars_class("MlpPolicy", env, skill_model=skill, variant=variant, max_phase1_steps=10**9, alpha_steps=10**9,
                             warmup_steps=10**9, frozen_feature_cache=cache, **common)
        if phase is not None and phase > 1:
            model.start_phase(phase, "benchmark")
            if phase == 2 and variant == "schedule":
                model.set_alpha(0.5)
    row = {"name": name, "backend": backend, "n_critics": n_critics, "phase": phase, "variant": variant if skill else None,
           "frozen_feature_cache": cache if skill else None}
    if args.flops_only:  # fill the buffer, make one update, count
        model.learn(args.learning_starts + 1)
    else:
        clock = StepClock(args.learning_starts)
        model.learn(args.learning_starts + args.steps, callback=clock)
        row["steps_per_s"] = round(clock.steps_per_second, 2)
    if args.flops:
        row["mflop_per_update"] = round(flops_per_update(model, args.flops) / 1e6, 1)
    return row


def flops_per_update(model: Any, updates: int) -> float:
    """Floating-point operations of one gradient update (``torch.utils.flop_counter``'s count over the matrix products
    of the forward and backward passes, which is where an MLP update's arithmetic is), averaged over ``updates``
    updates run after the clock stopped. Counted as the ops dispatch, so it costs no profiler trace to parse."""
    with FlopCounterMode(display=False) as counter:
        model.train(gradient_steps=updates, batch_size=model.batch_size)
    return counter.get_total_flops() / updates


def one_pass(args: argparse.Namespace, skill: SkillModel) -> list[dict[str, Any]]:
    """Every configuration once, each backend's own class first."""
    rows = []
    for backend in args.backends:
        base_class, spaars_class = BACKENDS[backend]
        rows.append(run_one(base_class.__name__, 2, args, None, None, backend=backend))
        for phase in args.phases:
            rows.append(run_one(f"{spaars_class.__name__} schedule, Phase {phase}", 2, args, skill, phase, backend=backend))
            if args.without_cache and phase < 3:  # Phase 3 reads no frozen features
                rows.append(run_one(f"{spaars_class.__name__} schedule, Phase {phase}, no cache", 2, args, skill, phase,
                                    backend=backend, cache=False))
    rows.append(run_one("SAC", 10, args, None, None))
    rows.append(run_one("SPAARS gate, gating", 10, args, skill, 2, variant="gate"))
    if args.without_cache:
        rows.append(run_one("SPAARS gate, gating, no cache", 10, args, skill, 2, variant="gate", cache=False))
    return rows


def baseline(rows: list[dict[str, Any]], row: dict[str, Any]) -> dict[str, Any]:
    """The backend's own class with the same K, in the same pass."""
    return next(r for r in rows if r["variant"] is None and (r["backend"], r["n_critics"]) == (row["backend"], row["n_critics"]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=positive_int, default=3000, help="timed env steps per configuration")
    parser.add_argument("--learning-starts", type=positive_int, default=1000)
    parser.add_argument("--skill-model", required=True, help="a CVAE saved by sb3_spaars.skills.pretrain for Hopper")
    parser.add_argument("--phases", type=int, nargs="+", default=[1, 3])
    parser.add_argument("--backends", nargs="+", default=["sac"], choices=list(BACKENDS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--without-cache", action="store_true",
                        help="also time each SPAARS phase that reads them with frozen_feature_cache=False")
    parser.add_argument("--repeats", type=positive_int, default=1, help="passes over every configuration (ratios: median)")
    parser.add_argument("--flops", type=int, default=0, help="also count the FLOPs of this many updates (first pass)")
    parser.add_argument("--flops-only", action="store_true", help="count FLOPs (--flops updates) without timing anything")
    parser.add_argument("-o", "--output", default="benchmarks/results/speed.json")
    parser.add_argument("--overwrite", action="store_true", help="replace the output file if it exists")
    args = parser.parse_args()
    try:
        output = result_path(args.output, args.overwrite, "-o/--output")
    except FileExistsError as exc:
        parser.error(str(exc))
    th.set_num_threads(1)
    skill = SkillModel.load(args.skill_model)
    if args.flops_only:
        args.flops, args.repeats = max(args.flops, 1), 1
        rows = one_pass(args, skill)
        for row in rows:
            row["flop_ratio_vs_backend_same_k"] = round(row["mflop_per_update"] / baseline(rows, row)["mflop_per_update"], 3)
            print(f"{row['name']:<36} K={row['n_critics']:<3} {row['mflop_per_update']:>7.0f} MFLOP/update  x{row['flop_ratio_vs_backend_same_k']:.2f}")
        write(args, output, rows)
        return
    passes = [one_pass(args, skill) for _ in range(args.repeats)]
    rows = []
    for i, row in enumerate(passes[0]):
        speeds = [p[i]["steps_per_s"] for p in passes]
        ratios = [p[i]["steps_per_s"] / baseline(p, p[i])["steps_per_s"] for p in passes]
        row = {**row, "steps_per_s": round(statistics.median(speeds), 2), "steps_per_s_per_repeat": speeds,
               "ratio_vs_backend_same_k": round(statistics.median(ratios), 3),
               "ratio_per_repeat": [round(r, 3) for r in ratios]}  # fmt: skip
        if args.flops:
            row["flop_ratio_vs_backend_same_k"] = round(row["mflop_per_update"] / baseline(passes[0], row)["mflop_per_update"], 3)
        rows.append(row)
        spread = f"  ({min(ratios):.2f}-{max(ratios):.2f})" if len(ratios) > 1 else ""
        flops = f"  {row['mflop_per_update']:.0f} MFLOP/update (x{row['flop_ratio_vs_backend_same_k']:.2f})" if args.flops else ""
        print(f"{row['name']:<36} K={row['n_critics']:<3} {row['steps_per_s']:>7.1f} steps/s  x{row['ratio_vs_backend_same_k']:.2f}{spread}{flops}")
    write(args, output, rows)


def write(args: argparse.Namespace, output: Any, rows: list[dict[str, Any]]) -> None:
    record = provenance(command="python -m benchmarks.speed " + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if k not in ("output", "overwrite")),
                        env="Hopper-v5", torch_threads=1, timed_steps=0 if args.flops_only else args.steps, seed=args.seed, skill_model=args.skill_model, results=rows)
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
