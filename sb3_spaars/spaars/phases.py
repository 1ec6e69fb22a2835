"""The phase table: in each phase of each variant, who acts, which actor trains by which loss, and what the critic's
target charges. ``SPAARS.train`` and ``SPAARSPolicy.behaviour_action`` read it; nothing else branches on the phase.

=========  =====  ===========  ========================  ===========  =================  ================
variant    phase  acts         pi_z trained by           pi_raw by    target charges     RND bonus
=========  =====  ===========  ========================  ===========  =================  ================
schedule   1      Dec(pi_z)    SAC through the decoder   BC           pi_z's density     yes
schedule   2      the blend    (frozen)                  SAC          pi_raw's density   no
schedule   3      pi_raw       (frozen)                  SAC          pi_raw's density   no
gate       1      Dec(pi_z)    SAC through the decoder   BC           pi_z's density     yes (the lockout)
gate       2      gate's pick  SAC through the decoder   SAC          the chosen actor's no
=========  =====  ===========  ========================  ===========  =================  ================

With ``gate_latent="frozen"`` (not in the paper) the gate's Phase-2 pi_z takes no step (``SPAARS.latent_holds_still``).

With ``handover_guard`` (not in the paper) the gate's pick where it fires is the blend at the guard's alpha, which
the guard raises from 0 to 1 as the blend it accepted does.

In every phase the target bootstraps from the min over a random pair of target members
(:func:`~sb3_spaars.spaars.equations.ensemble_target`) and each actor ascends
:func:`~sb3_spaars.spaars.equations.actor_q_value` of a fresh random pair (min for K <= 2, mean above).
"""

from __future__ import annotations

from dataclasses import dataclass

VARIANTS = ("schedule", "gate")
ACTS = ("latent", "blend", "raw", "gate")


@dataclass(frozen=True)
class PhaseRole:
    """One row of the phase table.

    :param acts: the executed action: ``"latent"`` Dec(pi_z(s), s), ``"blend"`` (1 - alpha) Dec(pi_z(s), s) +
        alpha pi_raw(s), ``"raw"`` pi_raw(s), ``"gate"`` whichever the gate picks.
    :param trains_latent: pi_z takes a SAC step through the frozen decoder.
    :param raw_loss: ``"bc"`` (behaviour cloning on the buffer) or ``"sac"``.
    :param target_charges: whose log-density the soft target charges: ``"latent"``, ``"raw"`` or ``"chosen"``
        (:func:`~sb3_spaars.spaars.equations.entropy_charge`).
    :param intrinsic_reward: the critic's reward gets the RND bonus.
    """

    acts: str
    trains_latent: bool
    raw_loss: str
    target_charges: str
    intrinsic_reward: bool

    @property
    def needs_latent(self) -> bool:
        """Whether the executed action needs Dec(pi_z(s), s)."""
        return self.acts != "raw"

    @property
    def needs_raw(self) -> bool:
        """Whether the executed action needs pi_raw(s)."""
        return self.acts != "latent"


_LATENT_ONLY = PhaseRole(acts="latent", trains_latent=True, raw_loss="bc", target_charges="latent", intrinsic_reward=True)

PHASE_TABLE: dict[tuple[str, int], PhaseRole] = {
    ("schedule", 1): _LATENT_ONLY,
    ("schedule", 2): PhaseRole(
        acts="blend", trains_latent=False, raw_loss="sac", target_charges="raw", intrinsic_reward=False
    ),
    ("schedule", 3): PhaseRole(acts="raw", trains_latent=False, raw_loss="sac", target_charges="raw", intrinsic_reward=False),
    ("gate", 1): _LATENT_ONLY,
    ("gate", 2): PhaseRole(acts="gate", trains_latent=True, raw_loss="sac", target_charges="chosen", intrinsic_reward=False),
}


def phase_role(variant: str, phase: int) -> PhaseRole:
    """The table's row for ``variant`` in ``phase``."""
    try:
        return PHASE_TABLE[(variant, phase)]
    except KeyError:
        raise ValueError(
            f"SPAARS has no phase {phase} in the '{variant}' variant (the table has {sorted(PHASE_TABLE)})."
        ) from None
