"""The paper's equations, one function each, named after them. Actions here are in SB3's [-1, 1] scale."""

from __future__ import annotations

import torch as th


def blend_action(a_z: th.Tensor, a_raw: th.Tensor, alpha: float | th.Tensor) -> th.Tensor:
    """The curriculum's executed action: ``a = (1 - alpha) Dec(pi_z(s), s) + alpha pi_raw(s)``."""
    return (1.0 - alpha) * a_z + alpha * a_raw


def exploitation_advantage(q_raw: th.Tensor, q_z: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """Ensemble gate statistics: ``A_exploit = mean_k Q_k(s, a_raw) - mean_k Q_k(s, a_z)`` and ``sigma_raw = std_k Q_k(s, a_raw)``.

    :param q_raw: ``(K, B)`` Q-values of the raw policy's action.
    :param q_z: ``(K, B)`` Q-values of the decoded latent action.
    """
    sigma_raw = q_raw.std(0, unbiased=False) if q_raw.shape[0] > 1 else th.zeros_like(q_raw[0])
    return q_raw.mean(0) - q_z.mean(0), sigma_raw


def gate_fires(advantage: th.Tensor, sigma_raw: th.Tensor, margin: float, sigma_max: float) -> th.Tensor:
    """The gate condition: use pi_raw iff ``A_exploit > m`` and ``sigma_raw < sigma_max``."""
    return (advantage > margin) & (sigma_raw < sigma_max)


def sample_members(n_critics: int, n: int = 2, device: th.device | str = "cpu") -> th.Tensor | None:
    """A random subset of ``n`` ensemble members, or ``None`` (all of them) when K <= n."""
    return None if n_critics <= n else th.randperm(n_critics, device=device)[:n]


def ensemble_target(q_next: th.Tensor) -> th.Tensor:
    """Bootstrap value from the target Q-values of a random pair of members (:func:`sample_members`): their min.

    With K = 2 this is SAC's clipped double-Q; with larger K it is RLPD/REDQ's subset min, which keeps the
    target from growing more pessimistic as the ensemble grows. The critic update evaluates only the pair;
    the gate, which needs every member's Q for its mean and std, hands the pair its own values.
    """
    return q_next.min(0).values


def actor_q_value(q: th.Tensor, n_critics: int) -> th.Tensor:
    """The value an actor ascends: SAC's min for K <= 2; beyond, the mean of a random pair of members.

    The pair's mean is an unbiased estimate of REDQ's ensemble mean, at 2/K of the cost of evaluating (and
    back-propagating through) every member.
    """
    return q.min(0).values if n_critics <= 2 else q.mean(0)


def bc_loss(a_pred: th.Tensor, a_buffer: th.Tensor) -> th.Tensor:
    """Phase 1's behaviour cloning of pi_raw: ``E ||pi_raw(s) - a||^2`` over the shared buffer."""
    return ((a_pred - a_buffer) ** 2).sum(-1).mean()


def anchor_penalty(a_raw: th.Tensor, a_z: th.Tensor, q: th.Tensor, weight: float | th.Tensor) -> th.Tensor:
    """Not in the paper: Phase 2's pull of pi_raw toward the latent actor, ``weight * mean|Q| * ||pi_raw(s) - Dec(pi_z(s), s)||^2``.

    Proposition 2 bounds the blend's distance from the manifold by ``alpha ||pi_raw(s) - Dec(pi_z(s), s)||``, which
    Phase 1's BC keeps small only until Phase 2 trains pi_raw by SAC against a critic calibrated on the manifold alone.
    Scaling by the batch's mean |Q| (TD3+BC's normalisation) makes ``weight`` independent of the reward scale.

    :param a_raw: pi_raw's mean action.
    :param a_z: Dec(pi_z(s), s), the anchor (no gradient).
    :param q: the critic's values that the actor ascends in the same loss.
    :param weight: the penalty's weight (SPAARS: ``raw_anchor_coef * (1 - alpha)``).
    """
    return weight * q.abs().mean().detach() * bc_loss(a_raw, a_z.detach())


def bc_std_nll(mean: th.Tensor, log_std: th.Tensor, a_buffer: th.Tensor) -> th.Tensor:
    """Gaussian NLL of the buffer actions (pre-tanh) under pi_raw's std, with the mean held fixed.

    Not in the paper: :func:`bc_loss` fits only pi_raw's mean, so its exploration noise would enter Phase 2
    untrained (std ~ 1 before the squash). Fitting the std to the buffer's spread around the cloned mean
    hands over a policy that explores like the one it replaces.
    """
    u = th.atanh(a_buffer.clamp(-0.999, 0.999))
    return (0.5 * ((u - mean.detach()) / log_std.exp()) ** 2 + log_std).sum(-1).mean()
