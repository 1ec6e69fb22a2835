"""This project's IQL with its floating-point operations in d3rlpy's order, the same mathematics otherwise.

``benchmarks.peer_lockstep`` shows that under :func:`d3rlpy_float_order` this IQL's update is d3rlpy's bit for bit on
the same batches from the same weights; ``benchmarks.peer``'s arm ``sb3_spaars_d3rlpy_float_order`` trains with it on,
so that what is left between that arm and d3rlpy's runs is the random streams (initial weights, batches) alone.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any
from unittest import mock

import torch as th

import sb3_spaars.iql.iql as iql_module
from sb3_spaars.common.ensemble import EnsembleCritic
from sb3_spaars.iql import IQL


@contextlib.contextmanager
def d3rlpy_float_order() -> Iterator[None]:
    """This project's IQL with its floating-point operations in d3rlpy's order; the same mathematics (the critic
    loss without 0.5 differs only through Adam's epsilon)."""

    def quantiles(self: EnsembleCritic, obs: th.Tensor, actions: th.Tensor, members: Any = None) -> th.Tensor:
        x0, last, out = th.cat([obs.float(), actions.float()], dim=-1), len(self.weights) - 1, []
        for k in range(self.n_critics):
            x = x0
            for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
                x = th.nn.functional.linear(x, w[k].T, b[k].reshape(-1))
                x = th.relu(x) if i < last else x
            out.append(x)
        return th.stack(out)

    def td_target(self: IQL, rewards: th.Tensor, not_done: th.Tensor, next_obs: th.Tensor) -> th.Tensor:
        return rewards + self.gamma * self.value(next_obs).squeeze(-1) * not_done

    def critic_loss(q: th.Tensor, y: th.Tensor) -> th.Tensor:
        total = th.tensor(0.0)
        for member in q:
            total += th.nn.functional.mse_loss(member, y, reduction="none").mean()
        return total

    def polyak(params: Any, targets: Any, tau: float) -> None:
        with th.no_grad():
            for p, t in zip(params, targets, strict=True):
                t.data.mul_(1 - tau)
                t.data.add_(tau * p.data)

    with (
        mock.patch.object(EnsembleCritic, "quantiles", quantiles),
        mock.patch.object(IQL, "td_target", td_target),
        mock.patch.object(iql_module, "critic_regression_loss", critic_loss),
        mock.patch.object(iql_module, "polyak_update", polyak),
    ):
        yield
