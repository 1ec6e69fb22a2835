"""SB3 callbacks for SPAARS's internals in run folders (the curriculum's own callbacks are
:mod:`sb3_spaars.spaars.curriculum`)."""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

# Models saved before the curriculum moved to sb3_spaars.spaars.curriculum pickled their detector under this module.
from sb3_spaars.spaars.curriculum import RNDPlateauDetector  # noqa: F401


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
