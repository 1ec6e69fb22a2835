"""The SPAARS curriculum as SB3 callbacks: the RND plateau detector (Definition 1), the alpha schedule, the gate's lockout,
and (not in the paper) pi_z's KL budget.

The state they drive (phase, alpha, the detector's moving average) lives on the model, so ``SPAARS.save`` keeps it
and a loaded model resumes where it stopped; ``SPAARS.learn`` adds these callbacks itself. They see the model only
through :class:`CurriculumHost`, the part of ``SPAARS``'s public interface a curriculum needs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple, Protocol

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from sb3_spaars.spaars.equations import (
    alpha_schedule,
    latent_kl_budget,
    latent_kl_trust_region,
    phase1_exit,
    rnd_plateau,
    trust_region_passes,
)


@dataclass
class RNDPlateauDetector:
    """Exponential moving average of the episodic intrinsic reward, and Definition 1 over a window of W episodes.

    The episodic value is the episode's *mean* per-step RND error: a sum would grow with episode length, which
    changes as the agent improves, and read as novelty.

    :param tau: relative-change threshold (paper: 0.01).
    :param window: W, in episodes.
    :param ema_coef: weight of the old average in each update.
    """

    tau: float = 0.01
    window: int = 20
    ema_coef: float = 0.9
    ema: float | None = None
    history: list[float] = field(default_factory=list)

    def add_episode(self, episodic_intrinsic: float) -> None:
        value = float(episodic_intrinsic)
        self.ema = value if self.ema is None else self.ema_coef * self.ema + (1.0 - self.ema_coef) * value
        self.history.append(self.ema)
        # Only the last W + 1 averages are ever compared.
        del self.history[: -(self.window + 1)]

    @property
    def plateaued(self) -> bool:
        if len(self.history) <= self.window:
            return False
        return rnd_plateau(self.history[-1], self.history[-1 - self.window], self.tau)

    @property
    def relative_change(self) -> float | None:
        """Definition 1's statistic ``|r(T) - r(T - W)| / |r(T - W)|`` now (``None`` before W + 1 episodes), for logs."""
        if len(self.history) <= self.window or self.history[-1 - self.window] == 0.0:
            return None
        before = self.history[-1 - self.window]
        return abs(self.history[-1] - before) / abs(before)


# ReturnWindows(early_pass=True): the fewest episodes whose spread a window reads before the window is full, and the
# standard errors of the difference by which their mean must then clear the reference.
EARLY_PASS_EPISODES = 3
EARLY_PASS_SE = 2.0


class WindowVerdict(NamedTuple):
    """A window of returns, decided: ``passed`` its test, its ``mean``, the ``margin`` it was allowed (``reference``:
    it was the first window, which sets the reference and passes; ``episodes``: how many it read, fewer than the
    window for an early pass)."""

    passed: bool
    mean: float
    margin: float
    reference: bool
    episodes: int = 0


@dataclass
class ReturnWindows:
    """Not in the paper: the evidence safe policy improvement reads, finished episodes' returns in windows of
    ``window``, each window's mean tested against the first window's (the reference,
    :func:`~sb3_spaars.spaars.equations.trust_region_passes`): no worse unless by more than ``tolerance`` standard
    errors of the difference of the two means.

    With ``evidence="mode"`` every env alternates its episodes between the policy's usual samples and *probes*,
    episodes it plays by its mode (the policy that is evaluated); only the probes' returns are evidence (both kinds
    are stored and trained on). A sampled policy's returns can hold while its mode collapses, since the noise carries
    the policy off the states where the mode fails.

    :param window: episodes per decision (probe episodes with ``evidence="mode"``).
    :param tolerance: in standard errors; 0 passes only a mean at least the reference's.
    :param evidence: whose returns decide: ``"training"`` (every episode) or ``"mode"`` (the probes).
    :param ratchet: a window that passes becomes the reference (its mean and standard error): each candidate is then
        tested against the last accepted one's own return, not against the first window's.
    :param early_pass: a window after the reference passes before it is full, from its ``EARLY_PASS_EPISODES``-th
        episode on, once its mean clears the reference by ``EARLY_PASS_SE`` standard errors of the difference
        (evidence that the candidate is better, where the full window's test asks for no evidence that it is worse);
        a window that never clears it is decided at its end as before. A candidate far better than the reference
        is then accepted after a few episodes instead of a whole window.
    """

    window: int = 10
    tolerance: float = 0.0
    evidence: str = "training"
    ratchet: bool = False
    early_pass: bool = False
    probing: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))  # per env: this episode is a probe
    reference_se: float = 0.0
    reference: float | None = None
    returns: list[float] = field(default_factory=list)
    decisions: int = 0  # windows decided after the reference
    failures: int = 0  # of which failed the test
    early_passes: int = 0  # of which passed before they were full

    def probe_mask(self, n_envs: int) -> np.ndarray | None:
        """Which envs' current episodes play by the mode (``None``: none, or ``evidence="training"``)."""
        if self.evidence != "mode":
            return None
        if self.probing.shape != (n_envs,):  # a first rollout, or another number of envs: start with sampled episodes
            self.probing = np.zeros(n_envs, dtype=bool)
        return self.probing if self.probing.any() else None

    def counts(self, env: int) -> bool:
        """Whether the episode env ``env`` just ended is evidence (every episode, or a probe with ``"mode"``)."""
        return self.evidence != "mode" or (env < len(self.probing) and bool(self.probing[env]))

    def end_episodes(self, dones: np.ndarray) -> None:
        """With ``"mode"``, each env that ended an episode plays its next one the other way."""
        if self.evidence == "mode" and self.probing.shape == dones.shape:
            self.probing = np.where(dones, ~self.probing, self.probing)

    def restart(self) -> None:
        """Forget the reference and the open window: the next window measures a new reference."""
        self.reference, self.reference_se, self.returns = None, 0.0, []

    def add_return(self, episode_return: float) -> WindowVerdict | None:
        """Count one episode of evidence; at a window's end, its verdict (``None`` mid-window)."""
        self.returns.append(float(episode_return))
        episodes = len(self.returns)
        full = episodes >= self.window
        if not full and not (self.early_pass and self.reference is not None and episodes >= EARLY_PASS_EPISODES):
            return None
        mean = float(np.mean(self.returns))
        se = float(np.std(self.returns, ddof=1) / np.sqrt(episodes)) if episodes > 1 else 0.0
        if self.reference is None:
            self.returns = []
            self.reference, self.reference_se = mean, se
            return WindowVerdict(True, mean, 0.0, True, episodes)
        spread = float(np.hypot(se, self.reference_se))
        # Full: no evidence that the candidate is worse. Early: evidence that it is better (the margin counts against it).
        margin = self.tolerance * spread if full else -EARLY_PASS_SE * spread
        passed = trust_region_passes(mean, self.reference, margin)
        if not full and not passed:  # the window goes on
            return None
        self.returns = []
        if passed and self.ratchet:
            self.reference, self.reference_se = mean, se
        self.decisions += 1
        self.failures += int(not passed)
        self.early_passes += int(not full)
        return WindowVerdict(passed, mean, margin, False, episodes)


@dataclass
class LatentKLTrustRegion(ReturnWindows):
    """Not in the paper (``latent_kl_ramp="returns"``): pi_z's KL(pi_z || p) budget, widened and narrowed by Phase 1's
    own returns (:func:`~sb3_spaars.spaars.equations.latent_kl_trust_region`), read in :class:`ReturnWindows`.

    The budget starts at the KL pi_z starts with (measured on the first update's batch), or at the cap if that is
    lower, and never goes below its start; the first window at that budget sets the reference return; each later
    window moves the budget by ``factor`` (PPO's adaptive-KL step), up to the model's ``latent_target_kl``: up unless
    the window fails its test. With ``evidence="mode"`` (not in the paper) the probes are pi_z's mode's episodes.

    :param factor: the multiplicative step.
    """

    factor: float = 1.5
    budget: float | None = None
    floor: float | None = None

    def start(self, kl: float, ceiling: float) -> None:
        self.budget = self.floor = min(float(kl), ceiling)

    def add_episode(self, episode_return: float, ceiling: float) -> bool | None:
        """Count one episode of evidence; at a window's end, move the budget. Returns whether the window passed the
        test (the reference window passes), or ``None`` mid-window."""
        assert self.budget is not None and self.floor is not None, "start() the region at pi_z's first KL"
        verdict = self.add_return(episode_return)
        if verdict is None:
            return None
        if not verdict.reference:
            assert self.reference is not None
            self.budget = latent_kl_trust_region(
                self.budget, verdict.mean, self.reference, self.floor, ceiling, self.factor, verdict.margin
            )
        return verdict.passed


class CurriculumHost(Protocol):
    """What the curriculum callbacks read and call on the model (``SPAARS`` provides it)."""

    num_timesteps: int
    plateau_detector: RNDPlateauDetector
    bc_loss_ema: float | None
    epsilon_bc: float
    max_phase1_steps: int
    alpha_steps: int
    alpha_kind: str
    warmup_steps: int
    rnd_episode_sum: np.ndarray
    rnd_episode_len: np.ndarray
    latent_kl_ramp: str | bool
    latent_kl_rollback: bool
    kl_trust_region: LatentKLTrustRegion
    handover_guard: bool
    handover_guard_scope: str
    handover_windows: ReturnWindows
    target_latent_entropy: float | None

    @property
    def phase(self) -> int: ...

    @property
    def alpha(self) -> float: ...

    @property
    def phase_start(self) -> int: ...

    @property
    def latent_on_trial(self) -> bool: ...

    def set_alpha(self, alpha: float) -> None: ...

    def start_phase(self, phase: int, reason: str) -> None: ...

    def intrinsic_errors(self, unit_actions: np.ndarray) -> np.ndarray: ...

    def target_kl(self) -> float: ...

    def trust_region_decided(self, passed: bool) -> None: ...

    def guarded_alpha(self) -> float: ...

    def handover_decided(self, verdict: WindowVerdict) -> None: ...


class RNDPlateauCallback(BaseCallback):
    """Feeds each finished episode's mean RND error to the model's detector and ends Phase 1
    (:func:`~sb3_spaars.spaars.equations.phase1_exit`)."""

    model: CurriculumHost  # type: ignore[assignment]

    def _on_step(self) -> bool:
        model = self.model
        if model.phase != 1:
            return True
        episode_sum, episode_len = model.rnd_episode_sum, model.rnd_episode_len  # updated in place
        episode_sum += model.intrinsic_errors(self.locals["buffer_actions"])
        episode_len += 1
        for i, done in enumerate(self.locals["dones"]):
            if done:
                model.plateau_detector.add_episode(episode_sum[i] / max(1.0, episode_len[i]))
                episode_sum[i] = episode_len[i] = 0.0
        detector = model.plateau_detector
        if detector.ema is not None:
            self.logger.record("spaars/rnd_ema", detector.ema)
        steps_in_phase = model.num_timesteps - model.phase_start
        reason = phase1_exit(detector.plateaued, model.bc_loss_ema, model.epsilon_bc, steps_in_phase, model.max_phase1_steps)
        if reason is not None:
            model.start_phase(2, reason)
        return True


def episode_return(info: dict, what: str) -> float:
    """The return of the episode that ``info`` ends, from SB3's Monitor; a clear error when the env has none."""
    if "episode" not in info:
        raise RuntimeError(
            f"{what} reads each finished episode's return from SB3's Monitor (info['episode']), and this env gives none: "
            "wrap it in stable_baselines3.common.monitor.Monitor (or a VecEnv in VecMonitor)."
        )
    return float(info["episode"]["r"])


class AlphaScheduleCallback(BaseCallback):
    """Sets alpha on the schedule during Phase 2 and enters Phase 3 when it reaches 1 (schedule variant only); with
    ``handover_guard`` (not in the paper) alpha follows the guard's ramp, fed each finished probe's return."""

    model: CurriculumHost  # type: ignore[assignment]

    def _on_step(self) -> bool:
        model = self.model
        if model.phase >= 2 and model.handover_guard:
            windows = model.handover_windows
            for i, (done, info) in enumerate(zip(self.locals["dones"], self.locals["infos"], strict=True)):
                if done and windows.counts(i):
                    verdict = windows.add_return(episode_return(info, "handover_guard"))
                    if verdict is not None:
                        model.handover_decided(verdict)
        if model.phase == 2:
            if model.handover_guard:  # Phase 3 comes from the guard's verdict at alpha = 1
                if model.handover_guard_scope == "training":  # "predict": training's gate stays at alpha = 1
                    model.set_alpha(model.guarded_alpha())
                return True
            model.set_alpha(alpha_schedule(model.num_timesteps, model.phase_start, model.alpha_steps, model.alpha_kind))
            if model.alpha >= 1.0:
                model.start_phase(3, "alpha reached 1")
        return True


class GateLockoutCallback(BaseCallback):
    """The gate variant's warm-up lockout: pi_z alone drives for ``warmup_steps``, then the gate decides."""

    model: CurriculumHost  # type: ignore[assignment]

    def _on_step(self) -> bool:
        if self.model.phase == 1 and self.model.num_timesteps >= self.model.warmup_steps:
            self.model.start_phase(2, f"warm-up lockout of {self.model.warmup_steps} steps over")
        return True


class LatentKLBudgetCallback(BaseCallback):
    """Not in the paper: sets the KL(pi_z || p) that ``"prior_kl"``'s temperature steers toward at every env step,
    linear in the env steps (``latent_kl_ramp="linear"``) or by the trust region on Phase 1's returns
    (``"returns"``, fed each finished training episode's return while pi_z alone acts, and in the gate's phase with
    ``gate_latent="guarded"``)."""

    model: CurriculumHost  # type: ignore[assignment]

    def _on_step(self) -> bool:
        model = self.model
        if model.latent_kl_ramp == "returns":
            region = model.kl_trust_region
            if region.budget is None:
                if model.target_latent_entropy is None:  # pi_z's first update has not measured its KL yet
                    return True
                region.start(-model.target_latent_entropy, model.target_kl())
            if model.latent_on_trial:
                for i, (done, info) in enumerate(zip(self.locals["dones"], self.locals["infos"], strict=True)):
                    if done and region.counts(i):  # the finished episode's extrinsic return
                        what = "latent_kl_ramp='returns' (or use 'linear')"
                        passed = region.add_episode(episode_return(info, what), model.target_kl())
                        if passed is not None:
                            model.trust_region_decided(passed)
            assert region.budget is not None
            budget = region.budget
        else:  # "linear"
            budget = latent_kl_budget(model.target_kl(), model.num_timesteps, model.max_phase1_steps)
        model.target_latent_entropy = -budget
        self.logger.record("spaars/latent_target_kl", budget)
        return True
