"""SPAARS on sb3-contrib's CrossQ: the same algorithm over a batch-renormalized critic without a target network."""

from __future__ import annotations

from typing import Any

from stable_baselines3.common.type_aliases import GymEnv, Schedule

from sb3_spaars.spaars.policies import SPAARSPolicy
from sb3_spaars.spaars.spaars import SPAARS


class SPAARSCrossQ(SPAARS):
    """SPAARS whose shared critic is CrossQ's (Bhatt et al., 2024; sb3-contrib ``CrossQ``): batch renormalization in
    every critic member and no target network.

    The critic's step is CrossQ's (:meth:`~sb3_spaars.spaars.spaars.SPAARS.critic_loss`): one forward over (s, a) and
    (s', a') together, with the renormalization statistics moving, so they are the mixture's; the soft target is that
    forward's (s', a') half, detached (the min over the two members, SAC's, as CrossQ). Everywhere else the critic
    reads its running statistics: the actors' losses, the gate's decisions in rollouts and at s', evaluation. The
    actors step once per ``policy_delay`` critic updates (CrossQ's 3), with CrossQ's Adam (betas 0.5, 0.999) and
    learning rate 1e-3, and its wide critic (``net_arch={"pi": [256, 256], "qf": [1024, 1024]}``, sb3-contrib's
    default). What does not carry over: CrossQ also renormalizes its actor; SPAARS's pi_raw and pi_z have none (pi_z
    acts through the frozen decoder, and pi_raw is BC-trained on the buffer in Phase 1). Everything else (RND, the
    curriculum, the gate's rule, save/load) is :class:`~sb3_spaars.spaars.spaars.SPAARS`'s, one implementation.

    :param batch_norm_momentum: the renormalization statistics' rate (CrossQ's 0.01).
    :param renorm_warmup_steps: critic updates normalized with the batch's own statistics first (CrossQ's 100k).
    :param kwargs: everything else is :class:`~sb3_spaars.spaars.spaars.SPAARS`'s (and SB3 ``SAC``'s).
    """

    def __init__(
        self,
        policy: str | type[SPAARSPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-3,
        policy_delay: int = 3,
        batch_norm_momentum: float = 0.01,
        renorm_warmup_steps: int = 100_000,
        policy_kwargs: dict[str, Any] | None = None,
        **kwargs: Any,
    ) -> None:
        given = dict(policy_kwargs or {})
        policy_kwargs = {
            "critic_batch_renorm": True,
            "batch_norm_momentum": batch_norm_momentum,
            "renorm_warmup_steps": renorm_warmup_steps,
            "net_arch": {"pi": [256, 256], "qf": [1024, 1024]},
            **given,
            # CrossQ's Adam betas unless the user sets their own; other optimizer arguments are added to them.
            "optimizer_kwargs": {"betas": (0.5, 0.999), **given.get("optimizer_kwargs", {})},
        }
        if not policy_kwargs["critic_batch_renorm"]:
            raise ValueError("SPAARSCrossQ's critic is batch-renormalized; for SAC's critic use SPAARS.")
        if int(policy_kwargs.get("n_quantiles", 1)) > 1:
            raise ValueError("SPAARSCrossQ has no quantile critic (n_quantiles); for TQC's use SPAARSTQC.")
        super().__init__(
            policy, env, learning_rate=learning_rate, policy_delay=policy_delay, policy_kwargs=policy_kwargs, **kwargs
        )
