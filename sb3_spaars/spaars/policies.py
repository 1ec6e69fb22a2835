"""SPAARS's networks: the latent actor pi_z, the raw actor pi_raw, the ensemble critic, the frozen decoder and RND."""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.preprocessing import get_action_dim, get_flattened_obs_dim
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.common.utils import polyak_update
from stable_baselines3.sac.policies import Actor
from torch import nn

from sb3_spaars.choices import check_choice
from sb3_spaars.common.ensemble import EnsembleCritic
from sb3_spaars.common.networks import SQUASHED_LOG_STD_BOUNDS, mlp
from sb3_spaars.rnd import RND
from sb3_spaars.skills.base import SkillModel
from sb3_spaars.spaars.equations import (
    GATE_RULES,
    LATENT_DIVERGENCES,
    blend_action,
    exploitation_advantage,
    gate_fires,
    gaussian_log_density,
    prior_log_ratio,
    start_log_ratio,
    thompson_gate_fires,
    unanimous_gate_fires,
)
from sb3_spaars.spaars.phases import PhaseRole, phase_role


def squash_log_jacobian(scale: th.Tensor, squashed: th.Tensor) -> th.Tensor:
    """Per dimension, ``log |dz / du|`` of ``z = mu_p(s) + scale tanh(u)`` (``squashed`` = tanh(u)): what pi_z's
    density in z-space subtracts from the pre-squash Gaussian's."""
    return th.log(scale * (1.0 - squashed**2) + 1e-6)


class LatentActor(nn.Module):
    """pi_z(z | s): a squashed Gaussian in the prior's own coordinates, ``z = mu_p(s) + sigma_p(s) * c * tanh(u)``.

    pi_z can move z up to ``spread`` (c) prior standard deviations from the prior mean at each state, and no
    further: the region where the decoder was trained and decodes to the behaviour's kind of action. A fixed
    box such as [-2, 2]^k can hold z far in the prior's tails, where Dec(z, s) is extrapolation. u starts at
    N(0, 1/c^2) (a zero-initialised last layer), so at the first step pi_z(. | s) is close to p(z | s) and the
    decoded actions behave like the dataset's policy.

    :param obs_dim: observation size.
    :param skill_model: the frozen skill model whose prior it follows (held by reference, not owned).
    :param net_arch: hidden sizes of the network that outputs u's mean and log-std.
    :param spread: c, the reach in prior standard deviations.
    :param relative_to_prior: :meth:`sample` returns ``log pi_z(z | s) - log p(z | s)`` (a one-sample estimate of
        KL(pi_z || p), :func:`~sb3_spaars.spaars.equations.prior_log_ratio`) instead of ``log pi_z(z | s)``.
    :param relative_to_start: :meth:`sample` returns ``log pi_z(z | s) - log pi_z^0(z | s)``
        (:func:`~sb3_spaars.spaars.equations.start_log_ratio`), pi_z^0 a frozen copy of the network, ``start_trunk``,
        taken at construction and again by :meth:`restart` (after a warm start).
    """

    optimizer: th.optim.Optimizer
    trunk: nn.Sequential

    def __init__(
        self,
        obs_dim: int,
        skill_model: SkillModel,
        net_arch: list[int],
        spread: float = 2.0,
        relative_to_prior: bool = False,
        relative_to_start: bool = False,
    ) -> None:
        super().__init__()
        self.latent_dim, self.bound, self.spread = skill_model.latent_dim, skill_model.latent_bound, spread
        if relative_to_prior and relative_to_start:
            raise ValueError("pi_z's log-ratio is to the prior or to its start, not both.")
        self.relative_to_prior = relative_to_prior
        self.trunk = mlp(obs_dim, 2 * self.latent_dim, tuple(net_arch))
        last = self.trunk[-1]
        assert isinstance(last, nn.Linear)
        nn.init.zeros_(last.weight)
        nn.init.zeros_(last.bias)
        self.start_trunk: nn.Sequential | None = None
        if relative_to_start:
            self.start_trunk = copy.deepcopy(self.trunk).requires_grad_(False)
        self._prior = skill_model.prior  # a bound method: the skill model stays registered once, on the policy

    def restart(self) -> None:
        """pi_z^0 becomes pi_z as it now is (``relative_to_start``: after ``latent_init``'s warm start)."""
        assert self.start_trunk is not None, "built without relative_to_start"
        self.start_trunk.load_state_dict(self.trunk.state_dict())

    def trainable_parameters(self) -> list[nn.Parameter]:
        """The parameters pi_z's optimizer steps (not pi_z^0's)."""
        return list(self.trunk.parameters())

    def mean_log_std(self, trunk: nn.Sequential, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """u's mean and (clamped) log-std from ``trunk`` (pi_z's, or pi_z^0's)."""
        mean, log_std = trunk(obs).chunk(2, dim=-1)
        return mean, (log_std - math.log(self.spread)).clamp(*SQUASHED_LOG_STD_BOUNDS)

    def sample(
        self, obs: th.Tensor, deterministic: bool | th.Tensor = False, prior: tuple[th.Tensor, th.Tensor] | None = None
    ) -> tuple[th.Tensor, th.Tensor]:
        """``z`` (reparameterised) and ``log pi_z(z | s)`` in z-space, ``(B,)`` (minus ``log p(z | s)`` when
        ``relative_to_prior``). ``deterministic`` may be a ``(B,)`` bool tensor: those rows take pi_z's mode.
        ``prior``: p(z | s) at ``obs`` when the caller has it (:class:`~sb3_spaars.spaars.frozen_features.FrozenFeatures`)."""
        prior_mean, prior_log_std = prior if prior is not None else self._prior(obs)
        mean, log_std = self.mean_log_std(self.trunk, obs)
        if isinstance(deterministic, th.Tensor):
            u = th.where(deterministic.unsqueeze(-1), mean, mean + log_std.exp() * th.randn_like(mean))
        else:
            u = mean if deterministic else mean + log_std.exp() * th.randn_like(mean)
        squashed = th.tanh(u)
        scale = self.spread * prior_log_std.exp()
        z = self.latent(prior_mean, scale, squashed)
        gauss = gaussian_log_density(u, mean, log_std)
        if self.start_trunk is not None:  # the squash's Jacobian cancels in the ratio: not computed
            with th.no_grad():
                start_mean, start_log_std = self.mean_log_std(self.start_trunk, obs)
            return z, start_log_ratio(gauss, gaussian_log_density(u, start_mean, start_log_std))
        log_prob = (gauss - squash_log_jacobian(scale, squashed)).sum(-1)
        if not self.relative_to_prior:
            return z, log_prob
        whitened = self.spread * squashed  # (z - mu_p(s)) / sigma_p(s), before the box's clamp
        log_prior = (-0.5 * whitened**2 - prior_log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        return z, prior_log_ratio(log_prob, log_prior)

    def latent(self, prior_mean: th.Tensor, scale: th.Tensor, squashed: th.Tensor) -> th.Tensor:
        """``z = mu_p(s) + c sigma_p(s) tanh(u)`` (``scale`` = c sigma_p(s), ``squashed`` = tanh(u)), inside the box."""
        return (prior_mean + scale * squashed).clamp(-self.bound, self.bound)

    def log_prob_and_mode(
        self, obs: th.Tensor, z: th.Tensor, prior: tuple[th.Tensor, th.Tensor] | None = None
    ) -> tuple[th.Tensor, th.Tensor]:
        """``log pi_z(z | s)`` in z-space of given latents, ``(B,)`` (the density itself, whatever :meth:`sample`
        charges), and pi_z's mode at ``obs``, from one forward pass. A latent beyond pi_z's reach is taken just inside
        its edge (``tanh(u) = +-(1 - 1e-3)``), the nearest z pi_z can give it."""
        prior_mean, prior_log_std = prior if prior is not None else self._prior(obs)
        mean, log_std = self.mean_log_std(self.trunk, obs)
        scale = self.spread * prior_log_std.exp()
        squashed = ((z - prior_mean) / scale).clamp(-1.0 + 1e-3, 1.0 - 1e-3)
        log_prob = (gaussian_log_density(th.atanh(squashed), mean, log_std) - squash_log_jacobian(scale, squashed)).sum(-1)
        return log_prob, self.latent(prior_mean, scale, th.tanh(mean))


@dataclass
class BehaviourAction:
    """What the behaviour policy did at a batch of states (all actions in [-1, 1] scale)."""

    action: th.Tensor
    z: th.Tensor | None
    a_z: th.Tensor | None
    a_raw: th.Tensor | None
    log_prob_z: th.Tensor | None
    log_prob_raw: th.Tensor | None
    uses_raw: th.Tensor  # (B,) bool: whose entropy the soft target charges
    gate: th.Tensor | None = None  # (B,) bool, gate variant after the lockout
    advantage: th.Tensor | None = None
    sigma_raw: th.Tensor | None = None
    q_values: th.Tensor | None = None  # (K, B) Q of ``action`` under the critic the gate used, when it was computed
    alpha: th.Tensor | None = None  # (B, 1) per-row alpha of a blend whose probe rows play the candidate's


class SPAARSPolicy(BasePolicy):
    """The policy SPAARS trains: pi_z through the frozen decoder, pi_raw, a shared ensemble critic Q(s, a), RND.

    ``alpha`` and ``phase`` are buffers, so ``predict`` follows the curriculum and a saved model resumes it.

    :param observation_space: observation space.
    :param action_space: raw action space (a Box).
    :param lr_schedule: learning-rate schedule.
    :param skill_model_spec: ``{"kind": ..., "config": ..., "train_report": ...}`` of the skill model to build
        (weights come from the state dict or from :meth:`set_skill_model`).
    :param variant: ``"schedule"`` or ``"gate"``.
    :param net_arch: hidden sizes of the actors and critics (list, or dict with ``pi`` and ``qf``).
    :param n_critics: K, the ensemble size.
    :param critic_layer_norm: LayerNorm after each hidden layer of every critic member (not in the paper: RLPD's
        critic, whose normalised features bound how far Q can extrapolate off the data).
    :param n_quantiles: N quantiles per critic member (``SPAARSTQC``'s distributional critic; 1: a scalar Q, the
        paper's). The actors and the gate read each member's mean over its quantiles.
    :param critic_batch_renorm: CrossQ's critic (``SPAARSCrossQ``): batch renormalization before every linear layer
        of each member and no target network (``critic_target`` is ``critic``). The actors have none (CrossQ's do).
    :param batch_norm_momentum: the renormalization statistics' rate (CrossQ's).
    :param renorm_warmup_steps: critic updates that normalize with the batch's own statistics first (CrossQ's).
    :param gate_margin: m.
    :param gate_sigma_max: sigma_max.
    :param thompson_gate: not in the paper (``SPAARS(gate_exploration="thompson")`` sets it): in training's rollouts
        the gate picks each window by one ensemble member drawn at random (:func:`thompson_gate_fires`), not by the
        margin and veto; ``predict`` keeps the paper's gate.
    :param gate_rule: how the gate decides where it does not explore by one member (``predict``, and training's
        rollouts without ``thompson_gate``): ``"margin"`` (the paper's, :func:`gate_fires`) or ``"unanimous"`` (not in
        the paper, ``SPAARS(gate_rule="unanimous")``: :func:`unanimous_gate_fires`).
    :param latent_divergence: what pi_z's SAC charges: ``"entropy"`` (the paper's ``log pi_z(z | s)``),
        ``"prior_kl"`` (``log pi_z(z | s) - log p(z | s)``) or ``"start_kl"`` (``log pi_z(z | s) - log pi_z^0(z | s)``),
        see :class:`LatentActor`; it is the ``log_prob_z`` of every :class:`BehaviourAction`.
    :param keep_accepted_latent: not in the paper (``SPAARS(latent_kl_rollback=True)`` sets it): also hold
        ``accepted_latent_actor``, a frozen copy of pi_z's weights at the KL trust region's last passed window;
        ``predict`` plays it while pi_z alone acts (Phase 1), and :meth:`rollback_latent` restores pi_z to it.
    :param guard_gated_latent: not in the paper (``SPAARS(gate_latent="guarded")`` sets it): the accepted copy of pi_z
        and its probes' candidate stand for pi_z in the gate's phase too, not only while pi_z acts alone, so
        ``predict`` plays the accepted pi_z beside pi_raw and the probes play the candidate pi_z by its mode (pi_raw's
        mode beside it). Needs ``keep_accepted_latent`` and excludes ``keep_accepted_raw`` (one guard owns the probes).
    :param keep_accepted_raw: not in the paper (``SPAARS(handover_guard=True)`` sets it): also hold
        ``accepted_actor``, a frozen copy of pi_raw's weights, and ``accepted_alpha``, both at the hand-over guard's
        last passed window; ``predict`` plays them once pi_raw acts (Phases 2 and 3), and :meth:`rollback_raw`
        restores pi_raw to them. In the gate variant it also makes the gate's pick, where it fires, the blend at alpha.
    :param keep_trailing_raw: not in the paper (``SPAARS(raw_anchor_target="trailing")`` sets it): also hold
        ``trailing_actor``, pi_bar, a slow Polyak average of pi_raw's weights from the hand-over on (the trailing
        anchor's target, ``SPAARS.anchor_target``); it never acts.
    :param window_critic: not in the paper (``SPAARS(latent_critic="window")`` sets it): also hold ``window_critic``,
        an ensemble Q_H(s, z) over the latent decisions themselves (SUPE's high-level critic, K members like the
        shared critic's, scalar and SAC-style whatever the backend), and its Polyak ``window_critic_target``.
    :param rnd_hidden: hidden sizes of the RND networks.
    :param rnd_learning_rate: RND predictor's step size.
    :param optimizer_class: optimizer for every network.
    :param optimizer_kwargs: its extra arguments.
    :param use_sde: must stay False (SB3 passes it to every SAC policy).
    """

    alpha: th.Tensor  # buffers: saved with the policy, so predict() and a reloaded model follow the curriculum
    phase: th.Tensor
    accepted_alpha: th.Tensor  # with keep_accepted_raw

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        skill_model_spec: dict[str, Any],
        variant: str = "schedule",
        net_arch: list[int] | dict[str, list[int]] | None = None,
        n_critics: int = 2,
        critic_layer_norm: bool = False,
        n_quantiles: int = 1,
        critic_batch_renorm: bool = False,
        batch_norm_momentum: float = 0.01,
        renorm_warmup_steps: int = 100_000,
        gate_margin: float = 3.0,
        gate_sigma_max: float = 10.0,
        thompson_gate: bool = False,
        gate_rule: str = "margin",
        latent_divergence: str = "entropy",
        keep_accepted_latent: bool = False,
        guard_gated_latent: bool = False,
        keep_accepted_raw: bool = False,
        keep_trailing_raw: bool = False,
        window_critic: bool = False,
        rnd_hidden: tuple[int, ...] = (128, 128),
        rnd_learning_rate: float = 1e-4,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        use_sde: bool = False,
    ) -> None:
        if use_sde:
            raise ValueError("SPAARS does not support gSDE (use_sde=True).")
        check_choice("latent_divergence", latent_divergence, LATENT_DIVERGENCES)
        # Fused Adam: one kernel per step instead of one per parameter tensor (measurably faster on CPU).
        optimizer_kwargs = (
            {"fused": True, **(optimizer_kwargs or {})} if optimizer_class is th.optim.Adam else optimizer_kwargs
        )
        super().__init__(
            observation_space,
            action_space,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=True,
        )
        net_arch = [256, 256] if net_arch is None else net_arch
        pi_arch, qf_arch = (net_arch["pi"], net_arch["qf"]) if isinstance(net_arch, dict) else (net_arch, net_arch)
        self.net_arch, self.n_critics, self.variant = net_arch, n_critics, variant
        self.gate_margin, self.gate_sigma_max = gate_margin, gate_sigma_max
        self.thompson_gate = bool(thompson_gate)
        check_choice("gate_rule", gate_rule, GATE_RULES)
        self.gate_rule = gate_rule
        self.skill_model_spec = skill_model_spec
        self.rnd_hidden, self.rnd_learning_rate = tuple(rnd_hidden), rnd_learning_rate
        obs_dim, action_dim = get_flattened_obs_dim(observation_space), get_action_dim(action_space)

        self.skill_model = SkillModel.registry[skill_model_spec["kind"]](**skill_model_spec["config"]).freeze()
        self.skill_model.train_report = dict(skill_model_spec.get("train_report", {}))
        lr = lr_schedule(1)
        self.actor = Actor(observation_space, action_space, pi_arch, self.make_features_extractor(), obs_dim)
        self.actor.optimizer = optimizer_class(self.actor.parameters(), lr=lr, **self.optimizer_kwargs)  # type: ignore[call-arg]
        self.latent_divergence = latent_divergence

        def make_latent_actor() -> LatentActor:
            return LatentActor(
                obs_dim,
                self.skill_model,
                pi_arch,
                relative_to_prior=latent_divergence == "prior_kl",
                relative_to_start=latent_divergence == "start_kl",
            )

        self.latent_actor = make_latent_actor()
        self.latent_actor.optimizer = optimizer_class(self.latent_actor.trainable_parameters(), lr=lr, **self.optimizer_kwargs)  # type: ignore[call-arg]
        self.keep_accepted_latent = bool(keep_accepted_latent)
        if guard_gated_latent and not (self.keep_accepted_latent and variant == "gate" and not keep_accepted_raw):
            raise ValueError(
                "guard_gated_latent guards the gate's pi_z with its accepted copy: it needs variant='gate' and "
                "keep_accepted_latent=True, and not keep_accepted_raw (whose probes test pi_raw instead)."
            )
        self.guard_gated_latent = bool(guard_gated_latent)
        self.accepted_latent_actor: LatentActor | None = None
        if self.keep_accepted_latent:
            self.accepted_latent_actor = make_latent_actor()
            self.accepted_latent_actor.load_state_dict(self.latent_actor.state_dict())
            self.accepted_latent_actor.requires_grad_(False)
        self.critic_layer_norm, self.n_quantiles = bool(critic_layer_norm), int(n_quantiles)
        self.critic_batch_renorm = bool(critic_batch_renorm)
        self.batch_norm_momentum, self.renorm_warmup_steps = batch_norm_momentum, renorm_warmup_steps

        def make_critic() -> EnsembleCritic:
            return EnsembleCritic(
                obs_dim, action_dim, n_critics, qf_arch, layer_norm=self.critic_layer_norm, n_quantiles=self.n_quantiles,
                batch_renorm=self.critic_batch_renorm, batch_norm_momentum=batch_norm_momentum,
                renorm_warmup_steps=renorm_warmup_steps,
            )  # fmt: skip

        self.critic = make_critic()
        self.critic.optimizer = optimizer_class(self.critic.parameters(), lr=lr, **self.optimizer_kwargs)  # type: ignore[call-arg]
        if self.critic_batch_renorm:
            self.critic_target = self.critic  # CrossQ: no target network
        else:
            self.critic_target = make_critic()
            self.critic_target.load_state_dict(self.critic.state_dict())
            self.critic_target.requires_grad_(False)
        if window_critic and (self.critic_batch_renorm or self.n_quantiles > 1):
            raise ValueError(
                "window_critic (latent_critic='window') is a scalar SAC-style ensemble; it is not built beside TQC's or "
                "CrossQ's critic: use SPAARS (SAC) for it."
            )
        self.window_critic: EnsembleCritic | None = None
        self.window_critic_target: EnsembleCritic | None = None
        if window_critic:
            latent_dim = self.skill_model.latent_dim
            self.window_critic = EnsembleCritic(obs_dim, latent_dim, n_critics, qf_arch, layer_norm=self.critic_layer_norm)
            self.window_critic_target = copy.deepcopy(self.window_critic).requires_grad_(False)
            self.window_critic.optimizer = optimizer_class(self.window_critic.parameters(), lr=lr, **self.optimizer_kwargs)  # type: ignore[call-arg]
        self.rnd = RND(obs_dim + self.skill_model.latent_dim, self.rnd_hidden, learning_rate=rnd_learning_rate)
        self.register_buffer("alpha", th.zeros(()))
        self.register_buffer("phase", th.ones((), dtype=th.long))
        self.keep_accepted_raw = False
        self.accepted_actor: Actor | None = None
        if keep_accepted_raw:
            self.add_accepted_raw()
        self.keep_trailing_raw = False
        self.trailing_actor: Actor | None = None
        if keep_trailing_raw:
            self.add_trailing_raw()
        # The candidates the probes of the open window play: frozen snapshots, outside the state dict (a loaded model
        # restarts its open window), keyed "latent" (pi_z), "raw" (pi_raw) and "alpha".
        self._candidates: dict[str, Any] = {}
        # Temporal skills' H-step windows, one set per caller: rollouts and predict() must not share a z.
        self._held: dict[str, dict[str, Any]] = {}

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            skill_model_spec=self.skill_model_spec,
            variant=self.variant,
            net_arch=self.net_arch,
            n_critics=self.n_critics,
            critic_layer_norm=self.critic_layer_norm,
            n_quantiles=self.n_quantiles,
            critic_batch_renorm=self.critic_batch_renorm,
            batch_norm_momentum=self.batch_norm_momentum,
            renorm_warmup_steps=self.renorm_warmup_steps,
            gate_margin=self.gate_margin,
            gate_sigma_max=self.gate_sigma_max,
            thompson_gate=self.thompson_gate,
            gate_rule=self.gate_rule,
            latent_divergence=self.latent_divergence,
            keep_accepted_latent=self.keep_accepted_latent,
            guard_gated_latent=self.guard_gated_latent,
            keep_accepted_raw=self.keep_accepted_raw,
            keep_trailing_raw=self.keep_trailing_raw,
            window_critic=self.window_critic is not None,
            rnd_hidden=self.rnd_hidden,
            rnd_learning_rate=self.rnd_learning_rate,
        )
        return data

    def critics_require_grad(self, flag: bool) -> None:
        """Turn gradients for the critics' parameters (the shared critic's, and the window critic's) on or off."""
        self.critic.requires_grad_(flag)
        if self.window_critic is not None:
            self.window_critic.requires_grad_(flag)

    def follow_critics(self, tau: float) -> None:
        """Polyak step of each target critic toward its critic (the shared one's, and the window critic's)."""
        polyak_update(self.critic.parameters(), self.critic_target.parameters(), tau)
        if self.window_critic is not None and self.window_critic_target is not None:
            polyak_update(self.window_critic.parameters(), self.window_critic_target.parameters(), tau)

    def set_skill_model(self, skill_model: SkillModel) -> None:
        """Copy a trained skill model's weights (and training report) into the policy's (frozen) copy."""
        self.skill_model.load_state_dict(skill_model.state_dict())
        self.skill_model.train_report = dict(skill_model.train_report)
        self.skill_model.freeze()

    def set_training_mode(self, mode: bool) -> None:
        self.actor.set_training_mode(mode)
        self.latent_actor.train(mode)
        self.critic.set_training_mode(mode)
        if self.window_critic is not None:
            self.window_critic.set_training_mode(mode)
        self.skill_model.eval()  # frozen: its batch-norm statistics never move
        self.training = mode

    # -- actions, all in SB3's [-1, 1] scale --------------------------------------------------------------
    def to_unit_scale(self, env_action: th.Tensor) -> th.Tensor:
        low, high = self.skill_model.action_low, self.skill_model.action_high
        return 2.0 * (env_action - low) / (high - low) - 1.0

    def to_env_scale(self, unit_action: th.Tensor) -> th.Tensor:
        low, high = self.skill_model.action_low, self.skill_model.action_high
        return low + 0.5 * (unit_action + 1.0) * (high - low)

    def decode(self, z: th.Tensor, obs: th.Tensor) -> th.Tensor:
        """Dec(z, s), the frozen decoder's action for latent ``z``, in SB3's [-1, 1] scale."""
        return self.to_unit_scale(self.skill_model.decode(z, obs))

    def latent_action(
        self,
        obs: th.Tensor,
        deterministic: bool | th.Tensor = False,
        accepted: bool = False,
        prior: tuple[th.Tensor, th.Tensor] | None = None,
    ) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """``z ~ pi_z(s)``, its log-prob, and ``Dec(z, s)``; gradients flow through the frozen decoder into pi_z.

        :param accepted: sample the accepted copy of pi_z instead (``keep_accepted_latent``).
        :param prior: p(z | s) at ``obs``, when the caller has it (the frozen-feature cache); else computed.
        """
        obs = obs.float()  # MuJoCo's float64 observations reach here unconverted from the buffer
        actor = self.accepted_latent_actor if accepted else self.latent_actor
        assert actor is not None, "accepted=True needs a policy built with keep_accepted_latent"
        z, log_prob = actor.sample(obs, deterministic, prior)
        return z, log_prob, self.decode(z, obs)

    def guards_latent(self, role: PhaseRole) -> bool:
        """Whether the accepted pi_z and its probes' candidate stand for pi_z in ``role``'s phase: while pi_z acts
        alone, and in the gate's phase with ``guard_gated_latent``."""
        if self.accepted_latent_actor is None:
            return False
        return role.acts == "latent" or (role.acts == "gate" and self.guard_gated_latent)

    def guards_raw(self, role: PhaseRole) -> bool:
        """Whether the accepted pi_raw and alpha, and their candidate, stand for them in ``role``'s phase."""
        return role.acts in ("blend", "raw", "gate") and self.accepted_actor is not None

    def plays_accepted(self, caller: str, role: PhaseRole) -> bool:
        """Whether ``caller`` plays the accepted copies: ``predict`` does, where the policy keeps one for an actor
        that acts (pi_z's while it acts alone or with ``guard_gated_latent``, pi_raw's and alpha once pi_raw acts)."""
        return caller == "predict" and (self.guards_latent(role) or self.guards_raw(role))

    def add_accepted_raw(self) -> None:
        """Start holding pi_raw's accepted copy (its current weights) and ``accepted_alpha`` (the current alpha): at
        construction, or when a model saved without them is loaded with ``handover_guard=True``."""
        if self.accepted_actor is not None:
            return
        self.keep_accepted_raw = True
        self.accepted_actor = self.frozen_copy(self.actor)
        self.register_buffer("accepted_alpha", self.alpha.detach().clone())

    def accept_raw(self) -> None:
        """The window's candidate pi_raw and alpha become the accepted ones (a hand-over window passed)."""
        assert self.accepted_actor is not None, "built without keep_accepted_raw"
        self.accepted_actor.load_state_dict(self.candidate("raw").state_dict())
        self.accepted_alpha.copy_(self._candidates["alpha"])

    def rollback_raw(self) -> None:
        """pi_raw and alpha return to the accepted ones, with fresh optimizer moments (the old ones point where it failed)."""
        assert self.accepted_actor is not None, "built without keep_accepted_raw"
        self.actor.load_state_dict(self.accepted_actor.state_dict())
        self.actor.optimizer.state.clear()
        self.alpha.copy_(self.accepted_alpha)

    def add_trailing_raw(self) -> None:
        """Start holding pi_bar, the trailing average of pi_raw (from its current weights): at construction, or when a
        model saved without it is loaded with ``raw_anchor_target="trailing"``."""
        if self.trailing_actor is None:
            self.keep_trailing_raw = True
            self.trailing_actor = self.frozen_copy(self.actor)

    def restart_trailing_raw(self) -> None:
        """pi_bar becomes pi_raw as it is now (the hand-over's start: the average begins at the policy handed over)."""
        assert self.trailing_actor is not None, "built without keep_trailing_raw"
        self.trailing_actor.load_state_dict(self.actor.state_dict())

    def trail_raw(self, rate: float) -> None:
        """pi_bar <- (1 - rate) pi_bar + rate pi_raw, weight by weight."""
        assert self.trailing_actor is not None, "built without keep_trailing_raw"
        polyak_update(self.actor.parameters(), self.trailing_actor.parameters(), rate)

    def frozen_copy(self, actor: nn.Module) -> Any:
        """``actor``'s weights in a copy that never trains: no gradients, no optimizer, and the policy's one frozen skill
        model shared, not copied (pi_z holds its prior by reference)."""
        memo = {id(self.skill_model): self.skill_model, id(getattr(actor, "optimizer", None)): None}
        # SB3's action distribution caches its last forward's tensors, which may still hold a graph: not copied.
        dist = getattr(actor, "action_dist", None)
        for name in ("distribution", "gaussian_actions"):
            memo[id(getattr(dist, name, None))] = None
        frozen = copy.deepcopy(actor, memo)
        frozen.requires_grad_(False)
        return frozen

    def snapshot_candidate(self, kind: str, alpha: float | None = None) -> None:
        """The next window's probes play a frozen copy of the current pi_z (``"latent"``) or pi_raw and alpha
        (``"raw"``; ``alpha`` given: that one instead of the current): the window then tests one fixed policy, the one
        a pass accepts."""
        self._candidates[kind] = self.frozen_copy(self.latent_actor if kind == "latent" else self.actor)
        if kind == "raw":
            current = self.alpha.detach().clone()
            self._candidates["alpha"] = current if alpha is None else th.full_like(current, float(alpha))

    def candidate(self, kind: str) -> Any:
        """The open window's candidate (:meth:`snapshot_candidate`; taken now if there is none yet)."""
        if kind not in self._candidates:
            self.snapshot_candidate(kind)
        return self._candidates[kind]

    def accept_latent(self) -> None:
        """The window's candidate pi_z becomes the accepted one (a trust-region window passed)."""
        assert self.accepted_latent_actor is not None, "built without keep_accepted_latent"
        self.accepted_latent_actor.load_state_dict(self.candidate("latent").state_dict())

    def rollback_latent(self) -> None:
        """pi_z returns to the accepted weights, with fresh optimizer moments (the old ones point where it failed)."""
        assert self.accepted_latent_actor is not None, "built without keep_accepted_latent"
        self.latent_actor.load_state_dict(self.accepted_latent_actor.state_dict())
        self.latent_actor.optimizer.state.clear()

    def raw_action(
        self, obs: th.Tensor, deterministic: bool | th.Tensor = False, accepted: bool = False
    ) -> tuple[th.Tensor, th.Tensor]:
        """``a ~ pi_raw(s)`` and its log-prob (0 for its mode). ``deterministic`` may be a ``(B,)`` bool tensor: those
        rows take pi_raw's mode, from the same forward pass.

        :param accepted: the accepted copy of pi_raw acts instead (``keep_accepted_raw``).
        """
        actor = self.accepted_actor if accepted else self.actor
        assert actor is not None, "accepted=True needs a policy built with keep_accepted_raw"
        if isinstance(deterministic, th.Tensor):
            mean, log_std, kwargs = actor.get_action_dist_params(obs)
            action, log_prob = actor.action_dist.log_prob_from_params(mean, log_std, **kwargs)
            mode = actor.action_dist.mode()  # the squashed mean of the distribution just built
            return th.where(deterministic.unsqueeze(-1), mode, action), th.where(deterministic, 0.0, log_prob)
        if deterministic:
            action = actor(obs, deterministic=True)
            return action, th.zeros(action.shape[0], device=action.device)
        action, log_prob = actor.action_log_prob(obs)
        return action, log_prob

    def action_embedding(self, obs: th.Tensor, unit_actions: th.Tensor) -> th.Tensor:
        """Where an executed action sits in the latent space: the skill model's ``embed_step`` of ``(s, a)``."""
        return self.skill_model.embed_step(obs.float(), self.to_env_scale(unit_actions))

    def rnd_input(self, obs: th.Tensor, unit_actions: th.Tensor, embedding: th.Tensor | None = None) -> th.Tensor:
        """RND's input ``(s, z)``: the state and the latent embedding of the executed action (``embedding``, when the
        caller has it)."""
        obs = obs.float()
        return th.cat([obs, embedding if embedding is not None else self.action_embedding(obs, unit_actions)], dim=-1)

    @property
    def role(self) -> PhaseRole:
        """This phase's row of the phase table (:mod:`sb3_spaars.spaars.phases`)."""
        return phase_role(self.variant, int(self.phase))

    def behaviour_action(
        self,
        obs: th.Tensor,
        deterministic: bool | th.Tensor = False,
        critic: EnsembleCritic | None = None,
        with_latent: bool = True,
        role: PhaseRole | None = None,
        accepted: bool = False,
        prior: tuple[th.Tensor, th.Tensor] | None = None,
        gate: tuple[float, float] | None = None,
        thompson: bool = False,
    ) -> BehaviourAction:
        """The action the current phase executes at ``obs`` (per state; see :meth:`act` for H-step holding).

        ``with_latent=False`` skips Dec(pi_z(s), s) where the executed action does not need it (Phase 3), where only
        the rollouts' manifold distance would use it. ``role``: this phase's row when the caller has it (reading the
        phase buffer costs a sync per call). ``accepted``: the accepted copy of the actor that acts plays instead (see
        ``keep_accepted_latent``, ``keep_accepted_raw``; the blend then mixes at ``accepted_alpha``). ``prior``: p(z | s)
        at ``obs`` when the caller has it. ``gate``: the ``(margin, sigma_max)`` the gate decides with, by the margin
        rule, instead of the policy's ``gate_rule`` and settings (the soft target's ``gate_target="greedy"``:
        ``(0, inf)``). ``thompson``: the gate picks by one ensemble member drawn per state instead
        (:func:`thompson_gate_fires`; training's rollouts with ``thompson_gate``), except on the probes' rows, which
        play the policy's rule as ``predict`` does.
        """
        obs = obs.float()
        role = role if role is not None else self.role
        z = a_z = lp_z = a_raw = lp_raw = None
        # A per-row mask names the probes of the KL trust region (Phase 1; with guard_gated_latent the gate's phase too)
        # or of the hand-over guard (Phases 2-3):
        # they play the window's candidate by its mode, where the policy keeps accepted copies to test it for.
        probes = deterministic if isinstance(deterministic, th.Tensor) else None
        raw_accepted = accepted and self.guards_raw(role)
        if with_latent or role.needs_latent:
            z, lp_z, a_z = self.latent_action(obs, deterministic, accepted and self.guards_latent(role), prior)
            if probes is not None and self.guards_latent(role):
                z_c, _ = self.candidate("latent").sample(obs, True)
                a_c = self.decode(z_c, obs)
                z, a_z = th.where(probes.unsqueeze(-1), z_c, z), th.where(probes.unsqueeze(-1), a_c, a_z)
        probe_alpha = None
        if role.needs_raw:
            raw_probes = probes is not None and not self.guards_latent(role)
            assert not raw_probes or self.accepted_actor is not None, "pi_raw's probes need handover_guard's candidate"
            raw_deterministic: bool | th.Tensor = deterministic is True
            if probes is not None and not raw_probes:  # pi_z's probes in the gate's phase: pi_raw's mode beside them
                raw_deterministic = probes
            a_raw, lp_raw = self.raw_action(obs, raw_deterministic, raw_accepted)
            if raw_probes:
                assert probes is not None
                a_c = self.candidate("raw")(obs, deterministic=True)
                a_raw = th.where(probes.unsqueeze(-1), a_c, a_raw)
                probe_alpha = th.where(probes, self._candidates["alpha"], self.alpha).unsqueeze(-1)
        batch = obs.shape[0]
        if role.acts == "latent":
            assert a_z is not None
            return BehaviourAction(a_z, z, a_z, None, lp_z, None, th.zeros(batch, dtype=th.bool, device=obs.device))
        assert a_raw is not None
        if role.acts == "gate":
            assert a_z is not None
            critic = critic if critic is not None else self.critic
            q_raw, q_z = critic(obs, a_raw), critic(obs, a_z)
            advantage, sigma = exploitation_advantage(q_raw, q_z)
            margin, sigma_max = gate if gate is not None else (self.gate_margin, self.gate_sigma_max)
            rule = "margin" if gate is not None else self.gate_rule  # a given (margin, sigma_max) is the margin rule's
            if thompson and probes is None:  # no probe row: the rule's picks would all be overwritten
                fired = thompson_gate_fires(q_raw, q_z)
            else:
                if rule == "unanimous":
                    fired = unanimous_gate_fires(q_raw, q_z)
                else:
                    fired = gate_fires(advantage, sigma, margin, sigma_max)
                if thompson and probes is not None:  # the probes measure what predict plays, so they keep the rule
                    fired = th.where(probes, fired, thompson_gate_fires(q_raw, q_z))
            action = self.executed_action(a_z, a_raw, fired, role, raw_accepted, probe_alpha)
            # The guarded gate executes a blend where it fires, which neither Q was read at: the caller evaluates it.
            q_chosen = None if self.keep_accepted_raw else th.where(fired.unsqueeze(0), q_raw, q_z)
            return BehaviourAction(
                action, z, a_z, a_raw, lp_z, lp_raw, fired, fired, advantage, sigma, q_chosen, alpha=probe_alpha
            )
        uses_raw = th.ones(batch, dtype=th.bool, device=obs.device)
        action = self.executed_action(a_z, a_raw, role=role, accepted=raw_accepted, alpha=probe_alpha)
        return BehaviourAction(action, z, a_z, a_raw, lp_z, lp_raw, uses_raw, alpha=probe_alpha)

    def executed_action(
        self,
        a_z: th.Tensor | None,
        a_raw: th.Tensor | None,
        fired: th.Tensor | None = None,
        role: PhaseRole | None = None,
        accepted: bool = False,
        alpha: th.Tensor | None = None,
    ) -> th.Tensor:
        """The action the phase executes given both actors' actions: a_z, the blend, a_raw, or the gate's pick
        (``fired``: per state, pi_raw's; with ``keep_accepted_raw``, the guarded gate's, the blend). The blend mixes at
        ``alpha`` when given (per row: the probes' candidate alpha), else at ``accepted_alpha`` with ``accepted``
        (pi_raw's accepted copy plays, :meth:`guards_raw`), else at the curriculum's."""
        acts = (role if role is not None else self.role).acts
        if acts == "latent":
            assert a_z is not None
            return a_z
        assert a_raw is not None
        if acts == "raw":
            return a_raw
        assert a_z is not None
        if alpha is None:
            alpha = self.accepted_alpha if accepted else self.alpha
        if acts == "gate":
            assert fired is not None
            picked = blend_action(a_z, a_raw, alpha) if self.keep_accepted_raw else a_raw  # the guarded gate ramps it in
            return th.where(fired.unsqueeze(-1), picked, a_z)
        return blend_action(a_z, a_raw, alpha)

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """SB3's ``predict``; an episode that starts (``episode_start``) starts a fresh H-step window."""
        if episode_start is not None:
            self.end_windows(episode_start, caller="predict")
        return super().predict(observation, state, episode_start, deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        assert isinstance(observation, th.Tensor)
        return self.act(observation, deterministic, with_latent=False, caller="predict").action

    def act(
        self, obs: th.Tensor, deterministic: bool | th.Tensor = False, with_latent: bool = True, caller: str = "rollout"
    ) -> BehaviourAction:
        """:meth:`behaviour_action`, with temporal skills (horizon H > 1) holding z and the gate for H steps per env.

        ``deterministic``: for every env, or a ``(n_envs,)`` bool tensor naming the envs whose actors act by their modes.

        :param caller: whose windows to hold: ``"rollout"`` (training's envs) or ``"predict"`` (evaluation, enjoy).
            ``"predict"`` plays the accepted copies the policy keeps (:meth:`plays_accepted`).
        """
        obs = obs.float()
        horizon = self.skill_model.horizon
        role = self.role
        accepted = self.plays_accepted(caller, role)
        thompson = self.thompson_gate and caller == "rollout"
        out = self.behaviour_action(
            obs, deterministic, with_latent=with_latent, role=role, accepted=accepted, thompson=thompson
        )
        if horizon == 1 or out.a_z is None:
            return out
        n = obs.shape[0]
        assert out.z is not None
        held = self._held.get(caller)
        if held is None or held["z"].shape[0] != n:
            held = self._held[caller] = {"z": out.z, "raw": th.zeros(n, dtype=th.bool), "left": np.zeros(n, dtype=np.int64)}
        fresh = th.as_tensor(held["left"] <= 0, device=obs.device)
        held["z"] = th.where(fresh.unsqueeze(-1), out.z, held["z"].to(obs.device))
        if out.gate is not None:
            held["raw"] = th.where(fresh, out.gate, held["raw"].to(obs.device))
        held["left"] = np.where(held["left"] <= 0, horizon, held["left"]) - 1
        out.a_z = self.decode(held["z"], obs)
        fired = held["raw"] if out.gate is not None else None
        out.action = self.executed_action(out.a_z, out.a_raw, fired, role, accepted and self.guards_raw(role), out.alpha)
        if fired is not None:  # what the window executes is what the gate's tallies and logs count
            out.gate = out.uses_raw = fired
            out.q_values = None  # read at this step's own pick, not at the window's
        return out

    def end_windows(self, env_done: np.ndarray, caller: str = "rollout") -> None:
        """Episodes that ended start a fresh H-step window."""
        held, done = self._held.get(caller), np.asarray(env_done, dtype=bool).reshape(-1)
        if held is not None and held["left"].shape[0] != done.shape[0]:
            del self._held[caller]  # another number of envs: every window starts fresh
        elif held is not None:
            held["left"][done] = 0
