"""pi_z's warm start from a pretrained latent policy (SPAARS-SUPE: "pi_z inherits the pretrained OPAL IQL policy").

OPAL-IQL's actor (:mod:`sb3_spaars.supe.opal_iql`) is a Gaussian over the latent box; pi_z is a squashed Gaussian in
the prior's coordinates (:class:`~sb3_spaars.spaars.policies.LatentActor`), so the weights cannot be copied across.
pi_z inherits the policy instead: its mode is regressed onto the teacher's mode at the dataset's states,

    L_distil = E_{s ~ D} || mode pi_z(s) - mode pi_teacher(s) ||^2,

which needs nothing of the teacher but its actions. Where the teacher's z lies beyond pi_z's reach (``spread`` prior
standard deviations from the prior's mean) pi_z can only come as close as its reach allows: the report says how often.
"""

from __future__ import annotations

import itertools
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.base_class import BaseAlgorithm
from torch import nn

from sb3_spaars.common.ensemble import EnsembleCritic
from sb3_spaars.skills.base import SkillModel
from sb3_spaars.spaars.policies import LatentActor


def load_latent_teacher(
    source: str | Path | BaseAlgorithm, skill_model: SkillModel, observation_space: spaces.Space
) -> BaseAlgorithm:
    """The latent policy to inherit: an SB3 model (or the path of an :class:`~sb3_spaars.IQL` saved by
    ``python -m sb3_spaars.supe.opal_iql --save``) that acts in ``skill_model``'s latent box on these observations.

    :raises FileNotFoundError: no file at the path.
    :raises ValueError: its spaces are not this skill model's latent box and the env's observations, or it was trained
        on another skill model's latents (its ``skill_model_fingerprint``, which ``opal_iql`` records).
    """
    if isinstance(source, BaseAlgorithm):
        teacher = source
    else:
        from sb3_spaars.iql.iql import IQL

        path = Path(source)
        if not path.is_file() and not path.with_suffix(".zip").is_file():
            raise FileNotFoundError(
                f"latent_init: no saved latent policy at {path}; make one with `python -m sb3_spaars.supe.opal_iql TASK "
                f"--skill-model SKILL.pt --save {path}`."
            )
        teacher = IQL.load(path, device="cpu")
    space, latent = teacher.action_space, skill_model.latent_space
    if not isinstance(space, spaces.Box) or space.shape != latent.shape or not np.allclose(space.high, latent.high):
        raise ValueError(
            f"latent_init acts in {space}, not in this skill model's latent box {latent}: it must be trained on this "
            "skill model's latents (sb3_spaars.supe.opal_iql with the same --skill-model)."
        )
    if teacher.observation_space.shape != observation_space.shape:
        raise ValueError(
            f"latent_init observes {teacher.observation_space.shape}, the env {observation_space.shape}: "
            "another task's policy?"
        )
    recorded, own = getattr(teacher, "skill_model_fingerprint", None), skill_model.fingerprint()
    if recorded is None:
        warnings.warn(
            "latent_init records no skill-model fingerprint (saved before opal_iql recorded one, or made elsewhere): "
            "whether it was trained on this skill model's latents cannot be checked.",
            stacklevel=2,
        )
    elif recorded != own:
        raise ValueError(
            f"latent_init was trained on the latents of another skill model (fingerprint {recorded[:12]}..., this one "
            f"{own[:12]}...): its z would decode to other actions here. Train OPAL-IQL on this "
            "skill model, or give SPAARS the skill model it was trained on."
        )
    return teacher


def distillation_loss(student_mode: th.Tensor, teacher_mode: th.Tensor) -> th.Tensor:
    """L_distil: the squared distance between the two modes in z-space, summed over z's dimensions, batch mean."""
    return ((student_mode - teacher_mode) ** 2).sum(-1).mean()


def warm_start_latent_actor(
    actor: LatentActor,
    teacher: BaseAlgorithm,
    observations: np.ndarray,
    steps: int,
    batch_size: int = 256,
    learning_rate: float = 1e-3,
    max_states: int = 100_000,
    seed: int | None = None,
) -> dict[str, Any]:
    """Regress ``actor``'s mode onto ``teacher``'s at (up to ``max_states`` of) ``observations`` for ``steps`` Adam
    steps; the actor's own optimizer is left untouched. Returns the report SPAARS keeps (``latent_init_report``): the
    loss before and after, on the same states, and the share of the teacher's z beyond pi_z's reach."""
    rng = np.random.default_rng(seed)
    if len(observations) > max_states:
        observations = observations[rng.choice(len(observations), max_states, replace=False)]
    targets, _ = teacher.predict(observations, deterministic=True)
    device = next(actor.parameters()).device
    obs_t = th.as_tensor(np.asarray(observations, dtype=np.float32), device=device)
    target_t = th.as_tensor(np.asarray(targets, dtype=np.float32), device=device)

    def loss_on_all() -> float:
        with th.no_grad():
            return float(distillation_loss(actor.sample(obs_t, deterministic=True)[0], target_t))

    with th.no_grad():
        mean, log_std = actor._prior(obs_t)
        beyond = float(((target_t - mean).abs() > actor.spread * log_std.exp()).any(-1).float().mean())
    before = loss_on_all()
    optimizer = th.optim.Adam(actor.parameters(), lr=learning_rate)
    generator = th.Generator(device="cpu").manual_seed(int(rng.integers(2**31)))
    for _ in range(int(steps)):
        rows = th.randint(len(obs_t), (batch_size,), generator=generator).to(device)
        mode, _ = actor.sample(obs_t[rows], deterministic=True)
        loss = distillation_loss(mode, target_t[rows])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    after = loss_on_all()
    return {
        "steps": int(steps),
        "states": len(obs_t),
        "loss_before": before,
        "loss_after": after,
        "teacher_beyond_reach": beyond,
        "teacher_fingerprint": getattr(teacher, "skill_model_fingerprint", None),
    }


def inherit_window_critic(critic: EnsembleCritic, teacher_critic: nn.Module | None) -> dict[str, Any]:
    """Copy the inherited latent policy's own critic (OPAL-IQL's Q(s, z) over the same skill windows) into the window
    critic Q_H(s, z): member k takes teacher member k mod K_teacher's weights. IQL fitted that critic in-sample for
    the policy pi_z inherits, so Q_H starts with the values that policy was extracted from instead of a fresh
    network's (at the lockout's end a fresh Q_H ranks OPAL-IQL's mode above the prior's mean at only 43-51% of states).

    :raises ValueError: the teacher's critic is not an ensemble of the same layer sizes and LayerNorm.
    """
    own = [tuple(w.shape[1:]) for w in critic.weights]
    if not isinstance(teacher_critic, EnsembleCritic):
        raise ValueError(
            f"latent_init_critic copies latent_init's critic into the window critic, but latent_init holds "
            f"{type(teacher_critic).__name__}, not an ensemble Q(s, z): give an OPAL-IQL (sb3_spaars.supe.opal_iql --save)."
        )
    theirs = [tuple(w.shape[1:]) for w in teacher_critic.weights]
    if own != theirs or teacher_critic.layer_norm != critic.layer_norm:  # the shapes include each member's output
        raise ValueError(
            f"latent_init_critic copies latent_init's critic into the window critic, but its layers {theirs} are not the "
            f"window critic's {own} (or their LayerNorm differs): give SPAARS the teacher's net_arch "
            "(policy_kwargs['net_arch']) and critic_layer_norm, or drop latent_init_critic."
        )
    members = th.arange(critic.n_critics) % teacher_critic.n_critics
    with th.no_grad():
        for mine, source in itertools.chain(
            zip(critic.weights, teacher_critic.weights, strict=True),
            zip(critic.biases, teacher_critic.biases, strict=True),
            zip(critic.norm_scales, teacher_critic.norm_scales, strict=True),
            zip(critic.norm_shifts, teacher_critic.norm_shifts, strict=True),
        ):
            mine.copy_(source.detach().to(mine.device)[members.to(source.device)])
    return {"members_from": members.tolist(), "teacher_members": int(teacher_critic.n_critics)}
