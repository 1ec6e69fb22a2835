"""SPAARS: SAC with a latent actor through a frozen skill decoder, a BC-then-SAC raw actor, and a curriculum between them."""

from __future__ import annotations

import inspect
import math
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, ReplayBufferSamples

from sb3_spaars.choices import check_choice
from sb3_spaars.common.ensemble import (
    EnsembleCritic,
    critic_regression_loss,
    quantile_regression_loss,
    sample_members,
    truncated_quantile_target,
)
from sb3_spaars.common.entropy import temperature_step
from sb3_spaars.common.offline_buffer import (
    OfflineDataLoadMixin,
    batch_indices,
    env_task_id,
    offline_returns,
    resolve_offline_data,
    seed_replay_buffer,
)
from sb3_spaars.data.dataset import OfflineDataset
from sb3_spaars.skills.base import SkillModel, SkillShapeError
from sb3_spaars.spaars.curriculum import (
    AlphaScheduleCallback,
    GateLockoutCallback,
    LatentKLBudgetCallback,
    LatentKLTrustRegion,
    ReturnWindows,
    RNDPlateauCallback,
    RNDPlateauDetector,
    WindowVerdict,
)
from sb3_spaars.spaars.equations import (
    ALPHA_KINDS,
    BC_TARGETS,
    GATE_RULES,
    LATENT_ACTOR_LOSSES,
    LATENT_AWR_ADVANTAGES,
    LATENT_CRITICS,
    LATENT_DIVERGENCES,
    RAW_ANCHOR_TARGETS,
    RAW_CRITIC_INPUTS,
    actor_q_value,
    alpha_schedule,
    anchor_penalty,
    anchor_weight,
    bc_loss,
    bc_std_nll,
    blend_action,
    ensemble_target,
    entropy_charge,
    inherited_temperature,
    latent_awr_loss,
    latent_charge_share,
    monte_carlo_floor,
    raw_actor_critic_input,
    sac_actor_loss,
    soft_td_target,
    trailing_rate,
    window_advantage,
    window_return,
    window_td_target,
)
from sb3_spaars.spaars.frozen_features import FrozenFeatureCache, FrozenFeatures, chunk_latents, chunk_rows
from sb3_spaars.spaars.phases import PHASE_TABLE, VARIANTS, PhaseRole
from sb3_spaars.spaars.policies import BehaviourAction, SPAARSPolicy
from sb3_spaars.spaars.warm_start import inherit_window_critic, load_latent_teacher, warm_start_latent_actor
from sb3_spaars.supe.optimistic_labels import OptimisticLabeller

CHECKED_SETTINGS = (
    "variant",
    "alpha_kind",
    "raw_anchor_coef",
    "raw_anchor_target",
    "gate_margin",
    "gate_sigma_max",
    "latent_ent_coef",
    "latent_target_entropy",
    "latent_divergence",
    "latent_actor_loss",
    "latent_awr_advantage",
    "latent_critic",
    "latent_target_kl",
    "latent_kl_ramp",
    "latent_kl_window",
    "latent_kl_tolerance",
    "latent_kl_evidence",
    "latent_kl_rollback",
    "handover_guard",
    "handover_reference",
    "handover_guard_scope",
    "handover_early_pass",
    "gate_latent",
    "gate_target",
    "gate_exploration",
    "gate_rule",
    "policy_delay",
    "bc_target",
    "offline_ratio",
    "offline_reward",
    "raw_critic_input",
)

HANDOVER_REFERENCES = ("handover", "accepted")
HANDOVER_GUARD_SCOPES = ("training", "predict")
GATE_LATENTS = ("train", "frozen", "guarded")
GATE_TARGETS = ("gate", "greedy")
GATE_EXPLORATIONS = ("gate", "thompson")
OFFLINE_REWARDS = ("dataset", "optimistic")

# The settings that name one of a few choices: each setting's default and its choices.
CHOICES: dict[str, tuple[str, tuple[str, ...]]] = {
    "variant": ("schedule", VARIANTS),
    "alpha_kind": ("linear", ALPHA_KINDS),
    "latent_divergence": ("entropy", LATENT_DIVERGENCES),
    "latent_actor_loss": ("sac", LATENT_ACTOR_LOSSES),
    "latent_awr_advantage": ("step", LATENT_AWR_ADVANTAGES),
    "latent_critic": ("shared", LATENT_CRITICS),
    "bc_target": ("buffer", BC_TARGETS),
    "raw_critic_input": ("raw", RAW_CRITIC_INPUTS),
    "raw_anchor_target": ("latent_actor", RAW_ANCHOR_TARGETS),
    "handover_reference": ("handover", HANDOVER_REFERENCES),
    "handover_guard_scope": ("training", HANDOVER_GUARD_SCOPES),
    "gate_latent": ("train", GATE_LATENTS),
    "gate_target": ("gate", GATE_TARGETS),
    "gate_exploration": ("gate", GATE_EXPLORATIONS),
    "gate_rule": ("margin", GATE_RULES),
    "offline_reward": ("dataset", OFFLINE_REWARDS),
}


LATENT_KL_RAMPS = (False, True, "linear", "returns")
INHERITED_TEMPERATURE = "auto_inherit"  # latent_ent_coef: learned, starting at latent_init's 1 / beta
FIXED_INHERITED_TEMPERATURE = "inherit"  # latent_ent_coef: held at latent_init's 1 / beta
INHERITED_TEMPERATURES = (INHERITED_TEMPERATURE, FIXED_INHERITED_TEMPERATURE)
LATENT_KL_EVIDENCE = ("training", "mode")


def refuse_change(path: Any, setting: str, saved: Any, given: Any, part: str) -> None:
    """``load(setting=given)`` may only repeat a setting that built a part of the saved policy (``part``)."""
    if given is not None and type(saved)(given) != saved:
        raise ValueError(
            f"{path} was trained with {setting}={saved!r}; loading cannot change it to {given!r} ({part} is part of "
            "the saved policy, or absent). Train a new model for the other setting."
        )


def kl_ramp_kind(value: Any) -> str | bool:
    """``latent_kl_ramp`` as the model holds it: ``False``, ``"linear"`` (which ``True`` also names) or ``"returns"``."""
    return "linear" if value is True else value


def _number(value: Any) -> float | None:
    try:
        return float(value)
    except (TypeError, ValueError):
        return None


def _check_latent_kl(settings: dict[str, Any]) -> None:
    """``check_settings``'s part for pi_z's KL budget: ``latent_target_kl``, ``latent_kl_ramp``, ``latent_kl_window``."""
    target_kl = settings.get("latent_target_kl", "posterior")
    if target_kl != "posterior" and not ((value := _number(target_kl)) is not None and value > 0):
        raise ValueError(f"latent_target_kl {target_kl!r}: give 'posterior' or a positive number of nats.")
    ramp = settings.get("latent_kl_ramp", False)
    if not any(ramp is choice or (isinstance(choice, str) and ramp == choice) for choice in LATENT_KL_RAMPS):
        raise ValueError(f"Unknown latent_kl_ramp {ramp!r}; choose one of {LATENT_KL_RAMPS}.")
    if ramp and settings.get("latent_divergence", "prior_kl") != "prior_kl":
        raise ValueError("latent_kl_ramp ramps the KL target of latent_divergence='prior_kl': set that too, or drop it.")
    if "latent_kl_window" in settings and int(settings["latent_kl_window"]) < 1:
        raise ValueError(f"latent_kl_window must be at least 1 episode, got {settings['latent_kl_window']}.")
    evidence = settings.get("latent_kl_evidence", "training")
    check_choice("latent_kl_evidence", evidence, LATENT_KL_EVIDENCE)
    if evidence == "mode" and "latent_kl_ramp" in settings and ramp != "returns":
        raise ValueError("latent_kl_evidence='mode' is evidence for latent_kl_ramp='returns's trust region: set that too.")
    if settings.get("latent_kl_rollback") and "latent_kl_evidence" in settings and evidence != "mode":
        raise ValueError(
            "latent_kl_rollback keeps the pi_z whose mode passed the trust region's test: set latent_kl_evidence='mode' too."
        )
    if float(settings.get("latent_kl_tolerance", 0.0)) < 0:
        raise ValueError(f"latent_kl_tolerance is a number of standard errors >= 0, got {settings['latent_kl_tolerance']}.")


def _check_latent_loss(settings: dict[str, Any]) -> None:
    """``check_settings``'s part for what pi_z's loss reads: ``latent_awr_advantage`` and ``latent_critic``."""
    if settings.get("latent_awr_advantage", "step") != "step" and settings.get("latent_actor_loss", "awr") != "awr":
        raise ValueError("latent_awr_advantage weighs the regression of latent_actor_loss='awr': set that too, or drop it.")
    if settings.get("latent_critic", "shared") == "window" and settings.get("latent_awr_advantage", "step") == "window":
        raise ValueError(
            "latent_critic='window' already rates each H-step chunk (Q_H(s, z)); latent_awr_advantage='window' is the "
            "shared critic's chunk advantage: drop one of them."
        )


def _check_gate_settings(settings: dict[str, Any]) -> None:
    """``check_settings``'s part for the gate variant's own settings (``gate_latent``, ``gate_target``,
    ``gate_exploration``, ``gate_rule``): refused on the schedule variant, and ``gate_latent="guarded"`` with its
    trust region."""
    for name, sets in (("gate_target", "what the gate variant's soft target bootstraps from"),
                       ("gate_exploration", "how the gate variant picks its actor in training"),
                       ("gate_rule", "how the gate variant decides")):  # fmt: skip
        if settings.get(name, CHOICES[name][0]) != CHOICES[name][0] and settings.get("variant", "gate") != "gate":
            raise ValueError(f"{name} sets {sets}: set variant='gate'.")
    if settings.get("gate_latent", "train") != "train" and settings.get("variant", "gate") != "gate":
        raise ValueError(
            "gate_latent acts on the gate variant's Phase 2; the schedule variant's pi_z is frozen after Phase 1 "
            "already (drop gate_latent, or set variant='gate')."
        )
    # load() checks its keywords alone before it reads the saved model: only a rollback given as off is refused there.
    rollback_off = "latent_kl_rollback" in settings and not settings["latent_kl_rollback"]
    if settings.get("gate_latent") == "guarded" and (rollback_off or settings.get("handover_guard")):
        raise ValueError(
            "gate_latent='guarded' keeps latent_kl_rollback's trust region testing pi_z after the lockout: set "
            "latent_kl_rollback=True (with latent_kl_ramp='returns', latent_kl_evidence='mode'), and not handover_guard, "
            "whose windows test pi_raw with the same probes."
        )


def _check_handover_settings(settings: dict[str, Any]) -> None:
    """``check_settings``'s part for the hand-over guard's own settings (``handover_reference``,
    ``handover_guard_scope``, ``handover_early_pass``): refused without the guard, and the scope ``"predict"`` on the
    schedule variant."""
    for name in ("handover_reference", "handover_guard_scope"):
        if settings.get(name, CHOICES[name][0]) != CHOICES[name][0] and not settings.get("handover_guard", True):
            raise ValueError(f"{name} sets what the hand-over guard tests or moves: set handover_guard=True.")
    if settings.get("handover_early_pass") and not settings.get("handover_guard", True):
        raise ValueError("handover_early_pass decides the hand-over guard's windows: set handover_guard=True.")
    if settings.get("handover_guard_scope", "training") == "predict" and settings.get("variant", "gate") != "gate":
        raise ValueError(
            "handover_guard_scope='predict' leaves the training actors to the gate; the schedule variant's alpha is the "
            "hand-over itself: use handover_guard_scope='training' (or variant='gate')."
        )


def latent_temperature_start(coef: str | float) -> float | None:
    """The number in ``latent_ent_coef`` (``0.2`` or ``"auto_0.2"``), ``None`` where it holds none (``"auto"``,
    ``"auto_inherit"``, a typo)."""
    return _number(coef[len("auto_") :]) if isinstance(coef, str) and coef.startswith("auto_") else _number(coef)


def check_settings(**settings: Any) -> None:
    """Fail on a bad value among the SPAARS settings given (construction and ``load`` both check before any work).

    Checks the choices of :data:`CHOICES`, ``raw_anchor_coef`` (>= 0), ``gate_margin`` /
    ``gate_sigma_max`` (>= 0), ``latent_ent_coef`` (``"auto"``, ``"auto_<init>"`` or a positive number),
    ``latent_target_entropy`` (``"prior"``, ``"auto"`` or a number), ``latent_target_kl`` (``"posterior"`` or a
    positive number) and ``offline_ratio`` (``None`` or in [0, 1)).
    """
    for name, (default, choices) in CHOICES.items():
        check_choice(name, settings.get(name, default), choices)
    anchor = float(settings.get("raw_anchor_coef", 0.0))
    if anchor < 0:
        raise ValueError(f"raw_anchor_coef must be >= 0 (0 turns the anchor off), got {anchor}.")
    target = settings.get("raw_anchor_target", "latent_actor")
    if target != "latent_actor" and "raw_anchor_coef" in settings and anchor <= 0:
        raise ValueError(f"raw_anchor_target='{target}' weighs its pull by raw_anchor_coef: set raw_anchor_coef > 0 (0.4).")
    if target == "accepted" and "handover_guard" in settings and not settings["handover_guard"]:
        raise ValueError(
            "raw_anchor_target='accepted' pulls pi_raw toward the hand-over guard's accepted copy: set handover_guard=True "
            "(or use raw_anchor_target='trailing')."
        )
    _check_gate_settings(settings)
    _check_latent_loss(settings)
    _check_handover_settings(settings)
    for name in ("gate_margin", "gate_sigma_max"):
        if name in settings and float(settings[name]) < 0:
            raise ValueError(f"{name} ({float(settings[name])}) must be >= 0.")
    coef = settings.get("latent_ent_coef", "auto")
    init = latent_temperature_start(coef)
    if coef not in ("auto", *INHERITED_TEMPERATURES) and not (init is not None and init > 0):
        raise ValueError(
            f"latent_ent_coef {coef!r}: give 'auto', 'auto_<initial value>' (e.g. 'auto_0.1'), "
            f"'{INHERITED_TEMPERATURE}', '{FIXED_INHERITED_TEMPERATURE}' or a positive number."
        )
    if coef in INHERITED_TEMPERATURES and settings.get("latent_divergence", "entropy") != "prior_kl":
        raise ValueError(
            f"latent_ent_coef='{coef}' is the temperature of the KL to the skill prior that an "
            "inherited AWR policy optimises: set latent_divergence='prior_kl' too."
        )
    target = settings.get("latent_target_entropy", "prior")
    if target not in ("prior", "auto") and _number(target) is None:
        raise ValueError(f"latent_target_entropy {target!r}: give 'prior', 'auto' or a number.")
    _check_latent_kl(settings)
    if "policy_delay" in settings and int(settings["policy_delay"]) < 1:
        raise ValueError(f"policy_delay must be at least 1, got {settings['policy_delay']}.")
    ratio = settings.get("offline_ratio")
    if ratio is not None and not 0.0 <= float(ratio) < 1.0:
        raise ValueError(f"offline_ratio must be None (uniform over the buffer) or in [0, 1), got {ratio}.")
    if settings.get("offline_reward", "dataset") == "optimistic" and not ratio:
        raise ValueError(
            "offline_reward='optimistic' fits its reward model and RND on each batch's online rows: set offline_ratio "
            "(SUPE's 0.5), so that every batch has both."
        )


class SPAARS(OfflineDataLoadMixin, SAC):
    """SPAARS (Algorithm 1): offline-to-online RL that explores inside a latent action space, then hands over to raw actions.

    - **Phase 0**: the skill model (a path, an object, or ``None`` to pretrain a CVAE on the task's dataset)
      is frozen inside the policy, so pi_z's gradient flows through Dec(z, s) into the shared critic.
    - **Phase 1** (alpha = 0): act with ``a = Dec(pi_z(s), s)``; pi_z is trained by SAC in z-space against
      the shared critic Q(s, a), with its own entropy coefficient (its target: the prior's entropy, see
      ``latent_target_entropy``); pi_raw by behaviour cloning on the same buffer (the paper's squared error on its
      mean, plus a likelihood fit of its std so that it explores like pi_z when it takes over; it also inherits pi_z's
      temperature); the reward gets ``rnd_coef`` times the RND bonus over ``(s, z)`` (:class:`~sb3_spaars.rnd.RND`).
      pi_z starts at the prior p(z|s), so the first episodes behave like the data. Which actor acts and trains by
      which loss in each phase is the phase table, :mod:`sb3_spaars.spaars.phases`.
    - **Phase 1 -> 2** when the RND plateau (Definition 1) holds and the BC loss is below ``epsilon_bc``, or
      after ``max_phase1_steps``.
    - **Phase 2** (schedule variant): alpha ramps 0 -> 1 over ``alpha_steps``; the executed action is the blend;
      pi_raw is trained by SAC on the shared critic. **Phase 3**: alpha = 1.
    - **Gate variant**: Phase 1 lasts ``warmup_steps`` (the lockout); afterwards, at each decision point, pi_raw
      acts iff the ensemble-mean exploitation advantage exceeds ``gate_margin`` and the ensemble std of
      Q(s, a_raw) is below ``gate_sigma_max``; both actors keep training by SAC; there is no Phase 3.

    The critic is trained on the executed (buffer) actions; its soft target bootstraps from the action the
    current behaviour policy would take at s', charging the entropy of the policy that chose it (pi_raw's in a
    Phase-2 blend, whose own density is intractable). The ensemble size is ``policy_kwargs=dict(n_critics=K)``.

    :param policy: ``"MlpPolicy"`` or :class:`SPAARSPolicy`.
    :param env: the raw env (Box actions).
    :param skill_model: a :class:`~sb3_spaars.skills.SkillModel`, the path of a saved one, or ``None``.
    :param variant: ``"schedule"`` or ``"gate"``.
    :param task_id: the task whose dataset pretrains a CVAE when ``skill_model`` is None (default: the env's id).
    :param skill_kwargs: keyword arguments for :func:`sb3_spaars.skills.pretrain.pretrain` (``kind="opal"`` for
        temporal skills; default ``"cvae"``).
    :param rnd_coef: weight of the RND bonus in Phase 1 (0 disables it).
    :param plateau_tau: Definition 1's tau.
    :param plateau_window: Definition 1's W, in episodes.
    :param plateau_ema: EMA coefficient of the episodic intrinsic reward.
    :param epsilon_bc: BC-loss threshold for leaving Phase 1 (squared error summed over action dims, [-1, 1] scale).
    :param bc_target: what Phase 1's BC regresses pi_raw's mean onto: ``"buffer"`` (the paper's: the buffer's
        actions, mostly the dataset's, whose noise around their mean puts a floor under the loss that can sit above
        ``epsilon_bc``) or ``"latent_actor"`` (not in the paper: Dec(pi_z(s), s) at pi_z's mode at the buffer's states,
        the action Proposition 3 assumes pi_raw is close to when Phase 2 starts; the loss can then reach 0).
    :param bc_fit_std: Phase 1 also fits pi_raw's std to the buffer actions by likelihood
        (:func:`~sb3_spaars.spaars.equations.bc_std_nll`; not in the paper, whose BC fits the mean alone: ``False``).
    :param max_phase1_steps: Phase 1 never lasts longer than this many env steps.
    :param alpha_steps: Phase 2's ramp length in env steps.
    :param alpha_kind: ``"linear"`` or ``"cosine"``.
    :param raw_anchor_coef: not in the paper (0 = the paper): during Phase 2, pi_raw's SAC loss also pays
        ``raw_anchor_coef * (1 - alpha) * mean|Q| * ||pi_raw(s) - Dec(pi_z(s), s)||^2``
        (:func:`~sb3_spaars.spaars.equations.anchor_penalty`), which keeps the blend near the decoder's manifold
        while alpha ramps and fades with it. TD3+BC's weighting corresponds to 0.4. In the gate variant the weight
        stays ``raw_anchor_coef`` through its Phase 2 (:func:`~sb3_spaars.spaars.equations.anchor_weight`): pi_raw acts
        only where the gate fires, so the critic keeps seeing Dec(pi_z(s), s) and almost never pi_raw's own actions,
        which an unanchored pi_raw ascends into the critic's errors (RESULTS.md, issue 17: 10k steps after the
        lockout, pi_raw alone falls every ~8 steps where the critic values its actions at ~130).
    :param raw_anchor_target: not in the paper unless the anchor is off. What the anchor pulls pi_raw toward:
        ``"latent_actor"`` (Dec(pi_z(s), s), its weight fading with ``1 - alpha`` to 0 at Phase 3) or ``"trailing"``
        (the executed blend with pi_raw replaced by pi_bar, ``(1 - alpha) Dec(pi_z(s), s) + alpha pi_bar(s)``, at the
        full weight ``raw_anchor_coef`` in Phases 2 and 3, where pi_bar, a Polyak average of pi_raw
        that starts at the pi_raw handed over, follows it with a time constant of ``alpha_steps`` env steps). With
        ``"latent_actor"`` nothing holds pi_raw once alpha is 1; with ``"trailing"`` it keeps moving, at the
        average's pace. ``"accepted"`` (needs ``handover_guard``) is ``"trailing"`` with pi_bar replaced by the guard's
        accepted pi_raw, which moves only when a window's probes pass: pi_raw is held near the last pi_raw measured no
        worse than what Phase 1 handed over, with no time constant of its own.
    :param raw_critic_input: where pi_raw's Phase-2 SAC loss evaluates the critic: ``"raw"`` (the paper's: at
        pi_raw's action) or ``"blend"`` (not in the paper: at the executed blend with Dec(pi_z(s), s) held fixed,
        :func:`~sb3_spaars.spaars.equations.raw_actor_critic_input`).
    :param gate_margin: m >= 0.
    :param gate_sigma_max: sigma_max >= 0.
    :param warmup_steps: T_warm, the gate variant's lockout.
    :param latent_ent_coef: pi_z's entropy coefficient (``"auto"`` to learn it, from SB3's 1.0; ``"auto_<init>"``
        from ``init``). ``"auto_inherit"`` (not in the paper; with ``latent_init`` an IQL and ``"prior_kl"``) learns it
        from the inherited policy's AWR temperature 1 / beta, at which that policy is already the optimum of pi_z's
        loss (:func:`~sb3_spaars.spaars.equations.inherited_temperature`); ``"inherit"`` holds it there (with
        ``latent_actor_loss="awr"`` the inherited policy is then the fixed point of pi_z's update; a learned temperature
        steered toward a KL budget is SAC's control loop, which AWR's regression does not close: on maze2d-medium it
        ran from 1 to 12 by 20k and AWR's weights flattened to behaviour cloning of the buffer, RESULTS.md).
    :param latent_target_entropy: pi_z's target entropy: ``"prior"`` (the entropy pi_z starts with, i.e. the
        prior's, measured on the first batch), ``"auto"`` (SAC's ``-k``) or a number. With ``-k`` the temperature
        drives z over the whole latent box, far outside where the decoder was trained. Unused with ``"prior_kl"``.
    :param latent_divergence: not in the paper when ``"prior_kl"`` (``"entropy"`` = the paper's SAC in z-space):
        pi_z's SAC charges ``log pi_z(z | s) - log p(z | s)`` instead of ``log pi_z(z | s)`` in its actor loss, its
        temperature's step and the soft target (SPiRL/SUPE's KL to the skill prior, with its temperature learned
        toward ``latent_target_kl``; :func:`~sb3_spaars.spaars.equations.prior_log_ratio`). pi_z then pays for
        leaving the data's latent distribution, and the target no longer rewards states where the prior is wide.
        ``"start_kl"`` (not in the paper either): the same with ``log pi_z(z | s) - log pi_z^0(z | s)``, pi_z^0 the pi_z
        it started with, the inherited one after ``latent_init`` (:func:`~sb3_spaars.spaars.equations.start_log_ratio`):
        at a high temperature pi_z is held at its start instead of pulled to the prior's centre (or, with
        ``"entropy"``, to the widest squashed Gaussian, the same centre); the temperature steers toward
        ``latent_target_kl``.
    :param latent_actor_loss: how pi_z learns from the shared critic: ``"sac"`` (the paper's, ascending Q at its own
        samples through the decoder) or ``"awr"`` (not in the paper: advantage-weighted regression onto the latents of
        the buffer's actions, ``q(z | s, a)``'s mean, weighted by ``exp(A / temperature)`` at pi_z's own temperature,
        AWAC's and IQL's extraction; :func:`~sb3_spaars.spaars.equations.latent_awr_loss`). Both aim at the same
        policy; ``"awr"`` reads Q only at actions the critic was fitted on. Temperature, its target and the soft target
        are as with ``"sac"``. With temporal skills a row's latent is the posterior mean of the H-step chunk it starts
        in the buffer (:func:`~sb3_spaars.spaars.frozen_features.chunk_latents`), weighted by its first step's advantage
        (``latent_awr_advantage``).
    :param latent_awr_advantage: what weighs AWR's rows: ``"step"``, the first step's ``Q(s, a) - V(s)``, or
        ``"window"`` (not in the paper), the advantage of the chunk whose latent the row regresses onto, its summed
        rewards plus the discounted V after it (:func:`~sb3_spaars.spaars.equations.window_advantage`), as OPAL-IQL
        weighed the windows its latent policy was extracted from. ``V(s)`` is the ensemble's mean at Dec(mode pi_z(s), s).
        Reads the buffer's next rows: needs the frozen-feature cache's buffer (SB3's ``ReplayBuffer``, one env).
    :param latent_critic: what pi_z's loss reads: ``"shared"`` (the paper's: the shared critic Q(s, a) at Dec(z, s),
        the critic the gate compares both actors with) or ``"window"`` (not in the paper): a second ensemble
        Q_H(s, z) over the latent decisions themselves, SUPE's high-level critic beside the shared one, fitted on the
        H-step chunks each batch row starts under the posterior latent of the chunk's own actions (offline and online
        rows alike, as SUPE relabels its offline windows), the chunk's rewards as the shared critic sees them
        (:meth:`critic_rewards`) and one charge per decision (:func:`~sb3_spaars.spaars.equations.window_td_target`).
        pi_z's SAC then ascends ``Q_H(s, z)`` at its own samples (no decoder in its gradient), and AWR weighs a chunk's
        latent by ``Q_H(s, z_chunk) - Q_H(s, mode pi_z(s))``. The gate, pi_raw and the shared critic are unchanged
        (``critic_mc_floor`` floors the shared critic's targets only).
        Reads the buffer's next rows: needs the frozen-feature cache's buffer (SB3's ``ReplayBuffer``, one env).
    :param latent_target_kl: the KL the temperature steers toward with ``"prior_kl"`` or ``"start_kl"``: ``"posterior"``
        (the skill model's own mean KL(q(z | s, a) || p(z | s)) on its held-out data, from its training report: pi_z
        may be as specific as the posterior of one dataset action) or a number of nats.
    :param latent_kl_ramp: not in the paper unless ``False`` (``latent_target_kl`` throughout). With
        ``"prior_kl"``, how the target grows toward ``latent_target_kl``. ``"linear"`` (or ``True``): linearly in the
        model's env steps (``num_timesteps``) from 0 to ``latent_target_kl`` at ``max_phase1_steps``
        (:func:`~sb3_spaars.spaars.equations.latent_kl_budget`); a Phase 1 that ends early by its exit test leaves
        pi_z at part of the budget, a ``learn(reset_num_timesteps=True)`` restarts the ramp, and pi_z, a squashed
        Gaussian whose KL never reaches 0, sees its temperature rise while the budget is below that floor.
        ``"returns"``: a trust region on Phase 1's own training returns (:class:`~sb3_spaars.spaars.curriculum.
        LatentKLTrustRegion`): the target starts at the KL pi_z starts with, and after each ``latent_kl_window``
        episodes grows 1.5x if their mean return is at least the first window's, else shrinks 1.5x. The gate
        variant's pi_z drives alone only during the warm-up lockout (its Phase 1): the region decides there, and its
        budget then holds for pi_z's SAC steps under the gate. A later ``learn()`` keeps the region's
        reference and budget, also with ``reset_num_timesteps=True``: they are evidence about pi_z, not a clock.
    :param latent_kl_window: episodes per trust-region decision with ``latent_kl_ramp="returns"``.
    :param latent_kl_tolerance: with ``"returns"``, how many standard errors (of the difference between the window's
        mean return and the reference's) below the reference a window may fall and still grow the budget; 0 grows
        only on a mean at least the reference's.
    :param latent_kl_evidence: with ``"returns"``, whose returns the trust region reads: ``"training"`` (every
        Phase-1 episode, pi_z sampled) or ``"mode"`` (not in the paper: each env alternates sampled episodes with
        episodes pi_z plays by its mode, the policy evaluation scores, and only those are the evidence; every episode
        is stored and trained on as usual).
    :param latent_kl_rollback: not in the paper (``False``): with ``latent_kl_evidence="mode"``, safe policy
        improvement on top of the trust region. pi_z takes no step until the reference window is over (or Phase 1
        is: a gate lockout shorter than one window hands the gate the starting pi_z), so the reference is the
        starting pi_z's own return (the critic and pi_raw's BC train meanwhile, as in WSRL's
        warm-up). Each window tests one fixed *candidate*: its probes play a frozen snapshot of pi_z taken when the
        window opened, while the sampled episodes train pi_z on. A window that passes the region's test makes its
        candidate the *accepted* pi_z; one that fails restores the training pi_z to the accepted one (and clears its
        optimizer's moments); the next candidate is the training pi_z as it then is. ``predict`` (evaluation,
        ``enjoy.py``) plays the accepted pi_z while pi_z alone acts, and Phase 2 starts from it: the deployed policy
        is always one the probes measured no worse than the starting pi_z. (Up to commit ca79d6f the probes
        played the training pi_z and a pass accepted its weights at the window's end, which the probes had not seen:
        on hopper seed 0 that accepted a collapsed pi_z at ~61k.) A loaded model restarts its open window (the
        candidate is not saved).
    :param handover_guard: not in the paper (``False``): the same safe policy improvement over the hand-over
        (schedule variant). From Phase 2's start each env alternates sampled episodes with probes, windows of
        ``latent_kl_window`` probes tested with ``latent_kl_tolerance`` as the KL trust region's are. The first window
        measures the reference, the policy Phase 1 handed over (alpha = 0; pi_raw holds still meanwhile). After it the
        training actors' alpha advances at the schedule's rate, and each window's probes play its candidate, the blend
        by both modes with a frozen snapshot of pi_raw and alpha taken when the window opened. A pass accepts the
        candidate; a failure restores the training pi_raw and alpha (and its ramp) to the accepted ones and clears
        pi_raw's optimizer moments. alpha is accepted only as far as the probes show the blend no worse than what
        Phase 1 handed over; Phase 3 starts when a candidate at alpha = 1 passes, and its windows keep accepting or
        restoring pi_raw. ``predict`` plays the accepted pi_raw at the accepted alpha from Phase 2 on. In the gate
        variant the guard ramps the gate's pick instead: where the gate fires, the executed action is the blend
        ``(1 - alpha) Dec(pi_z(s), s) + alpha pi_raw(s)`` at the guarded alpha (alpha = 1 is the paper's gate), the
        reference window plays pi_z alone after the lockout, and with no Phase 3 the windows keep testing.
    :param handover_reference: not in the paper (the guard is not): what ``handover_guard``'s windows are tested
        against. ``"handover"``: the first window's return, what Phase 1 handed over, throughout; a candidate in Phase
        3 may then fall back to that level however far the accepted ones rose above it. ``"accepted"``: each passed
        window becomes the reference, so a candidate must be no worse than the last accepted candidate's own return.
    :param handover_guard_scope: not in the paper (the guard is not): what ``handover_guard``'s verdicts move.
        ``"training"``: the training actors, as above (the guarded alpha ramp, pi_raw held through the reference
        window and rolled back on a failure), and ``predict`` plays the accepted copies. ``"predict"`` (gate variant
        only): ``predict`` alone. Training's gate picks pi_raw's own action where it fires (alpha = 1, its
        ``gate_exploration``), pi_raw trains from the lockout's end and is never held or rolled back; the probes play
        the gate by its ``gate_rule`` and both actors' modes, with a frozen snapshot of pi_raw (the reference window:
        pi_z alone), and a pass hands ``predict`` that snapshot (a failure keeps the last accepted one, pi_z alone
        until a first pass). The deployed policy then changes only on measured returns, while exploration and
        pi_raw's learning go on unguarded (with ``gate_exploration="thompson"`` the unanimous gate loses the goal
        at 20k on every maze2d-medium seed as the critic's vote alone hands pi_raw windows, RESULTS.md).
    :param handover_early_pass: not in the paper (the guard is not; ``False``): a guard window after the reference
        passes before it is full once its probes' mean clears the reference by two standard errors of the
        difference, from its third probe on (:class:`~sb3_spaars.spaars.curriculum.ReturnWindows`' ``early_pass``);
        otherwise it is decided at its end by ``latent_kl_tolerance`` as before. The full window's test asks for no
        evidence that the candidate is worse, this one for evidence that it is better, so a candidate far above the
        reference is accepted a few probes after it was taken, not a whole window later (with
        ``handover_guard_scope="predict"`` each accepted snapshot of pi_raw was up to a window old, RESULTS.md).
    :param gate_latent: the gate variant's pi_z after the lockout. ``"train"`` (the paper's): it keeps its SAC step
        through the decoder beside pi_raw's. ``"frozen"`` (not in the paper; PEX's frozen offline policy): it stays
        the pi_z the lockout handed over (the accepted one with ``latent_kl_rollback``), as the schedule variant's
        does after Phase 1, and the gate chooses between that fixed policy and pi_raw. Under a KL budget the lockout
        left undecided, a training pi_z only pushes at the budget while its temperature climbs, and the soft target
        charges that temperature on every state where pi_z is picked (RESULTS.md, hopper: 1.4 -> 387 over 10k-50k,
        Q below zero by 50k). ``"guarded"`` (not in the paper; needs ``latent_kl_rollback``): it trains, and the KL
        trust region goes on deciding windows of probes after the lockout (the gated policy by its mode, pi_z's
        candidate in it), accepting or rolling back pi_z as in Phase 1; ``predict`` plays the accepted pi_z. On
        maze2d-medium a pi_z trained after the lockout leaves the inherited policy within 10k steps (RESULTS.md).
    :param gate_target: the action a' the gate variant's soft target bootstraps from at s'. ``"gate"`` (the paper's):
        the gate's own pick, margin and sigma veto included, so the shared critic values the gated policy as it plays.
        ``"greedy"`` (not in the paper): the better, by the target ensemble's mean Q, of pi_z's action and the action
        the gate plays where it fires (pi_raw's; the guarded gate's blend), with no margin and no veto: the critic
        values the policy the gate would become (policy iteration's greedy step over the pair), and the margin and
        veto stay where they guard, in acting. Under the gate's own target a change that pays only when repeated
        (stopping on maze2d's goal) is worth one step's reward against the rest of the gated policy, below the margin
        (m = 3 on 0/1 rewards): ``benchmarks.goal_values`` reads it in RESULTS.md.
    :param gate_exploration: how the gate variant picks the actor of each window in training's rollouts. ``"gate"``
        (the paper's): as it acts in ``predict``, by the margin and the veto. ``"thompson"`` (not in the paper):
        by one ensemble member drawn per window, pi_raw where that member rates its action above pi_z's
        (:func:`~sb3_spaars.spaars.equations.thompson_gate_fires`), so pi_raw acts in training about as often as the
        ensemble believes it is better, and the critic sees pi_raw's own actions; ``predict`` keeps the margin and
        veto. Under the paper's gate pi_raw acts on 1-2% of maze2d's windows and the critic cannot tell its actions
        apart at the goal (``benchmarks.goal_values``, RESULTS.md).
    :param gate_rule: how the gate variant decides where it does not explore by one member (``predict``; training's
        rollouts too with ``gate_exploration="gate"``). ``"margin"`` (the paper's): ``A_exploit > m`` and
        ``sigma_raw < sigma_max``. ``"unanimous"`` (not in the paper): pi_raw where every ensemble member rates its
        action above pi_z's (:func:`~sb3_spaars.spaars.equations.unanimous_gate_fires`), with no margin in reward
        units to set. On maze2d's 0/1 rewards the paper's m = 3 is above every advantage the critic sees even where
        pi_raw alone outscores pi_z (``benchmarks.gate_stats``, RESULTS.md).
    :param top_quantiles_to_drop_per_net: with a quantile critic (``policy_kwargs["n_quantiles"] > 1``, as
        :class:`~sb3_spaars.spaars.tqc.SPAARSTQC` builds it), how many of each member's top quantiles TQC's
        target drops; unused with the scalar critic.
    :param policy_delay: the SAC steps of both actors and their temperatures come once every ``policy_delay`` critic
        updates (TD3's and CrossQ's delayed policy updates; 1, every update, is the paper's SAC). Phase 1's BC of
        pi_raw reads no critic and runs at every update.
    :param offline_data: an :class:`~sb3_spaars.data.OfflineDataset` whose transitions seed the replay buffer,
        or ``True`` for the task's own dataset (:func:`sb3_spaars.data.load_dataset`).
    :param offline_ratio: not in the paper when set (``None`` = the paper's one buffer sampled uniformly): once
        online transitions exist, this share of every batch comes from the offline data's rows of the buffer and the
        rest from the online rows (RLPD's symmetric sampling, 0.5). Sampled uniformly, 5k online steps among a
        million offline transitions are 0.5% of each batch: the critic corrects its values of the actions the actors
        now take at that rate.
    :param offline_reward: what the offline rows' rewards are: ``"dataset"`` (as stored, the paper's standalone
        SPAARS) or ``"optimistic"`` (SUPE's relabelling, which the paper's SPAARS-SUPE shares with SUPE): at every draw
        an offline row (s, a) gets R_phi(s, a) + ``optimistic_rnd_coef`` * b(s, a), a reward model and an RND fitted on
        each batch's online rows (:mod:`sb3_spaars.supe.optimistic_labels`), so that the data's unvisited regions look
        rewarding until visited. Needs ``offline_data`` and ``offline_ratio``.
    :param optimistic_rnd_coef: the novelty bonus's weight in those labels (SUPE's ``rnd_coef``, 1).
    :param latent_charge_per_decision: not in the paper (``False``: every raw step): with temporal skills (H > 1) the
        soft target charges pi_z's density ``1 / H`` per raw step, once per H-step decision, as SUPE's critic over
        windows does (:func:`~sb3_spaars.spaars.equations.latent_charge_share`); no effect with H = 1.
    :param latent_charge_training_only: not in the paper (``False``: the paper's soft target charges pi_z's density
        whenever pi_z acts at s'): charge it only in updates where pi_z trains, none while it holds still (the trust
        region's reference window, ``gate_latent="frozen"`` after the lockout). The charge prices the exploration of
        the actor being improved; a pi_z that takes no step is part of the environment to the actor that does, and its
        charge only reshapes the task's reward: on maze2d, pi_z's KL at OPAL-IQL's temperature charges ~2.3 per raw
        step, above the goal's reward of 1, so the charged critic rates the goal lower than the start (RESULTS.md).
    :param critic_mc_floor: not in the paper (``False`` = the paper's soft target): the soft TD target of each
        dataset transition is held at or above the discounted return that followed it in the dataset,
        ``y = max(y_soft, G)`` (:func:`~sb3_spaars.spaars.equations.monte_carlo_floor`; Cal-QL's Monte Carlo lower
        bound). TD alone propagates returns one step per update, so a critic pretrained briefly on the data values the
        behaviour policy's actions at a fraction of what followed them, and any action it has not seen can look better
        than those; the floor makes the data's actions worth at least their returns from the first update. Needs
        ``offline_data`` and SB3's ``ReplayBuffer``; a time-limit cut in the data drops the return's tail (a lower
        bound where rewards are non-negative).
    :param critic_pretrain_steps: critic-only gradient steps on the buffer before the first rollout (useful
        with ``offline_data``: the actors then follow a critic that has seen the behaviour policy's returns).
    :param frozen_feature_cache: keep the frozen skill model's p(z | s), p(z | s') and action embedding of every buffer
        row instead of recomputing them for every batch (:class:`~sb3_spaars.spaars.frozen_features.FrozenFeatureCache`;
        the same numbers, three fewer forward passes per update, ``5 k`` floats per buffer row). Where the buffer does
        not allow it (another buffer class, several envs, ``optimize_memory_usage``, ``VecNormalize``) they are
        computed per batch, as with ``False``.
    :param latent_init: the paper's SPAARS-SUPE warm start: a pretrained latent policy pi_z inherits before any
        online step, an SB3 model acting in this skill model's latent box or the path of one (OPAL-IQL, saved by
        ``python -m sb3_spaars.supe.opal_iql TASK --skill-model SKILL.pt --save PATH``). pi_z's mode is regressed onto
        its mode at the dataset's states (:mod:`sb3_spaars.spaars.warm_start`; ``latent_init_report`` keeps the
        distances); a policy trained on another skill model's latents is refused. ``None``: pi_z starts at the prior.
    :param latent_init_steps: Adam steps of that regression.
    :param latent_init_critic: not in the paper; with ``latent_critic="window"`` and ``latent_init`` an OPAL-IQL (or
        any IQL over the same latents): Q_H also inherits the critic that policy was extracted from, its Q(s, z) fitted
        in-sample on the skill windows (:func:`~sb3_spaars.spaars.warm_start.inherit_window_critic`), instead of
        starting from a fresh network; the critic pretraining and online updates then go on from it.
    :param learning_starts: env steps before updates start (SPAARS always acts with its policy, never uniformly).
    :param kwargs: everything else is SB3 ``SAC``'s.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": SPAARSPolicy}
    policy: SPAARSPolicy  # type: ignore[assignment]
    critic: EnsembleCritic  # type: ignore[assignment]
    critic_target: EnsembleCritic  # type: ignore[assignment]
    log_ent_coef: th.Tensor
    # The frozen skill model is saved inside the policy; the inherited pi_z is in its weights.
    load_only_kwargs = ("skill_model", "skill_kwargs", "latent_init", "latent_init_steps", "latent_init_critic")

    def __init__(
        self,
        policy: str | type[SPAARSPolicy],
        env: GymEnv | str,
        skill_model: SkillModel | str | Path | None = None,
        variant: str = "schedule",
        task_id: str | None = None,
        skill_kwargs: dict[str, Any] | None = None,
        rnd_coef: float = 0.1,
        plateau_tau: float = 0.01,
        plateau_window: int = 20,
        plateau_ema: float = 0.9,
        epsilon_bc: float = 0.05,
        bc_target: str = "buffer",
        bc_fit_std: bool = True,
        max_phase1_steps: int = 100_000,
        alpha_steps: int = 50_000,
        alpha_kind: str = "linear",
        raw_anchor_coef: float = 0.0,
        raw_critic_input: str = "raw",
        raw_anchor_target: str = "latent_actor",
        gate_margin: float = 3.0,
        gate_sigma_max: float = 10.0,
        warmup_steps: int = 10_000,
        latent_ent_coef: str | float = "auto",
        latent_target_entropy: str | float = "prior",
        latent_divergence: str = "entropy",
        latent_actor_loss: str = "sac",
        latent_awr_advantage: str = "step",
        latent_critic: str = "shared",
        latent_target_kl: str | float = "posterior",
        latent_kl_ramp: bool | str = False,
        latent_kl_window: int = 10,
        latent_kl_tolerance: float = 0.0,
        latent_kl_evidence: str = "training",
        latent_kl_rollback: bool = False,
        handover_guard: bool = False,
        handover_reference: str = "handover",
        handover_guard_scope: str = "training",
        handover_early_pass: bool = False,
        gate_latent: str = "train",
        gate_target: str = "gate",
        gate_exploration: str = "gate",
        gate_rule: str = "margin",
        top_quantiles_to_drop_per_net: int = 2,
        policy_delay: int = 1,
        offline_data: Any = None,
        offline_ratio: float | None = None,
        offline_reward: str = "dataset",
        optimistic_rnd_coef: float = 1.0,
        latent_charge_per_decision: bool = False,
        latent_charge_training_only: bool = False,
        critic_mc_floor: bool = False,
        critic_pretrain_steps: int = 0,
        frozen_feature_cache: bool = True,
        latent_init: str | Path | BaseAlgorithm | None = None,
        latent_init_steps: int = 5000,
        latent_init_critic: bool = False,
        learning_starts: int = 1000,
        policy_kwargs: dict[str, Any] | None = None,
        _init_setup_model: bool = True,
        **kwargs: Any,
    ) -> None:
        # Every setting is checked here, before Phase 0 spends minutes pretraining a CVAE.
        if latent_ent_coef in INHERITED_TEMPERATURES and latent_init is None:
            raise ValueError(
                f"latent_ent_coef='{latent_ent_coef}' takes pi_z's temperature at that of the policy it inherits: "
                "give latent_init (an OPAL-IQL saved by sb3_spaars.supe.opal_iql --save), or use 'auto'."
            )
        if latent_init_critic and (latent_init is None or latent_critic != "window"):
            raise ValueError(
                "latent_init_critic copies latent_init's critic into the window critic: give latent_init (an OPAL-IQL "
                "saved by sb3_spaars.supe.opal_iql --save) and latent_critic='window', or drop it."
            )
        check_settings(
            variant=variant,
            alpha_kind=alpha_kind,
            raw_anchor_coef=raw_anchor_coef,
            raw_critic_input=raw_critic_input,
            raw_anchor_target=raw_anchor_target,
            gate_margin=gate_margin,
            gate_sigma_max=gate_sigma_max,
            latent_ent_coef=latent_ent_coef,
            latent_target_entropy=latent_target_entropy,
            latent_divergence=latent_divergence,
            latent_actor_loss=latent_actor_loss,
            latent_awr_advantage=latent_awr_advantage,
            latent_critic=latent_critic,
            latent_target_kl=latent_target_kl,
            latent_kl_ramp=latent_kl_ramp,
            latent_kl_window=latent_kl_window,
            latent_kl_tolerance=latent_kl_tolerance,
            latent_kl_evidence=latent_kl_evidence,
            latent_kl_rollback=latent_kl_rollback,
            handover_guard=handover_guard,
            handover_reference=handover_reference,
            handover_guard_scope=handover_guard_scope,
            handover_early_pass=handover_early_pass,
            gate_latent=gate_latent,
            gate_target=gate_target,
            gate_exploration=gate_exploration,
            gate_rule=gate_rule,
            policy_delay=policy_delay,
            bc_target=bc_target,
            offline_ratio=offline_ratio,
            offline_reward=offline_reward,
        )
        n_critics = (policy_kwargs or {}).get("n_critics", 2)
        if int(n_critics) < 1:
            raise ValueError(f"policy_kwargs['n_critics'] must be at least 1, got {n_critics}.")
        n_quantiles = int((policy_kwargs or {}).get("n_quantiles", 1))
        if n_quantiles > 1 and (policy_kwargs or {}).get("critic_batch_renorm"):
            raise ValueError("A critic is TQC's (n_quantiles > 1) or CrossQ's (critic_batch_renorm), not both.")
        policy_kwargs = dict(policy_kwargs or {})
        policy_kwargs.setdefault("variant", variant)
        policy_kwargs.setdefault("gate_margin", gate_margin)
        policy_kwargs.setdefault("gate_sigma_max", gate_sigma_max)
        policy_kwargs.setdefault("latent_divergence", latent_divergence)
        policy_kwargs.setdefault("keep_accepted_latent", bool(latent_kl_rollback))
        policy_kwargs.setdefault("guard_gated_latent", gate_latent == "guarded")
        policy_kwargs.setdefault("thompson_gate", gate_exploration == "thompson")
        policy_kwargs.setdefault("gate_rule", gate_rule)
        policy_kwargs.setdefault("keep_accepted_raw", bool(handover_guard))
        policy_kwargs.setdefault("keep_trailing_raw", raw_anchor_target == "trailing")
        policy_kwargs.setdefault("window_critic", latent_critic == "window")
        if bool(policy_kwargs["window_critic"]) != (latent_critic == "window"):
            raise ValueError("policy_kwargs['window_critic'] is set by latent_critic='window': drop it from policy_kwargs.")
        if raw_anchor_target == "trailing" and not policy_kwargs["keep_trailing_raw"]:
            raise ValueError("raw_anchor_target='trailing' needs pi_bar: drop policy_kwargs['keep_trailing_raw']=False.")
        if handover_guard and not policy_kwargs["keep_accepted_raw"]:
            raise ValueError("handover_guard keeps an accepted copy of pi_raw: drop policy_kwargs['keep_accepted_raw']=False.")
        super().__init__(
            policy,  # type: ignore[arg-type]  # SAC names SACPolicy; any BasePolicy subclass works
            env,
            learning_starts=learning_starts,
            policy_kwargs=policy_kwargs,
            _init_setup_model=False,
            **kwargs,
        )
        accepted = inspect.signature(self.policy_class).parameters
        unknown = sorted(set(self.policy_kwargs) - set(accepted))
        if unknown and not any(p.kind is p.VAR_KEYWORD for p in accepted.values()):
            raise ValueError(
                f"policy_kwargs {unknown} are not arguments of {self.policy_class.__name__}; "
                f"it takes {sorted(k for k in accepted if k not in ('observation_space', 'action_space', 'lr_schedule'))}."
            )
        self.variant, self.rnd_coef = variant, rnd_coef
        self.epsilon_bc, self.max_phase1_steps, self.bc_target = epsilon_bc, max_phase1_steps, bc_target
        self.bc_fit_std = bool(bc_fit_std)
        self.alpha_steps, self.alpha_kind, self.warmup_steps = alpha_steps, alpha_kind, warmup_steps
        self.raw_anchor_coef, self.raw_critic_input = raw_anchor_coef, raw_critic_input
        self.raw_anchor_target = raw_anchor_target
        self.trailing_since = 0  # the env step pi_bar last followed pi_raw (raw_anchor_target="trailing")
        self.latent_ent_coef = latent_ent_coef
        self.latent_target_entropy = latent_target_entropy
        self.latent_divergence, self.latent_target_kl = latent_divergence, latent_target_kl
        self.latent_actor_loss, self.latent_awr_advantage = latent_actor_loss, latent_awr_advantage
        self.latent_critic = latent_critic
        self.latent_kl_ramp = kl_ramp_kind(latent_kl_ramp)
        self.latent_kl_rollback = bool(latent_kl_rollback)
        self.kl_trust_region = LatentKLTrustRegion(
            window=int(latent_kl_window), tolerance=float(latent_kl_tolerance), evidence=latent_kl_evidence
        )
        self.handover_guard = bool(handover_guard)
        self.handover_guard_scope = handover_guard_scope
        self.gate_latent = gate_latent
        self.gate_target = gate_target
        self.gate_exploration = gate_exploration
        self.gate_rule = gate_rule
        self.handover_windows = self.new_handover_windows(
            int(latent_kl_window), float(latent_kl_tolerance), handover_reference == "accepted", bool(handover_early_pass)
        )
        # The guarded alpha ramp's positions (0..1): where the training actors' ramp last (re)started, what the open
        # window's candidate and the last accepted candidate played; and the env step the ramp (re)started at.
        self.handover_base = self.handover_candidate_position = self.handover_accepted_position = 0.0
        self.handover_since = 0
        self.top_quantiles_to_drop_per_net = int(top_quantiles_to_drop_per_net)
        self.policy_delay = int(policy_delay)
        self.critic_pretrain_steps, self.critic_pretrained = critic_pretrain_steps, False
        self.offline_ratio = offline_ratio
        self.offline_reward, self.optimistic_rnd_coef = offline_reward, float(optimistic_rnd_coef)
        self.latent_charge_per_decision = bool(latent_charge_per_decision)
        self.latent_charge_training_only = bool(latent_charge_training_only)
        self.offline_rows: tuple[int, int] | None = None  # the buffer rows the offline data fills
        self.critic_mc_floor = bool(critic_mc_floor)
        self._mc_floor: np.ndarray | None = None  # per buffer row (critic_mc_floor), rebuilt from the buffer, not saved
        self.frozen_feature_cache = bool(frozen_feature_cache)
        self._frozen_features: FrozenFeatureCache | None = None
        self.plateau_detector = RNDPlateauDetector(tau=plateau_tau, window=plateau_window, ema_coef=plateau_ema)
        self.bc_loss_ema: float | None = None
        self.dataset_metadata: dict[str, Any] | None = None  # of the offline data in the buffer, for the run's records
        self.latent_init_report: dict[str, Any] | None = None  # what pi_z inherited (``latent_init``), saved
        self.phase_start = 0
        self.phase_log: list[tuple[int, int, str]] = []
        self._rollout_stats: dict[str, list[float]] = {}
        self.gate_tally = np.zeros(2, dtype=np.int64)  # (decisions for pi_raw, decisions) since construction
        # Each env's running episode: summed RND error and length, for Definition 1's detector. Held here, not in the
        # callback, so a later learn() call (and a saved model) continues the episode it was in.
        self.rnd_episode_sum = np.zeros(0)
        self.rnd_episode_len = np.zeros(0)
        if _init_setup_model:
            model = self._resolve_skill_model(skill_model, task_id, skill_kwargs or {})
            model.check_spaces(self.observation_space, self.action_space, what="the env")
            self.policy_kwargs["skill_model_spec"] = {
                "kind": model.kind,
                "config": model.config,
                "train_report": model.train_report,
            }
            self._setup_model()
            self.policy.set_skill_model(model)
            dataset = resolve_offline_data(offline_data, self._task_id(task_id) if offline_data is True else task_id)
            if dataset is not None:
                self.add_offline_data(dataset)
                if self.offline_ratio and self.replay_buffer is not None and self.replay_buffer.full:
                    raise ValueError(
                        f"The dataset's {len(dataset['rewards'])} rows fill the buffer (buffer_size {self.buffer_size}), so "
                        "no batch could hold online rows beside them (offline_ratio, offline_reward): raise buffer_size "
                        "by the online steps to come."
                    )
            elif self.labeller is not None:
                raise ValueError("offline_reward='optimistic' relabels the offline rows: give offline_data (True, the task's)")
            if latent_init is not None:
                states = dataset if dataset is not None else resolve_offline_data(True, self._task_id(task_id))
                assert states is not None
                self.inherit_latent_policy(latent_init, latent_init_steps, states["observations"], latent_init_critic)

    # -- construction ---------------------------------------------------------------------------------------
    def _resolve_skill_model(self, skill_model: Any, task_id: str | None, skill_kwargs: dict[str, Any]) -> SkillModel:
        if isinstance(skill_model, SkillModel):
            return skill_model
        if skill_model is not None:
            return SkillModel.load(skill_model)
        from sb3_spaars.skills.pretrain import pretrain

        task_id = self._task_id(task_id)
        kwargs = {"kind": "cvae", **skill_kwargs}
        print(f"[SPAARS] Phase 0: pretraining a {kwargs['kind'].upper()} on {task_id}'s dataset")
        model, _ = pretrain(task_id, **kwargs)
        return model

    def inherit_latent_policy(
        self, teacher: str | Path | BaseAlgorithm, steps: int, observations: np.ndarray, critic: bool = False
    ) -> None:
        """pi_z inherits a pretrained latent policy (``latent_init``): its mode regressed onto the teacher's at
        ``observations`` (:func:`~sb3_spaars.spaars.warm_start.warm_start_latent_actor`); the accepted copy of pi_z, if
        kept, starts as the inherited one, and pi_z's optimizer starts with fresh moments. ``critic``
        (``latent_init_critic``): the window critic and its target start as the teacher's critic."""
        policy = self.policy
        teacher_model = load_latent_teacher(teacher, policy.skill_model, self.observation_space)
        report = warm_start_latent_actor(
            policy.latent_actor,
            teacher_model,
            observations,
            steps,
            seed=self.seed,
        )
        policy.latent_actor.optimizer.state.clear()
        if policy.latent_actor.start_trunk is not None:  # "start_kl": pi_z^0 is the inherited policy
            policy.latent_actor.restart()
        if policy.accepted_latent_actor is not None:
            policy.accepted_latent_actor.load_state_dict(policy.latent_actor.state_dict())
        source = str(teacher) if not isinstance(teacher, BaseAlgorithm) else type(teacher).__name__
        self.latent_init_report = {"source": source, **report}
        if critic:
            window, teacher_critic = policy.window_critic, getattr(teacher_model.policy, "critic", None)
            assert window is not None and policy.window_critic_target is not None  # __init__ checked latent_critic
            self.latent_init_report["window_critic"] = inherit_window_critic(window, teacher_critic)
            policy.window_critic_target.load_state_dict(window.state_dict())
        if self.latent_ent_coef in INHERITED_TEMPERATURES:
            self.latent_init_report["temperature"] = self.inherit_temperature(teacher_model)
        print(
            f"[SPAARS] pi_z inherits {source}: mode distance {report['loss_before']:.3g} -> {report['loss_after']:.3g} "
            f"on {report['states']} dataset states ({report['teacher_beyond_reach']:.0%} of its z beyond pi_z's reach)",
            flush=True,
        )

    def inherit_temperature(self, teacher: BaseAlgorithm) -> float:
        """``latent_ent_coef="auto_inherit"`` / ``"inherit"``: pi_z's temperature starts at (is held at) the inherited
        AWR policy's own (:func:`~sb3_spaars.spaars.equations.inherited_temperature`); ``"auto_inherit"`` then learns
        it as ``"auto"`` does."""
        beta = getattr(teacher, "beta", None)
        if beta is None:
            raise ValueError(
                f"latent_ent_coef='{self.latent_ent_coef}' reads the AWR inverse temperature (beta) of the policy pi_z "
                f"inherits, and {type(teacher).__name__} has none: give latent_init an IQL (sb3_spaars.supe.opal_iql "
                "--save), or a number ('auto_<initial value>')."
            )
        temperature = inherited_temperature(float(beta))
        with th.no_grad():
            self.log_latent_ent_coef.fill_(math.log(temperature))
        return temperature

    def _task_id(self, task_id: str | None) -> str:
        """The task whose dataset Phase 0 and ``offline_data=True`` use: ``task_id``, else the env's id."""
        task_id = task_id or env_task_id(self.env)
        if task_id is None:
            raise SkillShapeError(
                "No task id to load a dataset for: pass task_id=, a skill_model and offline data explicitly."
            )
        return task_id

    def _setup_model(self) -> None:
        super()._setup_model()
        self.labeller: OptimisticLabeller | None = None
        if getattr(self, "offline_reward", "dataset") == "optimistic":  # a model saved before the setting has none
            obs_dim, action_dim = self.policy.skill_model.obs_dim, self.policy.skill_model.action_dim
            self.labeller = OptimisticLabeller(obs_dim + action_dim, (256, 256), self.optimistic_rnd_coef, self.lr_schedule(1))
            self.labeller.to(self.device)
        # Here, not in __init__: SB3's load rebuilds the policy through this too, after applying the given settings.
        n_quantiles, drop = self.policy.critic.n_quantiles, self.top_quantiles_to_drop_per_net
        if n_quantiles > 1 and not 0 <= drop < n_quantiles:
            raise ValueError(f"top_quantiles_to_drop_per_net ({drop}) must lie in [0, n_quantiles = {n_quantiles}).")
        if self.ent_coef_optimizer is None:  # a fixed SAC temperature, held like the learned one (never stepped)
            self.log_ent_coef = th.log(self.ent_coef_tensor).reshape(1)
        if self.latent_divergence in ("prior_kl", "start_kl"):
            # temperature_step's target enters as -target: the temperature rises while the KL exceeds it.
            self.target_latent_entropy: float | None = -self.target_kl()
            if self.latent_kl_ramp == "returns":  # the trust region's budget; None: measured at the first update
                budget = self.kl_trust_region.budget
                self.target_latent_entropy = None if budget is None else -budget
        elif self.latent_target_entropy == "auto":
            self.target_latent_entropy = -float(self.policy.skill_model.latent_dim)
        elif self.latent_target_entropy == "prior":
            self.target_latent_entropy = getattr(self, "target_latent_entropy", None)  # measured at the first update
        else:
            self.target_latent_entropy = float(self.latent_target_entropy)
        self.latent_ent_coef_optimizer: th.optim.Optimizer | None = None
        if isinstance(self.latent_ent_coef, str) and self.latent_ent_coef.startswith("auto"):
            # "auto" starts at SB3's 1.0, and so does "auto_inherit" until inherit_latent_policy reads the teacher's beta.
            init = latent_temperature_start(self.latent_ent_coef) or 1.0
            self.log_latent_ent_coef = th.log(th.ones(1, device=self.device) * init).requires_grad_(True)
            self.latent_ent_coef_optimizer = th.optim.Adam([self.log_latent_ent_coef], lr=self.lr_schedule(1), fused=True)
        else:  # "inherit": 1.0 until inherit_latent_policy reads the teacher's beta
            fixed = 1.0 if self.latent_ent_coef == FIXED_INHERITED_TEMPERATURE else float(self.latent_ent_coef)
            self.log_latent_ent_coef = th.log(th.ones(1, device=self.device) * fixed)

    def target_kl(self) -> float:
        """The KL(pi_z || p) in nats that ``"prior_kl"``'s temperature steers toward (see ``latent_target_kl``)."""
        if self.latent_target_kl != "posterior":
            return float(self.latent_target_kl)
        kl_per_dim = self.policy.skill_model.train_report.get("kl_per_dim")
        if not kl_per_dim:
            raise ValueError(
                "latent_target_kl='posterior' reads the skill model's KL(q || p) per dimension from its training report, "
                "and this skill model has none (made outside sb3_spaars.skills.pretrain?): give latent_target_kl in nats."
            )
        return float(sum(kl_per_dim))

    def _create_aliases(self) -> None:
        self.actor = self.policy.actor
        self.critic = self.policy.critic
        self.critic_target = self.policy.critic_target

    @classmethod
    def load(
        cls,
        path: Any,
        env: Any = None,
        device: Any = "auto",
        custom_objects: Any = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SPAARS:
        """SB3's ``load``; settings held by the curriculum's parts are set on those parts.

        SB3 sets every keyword as a model attribute, where ``plateau_*`` (the plateau detector's),
        ``latent_kl_window`` / ``latent_kl_tolerance`` (the KL trust region's) and ``gate_*`` (the policy's) would do
        nothing. ``variant`` cannot change: the saved phase and actors follow their variant.
        """
        offline_reward = kwargs.pop("offline_reward", None)  # fixed by the saved model: its labeller is in the file
        check_settings(**{key: kwargs[key] for key in CHECKED_SETTINGS if key in kwargs})
        variant = kwargs.pop("variant", None)
        fields = {"plateau_tau": "tau", "plateau_window": "window", "plateau_ema": "ema_coef"}
        detector = {fields[key]: kwargs.pop(key) for key in list(kwargs) if key in fields}
        gate = {key: float(kwargs.pop(key)) for key in ("gate_margin", "gate_sigma_max") if key in kwargs}
        region_settings = {"latent_kl_window": ("window", int), "latent_kl_tolerance": ("tolerance", float),
                           "latent_kl_evidence": ("evidence", str)}  # fmt: skip
        region = {region_settings[key]: kwargs.pop(key) for key in list(kwargs) if key in region_settings}
        rollback = kwargs.pop("latent_kl_rollback", None)
        latent_critic = kwargs.pop("latent_critic", None)
        guard = kwargs.pop("handover_guard", None)
        reference = kwargs.pop("handover_reference", None)
        scope = kwargs.pop("handover_guard_scope", None)
        early_pass = kwargs.pop("handover_early_pass", None)
        model = super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        if offline_reward is not None:
            model.check_offline_reward(path, offline_reward)
        if reference is not None:
            model.handover_windows.ratchet = reference == "accepted"
        if early_pass is not None:  # only how the next windows are decided: a saved guard may take it or drop it
            model.handover_windows.early_pass = bool(early_pass)
        model.load_guard_scope(path, scope)
        if guard is not None and bool(guard) != model.handover_guard:
            if not guard:
                raise ValueError(
                    f"{path} was trained with handover_guard=True; loading cannot turn it off (predict plays the guard's "
                    "accepted pi_raw). Train a new model without it."
                )
            model.enable_handover_guard()
        refuse_change(path, "latent_kl_rollback", model.latent_kl_rollback, rollback, "the accepted copy of pi_z")
        # a model saved before the setting: "shared"
        refuse_change(path, "latent_critic", getattr(model, "latent_critic", "shared"), latent_critic, "the window critic")
        model.latent_kl_ramp = kl_ramp_kind(model.latent_kl_ramp)
        # The open windows' candidates are not saved: their probes so far played a snapshot that is gone.
        if model.latent_kl_rollback:
            model.kl_trust_region.returns = []
        if model.handover_guard:
            model.handover_windows.returns = []
            if model.phase >= 2:  # the restarted window's candidate: the loaded pi_raw and alpha, where the ramp stands
                model.snapshot_handover_candidate()
                model.handover_candidate_position = model.handover_position()
        for (name, kind), value in region.items():
            setattr(model.kl_trust_region, name, kind(value))
            if name != "evidence":  # the guard's evidence is always the probes
                setattr(model.handover_windows, name, kind(value))
        if variant is not None and variant != model.variant:
            raise ValueError(
                f"{path} holds a '{model.variant}'-variant SPAARS model; loading cannot make it '{variant}'. "
                f"Train a new model for the '{variant}' variant (rl-zoo3: without -i, or with the -conf of the saved one)."
            )
        model.check_loaded_settings()
        if model.raw_anchor_target == "trailing" and model.policy.trailing_actor is None:
            model.enable_trailing_anchor()
        model.phase_log = [(int(step), int(phase), str(reason)) for step, phase, reason in model.phase_log]  # JSON made lists
        for key, value in detector.items():
            setattr(model.plateau_detector, key, type(getattr(model.plateau_detector, key))(value))
        for key, value in gate.items():
            setattr(model.policy, key, value)
            model.policy_kwargs[key] = value  # the next save keeps it
        return model

    def load_guard_scope(self, path: Any, scope: str | None) -> None:
        """``load(handover_guard_scope=...)``: a saved guard keeps the scope its training actors followed; a guard that
        starts at this load (``handover_guard=True`` on a model trained without it) may take either."""
        self.handover_guard_scope = getattr(self, "handover_guard_scope", "training")  # saved before the setting
        if self.handover_guard:
            refuse_change(path, "handover_guard_scope", self.handover_guard_scope, scope, "the guard's training actors")
        elif scope is not None:
            self.handover_guard_scope = scope

    def check_loaded_settings(self) -> None:
        """After ``load``: what only the saved model can tell (a gate model given an anchor, a ramp on an entropy
        model), and the policy's flag for a ``gate_latent`` given at load."""
        self.raw_anchor_target = getattr(self, "raw_anchor_target", "latent_actor")  # saved before the setting
        self.gate_latent = getattr(self, "gate_latent", "train")
        self.gate_target = getattr(self, "gate_target", "gate")
        self.gate_exploration = getattr(self, "gate_exploration", "gate")
        self.gate_rule = getattr(self, "gate_rule", "margin")
        self.latent_actor_loss = getattr(self, "latent_actor_loss", "sac")
        self.latent_awr_advantage = getattr(self, "latent_awr_advantage", "step")
        self.latent_critic = getattr(self, "latent_critic", "shared")
        check_settings(variant=self.variant, raw_anchor_coef=self.raw_anchor_coef, latent_kl_ramp=self.latent_kl_ramp,
                       latent_actor_loss=self.latent_actor_loss, latent_awr_advantage=self.latent_awr_advantage,
                       latent_critic=self.latent_critic,
                       latent_divergence=self.latent_divergence, raw_anchor_target=self.raw_anchor_target,
                       handover_guard=self.handover_guard, handover_reference=self.handover_reference,
                       handover_guard_scope=self.handover_guard_scope, handover_early_pass=self.handover_early_pass,
                       gate_latent=self.gate_latent,
                       gate_target=self.gate_target, gate_exploration=self.gate_exploration, gate_rule=self.gate_rule,
                       latent_kl_rollback=self.latent_kl_rollback)  # fmt: skip
        guarded = self.gate_latent == "guarded"
        if self.policy.guard_gated_latent != guarded:  # SB3 built the policy from the saved kwargs
            self.policy.guard_gated_latent = self.policy_kwargs["guard_gated_latent"] = guarded
        thompson = self.gate_exploration == "thompson"
        if self.policy.thompson_gate != thompson:  # saved before the setting, or given at load
            self.policy.thompson_gate = self.policy_kwargs["thompson_gate"] = thompson
        if self.policy.gate_rule != self.gate_rule:
            self.policy.gate_rule = self.policy_kwargs["gate_rule"] = self.gate_rule

    def check_offline_reward(self, path: Any, offline_reward: str) -> None:
        """``load(offline_reward=...)`` may only repeat the saved setting: the labeller is in the file, or absent."""
        check_choice("offline_reward", offline_reward, OFFLINE_REWARDS)
        if self.offline_reward != offline_reward:
            raise ValueError(
                f"{path} was trained with offline_reward={self.offline_reward!r}; loading cannot make it "
                f"{offline_reward!r} (its reward model and RND are part of the saved model, or absent). Train a new "
                "model for the other setting."
            )

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "_rollout_stats", "_mc_floor", "_frozen_features", "labeller"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        state_dicts += ["policy.latent_actor.optimizer", "policy.rnd.optimizer"]
        if self.latent_ent_coef_optimizer is not None:
            state_dicts.append("latent_ent_coef_optimizer")
        if self.policy.window_critic is not None:
            state_dicts.append("policy.window_critic.optimizer")
        if self.labeller is not None:
            state_dicts += ["labeller", "labeller.reward_optimizer", "labeller.rnd.optimizer"]
        return state_dicts, [*variables, "log_latent_ent_coef"]

    def add_offline_data(self, dataset: OfflineDataset) -> None:
        """Seed the replay buffer with an offline dataset's transitions (actions rescaled to [-1, 1])."""
        self.offline_rows = seed_replay_buffer(self, dataset)
        if self._frozen_features is not None:
            self._frozen_features.forget()

    # -- curriculum state -------------------------------------------------------------------------------------
    @property
    def phase(self) -> int:
        return int(self.policy.phase)

    @property
    def alpha(self) -> float:
        return float(self.policy.alpha)

    def intrinsic_errors(self, unit_actions: np.ndarray) -> np.ndarray:
        """The raw RND error of each env's current step: ``(s, z)`` with s the observation the rollout acted on and z
        the latent embedding of its action (``unit_actions``, [-1, 1] scale); what Definition 1's detector averages."""
        with th.no_grad():
            assert self._last_obs is not None
            obs = self.policy.obs_to_tensor(self._last_obs)[0]
            assert isinstance(obs, th.Tensor)
            actions = th.as_tensor(unit_actions, device=self.device, dtype=th.float32)
            return self.policy.rnd.prediction_error(self.policy.rnd_input(obs, actions)).cpu().numpy()

    def set_alpha(self, alpha: float) -> None:
        self.policy.alpha.fill_(float(np.clip(alpha, 0.0, 1.0)))

    @property
    def latent_holds_still(self) -> bool:
        """pi_z takes no step: in ``latent_kl_rollback``'s reference window, until the trust region has measured the
        starting pi_z's own return (the policy a candidate must not fall below, and the first accepted one); and after
        the gate's lockout with ``gate_latent="frozen"``."""
        if not self.latent_on_trial:
            return self.gate_latent == "frozen"
        return self.latent_kl_rollback and self.kl_trust_region.reference is None

    @property
    def latent_on_trial(self) -> bool:
        """Whether the KL trust region's windows are deciding: while pi_z acts alone, and with
        ``gate_latent="guarded"`` in the gate's phase too."""
        return self.gate_latent == "guarded" or self.phase == 1  # the string first: phase reads a buffer

    def trust_region_decided(self, passed: bool) -> None:
        """The KL trust region decided a window (``passed``: its test held); ``latent_kl_rollback`` accepts the
        window's candidate, the pi_z its probes played, on a pass and restores the accepted pi_z on a failure; the
        next window's candidate is pi_z as it then is."""
        if not self.latent_kl_rollback:
            return
        if passed:
            self.policy.accept_latent()
        else:
            self.policy.rollback_latent()
        self.policy.snapshot_candidate("latent")
        self.logger.record("spaars/latent_rollbacks", self.kl_trust_region.failures)

    @property
    def raw_holds_still(self) -> bool:
        """``handover_guard``'s reference window: pi_raw takes no step until the probes have measured the policy
        Phase 1 handed over (``handover_guard_scope="training"``)."""
        guarded = self.handover_guard and self.handover_guard_scope == "training"
        return guarded and self.phase >= 2 and self.handover_windows.reference is None

    @property
    def handover_reference(self) -> str:
        """``handover_reference``, as the guard's windows hold it (their ``ratchet``)."""
        return "accepted" if self.handover_windows.ratchet else "handover"

    @property
    def handover_early_pass(self) -> bool:
        """``handover_early_pass``, as the guard's windows hold it."""
        return self.handover_windows.early_pass

    @staticmethod
    def new_handover_windows(window: int, tolerance: float, ratchet: bool, early_pass: bool) -> ReturnWindows:
        """``handover_guard``'s windows: the probes' returns only."""
        return ReturnWindows(window=window, tolerance=tolerance, evidence="mode", ratchet=ratchet, early_pass=early_pass)

    def enable_handover_guard(self) -> None:
        """Turn ``handover_guard`` on for a model trained without it (``load(handover_guard=True)``: a hand-over replayed
        from a Phase-1 checkpoint); its windows take the KL trust region's size and tolerance. A model already past
        Phase 1 starts the guard now, from its current pi_raw and alpha."""
        self.handover_guard = True
        region, windows = self.kl_trust_region, self.handover_windows
        self.handover_windows = self.new_handover_windows(region.window, region.tolerance, windows.ratchet, windows.early_pass)
        self.policy.add_accepted_raw()
        self.policy_kwargs["keep_accepted_raw"] = True  # the next save rebuilds the policy with the copy
        if self.phase >= 2:
            self.start_handover_guard()

    def enable_trailing_anchor(self) -> None:
        """Give a model saved without pi_bar (``load(raw_anchor_target="trailing")``) its trailing average: a model past
        Phase 1 starts it from its current pi_raw, now."""
        self.policy.add_trailing_raw()
        self.policy_kwargs["keep_trailing_raw"] = True  # the next save rebuilds the policy with it
        self.restart_trailing_average()

    def restart_trailing_average(self) -> None:
        """pi_bar starts again from pi_raw as it is now (the hand-over's start, or the guard's rollback), if kept."""
        if self.policy.trailing_actor is not None:
            self.policy.restart_trailing_raw()
            self.trailing_since = self.num_timesteps

    def start_handover_guard(self) -> None:
        """The guard's start: a new reference window, from pi_raw's and alpha's current values, accepted (with
        ``handover_guard_scope="predict"``: pi_z alone, while training's gate goes to alpha = 1)."""
        predict_only = self.handover_guard_scope == "predict"
        start = 0.0 if predict_only else float(self.alpha)
        self.handover_windows.restart()
        self.handover_base = self.handover_accepted_position = self.handover_candidate_position = start
        self.handover_since = self.num_timesteps
        self.policy.snapshot_candidate("raw", alpha=start)
        self.policy.accept_raw()
        if predict_only:
            self.set_alpha(1.0)

    def snapshot_handover_candidate(self) -> None:
        """The guard's next candidate: pi_raw and alpha as they are now; with ``handover_guard_scope="predict"`` the
        reference window's candidate is the accepted policy's alpha (pi_z alone), not training's."""
        alpha = None
        if self.handover_guard_scope == "predict" and self.handover_windows.reference is None:
            alpha = float(self.policy.accepted_alpha)
        self.policy.snapshot_candidate("raw", alpha=alpha)

    def handover_position(self) -> float:
        """Where the guarded alpha ramp of the training actors stands (0..1): held while the reference is measured,
        then the schedule's progress from where it last restarted (Phase 2's start, or a failed window's accepted
        position)."""
        if self.handover_windows.reference is None:
            return self.handover_base
        progress = (self.num_timesteps - self.handover_since) / max(self.alpha_steps, 1)
        return min(1.0, self.handover_base + progress)

    def guarded_alpha(self) -> float:
        """alpha at the guarded ramp's position, in the schedule's shape (``alpha_kind``)."""
        return alpha_schedule(round(self.handover_position() * self.alpha_steps), 0, self.alpha_steps, self.alpha_kind)

    def handover_decided(self, verdict: WindowVerdict) -> None:
        """The guard decided a window: a pass accepts its candidate, the pi_raw and alpha its probes played (entering
        Phase 3 once that alpha is 1), a failure restores the training pi_raw and alpha to the accepted ones; the
        next window's candidate is the training pi_raw and alpha as they then are. With
        ``handover_guard_scope="predict"`` a verdict moves only what ``predict`` plays: a pass accepts the candidate, a
        failure keeps the accepted one, and the training actors are left as they are."""
        if self.handover_guard_scope == "predict":
            if verdict.passed and not verdict.reference:
                self.policy.accept_raw()
                self.handover_accepted_position = float(self.policy.accepted_alpha)
            self.snapshot_handover_candidate()
        else:
            self.move_training_actors(verdict)
        self.logger.record("spaars/handover_rollbacks", self.handover_windows.failures)
        self.logger.record("spaars/handover_early_passes", self.handover_windows.early_passes)
        self.logger.record("spaars/handover_accepted_position", self.handover_accepted_position)

    def move_training_actors(self, verdict: WindowVerdict) -> None:
        """:meth:`handover_decided` with ``handover_guard_scope="training"``: the guarded ramp, the pass's accept or
        the failure's rollback, the next candidate, and Phase 3 once an accepted alpha is 1."""
        if verdict.reference:  # the ramp starts now
            self.handover_since = self.num_timesteps
        elif verdict.passed:
            self.handover_accepted_position = self.handover_candidate_position
            self.policy.accept_raw()
        else:
            self.policy.rollback_raw()
            self.handover_base, self.handover_since = self.handover_accepted_position, self.num_timesteps
            self.restart_trailing_average()  # pi_bar had followed the rejected candidate
        self.set_alpha(self.guarded_alpha())
        self.snapshot_handover_candidate()
        self.handover_candidate_position = self.handover_position()
        if (self.variant, 3) in PHASE_TABLE and self.phase == 2 and self.handover_accepted_position >= 1.0:
            self.start_phase(3, "alpha reached 1 and passed the hand-over guard")

    def start_phase(self, phase: int, reason: str) -> None:
        """Enter ``phase`` now; printed with the step, and kept in ``phase_log``."""
        old = self.phase
        self.policy.phase.fill_(phase)
        self.phase_start = self.num_timesteps
        if phase == 3:
            self.set_alpha(1.0)
        if old == 1 and phase >= 2 and self.latent_kl_rollback:
            self.policy.rollback_latent()  # the hand-over starts from the pi_z whose mode last passed the probes
        if old == 1 and phase >= 2 and self.handover_guard:
            self.start_handover_guard()
        if old == 1 and phase >= 2:
            self.restart_trailing_average()
        if old == 1 and phase >= 2 and self.ent_coef_optimizer is not None and self.latent_divergence == "entropy":
            # pi_raw starts SAC with pi_z's current temperature, not SAC's initial 1.0: a smooth handover. Under
            # "prior_kl" pi_z's coefficient weighs a KL, not an entropy, so pi_raw keeps its own initial value.
            with th.no_grad():
                self.log_ent_coef.copy_(self.log_latent_ent_coef)
        self.phase_log.append((self.num_timesteps, phase, reason))
        label = "gate" if self.variant == "gate" and phase == 2 else f"Phase {phase}"
        print(f"[SPAARS] step {self.num_timesteps}: Phase {old} -> {label} ({reason})", flush=True)

    # -- rollouts ---------------------------------------------------------------------------------------------
    @property
    def probe_windows(self) -> ReturnWindows | None:
        """Whose windows choose this phase's probes: the KL trust region's while it decides (:attr:`latent_on_trial`),
        else the hand-over guard's."""
        if self.latent_on_trial:
            return self.kl_trust_region if self.latent_kl_ramp == "returns" else None
        return self.handover_windows if self.handover_guard else None

    def _sample_action(
        self, learning_starts: int, action_noise: ActionNoise | None = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        # No uniform warm-up: the point of SPAARS is that even the first actions stay on the behaviour manifold.
        assert self._last_obs is not None
        obs = self.policy.obs_to_tensor(self._last_obs)[0]
        assert isinstance(obs, th.Tensor)
        # In Phase 3 Dec(pi_z(s), s) only feeds the manifold-distance log: sample it every 10th step.
        with_latent = self.phase < 3 or self.num_timesteps % 10 == 0
        windows = self.probe_windows
        probes = windows.probe_mask(n_envs) if windows is not None else None
        deterministic = False if probes is None else th.as_tensor(probes, device=obs.device)
        with th.no_grad():
            out = self.policy.act(obs, deterministic=deterministic, with_latent=with_latent)
        scaled = out.action.cpu().numpy()
        if action_noise is not None:
            scaled = np.clip(scaled + action_noise(), -1, 1)
        self._record_rollout(out)
        return self.policy.unscale_action(scaled), scaled

    def _record_rollout(self, out: BehaviourAction) -> None:
        stats = self._rollout_stats
        if out.a_z is not None:
            distance = (self.policy.to_env_scale(out.action) - self.policy.to_env_scale(out.a_z)).norm(dim=-1)
            stats.setdefault("manifold_distance", []).append(float(distance.mean()))
        if out.gate is not None:
            assert out.advantage is not None and out.sigma_raw is not None
            self.gate_tally += (int(out.gate.sum()), out.gate.numel())
            stats.setdefault("gate_fire_rate", []).append(float(out.gate.float().mean()))
            stats.setdefault("a_exploit", []).extend(out.advantage.cpu().tolist())
            stats.setdefault("sigma_raw", []).append(float(out.sigma_raw.mean()))

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: Any,
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        row = replay_buffer.pos
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        if self._mc_floor is not None:  # an online row (possibly over a dataset row, once the buffer wraps): no floor
            self._mc_floor[row] = -np.inf
        if self._frozen_features is not None:
            self._frozen_features.forget(row)
        self.policy.end_windows(dones)
        windows = self.probe_windows
        if windows is not None:
            windows.end_episodes(np.asarray(dones, dtype=bool).reshape(-1))

    def learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "SPAARS",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SPAARS:
        if self.variant == "schedule":
            curriculum: list[BaseCallback] = [RNDPlateauCallback(), AlphaScheduleCallback()]
        else:  # the guarded gate's alpha follows the guard's ramp as the schedule's does
            curriculum = [GateLockoutCallback(), *([AlphaScheduleCallback()] if self.handover_guard else [])]
        if self.latent_kl_ramp:
            curriculum.append(LatentKLBudgetCallback())
        if callback is None:
            user: list[BaseCallback] = []
        elif isinstance(callback, list):
            user = list(callback)
        elif isinstance(callback, BaseCallback):
            user = [callback]
        else:
            raise TypeError("callback must be a BaseCallback, a list of them, or None (SPAARS adds its curriculum callbacks).")
        return super().learn(
            total_timesteps, CallbackList(curriculum + user), log_interval, tb_log_name, reset_num_timesteps, progress_bar
        )

    def _setup_learn(self, *args: Any, **kwargs: Any) -> Any:
        last_obs = self._last_obs
        result = super()._setup_learn(*args, **kwargs)
        if self._last_obs is not last_obs or len(self.rnd_episode_sum) != self.n_envs:  # the envs were reset
            self.rnd_episode_sum, self.rnd_episode_len = np.zeros(self.n_envs), np.zeros(self.n_envs)
        buffer = self.replay_buffer
        if (
            self.critic_pretrain_steps > 0
            and not self.critic_pretrained
            and buffer is not None
            and buffer.size() >= self.batch_size
        ):
            self.train(self.critic_pretrain_steps, self.batch_size, update_actors=False)
            self.critic_pretrained = True
            print(
                f"[SPAARS] critic pretrained for {self.critic_pretrain_steps} steps on {buffer.size()} buffered transitions",
                flush=True,
            )
        return result

    # -- updates ----------------------------------------------------------------------------------------------
    @th.no_grad()
    def next_behaviour(
        self, next_obs: th.Tensor, role: PhaseRole, next_prior: tuple[th.Tensor, th.Tensor] | None = None
    ) -> tuple[BehaviourAction, th.Tensor]:
        """a' ~ the phase's behaviour at s' (the gate decides under the target critic) and the charge the soft target
        subtracts for it, the density the phase table names (:func:`~sb3_spaars.spaars.equations.entropy_charge`).
        ``next_prior``: p(z | s') when the caller has it (:class:`~sb3_spaars.spaars.frozen_features.FrozenFeatures`)."""
        ent_z, ent_raw = self.log_latent_ent_coef.detach().exp(), self.log_ent_coef.detach().exp()
        policy, critic = self.policy, self.critic_target
        # gate_target="greedy": decide at s' by the better action, with no margin and no veto
        gate = (0.0, float("inf")) if role.acts == "gate" and self.gate_target == "greedy" else None
        nxt = policy.behaviour_action(next_obs, False, critic, with_latent=False, role=role, prior=next_prior, gate=gate)
        share = latent_charge_share(policy.skill_model.horizon, getattr(self, "latent_charge_per_decision", False))
        if getattr(self, "latent_charge_training_only", False) and self.latent_holds_still:
            share = 0.0
        return nxt, entropy_charge(role.target_charges, nxt.log_prob_z, nxt.log_prob_raw, ent_z, ent_raw, nxt.uses_raw, share)

    @th.no_grad()
    def critic_target_values(
        self,
        rewards: th.Tensor,
        not_done: th.Tensor,
        discounts: th.Tensor | float,
        next_obs: th.Tensor,
        role: PhaseRole | None = None,
        next_prior: tuple[th.Tensor, th.Tensor] | None = None,
    ) -> th.Tensor:
        """The soft TD target y of a batch in this phase (one draw of a' and of the target members); ``role`` is the
        phase's row when the caller holds it, ``next_prior`` p(z | s') when it has it.

        a' and its charge are :meth:`next_behaviour`'s; the value is :func:`ensemble_target`, ``(B,)``, or with a
        quantile critic TQC's truncated atoms, ``(B, K (N - top_quantiles_to_drop_per_net))``. CrossQ's critic (no
        target network) is read here with its running statistics; its training target is :meth:`critic_loss`'s.
        """
        critic_target = self.critic_target
        nxt, charge = self.next_behaviour(next_obs, role if role is not None else self.policy.role, next_prior)
        if critic_target.n_quantiles > 1:  # TQC: (B, atoms), every member's quantiles pooled, the top ones dropped
            next_quantiles = critic_target.quantiles(next_obs, nxt.action)
            atoms = truncated_quantile_target(next_quantiles, self.top_quantiles_to_drop_per_net)
            column = discounts.unsqueeze(-1) if isinstance(discounts, th.Tensor) else discounts
            return soft_td_target(rewards.unsqueeze(-1), not_done.unsqueeze(-1), column, atoms, charge.unsqueeze(-1))
        members = sample_members(critic_target.n_critics, device=self.device)
        if nxt.q_values is not None:  # the gate already evaluated every target member at (s', a')
            q_next = nxt.q_values if members is None else nxt.q_values[members]
        else:
            q_next = critic_target(next_obs, nxt.action, members)
        return soft_td_target(rewards, not_done, discounts, ensemble_target(q_next), charge)

    def critic_loss(
        self,
        obs: th.Tensor,
        actions: th.Tensor,
        rewards: th.Tensor,
        not_done: th.Tensor,
        discounts: th.Tensor | float,
        next_obs: th.Tensor,
        role: PhaseRole,
        floor: th.Tensor | None = None,
        next_prior: tuple[th.Tensor, th.Tensor] | None = None,
    ) -> th.Tensor:
        """The shared critic's loss on a batch: SAC's squared error per member against :meth:`critic_target_values`,
        TQC's quantile Huber loss with a quantile critic, or CrossQ's: no target network, one forward over (s, a) and
        (s', a') together with the batch-renorm statistics moving, so they are the mixture's (CrossQ's argument).
        ``floor`` (``critic_mc_floor``) holds each row's target at or above it; ``next_prior``: p(z | s')."""
        critic = self.critic
        if critic.batch_renorm:
            nxt, charge = self.next_behaviour(next_obs, role, next_prior)
            critic.set_bn_training_mode(True)
            q_both = critic(th.cat([obs, next_obs]), th.cat([actions, nxt.action]))
            critic.set_bn_training_mode(False)
            current, q_next = q_both.split(obs.shape[0], dim=1)
            members = sample_members(critic.n_critics, device=self.device)
            q_next = q_next.detach() if members is None else q_next.detach()[members]
            target_q = soft_td_target(rewards, not_done, discounts, ensemble_target(q_next), charge)
            if floor is not None:
                target_q = monte_carlo_floor(target_q, floor)
            return critic_regression_loss(current, target_q)
        target_q = self.critic_target_values(rewards, not_done, discounts, next_obs, role, next_prior)
        if floor is not None:
            target_q = monte_carlo_floor(target_q, floor)
        if critic.n_quantiles > 1:
            return quantile_regression_loss(critic.quantiles(obs, actions), target_q)
        return critic_regression_loss(critic(obs, actions), target_q)

    def train(self, gradient_steps: int, batch_size: int = 64, update_actors: bool = True) -> None:
        """``gradient_steps`` SPAARS updates; what each step does in this phase is its row of the phase table.

        :param update_actors: ``False`` fits the critic alone (``critic_pretrain_steps`` on the offline data).
        """
        policy, critic, critic_target = self.policy, self.critic, self.critic_target
        policy.set_training_mode(True)
        optimizers = [self.actor.optimizer, critic.optimizer, policy.latent_actor.optimizer]
        optimizers += [o for o in (self.ent_coef_optimizer, self.latent_ent_coef_optimizer) if o is not None]
        optimizers += [policy.window_critic.optimizer] if policy.window_critic is not None else []
        self._update_learning_rate(optimizers)
        phase, role, k, quantile_critic = self.phase, policy.role, critic.n_critics, critic.n_quantiles > 1
        # alpha only moves between train() calls (the curriculum's callbacks): read it, and what follows from it, once.
        alpha = self.alpha
        anchor_w = anchor_weight(self.raw_anchor_coef, alpha, phase, self.raw_anchor_target, self.variant)
        critic_input = self.raw_critic_input if role.acts == "blend" else "raw"
        # Both holds move only in the callbacks between train() calls (a window's end, a phase change): read once.
        raw_holds, latent_holds = self.raw_holds_still, self.latent_holds_still
        with_features = role.needs_latent or role.intrinsic_reward  # Phase 3 reads neither pi_z nor RND
        logs: dict[str, list[float]] = {}

        def log(key: str, value: float | None) -> None:
            if value is not None:  # a fixed temperature has no loss
                logs.setdefault(key, []).append(value)

        for _ in range(gradient_steps):
            data, floor, frozen, rows = self.sample_batch(batch_size, with_features)
            obs, actions, next_obs = data.observations, data.actions, data.next_observations
            prior, next_prior, embedding = (frozen.prior, frozen.next_prior, frozen.embedding) if frozen else (None,) * 3
            rewards, not_done = data.rewards.squeeze(-1), 1.0 - data.dones.squeeze(-1)
            discounts = data.discounts.squeeze(-1) if data.discounts is not None else self.gamma

            # Phase 1's intrinsic reward: r + beta * r_int(s, z), RND over the state and the action's latent embedding.
            if role.intrinsic_reward and self.rnd_coef > 0:
                with th.no_grad():
                    rnd_x = policy.rnd_input(obs, actions, embedding)
                r_int, rnd_loss = policy.rnd.update(rnd_x)
                rewards = rewards + self.rnd_coef * r_int
                log("rnd_loss", rnd_loss)
                log("intrinsic_reward", float(r_int.mean()))

            # Shared critic: soft TD target from the phase's behaviour action at s', charged the density the table names.
            critic_loss = self.critic_loss(obs, actions, rewards, not_done, discounts, next_obs, role, floor, next_prior)
            critic.optimizer.zero_grad()
            critic_loss.backward()
            critic.optimizer.step()
            log("critic_loss", float(critic_loss.detach()))

            # Not the paper's (latent_critic="window"): Q_H(s, z) on the H-step chunks the batch's rows start.
            chunk = self.batch_chunks(rows)
            log("window_critic_loss", self.window_critic_step(obs, chunk, role, update_actors))

            # policy_delay holds back the SAC steps (they follow the critic); BC reads no critic and runs every update.
            sac_step = self._n_updates % self.policy_delay == 0
            if update_actors and (sac_step or role.raw_loss == "bc"):
                policy.critics_require_grad(False)  # the actors' losses need no gradient for the critics' parameters
                # pi_z: SAC in z-space through the frozen decoder, a = Dec(z, s), against the shared critic, or AWR on
                # the buffer's latents (latent_actor_loss); log_prob_z is log pi_z - log p with "prior_kl".
                trains_z = role.trains_latent and sac_step
                if trains_z and (self.target_latent_entropy is None or not latent_holds):
                    z, log_prob_z = policy.latent_actor.sample(obs.float(), prior=prior)  # decoded where a loss reads it
                    if self.target_latent_entropy is None:  # "prior": keep the exploration pi_z starts with
                        self.target_latent_entropy = float(-log_prob_z.detach().mean())
                if trains_z and not latent_holds:
                    assert self.target_latent_entropy is not None
                    coef_z, coef_z_loss = temperature_step(
                        self.log_latent_ent_coef, self.latent_ent_coef_optimizer, log_prob_z, self.target_latent_entropy
                    )
                    latent_loss = self.latent_loss(obs, actions, prior, embedding, chunk, coef_z, log_prob_z, z)
                    policy.latent_actor.optimizer.zero_grad()
                    latent_loss.backward()
                    policy.latent_actor.optimizer.step()
                    log("latent_actor_loss", float(latent_loss.detach()))
                    log("latent_ent_coef", float(coef_z))
                    log("latent_ent_coef_loss", coef_z_loss)

                if not raw_holds:  # handover_guard: pi_raw waits for the reference window
                    mean, log_std, dist_kwargs = self.actor.get_action_dist_params(obs)
                    if role.raw_loss == "bc":
                        # pi_raw: behaviour cloning on the same buffer (its mean), its std fitted by likelihood (bc_fit_std).
                        cloned = bc_loss(th.tanh(mean), self.bc_targets(obs, actions, prior))
                        raw_loss = cloned
                        if self.bc_fit_std:
                            raw_loss = raw_loss + bc_std_nll(mean, log_std, actions)
                        log("bc_loss", float(cloned.detach()))
                    else:
                        # pi_raw: SAC in action space against the shared critic (one forward gives the sample and the mean).
                        a_raw, log_prob_raw = self.actor.action_dist.log_prob_from_params(mean, log_std, **dist_kwargs)
                        coef, coef_loss = temperature_step(
                            self.log_ent_coef, self.ent_coef_optimizer, log_prob_raw, float(self.target_entropy)
                        )
                        a_z_fixed = None
                        if critic_input == "blend":
                            with th.no_grad():
                                a_z_fixed = policy.latent_action(obs, prior=prior)[2]
                        q_input = raw_actor_critic_input(a_raw, a_z_fixed, alpha, critic_input)
                        q_raw = critic(obs, q_input, sample_members(k, device=self.device))
                        raw_loss = sac_actor_loss(coef, log_prob_raw, actor_q_value(q_raw, k, quantile_critic))
                        # Not the paper's: the anchor toward Dec(pi_z(s), s), or toward the trailing or accepted target.
                        if anchor_w > 0:
                            anchor = anchor_penalty(th.tanh(mean), self.anchor_target(obs, prior, alpha), q_raw, anchor_w)
                            raw_loss = raw_loss + anchor
                            log("anchor_penalty", float(anchor.detach()))
                        log("ent_coef", float(coef))
                        log("ent_coef_loss", coef_loss)
                    self.actor.optimizer.zero_grad()
                    raw_loss.backward()
                    self.actor.optimizer.step()
                    log("actor_loss", float(raw_loss.detach()))
                policy.critics_require_grad(True)

            if critic_target is not critic and self._n_updates % self.target_update_interval == 0:
                policy.follow_critics(self.tau)
            self._n_updates += 1

        self.follow_trailing_average()
        self._record_update(logs, phase)

    def latent_loss(
        self,
        obs: th.Tensor,
        unit_actions: th.Tensor,
        prior: tuple[th.Tensor, th.Tensor] | None,
        embedding: th.Tensor | None,
        chunk: tuple[np.ndarray, np.ndarray] | None,
        temperature: th.Tensor,
        log_prob_z: th.Tensor,
        z: th.Tensor,
    ) -> th.Tensor:
        """pi_z's loss on a batch, by ``latent_actor_loss``: SAC's at its samples ``z`` (their ``log_prob_z``), read by
        the shared critic at ``Dec(z, s)`` or by the window critic at ``z`` (``latent_critic``), or AWR's on the
        buffer actions' latents, weighted by their advantage over pi_z's mode under the ensemble's mean. Those latents
        are the posterior means of the batch rows' H-step chunks (``chunk``, :meth:`batch_chunks`;
        :func:`~sb3_spaars.spaars.frozen_features.chunk_latents`); with H = 1, or where the chunks are unknown (a
        buffer the cache does not support), each step's own (``embedding`` when the cache has it)."""
        critic, policy = self.critic, self.policy
        window_critic = policy.window_critic
        if getattr(self, "latent_actor_loss", "sac") == "sac":  # a model saved before the setting: "sac"
            k = critic.n_critics
            if window_critic is not None:
                q_z = window_critic(obs, z, sample_members(k, device=self.device))
                return sac_actor_loss(temperature, log_prob_z, actor_q_value(q_z, k))
            q_z = critic(obs, policy.decode(z, obs.float()), sample_members(k, device=self.device))
            return sac_actor_loss(temperature, log_prob_z, actor_q_value(q_z, k, critic.n_quantiles > 1))
        buffer, skill_model = self.replay_buffer, policy.skill_model
        by_window = getattr(self, "latent_awr_advantage", "step") == "window"  # a model saved before it: "step"
        if by_window and chunk is None:
            raise ValueError(self.chunks_needed("latent_awr_advantage='window'", "latent_awr_advantage='step'"))
        with th.no_grad():
            if skill_model.horizon > 1 and chunk is not None:
                assert buffer is not None
                z_data = chunk_latents(skill_model, buffer, chunk, policy.to_env_scale)
            else:
                z_data = embedding if embedding is not None else policy.action_embedding(obs, unit_actions)
        log_prob, z_mode = policy.latent_actor.log_prob_and_mode(obs.float(), z_data, prior)
        with th.no_grad():
            if window_critic is not None:  # the chunk's own value against pi_z's decision, both under Q_H
                advantage = window_critic(obs, z_data).mean(0) - window_critic(obs, z_mode).mean(0)
            else:
                v_start = critic(obs, policy.decode(z_mode, obs.float())).mean(0)
                if by_window:
                    assert chunk is not None
                    advantage = self.chunk_advantage(chunk, v_start)
                else:
                    advantage = critic(obs, unit_actions).mean(0) - v_start
        return latent_awr_loss(log_prob, advantage, temperature)

    def batch_chunks(self, rows: np.ndarray | None) -> tuple[np.ndarray, np.ndarray] | None:
        """The H-step chunks the batch's buffer ``rows`` start (:func:`~sb3_spaars.spaars.frozen_features.chunk_rows`'
        rows and lengths; a chunk never runs from the offline rows into online ones, nor back), or ``None`` where no
        loss reads them (pi_z by SAC on the shared critic), the rows are unknown or the buffer is one the frozen-feature
        cache does not read."""
        buffer = self.replay_buffer
        read = self.policy.window_critic is not None or getattr(self, "latent_actor_loss", "sac") == "awr"
        if not read or rows is None or buffer is None or not FrozenFeatureCache.supports(buffer, self._vec_normalize_env):
            return None
        return chunk_rows(buffer, rows, self.policy.skill_model.horizon, self.offline_rows or ())

    @staticmethod
    def chunks_needed(setting: str, instead: str) -> str:
        """The error for a setting that reads each batch row's next H buffer rows on a buffer that cannot give them."""
        return (
            f"{setting} reads each batch row's next H rows of the buffer: it needs SB3's ReplayBuffer with one env, no "
            f"optimize_memory_usage and no VecNormalize, and frozen_feature_cache=True (or offline_ratio set); else use "
            f"{instead}."
        )

    @th.no_grad()
    def window_targets(self, chunk: tuple[np.ndarray, np.ndarray]) -> tuple[th.Tensor, th.Tensor]:
        """Each chunk's latent, the posterior mean of its own actions
        (:func:`~sb3_spaars.spaars.frozen_features.chunk_latents`, as SUPE relabels its offline windows), and the window
        critic's target for it,
        :func:`~sb3_spaars.spaars.equations.window_td_target` on the rewards the shared critic is fitted to
        (:meth:`critic_rewards`), with ``z' ~ pi_z`` at the state after the chunk and a random pair of target members."""
        policy, buffer = self.policy, self.replay_buffer
        window_target = policy.window_critic_target
        assert buffer is not None and window_target is not None
        index, lengths = chunk
        z_chunk = chunk_latents(policy.skill_model, buffer, chunk, policy.to_env_scale)
        steps = th.as_tensor(lengths, device=self.device)
        returns = window_return(self.critic_rewards(index.reshape(-1)).view(index.shape), steps, float(self.gamma))
        last = index[np.arange(len(index)), lengths - 1]
        end_obs = th.as_tensor(buffer.next_observations[last, 0], device=self.device).float()
        z_next, log_prob_next = policy.latent_actor.sample(end_obs)
        charge = self.log_latent_ent_coef.detach().exp() * log_prob_next
        members = sample_members(window_target.n_critics, device=self.device)
        next_value = ensemble_target(window_target(end_obs, z_next, members))
        return z_chunk, window_td_target(returns, steps, float(self.gamma), self.stored_not_done(last), next_value, charge)

    def window_critic_step(
        self, obs: th.Tensor, chunk: tuple[np.ndarray, np.ndarray] | None, role: PhaseRole, update_actors: bool
    ) -> float | None:
        """``latent_critic="window"``: one Adam step of the window critic wherever pi_z
        learns (``role``) and in critic pretraining (not ``update_actors``): Q_H's squared error per member at the
        batch's states ``obs`` and their chunks' latents against :meth:`window_targets`. The loss, or ``None``."""
        window_critic = self.policy.window_critic
        if window_critic is None or not (role.trains_latent or not update_actors):
            return None
        if chunk is None:
            raise ValueError(self.chunks_needed("latent_critic='window'", "latent_critic='shared'"))
        z_chunk, target = self.window_targets(chunk)
        loss = critic_regression_loss(window_critic(obs, z_chunk), target)
        window_critic.optimizer.zero_grad()
        loss.backward()
        window_critic.optimizer.step()
        return float(loss.detach())

    def stored_not_done(self, rows: np.ndarray) -> th.Tensor:
        """``1 - d`` of buffer ``rows``, ``(N,)``: a stored ``done`` is terminal unless its ``timeouts`` says the episode
        was cut, as SB3's batches read it (the offline data's timeouts are written whatever
        ``handle_timeout_termination``)."""
        buffer = self.replay_buffer
        assert buffer is not None
        terminal = buffer.dones[rows, 0] * (1.0 - buffer.timeouts[rows, 0])
        return th.as_tensor(1.0 - terminal, device=self.device, dtype=th.float32)

    @th.no_grad()
    def chunk_advantage(self, chunk: tuple[np.ndarray, np.ndarray], v_start: th.Tensor) -> th.Tensor:
        """``latent_awr_advantage="window"``: the :func:`~sb3_spaars.spaars.equations.window_advantage` of each chunk
        of ``chunk`` (:func:`~sb3_spaars.spaars.frozen_features.chunk_rows`' rows and lengths), on the rewards the
        critic is fitted to (:meth:`critic_rewards`) and the charges and behaviour of its soft target at each next
        state (:meth:`next_behaviour`); ``v_start`` is V at the chunks' first rows; ``1 - d`` at a chunk's end is
        :meth:`stored_not_done`'s."""
        buffer, policy, critic = self.replay_buffer, self.policy, self.critic
        assert buffer is not None
        index, lengths = chunk
        batch = np.arange(len(index))
        rewards = self.critic_rewards(index.reshape(-1)).view(index.shape)
        next_obs = th.as_tensor(buffer.next_observations[index.reshape(-1), 0], device=self.device).float()
        nxt, charge = self.next_behaviour(next_obs, policy.role)
        last = batch * index.shape[1] + lengths - 1  # the chunk's last row, in the flattened index
        q_end = critic(next_obs[last], nxt.action[last]).mean(0)
        not_done = self.stored_not_done(index[batch, lengths - 1]).to(q_end.dtype)
        charges = charge.view(index.shape).to(q_end.dtype)
        steps = th.as_tensor(lengths, device=self.device)
        return window_advantage(rewards.to(q_end.dtype), charges, steps, float(self.gamma), v_start, q_end, not_done)

    @th.no_grad()
    def critic_rewards(self, rows: np.ndarray) -> th.Tensor:
        """The rewards the critic is fitted to at buffer ``rows``, ``(N,)``, without training anything: the stored
        reward, the labeller's label on offline rows (``offline_reward="optimistic"``), plus ``rnd_coef`` times RND's
        bonus in a phase with the intrinsic reward. Labeller and RND score the rows as they are now, after this update's
        steps (a batch's own rewards were scored before them). The labels are a fitted labeller's wherever pi_z trains:
        ``"optimistic"`` needs ``offline_ratio``, so every batch after the first rollout has online rows to fit it on.
        Before any online row exists (critic pretraining) the offline rows keep the dataset's rewards, as
        :meth:`relabel_offline` leaves a batch without online rows."""
        buffer, policy = self.replay_buffer, self.policy
        assert buffer is not None
        obs = th.as_tensor(buffer.observations[rows, 0], device=self.device).float()
        actions = th.as_tensor(buffer.actions[rows, 0], device=self.device)
        rewards = th.as_tensor(buffer.rewards[rows, 0], device=self.device).float()
        offline_rows = self.offline_rows
        if self.labeller is not None and offline_rows is not None and buffer.size() > offline_rows[1] - offline_rows[0]:
            offline = th.as_tensor(self.offline_mask(rows), device=self.device)
            if offline.any():
                rewards[offline] = self.labeller.label(obs[offline], actions[offline]).view(-1).float()
        if policy.role.intrinsic_reward and self.rnd_coef > 0:
            rewards = rewards + self.rnd_coef * policy.rnd.bonus(policy.rnd_input(obs, actions))
        return rewards

    def follow_trailing_average(self) -> None:
        """``raw_anchor_target="trailing"``: pi_bar takes a Polyak step toward pi_raw for the env steps since its last
        one (:func:`~sb3_spaars.spaars.equations.trailing_rate`), once per ``train`` call from Phase 2 on."""
        if self.phase >= 2 and self.raw_anchor_target == "trailing" and self.policy.trailing_actor is not None:
            self.policy.trail_raw(trailing_rate(self.num_timesteps - self.trailing_since, self.alpha_steps))
            self.trailing_since = self.num_timesteps

    @th.no_grad()
    def anchor_target(self, obs: th.Tensor, prior: tuple[th.Tensor, th.Tensor] | None, alpha: float) -> th.Tensor:
        """Where ``raw_anchor_coef``'s anchor pulls pi_raw's mean: Dec(pi_z(s), s) at pi_z's mode (``"latent_actor"``),
        or (``"trailing"``) the executed blend with pi_raw replaced by pi_bar, its slow average: at alpha = 0 the latent
        actor, at alpha = 1 pi_raw's own recent past (PROTO's iterative regularisation; Phase 3 reads no pi_z); with
        ``"accepted"``, pi_bar is the hand-over guard's accepted pi_raw."""
        if self.raw_anchor_target != "latent_actor":
            reference = self.policy.trailing_actor if self.raw_anchor_target == "trailing" else self.policy.accepted_actor
            assert reference is not None
            a_bar = reference(obs.float(), deterministic=True)
            if alpha >= 1.0:
                return a_bar
        a_z = self.policy.latent_action(obs, deterministic=True, prior=prior)[2]
        return a_z if self.raw_anchor_target == "latent_actor" else blend_action(a_z, a_bar, alpha)

    def sample_batch(
        self, batch_size: int, with_features: bool = True
    ) -> tuple[ReplayBufferSamples, th.Tensor | None, FrozenFeatures | None, np.ndarray | None]:
        """One training batch: uniform over the buffer, or split between offline and online rows (``offline_ratio``,
        :func:`~sb3_spaars.common.offline_buffer.batch_indices`); with ``critic_mc_floor`` each row's Monte Carlo
        floor (``-inf`` on online rows), else ``None``; and the rows' :class:`FrozenFeatures` where the cache holds
        (``frozen_feature_cache``) and ``with_features`` asks for them (the phase reads pi_z or RND), else ``None``.
        With ``offline_reward="optimistic"`` the offline rows carry :meth:`relabel_offline`'s labels, which takes one step
        of the labeller on the batch's online rows: each call trains it. Last, the batch's buffer rows (``None`` when
        the buffer class drew them)."""
        buffer, env = self.replay_buffer, self._vec_normalize_env
        assert buffer is not None
        cache = with_features and self.frozen_feature_cache and FrozenFeatureCache.supports(buffer, env)
        if not cache and not self.critic_mc_floor and (self.offline_ratio is None or self.offline_rows is None):
            return buffer.sample(batch_size, env=env), None, None, None  # the paper's buffer, whatever its class
        rows = batch_indices(buffer, batch_size, self.offline_rows, self.offline_ratio)  # uniform: SB3's own draw
        floor = th.as_tensor(self.mc_floor()[rows], device=self.device) if self.critic_mc_floor else None
        frozen = self.frozen_features.lookup(buffer, rows) if cache else None
        data = buffer._get_samples(rows, env=env)
        if self.labeller is not None and self.offline_rows is not None:
            data = self.relabel_offline(data, self.offline_mask(rows))
        return data, floor, frozen, rows

    def offline_mask(self, rows: np.ndarray) -> np.ndarray:
        """Which buffer ``rows`` hold the offline dataset (``offline_rows``)."""
        assert self.offline_rows is not None
        return (rows >= self.offline_rows[0]) & (rows < self.offline_rows[1])

    def relabel_offline(self, data: ReplayBufferSamples, offline: np.ndarray) -> ReplayBufferSamples:
        """``offline_reward="optimistic"``: fit the labeller on the batch's online rows, then give its ``offline`` rows
        (a ``(B,)`` mask) the optimistic label in place of the dataset's reward. A batch with no online row (before the
        first rollout, critic pretraining included) keeps the dataset's rewards."""
        assert self.labeller is not None
        if offline.all() or not offline.any():
            return data
        online = th.as_tensor(~offline, device=self.device)
        obs, actions = data.observations, data.actions
        reward_loss, rnd_loss = self.labeller.fit(obs[online], actions[online], data.rewards[online])
        self.logger.record("train/reward_model_loss", reward_loss)
        self.logger.record("train/offline_rnd_loss", rnd_loss)
        rewards = data.rewards.clone()
        rewards[~online] = self.labeller.label(obs[~online], actions[~online]).to(rewards.dtype)  # the offline rows only
        return data._replace(rewards=rewards)

    @property
    def frozen_features(self) -> FrozenFeatureCache:
        """The buffer rows' frozen-skill-model features (``frozen_feature_cache``), made on first use, not saved."""
        if self._frozen_features is None:
            self._frozen_features = FrozenFeatureCache(self.policy.skill_model, self.policy.action_embedding)
        return self._frozen_features

    def mc_floor(self) -> np.ndarray:
        """``critic_mc_floor``'s floor for every buffer row, computed from the buffer the first time it is needed."""
        buffer = self.replay_buffer
        if self._mc_floor is None or len(self._mc_floor) != buffer.buffer_size:  # type: ignore[union-attr]
            if self.offline_rows is None:
                raise ValueError(
                    "critic_mc_floor=True floors the targets of the dataset's transitions, and this model's buffer holds "
                    "none: pass offline_data=True (or a dataset), or set critic_mc_floor=False."
                )
            if type(buffer) is not ReplayBuffer or self._vec_normalize_env is not None:
                raise ValueError(
                    "critic_mc_floor=True reads the dataset's returns from SB3's ReplayBuffer with raw rewards; this "
                    f"model has a {type(buffer).__name__}{' under VecNormalize' if self._vec_normalize_env else ''}: "
                    "use the default replay_buffer_class without VecNormalize, or set critic_mc_floor=False."
                )
            if buffer.full and buffer.pos > self.offline_rows[0]:
                raise ValueError(
                    "critic_mc_floor=True: online transitions have overwritten the dataset's rows since the floor was "
                    "last computed (the buffer wrapped around); make buffer_size hold the dataset and every online step."
                )
            self._mc_floor = offline_returns(buffer, self.offline_rows, self.gamma)
        return self._mc_floor

    @th.no_grad()
    def bc_targets(self, obs: th.Tensor, actions: th.Tensor, prior: tuple[th.Tensor, th.Tensor] | None = None) -> th.Tensor:
        """What Phase 1's BC regresses pi_raw's mean onto at the batch's states (``bc_target``)."""
        if self.bc_target == "buffer":
            return actions
        return self.policy.latent_action(obs, deterministic=True, prior=prior)[2]

    def _record_update(self, logs: dict[str, list[float]], phase: int) -> None:
        """Log one ``train`` call's losses and the rollouts' statistics since the last one; the BC loss's EMA is what
        Phase 1's exit test reads."""
        if "bc_loss" in logs:
            bc = float(np.mean(logs["bc_loss"]))
            self.bc_loss_ema = bc if self.bc_loss_ema is None else 0.99 * self.bc_loss_ema + 0.01 * bc
            self.logger.record("spaars/bc_loss_ema", self.bc_loss_ema)
        for key, values in logs.items():
            self.logger.record(f"train/{key}", float(np.mean(values)))
        for key, values in self._rollout_stats.items():
            if key == "a_exploit" and values:
                self.logger.record("spaars/a_exploit_mean", float(np.mean(values)))
                self.logger.record("spaars/a_exploit_min", float(np.min(values)))
                self.logger.record("spaars/a_exploit_max", float(np.max(values)))
            elif values:
                self.logger.record(f"spaars/{key}", float(np.mean(values)))
        self._rollout_stats = {}
        self.logger.record("spaars/phase", phase)
        self.logger.record("spaars/alpha", self.alpha)
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
