"""SAC's automatic temperature, shared by every actor trained with an entropy bonus here."""

from __future__ import annotations

import torch as th


def temperature_step(
    log_coef: th.Tensor, optimizer: th.optim.Optimizer | None, log_prob: th.Tensor, target_entropy: float
) -> tuple[th.Tensor, float | None]:
    """One step of SAC's temperature loss ``-log(alpha) (log pi + H_target)``, or none for a fixed temperature.

    :param log_coef: the learned log-temperature (a fixed one when ``optimizer`` is ``None``).
    :param optimizer: its optimizer.
    :param log_prob: the actor's log-probabilities of its sampled actions (detached here).
    :param target_entropy: the entropy the temperature steers toward.
    :return: the temperature after this step (detached), and the loss (``None`` when fixed).
    """
    if optimizer is None:
        return log_coef.detach().exp(), None
    loss = -(log_coef * (log_prob.detach() + target_entropy)).mean()
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()
    return log_coef.detach().exp(), float(loss.detach())
