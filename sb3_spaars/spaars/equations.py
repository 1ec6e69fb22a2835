"""SPAARS's equations and choices, one function each, named after them. Actions here are in SB3's [-1, 1] scale.

Each docstring says whether the function is the paper's (arXiv 2603.09378) or this package's addition. The
ensemble's member sampling and the critic's regression loss, which RLPD shares, live in
:mod:`sb3_spaars.common.ensemble`; which of these functions a phase uses is :mod:`sb3_spaars.spaars.phases`.
"""

from __future__ import annotations

import math

import torch as th

from sb3_spaars.choices import check_choice
from sb3_spaars.common.advantage_weights import awr_weights
from sb3_spaars.common.ensemble import subset_min

ALPHA_KINDS = ("linear", "cosine")
LATENT_DIVERGENCES = ("entropy", "prior_kl", "start_kl")
BC_TARGETS = ("buffer", "latent_actor")
RAW_CRITIC_INPUTS = ("raw", "blend")
RAW_ANCHOR_TARGETS = ("latent_actor", "trailing", "accepted")
LATENT_ACTOR_LOSSES = ("sac", "awr")
LATENT_AWR_ADVANTAGES = ("step", "window")  # latent_actor_loss="awr"'s weights: the first step's, or the chunk's
LATENT_CRITICS = ("shared", "window")  # what pi_z's loss reads: the shared Q(s, a), or a window critic Q_H(s, z)
GATE_RULES = ("margin", "unanimous")  # the gate's decision where it does not explore: the paper's, or every member's
AWR_MAX_WEIGHT = 100.0  # IQL's and AWAC's cap on exp(A / temperature)


# -- the curriculum -------------------------------------------------------------------------------------------
def rnd_plateau(ema_now: float, ema_before: float, tau: float) -> bool:
    """The paper's Definition 1: ``|r_int(T) - r_int(T - W)| / |r_int(T - W)| < tau``.

    An average that was exactly 0 has plateaued only if it still is (the relative change is undefined).
    """
    if ema_before == 0.0:
        return ema_now == 0.0
    return abs(ema_now - ema_before) / abs(ema_before) < tau


def phase1_exit(
    plateaued: bool, bc_loss_ema: float | None, epsilon_bc: float, steps_in_phase: int, max_steps: int
) -> str | None:
    """Why Phase 1 ends now, or ``None``: the paper's exit test (RND plateau *and* BC loss below epsilon_BC), or
    this package's cap of ``max_steps`` env steps, which the paper does not have."""
    if plateaued and bc_loss_ema is not None and bc_loss_ema < epsilon_bc:
        return "RND plateau and BC loss below epsilon_BC"
    if steps_in_phase >= max_steps:
        return "max_phase1_steps"
    return None


def alpha_schedule(step: int, start: int, length: int, kind: str = "linear") -> float:
    """The paper's Phase 2 mixing weight: 0 at ``start``, 1 after ``length`` more steps (``"cosine"``, smooth at both
    ends, is this package's option).

    :param step: current env step.
    :param start: env step at which Phase 2 began.
    :param length: ramp length in env steps.
    :param kind: ``"linear"`` or ``"cosine"``.
    """
    check_choice("alpha schedule", kind, ALPHA_KINDS)
    if length <= 0:
        return 1.0
    progress = min(1.0, max(0.0, (step - start) / length))
    return progress if kind == "linear" else 0.5 * (1.0 - math.cos(math.pi * progress))


def blend_action(a_z: th.Tensor, a_raw: th.Tensor, alpha: float | th.Tensor) -> th.Tensor:
    """The paper's executed action in Phase 2: ``a = (1 - alpha) Dec(pi_z(s), s) + alpha pi_raw(s)``."""
    return (1.0 - alpha) * a_z + alpha * a_raw


# -- the gate -------------------------------------------------------------------------------------------------
def exploitation_advantage(q_raw: th.Tensor, q_z: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """The paper's gate statistics: ``A_exploit = mean_k Q_k(s, a_raw) - mean_k Q_k(s, a_z)`` and
    ``sigma_raw = std_k Q_k(s, a_raw)``.

    :param q_raw: ``(K, B)`` Q-values of the raw policy's action.
    :param q_z: ``(K, B)`` Q-values of the decoded latent action.
    """
    sigma_raw = q_raw.std(0, unbiased=False) if q_raw.shape[0] > 1 else th.zeros_like(q_raw[0])
    return q_raw.mean(0) - q_z.mean(0), sigma_raw


def gate_fires(advantage: th.Tensor, sigma_raw: th.Tensor, margin: float, sigma_max: float) -> th.Tensor:
    """The paper's gate condition: use pi_raw iff ``A_exploit > m`` and ``sigma_raw < sigma_max``."""
    return (advantage > margin) & (sigma_raw < sigma_max)


def thompson_gate_fires(q_raw: th.Tensor, q_z: th.Tensor) -> th.Tensor:
    """Not in the paper: the gate's pick in training by one ensemble member ``k`` drawn per state (Thompson
    sampling over the ensemble), use pi_raw iff ``Q_k(s, a_raw) > Q_k(s, a_z)``.

    pi_raw acts with the probability that the ensemble's members rate it better: about always where they agree it
    is, about never where they agree it is not, and in between where they disagree, with no margin to set.

    :param q_raw: ``(K, B)`` Q-values of the raw policy's action.
    :param q_z: ``(K, B)`` Q-values of the decoded latent action.
    """
    member = th.randint(q_raw.shape[0], (q_raw.shape[1],), device=q_raw.device)
    rows = th.arange(q_raw.shape[1], device=q_raw.device)
    return q_raw[member, rows] > q_z[member, rows]


def unanimous_gate_fires(q_raw: th.Tensor, q_z: th.Tensor) -> th.Tensor:
    """Not in the paper: use pi_raw iff every ensemble member rates its action above pi_z's,
    ``min_k [Q_k(s, a_raw) - Q_k(s, a_z)] > 0``.

    Thompson exploration's counterpart for acting: a window goes to pi_raw with certainty only where no member
    doubts it, so the members' disagreement is the margin, in Q's own units whatever the reward scale.

    :param q_raw: ``(K, B)`` Q-values of the raw policy's action.
    :param q_z: ``(K, B)`` Q-values of the decoded latent action.
    """
    return (q_raw > q_z).all(0)


# -- the critic -----------------------------------------------------------------------------------------------
def ensemble_target(q_next: th.Tensor) -> th.Tensor:
    """The bootstrap value: the min over a random pair of target members (drawn by
    :func:`~sb3_spaars.common.ensemble.sample_members`; all of them when K <= 2).

    With K = 2 this is SAC's clipped double-Q, the paper's critic; for larger K the random pair (RLPD/REDQ's
    subset min, this package's choice) keeps the target from growing more pessimistic as the ensemble grows.
    """
    return subset_min(q_next)


def entropy_charge(
    charges: str,
    log_prob_z: th.Tensor | None,
    log_prob_raw: th.Tensor | None,
    ent_z: th.Tensor,
    ent_raw: th.Tensor,
    uses_raw: th.Tensor,
    latent_share: float = 1.0,
) -> th.Tensor:
    """What the soft TD target subtracts at s': ``temperature * log pi(a' | s')`` of the actor the phase names.

    ``"latent"``: pi_z's z-space density with pi_z's temperature (Phase 1, the paper's SAC in latent space);
    ``"raw"``: pi_raw's with its own (Phases 2-3: the blend is charged pi_raw's density, as the paper's SAC on
    pi_raw); ``"chosen"``: per state, the actor the gate picked (``uses_raw``), so the two densities and their two
    temperatures meet in one critic. The paper does not say which density a blended or gated action is charged.
    With ``latent_divergence="prior_kl"``, ``log_prob_z`` is :func:`prior_log_ratio`'s ``log pi_z - log p``.
    ``latent_share`` scales pi_z's charge (:func:`latent_charge_share`).
    """
    if charges == "latent":
        assert log_prob_z is not None
        return latent_share * ent_z * log_prob_z
    assert log_prob_raw is not None
    if charges == "raw":
        return ent_raw * log_prob_raw
    assert log_prob_z is not None
    return th.where(uses_raw, ent_raw * log_prob_raw, latent_share * ent_z * log_prob_z)


def latent_charge_share(horizon: int, per_decision: bool) -> float:
    """Not in the paper when ``per_decision`` (``latent_charge_per_decision``): the share of pi_z's density the raw-step
    soft target charges at each s', ``1 / H`` for a skill of H steps, else 1 (the paper's, every step).

    pi_z draws one z per H-step window, so its entropy (or KL to the prior) is paid once per decision, as SUPE's
    high-level critic pays it once per window. A critic over raw steps charges a fresh z' at every s': H charges per
    decision, so with a positive entropy the soft target's bonus, ``temperature * entropy`` per step, is H times
    SUPE's per unit time. Spreading one charge over the decision's H steps pays one per window, up to gamma^(H-1).
    """
    return 1.0 / horizon if per_decision else 1.0


def soft_td_target(
    rewards: th.Tensor, not_done: th.Tensor, discounts: th.Tensor | float, next_value: th.Tensor, charge: th.Tensor
) -> th.Tensor:
    """SAC's soft target ``y = r + gamma (1 - d) (V(s') - temperature * log pi(a' | s'))`` (the paper's critic)."""
    return rewards + not_done * discounts * (next_value - charge)


def monte_carlo_floor(target: th.Tensor, floor: th.Tensor) -> th.Tensor:
    """Not in the paper (``critic_mc_floor``): ``y = max(y_soft, G)``, the soft TD target of a dataset transition held
    at or above the discounted return that followed it in the dataset (Cal-QL's Monte Carlo lower bound, in MCAC's
    form: on the target rather than on a conservative penalty). ``floor`` is ``(B,)``, ``-inf`` on online rows; with a
    quantile critic's ``(B, atoms)`` target every atom is floored."""
    return th.maximum(target, floor.view(-1, *([1] * (target.dim() - 1))))


# -- the actors -----------------------------------------------------------------------------------------------
def actor_q_value(q: th.Tensor, n_critics: int, quantile_critic: bool = False) -> th.Tensor:
    """The value an actor ascends, from the Q-values of a random pair of members (``(2, B)``; all when K <= 2).

    K <= 2: their min, SAC's clipped double-Q (the paper's). K > 2: their mean, an unbiased estimate of REDQ's
    ensemble mean at 2/K of the cost (this package's choice), which is less pessimistic than the target's min.
    A quantile critic (``SPAARSTQC``): the mean, as TQC's actor; its pessimism is the target's truncation.
    """
    return q.mean(0) if quantile_critic or n_critics > 2 else subset_min(q)


def prior_log_ratio(log_prob_z: th.Tensor, log_prior_z: th.Tensor) -> th.Tensor:
    """Not in the paper (SPiRL's and SUPE's latent regulariser): ``log pi_z(z | s) - log p(z | s)`` at ``z ~ pi_z``,
    whose mean is KL(pi_z(. | s) || p(z | s)).

    With ``latent_divergence="prior_kl"`` pi_z's SAC charges this in place of ``log pi_z`` (actor loss, temperature,
    soft target). ``log pi_z`` alone depends on the coordinates z is written in: pi_z lives in the prior's own
    coordinates, so its entropy holds ``sum log sigma_p(s)`` and the soft target pays a bonus wherever the prior is
    wide. The ratio does not (the Jacobians cancel), and it charges pi_z for leaving the data's latent distribution.
    """
    return log_prob_z - log_prior_z


def inherited_temperature(awr_beta: float) -> float:
    """Not in the paper (``latent_ent_coef="auto_inherit"``): the temperature of ``"prior_kl"``'s actor loss,
    ``temperature * KL(pi_z || p) - Q``, at which a latent policy inherited from IQL is already its optimum.

    IQL's AWR step fits ``pi_beta(z | s) exp(beta A(s, z)) / Z(s)``, the maximiser of
    ``E_pi[A] - KL(pi || pi_beta) / beta``; with the skill prior as pi_beta that is pi_z's own loss at temperature
    ``1 / beta``. SB3's starting 1.0 is beta times it and pulls the inherited mode toward the prior's.
    """
    if not awr_beta > 0:
        raise ValueError(f"an AWR inverse temperature must be > 0, got {awr_beta}")
    return 1.0 / awr_beta


def gaussian_log_density(u: th.Tensor, mean: th.Tensor, log_std: th.Tensor) -> th.Tensor:
    """Per dimension, ``log N(u; mean, exp(log_std)^2)``: pi_z's pre-squash density (and pi_z^0's, for the ratio)."""
    return -0.5 * ((u - mean) / log_std.exp()) ** 2 - log_std - 0.5 * math.log(2 * math.pi)


def start_log_ratio(log_density: th.Tensor, start_log_density: th.Tensor) -> th.Tensor:
    """Not in the paper (``latent_divergence="start_kl"``): ``log pi_z(z | s) - log pi_z^0(z | s)`` at ``z ~ pi_z``, whose
    mean is KL(pi_z(. | s) || pi_z^0(. | s)), pi_z^0 the pi_z it started with (after ``latent_init``, the inherited one).

    Both squash the same pre-squash Gaussian variable u into the same prior coordinates, so the squash's Jacobian
    cancels and the ratio is that of the two Gaussians at u (:func:`gaussian_log_density`, per dimension), summed.
    pi_z's SAC then pays for leaving its starting policy, not for leaving the prior: at a high temperature (SB3's
    start, 1.0) the entropy's charge pulls pi_z toward the widest squashed Gaussian, the prior's centre (maze2d-medium,
    RESULTS.md: the inherited OPAL-IQL mode is gone by 10k), where this one holds it at its start until the critic's Q
    outweighs it.
    """
    return (log_density - start_log_density).sum(-1)


def latent_kl_budget(final_kl: float, step: int, ramp_steps: int) -> float:
    """Not in the paper (``latent_kl_ramp``): the KL(pi_z || p) pi_z may spend at env step ``step``, growing linearly
    from 0 at the first rollout to ``final_kl`` after ``ramp_steps`` (Phase 1's cap, ``max_phase1_steps``).

    A trust region that widens as the buffer gathers online evidence: early on the critic's action-gradient is
    fitted on the behaviour policy's actions alone, so pi_z stays on the prior; by Phase 1's end it may be as
    specific as the posterior of one dataset action.
    """
    if ramp_steps <= 0:
        return final_kl
    return final_kl * min(1.0, max(0.0, step / ramp_steps))


def trust_region_passes(window_return: float, reference_return: float, margin: float = 0.0) -> bool:
    """Not in the paper: a trust-region window's test, no evidence (beyond ``margin``) that pi_z does worse than at
    its starting budget (:func:`latent_kl_trust_region` grows on it; ``latent_kl_rollback`` accepts pi_z on it)."""
    return window_return >= reference_return - margin


def latent_kl_trust_region(
    budget: float,
    window_return: float,
    reference_return: float,
    floor: float,
    ceiling: float,
    factor: float,
    margin: float = 0.0,
) -> float:
    """Not in the paper (``latent_kl_ramp="returns"``): the next KL(pi_z || p) budget after a window of Phase-1
    training episodes, a trust region whose evidence is the online return itself.

    The budget grows by ``factor`` when the window's mean return is at least the reference (the return pi_z had at
    its starting budget) less ``margin`` and shrinks by it otherwise, clipped to ``[floor, ceiling]``: pi_z leaves
    the data's latent distribution only as far as it has shown it can without doing worse than where it started.
    ``margin`` = 0 asks for evidence of no loss; a few standard errors of the difference asks only for no evidence
    of a loss.
    """
    grown = budget * factor if trust_region_passes(window_return, reference_return, margin) else budget / factor
    return min(ceiling, max(floor, grown))


def raw_actor_critic_input(a_raw: th.Tensor, a_z: th.Tensor | None, alpha: float | th.Tensor, where: str) -> th.Tensor:
    """The action at which pi_raw's Phase-2 SAC loss evaluates the critic.

    ``"raw"``: pi_raw's own action (the paper's SAC on pi_raw). ``"blend"`` (not in the paper): the executed blend
    ``(1 - alpha) a_z + alpha a_raw`` with ``a_z`` held fixed, so pi_raw is scored where the critic has data (it is
    fitted on the executed blends) and its Q-gradient is scaled by its share alpha of the action.
    """
    if where == "raw":
        return a_raw
    assert a_z is not None, "the blend needs Dec(pi_z(s), s)"
    return blend_action(a_z.detach(), a_raw, alpha)


def sac_actor_loss(coef: th.Tensor, log_prob: th.Tensor, q_value: th.Tensor) -> th.Tensor:
    """SAC's actor loss ``E[temperature * log pi(a | s) - Q(s, a)]``: pi_z's in z-space (through the frozen decoder)
    and pi_raw's in action space, the paper's both."""
    return (coef * log_prob - q_value).mean()


def latent_awr_loss(
    log_prob_data: th.Tensor, advantage: th.Tensor, temperature: float | th.Tensor, max_weight: float = AWR_MAX_WEIGHT
) -> th.Tensor:
    """Not in the paper (``latent_actor_loss="awr"``): pi_z by advantage-weighted regression onto the latents of the
    buffer's own actions, ``-E_B[min(exp(A(s, a) / temperature), w_max) log pi_z(z_a | s)]`` with
    ``z_a = E q(z | s, a)`` and ``A(s, a) = mean_k Q_k(s, a) - mean_k Q_k(s, Dec(mode pi_z(s), s))``.

    SAC's loss at temperature ``t`` with the KL to the data's latent distribution has the maximiser
    ``p(z | s) exp(Q / t) / Z(s)`` (:func:`inherited_temperature`); SAC reaches it by ascending Q at pi_z's own samples,
    where the critic may have no data and overrate (maze2d-medium, RESULTS.md: by 20k the critic ranks pi_z's drifted
    mode above OPAL-IQL's at 88-97% of states). This fits the same target from the buffer's latents alone (AWAC's and
    IQL's policy extraction), so Q is read only at actions the critic was fitted on.

    :param log_prob_data: ``(B,)`` log pi_z(z_a | s) (:meth:`~sb3_spaars.spaars.policies.LatentActor.log_prob_and_mode`).
    :param advantage: ``(B,)`` A(s, a), no gradient.
    :param temperature: pi_z's temperature, the one its SAC loss would charge.
    """
    weights = awr_weights(advantage.detach(), 1.0 / temperature, max_weight)
    return -(weights * log_prob_data).mean()


def window_advantage(
    rewards: th.Tensor,
    charges: th.Tensor,
    lengths: th.Tensor,
    gamma: float,
    v_start: th.Tensor,
    q_end: th.Tensor,
    not_done_end: th.Tensor,
) -> th.Tensor:
    """Not in the paper (``latent_awr_advantage="window"``): the advantage of the H-step chunk a buffer row starts,
    the chunk's soft return as the critic's own targets add it up, minus V at its start:

    ``A_H = sum_{i<L} gamma^i r_{t+i} - sum_{1<=i<L} gamma^i c(s_{t+i}) + gamma^L (1 - d) (Q(s_{t+L}, a') - c(s_{t+L}))
    - V(s_t)``

    with ``L <= H`` the chunk's length, ``(a', c)`` the soft target's behaviour action and charge at a state
    (``SPAARS.next_behaviour``) and ``V(s) = mean_k Q_k(s, Dec(mode pi_z(s), s))``. It rates the latent AWR regresses
    onto (the chunk's) by what the chunk did, as OPAL-IQL's window-level advantage did, where the one-step
    ``Q(s_t, a_t) - V(s_t)`` rates only its first action; at ``L = 1`` it is that advantage's TD estimate. The inner
    charges belong in it: the soft critic's V pays one at every step after s_t, so without them every chunk would rate
    ~``(L - 1) c`` above V (maze2d-medium: +3.2 to +3.5 at temperature 1/3, 70-80% of rows at AWR's weight cap).

    :param rewards: ``(B, H)`` the critic's rewards of the chunk's rows; columns at or past ``lengths`` are ignored.
    :param charges: ``(B, H)`` column i: the charge at the state after row i (``s_{t+i+1}``); likewise.
    :param lengths: ``(B,)`` each chunk's length L, 1 to H.
    :param v_start: ``(B,)`` V(s_t). :param q_end: ``(B,)`` the ensemble's mean at ``(s_{t+L}, a')``.
    :param not_done_end: ``(B,)`` 0 where the chunk ends in a terminal state, else 1.
    """
    steps = th.arange(rewards.shape[1], device=rewards.device)
    inner = (th.where(steps < lengths.unsqueeze(-1) - 1, charges, th.zeros_like(charges)) * gamma ** (steps + 1)).sum(-1)
    last_charge = charges.gather(1, (lengths - 1).long().unsqueeze(-1)).squeeze(-1)
    returns = window_return(rewards, lengths, gamma)
    return returns - inner + gamma ** lengths.to(q_end.dtype) * not_done_end * (q_end - last_charge) - v_start


def window_return(rewards: th.Tensor, lengths: th.Tensor, gamma: float) -> th.Tensor:
    """The discounted reward of each H-step chunk, ``R_H = sum_{i<L} gamma^i r_{t+i}``, ``(B, H) -> (B,)``; columns at
    or past a chunk's length ``L`` (``lengths``, ``(B,)``) are ignored."""
    steps = th.arange(rewards.shape[1], device=rewards.device)
    return (th.where(steps < lengths.unsqueeze(-1), rewards, th.zeros_like(rewards)) * gamma**steps).sum(-1)


def window_td_target(
    returns: th.Tensor, lengths: th.Tensor, gamma: float, not_done_end: th.Tensor, next_value: th.Tensor, charge: th.Tensor
) -> th.Tensor:
    """Not in the paper (``latent_critic="window"``): the soft target of the window critic Q_H(s_t, z), one latent
    decision held for the chunk's ``L`` steps, as SUPE's high level and OPAL-IQL back up their H-step transitions:

    ``y = R_H + gamma^L (1 - d) (Q_H(s_{t+L}, z') - temperature * log pi_z(z' | s_{t+L}))``, ``z' ~ pi_z(s_{t+L})``

    one charge per decision (pi_z's ``log_prob_z``, so ``- log p(z' | s')`` with ``"prior_kl"``), none inside the
    window. It is :func:`soft_td_target` with the chunk's return for r and ``gamma^L`` for the discount.

    :param returns: ``(B,)`` :func:`window_return`. :param lengths: ``(B,)`` L, 1 to H.
    :param not_done_end: ``(B,)`` 0 where the chunk ends in a terminal state. :param next_value: ``(B,)`` the
        ensemble target's value at ``(s_{t+L}, z')``. :param charge: ``(B,)`` the temperature times ``log_prob_z``.
    """
    return soft_td_target(returns, not_done_end, gamma ** lengths.to(returns.dtype), next_value, charge)


def bc_loss(a_pred: th.Tensor, a_buffer: th.Tensor) -> th.Tensor:
    """The paper's Phase 1 behaviour cloning of pi_raw: ``E ||pi_raw(s) - a||^2`` over the shared buffer."""
    return ((a_pred - a_buffer) ** 2).sum(-1).mean()


def bc_std_nll(mean: th.Tensor, log_std: th.Tensor, a_buffer: th.Tensor) -> th.Tensor:
    """Not in the paper: the Gaussian NLL of the buffer actions (pre-tanh) under pi_raw's std, the mean held fixed.

    :func:`bc_loss` fits only pi_raw's mean, so its exploration noise would enter Phase 2 untrained (std ~ 1
    before the squash). Fitting the std to the buffer's spread around the cloned mean hands over a policy that
    explores like the one it replaces.
    """
    u = th.atanh(a_buffer.clamp(-0.999, 0.999))
    return (0.5 * ((u - mean.detach()) / log_std.exp()) ** 2 + log_std).sum(-1).mean()


def anchor_weight(
    raw_anchor_coef: float, alpha: float, phase: int, target: str = "latent_actor", variant: str = "schedule"
) -> float:
    """Not in the paper: the anchor's weight. Toward ``"latent_actor"``, ``raw_anchor_coef * (1 - alpha)`` during
    Phase 2's ramp, else 0; toward the ``"trailing"`` target, ``raw_anchor_coef`` from Phase 2 on (the target, not the
    weight, hands over); the same for the ``"accepted"`` target. The gate variant's anchor never fades: pi_raw acts
    only where the gate fires, so the critic's data stays around Dec(pi_z(s), s) for as long as the gate runs, and
    there is no ramp after which pi_raw's own actions fill the buffer."""
    if raw_anchor_coef <= 0 or phase < 2:
        return 0.0
    if target in ("trailing", "accepted") or variant == "gate":
        return raw_anchor_coef
    return raw_anchor_coef * (1.0 - alpha) if phase == 2 else 0.0


def trailing_rate(env_steps: int, alpha_steps: int) -> float:
    """Not in the paper: the Polyak rate of the trailing average ``pi_bar`` over ``env_steps`` env steps, an average
    with a time constant of ``alpha_steps`` (the hand-over's own length, so no new time scale): ``min(1, n / T)``."""
    return min(1.0, max(env_steps, 0) / max(alpha_steps, 1))


def anchor_penalty(a_raw: th.Tensor, a_z: th.Tensor, q: th.Tensor, weight: float | th.Tensor) -> th.Tensor:
    """Not in the paper: the pull of pi_raw toward the latent actor (or the trailing / accepted target,
    ``blend_action(Dec(pi_z(s), s), pi_bar(s), alpha)``), ``weight * mean|Q| * ||pi_raw(s) - Dec(pi_z(s), s)||^2``.

    Proposition 2 bounds the blend's distance from the manifold by ``alpha ||pi_raw(s) - Dec(pi_z(s), s)||``, which
    Phase 1's BC keeps small only until Phase 2 trains pi_raw by SAC against a critic calibrated on the manifold
    alone. Scaling by the batch's mean |Q| (TD3+BC's normalisation) makes ``weight`` independent of the reward scale.

    :param a_raw: pi_raw's mean action.
    :param a_z: Dec(pi_z(s), s) or the trailing or accepted target, the anchor (no gradient).
    :param q: the critic's values that the actor ascends in the same loss.
    :param weight: the penalty's weight (:func:`anchor_weight`).
    """
    return weight * q.abs().mean().detach() * bc_loss(a_raw, a_z.detach())
