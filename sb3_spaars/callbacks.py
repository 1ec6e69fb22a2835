"""The SPAARS curriculum as SB3 callbacks: the RND plateau detector (Definition 1) and the alpha schedule.

The state they drive (phase, alpha, the detector's moving average) lives on the model, so ``SPAARS.save``
keeps it and a loaded model resumes where it stopped; ``SPAARS.learn`` adds both callbacks itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

if TYPE_CHECKING:
    from sb3_spaars.spaars.spaars import SPAARS


def rnd_plateau(ema_now: float, ema_before: float, tau: float) -> bool:
    """Definition 1: ``|r_int(T) - r_int(T - W)| / |r_int(T - W)| < tau``."""
    if ema_before == 0.0:
        return ema_now == 0.0
    return abs(ema_now - ema_before) / abs(ema_before) < tau


ALPHA_KINDS = ("linear", "cosine")


def alpha_schedule(step: int, start: int, length: int, kind: str = "linear") -> float:
    """Phase 2's mixing weight: 0 at ``start``, 1 after ``length`` more steps.

    :param step: current env step.
    :param start: env step at which Phase 2 began.
    :param length: ramp length in env steps.
    :param kind: ``"linear"`` or ``"cosine"`` (smooth at both ends).
    """
    if length <= 0:
        return 1.0
    progress = min(1.0, max(0.0, (step - start) / length))
    if kind == "linear":
        return progress
    if kind == "cosine":
        return 0.5 * (1.0 - math.cos(math.pi * progress))
    raise ValueError(f"Unknown alpha schedule '{kind}'; choose one of {ALPHA_KINDS}.")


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


class RNDPlateauCallback(BaseCallback):
    """Feeds each finished episode's mean RND error to the model's detector and ends Phase 1.

    Phase 1 ends when the detector has plateaued *and* the BC loss is below ``epsilon_bc``, or after
    ``max_phase1_steps`` env steps whatever the signals say.
    """

    model: SPAARS

    def _init_callback(self) -> None:
        self._episode_sum = np.zeros(self.training_env.num_envs)
        self._episode_len = np.zeros(self.training_env.num_envs)

    def _on_step(self) -> bool:
        model = self.model
        if model.phase != 1:
            return True
        with th.no_grad():
            obs = model.policy.obs_to_tensor(model._last_obs)[0]
            actions = th.as_tensor(self.locals["buffer_actions"], device=model.device, dtype=th.float32)
            errors = model.policy.rnd.prediction_error(model.policy.rnd_input(obs, actions)).cpu().numpy()
        self._episode_sum += errors
        self._episode_len += 1
        for i, done in enumerate(self.locals["dones"]):
            if done:
                model.plateau_detector.add_episode(self._episode_sum[i] / max(1.0, self._episode_len[i]))
                self._episode_sum[i] = self._episode_len[i] = 0.0
        detector = model.plateau_detector
        if detector.ema is not None:
            self.logger.record("spaars/rnd_ema", detector.ema)
        bc_ok = model.bc_loss_ema is not None and model.bc_loss_ema < model.epsilon_bc
        if (detector.plateaued and bc_ok) or model.num_timesteps - model.phase_start >= model.max_phase1_steps:
            reason = "RND plateau and BC loss below epsilon_BC" if detector.plateaued and bc_ok else "max_phase1_steps"
            model.start_phase(2, reason)
        return True


class AlphaScheduleCallback(BaseCallback):
    """Sets alpha on the schedule during Phase 2 and enters Phase 3 when it reaches 1 (schedule variant only)."""

    model: SPAARS

    def _on_step(self) -> bool:
        model = self.model
        if model.phase == 2:
            model.set_alpha(alpha_schedule(model.num_timesteps, model.phase_start, model.alpha_steps, model.alpha_kind))
            if model.alpha >= 1.0:
                model.start_phase(3, "alpha reached 1")
        return True


class GateLockoutCallback(BaseCallback):
    """The gate variant's warm-up lockout: pi_z alone drives for ``warmup_steps``, then the gate decides."""

    model: SPAARS

    def _on_step(self) -> bool:
        if self.model.phase == 1 and self.model.num_timesteps >= self.model.warmup_steps:
            self.model.start_phase(2, f"warm-up lockout of {self.model.warmup_steps} steps over")
        return True


class GateRate:
    """The fraction of gate decisions that chose pi_raw since the previous :meth:`read` (NaN when there were none)."""

    def __init__(self) -> None:
        self.last = np.zeros(2, dtype=np.int64)

    def read(self, model: object) -> float:
        tally = getattr(model, "gate_tally", None)
        if tally is None:
            return float("nan")
        fired, decisions = tally - self.last
        self.last = tally.copy()
        return float(fired / decisions) if decisions else float("nan")


INTERNALS_COLUMNS = ("step", "phase", "alpha", "gate_fire_rate")


class InternalsCSVCallback(BaseCallback):
    """Writes SPAARS's phase, alpha and gate firing rate to a CSV every ``every`` env steps (what ``sb3_spaars.plot`` draws).

    :param path: the CSV file (overwritten when training starts).
    :param every: env steps between rows.
    """

    def __init__(self, path: str, every: int = 1000) -> None:
        super().__init__()
        self.path, self.every, self.gate_rate = path, every, GateRate()

    def _on_training_start(self) -> None:
        with open(self.path, "w") as f:
            f.write(",".join(INTERNALS_COLUMNS) + "\n")

    def _on_step(self) -> bool:
        if self.num_timesteps % self.every == 0:
            model = self.model
            row = (self.num_timesteps, getattr(model, "phase", ""), getattr(model, "alpha", ""), self.gate_rate.read(model))
            with open(self.path, "a") as f:
                f.write(",".join(str(v) for v in row) + "\n")
        return True
