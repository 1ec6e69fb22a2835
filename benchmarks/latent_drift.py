"""How far a saved SPAARS model's pi_z has moved from the latent policy it inherited (``latent_init``) and from the
skill prior, at the dataset's states:

    python -m benchmarks.latent_drift maze2d-medium logs/keep/maze2d-medium_spaars_supe_seed1_step_000010000.zip

Reports the mean squared z-space distance of pi_z's mode from the teacher's mode (the warm start's own loss, so 0.056
just after ``latent_init`` on maze2d-medium), from the prior's mean, and the teacher's from the prior's mean; what
pi_z's SAC charges on average (``log pi_z`` for ``latent_divergence="entropy"``, so minus its entropy; the log-ratio to
the prior or to pi_z's start for the KL divergences), its temperature, and the critic's Q at pi_z's mode, at the
teacher's and at the prior's mean. Writes
``benchmarks/results/latent_drift/<task>_<label>.json`` with the provenance.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import torch as th

from benchmarks.checkpoints import open_or_report, saved_model_parser, saved_model_record, write_record
from sb3_spaars.cli import positive_int
from sb3_spaars.data import load_dataset
from sb3_spaars.spaars.warm_start import distillation_loss, load_latent_teacher

OUT_DIR = Path("benchmarks/results/latent_drift")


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
    rows = np.random.default_rng(args.seed).choice(len(data["observations"]), args.states, replace=False)
    obs = np.asarray(data["observations"])[rows]
    obs_t = th.as_tensor(obs, dtype=th.float32)
    th.manual_seed(args.seed)
    with th.no_grad():
        teacher_mode = th.as_tensor(teacher.predict(obs, deterministic=True)[0], dtype=th.float32)
        mode = policy.latent_actor.sample(obs_t, deterministic=True)[0]
        charge = policy.latent_actor.sample(obs_t)[1]
        prior_mean = policy.skill_model.prior(obs_t)[0]

        def q_at(z: th.Tensor) -> th.Tensor:  # the ensemble's mean Q of the first action z decodes to
            return policy.critic(obs_t, policy.decode(z, obs_t)).mean(-1)

        q_mode, q_teacher, q_prior = q_at(mode), q_at(teacher_mode), q_at(prior_mean)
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
        # What the critic says about the move: Q at the three latents, and how often it ranks the prior's mean above
        # the inherited mode (pi_z's SAC ascends that ranking).
        "q_at_mode": round(float(q_mode.mean()), 3),
        "q_at_teacher_mode": round(float(q_teacher.mean()), 3),
        "q_at_prior_mean": round(float(q_prior.mean()), 3),
        "share_prior_mean_above_teacher": round(float((q_prior > q_teacher).float().mean()), 4),
        "latent_init_report": model.latent_init_report,
    }
    write_record(path, record)
    print(json.dumps({k: record[k] for k in ("mode_to_teacher", "mode_to_prior_mean", "teacher_to_prior_mean",
                                              "mean_charged_log_prob", "latent_temperature", "q_at_mode",
                                              "q_at_teacher_mode", "q_at_prior_mean",
                                              "share_prior_mean_above_teacher")}))  # fmt: skip
    print(f"-> {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
