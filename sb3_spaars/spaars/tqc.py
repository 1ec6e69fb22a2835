"""SPAARS on sb3-contrib's TQC: the same algorithm over a truncated-quantile critic."""

from __future__ import annotations

from typing import Any

from stable_baselines3.common.type_aliases import GymEnv

from sb3_spaars.spaars.policies import SPAARSPolicy
from sb3_spaars.spaars.spaars import SPAARS


class SPAARSTQC(SPAARS):
    """SPAARS whose shared critic is TQC's (Kuznetsov et al., 2020; sb3-contrib ``TQC``): K networks of N quantiles.

    Only the critic changes. Its soft target pools every target member's quantiles at (s', a'), sorts them and drops
    the top ``top_quantiles_to_drop_per_net`` per member (TQC's answer to overestimation, in place of SAC's min over
    two critics), and it is fitted with sb3-contrib's quantile Huber loss
    (:func:`~sb3_spaars.common.ensemble.truncated_quantile_target`,
    :func:`~sb3_spaars.common.ensemble.quantile_regression_loss`). The actors ascend the mean over members and
    quantiles, as TQC's actor does. The gate's A_exploit and sigma_raw are the mean and spread over the K members'
    means over their quantiles: the spread between members, not the return distribution's width. Everything else
    (pi_z through the frozen decoder, pi_raw by BC then SAC, RND, the curriculum, the gate's rule, save/load) is
    :class:`~sb3_spaars.spaars.spaars.SPAARS`'s, one implementation.

    :param n_quantiles: N quantiles per critic member (TQC's default 25).
    :param top_quantiles_to_drop_per_net: d, the quantiles each member's top drops from the target (TQC's default 2).
    :param kwargs: everything else is :class:`~sb3_spaars.spaars.spaars.SPAARS`'s (and SB3 ``SAC``'s).
    """

    def __init__(
        self,
        policy: str | type[SPAARSPolicy],
        env: GymEnv | str,
        n_quantiles: int = 25,
        top_quantiles_to_drop_per_net: int = 2,
        policy_kwargs: dict[str, Any] | None = None,
        **kwargs: Any,
    ) -> None:
        if int(n_quantiles) < 2:
            raise ValueError(
                f"n_quantiles must be at least 2 for a quantile critic, got {n_quantiles}; SPAARS is the scalar critic."
            )
        given = (policy_kwargs or {}).get("n_quantiles", n_quantiles)
        if int(given) != int(n_quantiles):
            raise ValueError(f"n_quantiles={n_quantiles} and policy_kwargs['n_quantiles']={given} disagree: give one.")
        policy_kwargs = {**(policy_kwargs or {}), "n_quantiles": int(n_quantiles)}
        super().__init__(
            policy, env, top_quantiles_to_drop_per_net=top_quantiles_to_drop_per_net, policy_kwargs=policy_kwargs, **kwargs
        )
