"""An ensemble of K Q-networks evaluated in one batched pass, scalar or quantile (TQC's distributional critic)."""

from __future__ import annotations

import itertools
import math

import torch as th
from sb3_contrib.common.torch_layers import BatchRenorm1d
from torch import nn
from torch.autograd.function import once_differentiable


class EnsembleCritic(nn.Module):
    """K Q-networks Q_k(s, a) with stacked weights (no Python loop over members).

    :param obs_dim: observation size.
    :param action_dim: action size.
    :param n_critics: K.
    :param net_arch: hidden sizes of each member.
    :param layer_norm: LayerNorm after every hidden layer (RLPD's critic), each member with its own affine.
    :param activation_fn: the hidden layers' activation (SB3's ``policy_kwargs["activation_fn"]``).
    :param n_quantiles: N outputs per member, the quantiles of its return distribution (sb3-contrib TQC's critic);
        ``forward`` then gives each member's mean over them and :meth:`quantiles` the N values. 1: a scalar Q.
    :param batch_renorm: sb3-contrib's ``BatchRenorm1d`` before every linear layer, the input's included, with
        statistics per member and feature (CrossQ's critic). Its statistics move only while
        :meth:`set_bn_training_mode` is on (CrossQ's joint forward); every other call reads the running ones.
    :param batch_norm_momentum: the renormalization statistics' rate (CrossQ's 0.01).
    :param renorm_warmup_steps: updates that normalize with the batch's own statistics first (CrossQ's 100k).
    """

    optimizer: th.optim.Optimizer

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        n_critics: int,
        net_arch: list[int],
        layer_norm: bool = False,
        activation_fn: type[nn.Module] = nn.ReLU,
        n_quantiles: int = 1,
        batch_renorm: bool = False,
        batch_norm_momentum: float = 0.01,
        renorm_warmup_steps: int = 100_000,
    ) -> None:
        super().__init__()
        if n_quantiles < 1:
            raise ValueError(f"n_quantiles must be at least 1, got {n_quantiles}.")
        sizes = [obs_dim + action_dim, *net_arch, n_quantiles]
        self.n_critics, self.layer_norm, self.activation = n_critics, layer_norm, activation_fn()
        self.n_quantiles = n_quantiles
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in itertools.pairwise(sizes):
            bound = 1.0 / math.sqrt(fan_in)  # nn.Linear's default initialization, per member
            self.weights.append(nn.Parameter(th.empty(n_critics, fan_in, fan_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(th.empty(n_critics, 1, fan_out).uniform_(-bound, bound)))
        self.norm_scales = nn.ParameterList([nn.Parameter(th.ones(n_critics, 1, h)) for h in net_arch] if layer_norm else [])
        self.norm_shifts = nn.ParameterList([nn.Parameter(th.zeros(n_critics, 1, h)) for h in net_arch] if layer_norm else [])
        self.batch_renorm = batch_renorm
        momentum, warmup = batch_norm_momentum, renorm_warmup_steps
        renorms = (
            [BatchRenorm1d(n_critics * f, momentum=momentum, warmup_steps=warmup) for f in sizes[:-1]] if batch_renorm else []
        )
        self.renorms = nn.ModuleList(renorms)
        self.set_bn_training_mode(False)

    def forward(self, obs: th.Tensor, actions: th.Tensor, members: th.Tensor | None = None) -> th.Tensor:
        """``(K, B)`` Q-values, or ``(len(members), B)`` for a subset of the members (only those are computed); with
        quantiles, each member's mean over its N quantiles."""
        out = self.quantiles(obs, actions, members)
        return out.squeeze(-1) if self.n_quantiles == 1 else out.mean(-1)

    def quantiles(self, obs: th.Tensor, actions: th.Tensor, members: th.Tensor | None = None) -> th.Tensor:
        """``(M, B, N)``: every member's N outputs (N = 1 for a scalar critic)."""
        if self.batch_renorm and members is not None:  # the statistics are per member of the whole ensemble
            return self.quantiles(obs, actions)[members]
        n = self.n_critics if members is None else len(members)
        x = th.cat([obs.float(), actions.float()], dim=-1).unsqueeze(0).expand(n, -1, -1)
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if members is not None:
                w, b = w[members], b[members]
            if self.batch_renorm:
                batch = x.shape[1]
                x = self.renorms[i](x.transpose(0, 1).reshape(batch, -1)).reshape(batch, n, -1).transpose(0, 1)
            x = th.baddbmm(b, x, w)
            if i < last:
                if self.layer_norm:
                    scale, shift = self.norm_scales[i], self.norm_shifts[i]
                    if members is not None:
                        scale, shift = scale[members], shift[members]
                    x = nn.functional.layer_norm(x, x.shape[-1:]) * scale + shift
                x = self.activation(x)
        return x

    def set_training_mode(self, mode: bool) -> None:
        self.train(mode)

    def train(self, mode: bool = True) -> EnsembleCritic:
        super().train(mode)
        for norm in self.renorms:  # their mode is set_bn_training_mode's alone
            norm.train(self.bn_training)
        return self

    def set_bn_training_mode(self, mode: bool) -> None:
        """Let the batch-renorm statistics move (``True``: CrossQ's joint forward) or read the running ones."""
        self.bn_training = mode
        for norm in self.renorms:
            norm.train(mode)


def sample_members(n_critics: int, n: int = 2, device: th.device | str = "cpu") -> th.Tensor | None:
    """A random subset of ``n`` ensemble members (RLPD/REDQ), or ``None`` (all of them) when K <= n."""
    return None if n_critics <= n else th.randperm(n_critics, device=device)[:n]


def subset_min(q: th.Tensor) -> th.Tensor:
    """The min over the members' Q-values, ``(M, B) -> (B,)``: SAC's clipped double-Q when ``M = 2``."""
    return q.min(0).values


def critic_regression_loss(current_q: th.Tensor, target_q: th.Tensor) -> th.Tensor:
    """Every member's squared TD error, summed over members: ``0.5 * sum_k E_B (Q_k(s, a) - y)^2`` (SB3's SAC loss)."""
    return 0.5 * ((current_q - target_q.unsqueeze(0)) ** 2).mean(-1).sum()


def truncated_quantile_target(next_quantiles: th.Tensor, drop_per_member: int) -> th.Tensor:
    """TQC's bootstrap: every member's quantiles at (s', a') pooled and sorted, the top ``drop_per_member * K``
    dropped against overestimation; ``(K, B, N) -> (B, K N - drop_per_member K)``."""
    n_members, batch, n_quantiles = next_quantiles.shape
    pooled = th.sort(next_quantiles.permute(1, 0, 2).reshape(batch, n_members * n_quantiles), dim=-1).values
    return pooled[:, : n_members * (n_quantiles - drop_per_member)]


class _QuantileHuberMean(th.autograd.Function):
    """Forward and closed-form backward of :func:`quantile_regression_loss` (the target gets no gradient)."""

    @staticmethod
    def forward(ctx: th.autograd.function.FunctionCtx, current: th.Tensor, target: th.Tensor) -> th.Tensor:
        n_quantiles = current.shape[-1]
        tau = (th.arange(n_quantiles, device=current.device, dtype=current.dtype) + 0.5) / n_quantiles
        delta = target[None, :, None, :] - current.unsqueeze(-1)  # (K, B, N, M): atom minus quantile
        clipped = delta.clamp(-1.0, 1.0)  # the Huber loss's derivative; huber = clipped * (delta - clipped / 2)
        weighted = th.where(delta < 0, 1.0 - tau[:, None], tau[:, None]) * clipped
        loss = (weighted * (delta - 0.5 * clipped)).mean()
        ctx.save_for_backward(weighted.sum(-1))
        ctx.numel = delta.numel()  # type: ignore[attr-defined]
        return loss

    @staticmethod
    @once_differentiable
    def backward(ctx: th.autograd.function.FunctionCtx, grad_out: th.Tensor) -> tuple[th.Tensor, None]:
        (weighted_sum,) = ctx.saved_tensors  # type: ignore[attr-defined]
        return -weighted_sum * (grad_out / ctx.numel), None  # type: ignore[attr-defined]


def quantile_regression_loss(current_quantiles: th.Tensor, target_quantiles: th.Tensor) -> th.Tensor:
    """TQC's critic loss: every member's N quantiles ``(K, B, N)`` regressed on the truncated target's atoms ``(B, M)``
    by the quantile Huber loss (kappa = 1), averaged over members, batch and (quantile, atom) pairs.

    The value and gradient of sb3-contrib's ``quantile_huber_loss(..., sum_over_quantiles=False)``, in one pass whose
    backward is closed form (``d huber / d delta = clip(delta, -1, 1)``): autograd through the (K, B, N, M) pairwise
    tensor was a sixth of a TQC update on CPU. The target is a constant (it comes from ``th.no_grad``).
    """
    if current_quantiles.ndim != 3 or target_quantiles.ndim != 2 or target_quantiles.shape[0] != current_quantiles.shape[1]:
        raise ValueError(
            "quantile_regression_loss takes quantiles (K, B, N) and target atoms (B, M); "
            f"got {tuple(current_quantiles.shape)} and {tuple(target_quantiles.shape)}."
        )
    if target_quantiles.requires_grad:
        raise ValueError("quantile_regression_loss treats the target as a constant: compute it under th.no_grad().")
    return _QuantileHuberMean.apply(current_quantiles, target_quantiles)
