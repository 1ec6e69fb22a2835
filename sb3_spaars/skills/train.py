"""Phase 0: fit a skill model by its ELBO, with the posterior-collapse mitigations, and report its diagnostics."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.logger import Logger
from tqdm.auto import tqdm

from sb3_spaars.skills.base import SkillModel, SkillShapeError, gaussian_kl_per_dim
from sb3_spaars.skills.training_data import ChunkData, PairData

MAX_HOLDOUT = 20_000


def negative_elbo(recon: th.Tensor, kl_per_dim: th.Tensor, beta: float, free_bits: float, decoder_std: float) -> th.Tensor:
    """-ELBO (up to a constant) with free bits: ``E||a - Dec(z, s)||^2 / (2 sigma^2) + beta * sum_j max(KL_j, free_bits)``.

    ``sigma`` is the decoder's Gaussian noise scale: it sets what a nat of KL is worth in squared action error
    (with sigma = 1 on actions in [-1, 1], ignoring z is optimal and the posterior collapses). ``KL_j`` is the
    batch-mean KL of latent dimension j; below ``free_bits`` nats a dimension is not pushed further toward the
    prior (Appendix, "CVAE Convergence and Posterior Collapse").
    """
    return recon.mean() / (2.0 * decoder_std**2) + beta * kl_per_dim.mean(0).clamp(min=free_bits).sum()


def prior_anchor(prior_mean: th.Tensor, prior_log_std: th.Tensor) -> th.Tensor:
    """Not in the paper: ``E_s sum_j KL(p(z_j | s) || N(0, 1))``, the learned prior's distance from a standard normal.

    With an encoder and a decoder that both see s, the ELBO does not change when every state's latents are shifted
    and scaled (z -> mu(s) + sigma(s) z, the prior and the decoder absorbing it): the learned prior only fixes a
    coordinate system, and left alone its mean drifts, at random from fit to fit, to wherever the optimiser leaves
    it (seen here: 40-80% of the data's latents outside the [-2, 2] box the latent actors act in, so the decoded
    prior mean, SPAARS's first action, was no longer the data's). Added to the loss with the KL's weight, this term
    picks the coordinates where the prior is as close to N(0, I) as the fit allows, at no cost in the ELBO's optimum.
    """
    standard = th.zeros_like(prior_mean)  # N(0, 1): mean 0, log std 0
    return gaussian_kl_per_dim(prior_mean, prior_log_std, standard, standard).sum(-1).mean()


def widened_latent_bound(max_abs_latent: np.ndarray, bound: float, standard_share: float) -> float:
    """Not in the paper: the latent box's half-width, from the held-out posterior means' largest ``|mu_j|`` per item.

    The box stays as it is while the share of items outside it is at most twice ``standard_share``, the share of
    N(0, I) latents outside ``[-2, 2]^k`` (the test :meth:`~sb3_spaars.skills.SkillModel.freeze` warns by). Past that
    the prior anchor did not hold the latents near N(0, I) (OPAL's KL weight of 0.1 lets the posteriors spread), and
    the box widens to the bound that leaves out exactly ``standard_share`` of the items: latent actors can then reach
    the data's latents as they could a standard normal's, with no per-task constant.
    """
    if max_abs_latent.size == 0 or float(np.mean(max_abs_latent > bound)) <= 2.0 * standard_share:
        return float(bound)
    return max(float(bound), float(np.quantile(max_abs_latent, 1.0 - standard_share)))


def beta_schedule(step: int, beta: float, warmup_steps: int) -> float:
    """KL weight annealed linearly from 0 to ``beta`` over ``warmup_steps``."""
    if warmup_steps <= 0:
        return beta
    return beta * min(1.0, step / warmup_steps)


@dataclass
class SkillTrainReport:
    """What training measured, on held-out pairs or chunks.

    :param epsilon_rec: ``E[||a - Dec(Enc(s, a), s)||^2]^(1/2)`` (Proposition 2), per step.
    :param epsilon_rec_prior: the same with the prior's mean as z: what a decoder that ignores z would score.
    :param kl_per_dim: mean KL(q || p) of each latent dimension, in nats.
    :param active_dims: dimensions with KL above ``active_threshold``.
    :param outside_latent_bound: share of held-out items whose posterior mean lies outside the latent box
        ``[-latent_bound, latent_bound]^k`` in some dimension (latent actors cannot reach those latents).
    :param latent_bound: the box's half-width after the fit (:func:`widened_latent_bound`).
    :param outside_initial_bound: the same share in the box the model was built with.
    :param collapsed: no active dimension: the decoder ignores z.
    """

    epsilon_rec: float
    epsilon_rec_prior: float
    kl_per_dim: list[float]
    active_dims: int
    collapsed: bool
    outside_latent_bound: float
    latent_bound: float
    outside_initial_bound: float
    active_threshold: float
    steps: int
    n_train: int
    n_holdout: int
    wall_time_s: float
    final_loss: float
    history: list[dict[str, float]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def _eval_batches(n: int, size: int = 4096) -> list[np.ndarray]:
    return [np.arange(i, min(i + size, n)) for i in range(0, n, size)]


@th.no_grad()
def evaluate_skill_model(
    model: SkillModel, data: PairData | ChunkData, idx: np.ndarray, active_threshold: float
) -> dict[str, Any]:
    """eps_rec, eps_rec with the prior mean, KL per dimension, and each item's largest ``|posterior mean|`` (key
    ``max_abs_latent``, an array) over the items ``idx``."""
    was_training = model.training
    model.eval()
    sq_err, sq_err_prior, kl_sum, count, max_abs = 0.0, 0.0, th.zeros(model.latent_dim), 0, []
    for rows in _eval_batches(len(idx)):
        obs, act = data.batch(idx[rows])
        err = model.reconstruction_error(obs, act)
        sq_err += float(err.sum())
        count += err.numel()
        prior_mean, _ = model.prior(model.prior_obs(obs))
        sq_err_prior += float(((model.decode(prior_mean, obs) - act) ** 2).sum())
        mean, log_std = model.encode(obs, act)
        kl_sum += gaussian_kl_per_dim(mean, log_std, *model.prior(model.prior_obs(obs))).sum(0)
        max_abs.append(mean.abs().amax(-1))
    model.train(was_training)
    kl_per_dim = (kl_sum / len(idx)).tolist()
    active = int(sum(k > active_threshold for k in kl_per_dim))
    return dict(
        epsilon_rec=float(np.sqrt(sq_err / count)),
        epsilon_rec_prior=float(np.sqrt(sq_err_prior / count)),
        kl_per_dim=kl_per_dim,
        active_dims=active,
        collapsed=active == 0,
        max_abs_latent=th.cat(max_abs).numpy(),
    )


def train_skill_model(
    model: SkillModel,
    data: PairData | ChunkData,
    steps: int = 10_000,
    batch_size: int = 1024,
    learning_rate: float = 1e-3,
    beta: float = 1.0,
    decoder_std: float = 0.1,
    beta_warmup_steps: int | None = None,
    free_bits: float = 0.0,
    anchor_prior: bool = True,
    fit_latent_bound: bool = True,
    holdout_fraction: float = 0.05,
    active_threshold: float = 0.05,
    seed: int = 0,
    logger: Logger | None = None,
    log_interval: int = 1000,
    progress_bar: bool = True,
) -> SkillTrainReport:
    """Fit ``model`` by minimizing :func:`negative_elbo`, then freeze it and report on held-out data.

    :param model: a :class:`~sb3_spaars.skills.CVAE` with :class:`PairData`, or an OPAL with :class:`ChunkData`.
    :param data: the training items; a share ``holdout_fraction`` (at most 20k) is held out.
    :param steps: gradient steps.
    :param batch_size: items per step.
    :param learning_rate: Adam's step size.
    :param beta: KL weight after annealing (1 is the plain ELBO; OPAL uses 0.1).
    :param decoder_std: noise scale of the Gaussian decoder p(a | s, z), in action units.
    :param beta_warmup_steps: steps of linear annealing from 0 (default: a fifth of ``steps``; 0 disables).
    :param free_bits: nats per latent dimension below which the KL is not penalized.
    :param anchor_prior: add :func:`prior_anchor` (with the KL's weight), which keeps the learned prior near N(0, I) so
        the data's latents lie inside the latent box (not in the paper; ``False`` reproduces fits made before it).
    :param fit_latent_bound: widen the latent box after the fit where the held-out latents leave it
        (:func:`widened_latent_bound`; not in the paper, which does not say how its latent space is bounded;
        ``False`` keeps the model's box, as fits made before it did).
    :param holdout_fraction: share of items kept for the report.
    :param active_threshold: nats of KL above which a dimension counts as active.
    :param seed: seed for the split, batches and noise.
    :param logger: SB3 logger to record ``skill/*`` values to.
    :param log_interval: steps between logger dumps.
    :param progress_bar: show a tqdm bar.
    """
    n = len(data)
    n_holdout = min(MAX_HOLDOUT, max(1, round(holdout_fraction * n))) if holdout_fraction > 0 else 0
    n_train = n - n_holdout
    if n_train < batch_size:
        what = "chunks" if isinstance(data, ChunkData) else "pairs"
        detail = f" (horizon {data.horizon})" if isinstance(data, ChunkData) else ""
        raise SkillShapeError(
            f"The dataset gives {n} {what}{detail}, {n_train} after holding out {n_holdout}: fewer than the batch "
            f"size {batch_size}. Use a smaller batch size or more data."
        )
    obs_probe, act_probe = data.batch(np.array([0]))
    if obs_probe.shape[-1] != model.obs_dim or act_probe.shape[-1] != model.action_dim:
        raise SkillShapeError(
            f"The data has observations of size {obs_probe.shape[-1]} and actions of size {act_probe.shape[-1]}, "
            f"the model expects {model.obs_dim} and {model.action_dim}."
        )
    rng = np.random.default_rng(seed)
    th.manual_seed(seed)
    order = rng.permutation(n)
    holdout, train_idx = order[:n_holdout], order[n_holdout:]
    if beta_warmup_steps is None:
        beta_warmup_steps = steps // 5
    optimizer = th.optim.Adam(model.parameters(), lr=learning_rate)
    model.train()
    history: list[dict[str, float]] = []
    start = time.time()
    loss_value = float("nan")
    bar = tqdm(range(steps), desc=f"{model.kind} pretraining", unit="step", disable=not progress_bar, mininterval=2.0)
    for step in bar:
        obs, act = data.batch(train_idx[rng.integers(0, n_train, size=batch_size)])
        recon, kl_per_dim, prior = model.elbo_terms(obs, act)
        current_beta = beta_schedule(step, beta, beta_warmup_steps)
        loss = negative_elbo(recon, kl_per_dim, current_beta, free_bits, decoder_std)
        if anchor_prior:
            loss = loss + current_beta * prior_anchor(*prior)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if (step + 1) % log_interval == 0 or step + 1 == steps:
            loss_value = float(loss.detach())
            row = dict(
                step=step + 1,
                loss=loss_value,
                recon=float(recon.detach().mean()),
                kl=float(kl_per_dim.detach().mean(0).sum()),
                beta=current_beta,
            )
            history.append(row)
            bar.set_postfix(loss=f"{loss_value:.4f}", kl=f"{row['kl']:.3f}")
            if logger is not None:
                for key, value in row.items():
                    logger.record(f"skill/{key}", value)
                logger.dump(step + 1)
    model.freeze()
    metrics = evaluate_skill_model(model, data, holdout if n_holdout else train_idx[:MAX_HOLDOUT], active_threshold)
    max_abs_latent = metrics.pop("max_abs_latent")
    outside_initial = float(np.mean(max_abs_latent > model.latent_bound))
    if fit_latent_bound:
        bound = widened_latent_bound(max_abs_latent, model.latent_bound, model.tolerated_outside_share())
        model.latent_bound = model.config["latent_bound"] = bound
    report = SkillTrainReport(
        **metrics,
        outside_latent_bound=float(np.mean(max_abs_latent > model.latent_bound)),
        latent_bound=model.latent_bound,
        outside_initial_bound=outside_initial,
        active_threshold=active_threshold,
        steps=steps,
        n_train=n_train,
        n_holdout=n_holdout,
        wall_time_s=round(time.time() - start, 2),
        final_loss=loss_value,
        history=history,
    )
    if logger is not None:
        logger.record("skill/epsilon_rec", report.epsilon_rec)
        logger.record("skill/epsilon_rec_prior", report.epsilon_rec_prior)
        logger.record("skill/active_dims", report.active_dims)
        logger.record("skill/wall_time_s", report.wall_time_s)
        for j, kl in enumerate(report.kl_per_dim):
            logger.record(f"skill/kl_dim_{j}", kl)
        logger.dump(steps)
    model.train_report = {k: v for k, v in report.to_dict().items() if k != "history"}
    return report
