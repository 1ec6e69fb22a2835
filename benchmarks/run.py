"""Benchmark harness: every method on the same tasks, seeds and step budget, one CSV per run.

    python -m benchmarks.run --tasks hopper-medium walker2d-medium --methods sac rlpd latent_sac iql spaars spaars_gate \
        --seeds 0 1 --steps 100000 --eval-every 10000 --jobs 2

Each method is an rl-zoo3 algorithm plus a YAML file in ``hyperparams/`` (:data:`METHODS`), so the harness trains
exactly what ``train.py`` would. Runs write ``benchmarks/results/runs/<task>/<method>/seed<k>.csv`` (after every
evaluation) and, when finished, ``seed<k>.json`` with the provenance (commit, command, dataset, hyperparameters,
wall time). A run whose JSON says it finished with at least the requested steps is skipped. Every evaluation also
checkpoints the run (:mod:`benchmarks.checkpoints`, under ``logs/``), so an unfinished one (killed, or finished
with fewer steps than now asked for) resumes from its last evaluation; the JSON's ``segments`` then list where each
stretch started and from which commit. ``--restart`` throws the checkpoints away instead. One torch thread per job.

CSV columns: ``step`` (env steps), ``normalized`` / ``return`` (deterministic evaluation, mean over episodes),
``falls`` (training episodes ended by termination so far; on the maze2d tasks, whose episodes never end early,
the training steps that struck a wall, ``info["collisions"]``), ``worst_train_return`` (lowest training-episode return
so far), ``manifold_distance`` (mean ||a - Dec(mu_z(s, a), s)|| of the executed training actions since the last
evaluation, measured with the task's frozen CVAE for every method), ``steps_per_s`` (training env steps per second
since the last evaluation, evaluation time excluded), ``phase`` / ``alpha`` / ``gate_fire_rate`` (SPAARS only),
``success`` (share of evaluation episodes whose last ``info["success"]`` is true: the maze2d tasks; ``nan`` elsewhere).
A CSV an older harness wrote without the last columns gets them as ``nan`` when its run resumes.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

import sb3_spaars
from benchmarks.checkpoints import (
    CHECKPOINTS_DIR,
    checkpoint_dir,
    checkpoint_step,
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
)
from sb3_spaars.callbacks import GateRate
from sb3_spaars.cli import positive_int
from sb3_spaars.data.behavior import sha256
from sb3_spaars.provenance import provenance
from sb3_spaars.skills.base import SkillModel
from sb3_spaars.zoo import ALGOS, HYPERPARAMS_DIR, HyperparameterError, constructor_kwargs, load_hyperparams

RESULTS_DIR = Path("benchmarks/results/runs")
SKILLS_DIR = Path("logs/skills")
EPISODE_COLUMNS = ("step", "return", "length", "fell", "phase", "alpha", "latent_target_kl", "kl_reference", "probe")
COLUMNS = ("step", "normalized", "return", "return_std", "falls", "worst_train_return", "manifold_distance",
           "steps_per_s", "phase", "alpha", "gate_fire_rate", "success")


@dataclass(frozen=True)
class Method:
    """A benchmarked method: an rl-zoo3 algorithm name, its hyperparameter file, and settings that replace the file's
    (``overrides``: one ablation row, the file's entry with one setting changed)."""

    algo: str
    conf: str
    uses_skill_model: bool = False
    overrides: tuple[tuple[str, Any], ...] = ()

    def hyperparams(self, task: str) -> dict[str, Any]:
        return {**load_hyperparams(self.algo, task, HYPERPARAMS_DIR / self.conf), **dict(self.overrides)}


# The first table's SPAARS entry: what the ablations change one setting of, so that each row names one fix.
_UNGUARDED = "spaars_unguarded.yml"
# ... and its gate variant, which the gate's rows change settings of.
_GATE_UNGUARDED = "spaars_gate_unguarded.yml"
# The trust region on the mode's returns (issue 17), which spaars+kl_rollback builds on.
_TRUST_MODE = (("latent_divergence", "prior_kl"), ("latent_kl_ramp", "returns"), ("latent_kl_tolerance", 2.0),
               ("latent_kl_evidence", "mode"))
# Safe policy improvement in both halves: Phase 1's rollback, then the guarded hand-over (same windows and tolerance).
_ROLLBACK_GUARD = (*_TRUST_MODE, ("latent_kl_rollback", True), ("handover_guard", True))
# ... with pi_raw anchored toward the blend the guard last accepted.
_GUARD_ACCEPTED = (*_ROLLBACK_GUARD, ("raw_anchor_coef", 0.4), ("raw_anchor_target", "accepted"))
# ... with the guard's windows tested against the last accepted one (a ratchet): spaars_sac.yml's locomotion default.
_RATCHET = (*_GUARD_ACCEPTED, ("handover_reference", "accepted"))
# The maze gate rows' Thompson exploration: pi_z frozen after its guarded lockout, the greedy target, no RND, and each
# training window picked by one ensemble member drawn at random; then the same acting by the unanimous rule.
_THOMPSON = (*_TRUST_MODE, ("latent_kl_rollback", True), ("gate_latent", "frozen"), ("latent_charge_training_only", True),
             ("offline_reward", "dataset"), ("rnd_coef", 0.0), ("gate_target", "greedy"), ("gate_exploration", "thompson"))
_THOMPSON_UNANIMOUS = (*_THOMPSON, ("gate_rule", "unanimous"))
# ... with the hand-over guard over predict alone.
_GUARDED_UNANIMOUS = (*_THOMPSON_UNANIMOUS, ("handover_guard", True), ("handover_guard_scope", "predict"))

# _ROLLBACK_GUARD with the gate's pi_z frozen after its lockout: spaars_gate.yml's locomotion default.
_GATE_FROZEN = (*_ROLLBACK_GUARD, ("gate_latent", "frozen"))

# The locomotion gate entry's lockout over the maze's pi_z: the KL trust region on mode episodes and its rollback.
_SAFE_LATENT = (("latent_divergence", "prior_kl"), ("latent_kl_ramp", "returns"), ("latent_kl_tolerance", 2.0),
                ("latent_kl_evidence", "mode"), ("latent_kl_rollback", True))

METHODS = {
    "sac": Method("sac", "sac.yml"),
    "tqc": Method("tqc", "tqc.yml"),
    "crossq": Method("crossq", "crossq.yml"),
    "rlpd": Method("rlpd", "rlpd.yml"),
    # RLPD nearer its reference's UTD 20 (issue 21): 5 critic and actor updates per env step, 5x the compute of `rlpd`.
    "rlpd_utd5": Method("rlpd", "rlpd.yml", overrides=(("gradient_steps", 5),)),
    "iql": Method("iql", "iql.yml"),
    # On the maze tasks, issue 20's iql row: OPAL-IQL fine-tuned (IQL over the SUPE OPAL's skill windows).
    "opal_iql": Method("opal_iql", "opal_iql.yml"),
    "latent_sac": Method("sac", "latent_sac.yml", uses_skill_model=True),
    "spaars": Method("spaars_sac", "spaars_sac.yml", uses_skill_model=True),  # the default: the ratcheted hand-over
    # The default at RLPD's rlpd_utd5 update ratio (issue 17's suspect for the Phase-3 plateau): 5 critic updates per step.
    "spaars_utd5": Method("spaars_sac", "spaars_sac.yml", uses_skill_model=True, overrides=(("gradient_steps", 5),)),
    "spaars_unguarded": Method("spaars_sac", _UNGUARDED, uses_skill_model=True),  # the first table's spaars_sac.yml
    "spaars_gate": Method("spaars_sac", "spaars_gate.yml", uses_skill_model=True),  # the gate measured best
    "spaars_gate_unguarded": Method("spaars_sac", _GATE_UNGUARDED, uses_skill_model=True),  # the first table's gate
    # The gate with the hand-over guard (its windows and tolerance as the default schedule's): where the gate fires it
    # executes the blend at the guarded alpha, from pi_z alone after the lockout up to the paper's gate at alpha 1.
    "spaars_gate+guard": Method("spaars_sac", _GATE_UNGUARDED, True, (("handover_guard", True), ("latent_kl_tolerance", 2.0))),
    # ... and with Phase 1's safe pieces too: the trust region and rollback through the lockout (pi_z holds still
    # until its probes measured it), the guard after it, as the default schedule has them.
    "spaars_gate+rollback_guard": Method("spaars_sac", _GATE_UNGUARDED, True, _ROLLBACK_GUARD),
    # ... with pi_z frozen after the lockout (gate_latent="frozen"): the gate picks between it and pi_raw, PEX-style;
    # spaars_gate.yml's locomotion entries, so this row and `spaars_gate` train the same model.
    "spaars_gate+frozen_latent": Method("spaars_sac", _GATE_UNGUARDED, True, _GATE_FROZEN),
    # ... with pi_raw's SAC anchored toward Dec(pi_z(s), s) at full weight (TD3+BC's 0.4; the gate's anchor never fades).
    "spaars_gate+raw_anchor": Method("spaars_sac", _GATE_UNGUARDED, True, (*_GATE_FROZEN, ("raw_anchor_coef", 0.4))),
    "spaars_paper": Method("spaars_sac", "spaars_paper.yml", uses_skill_model=True),
    "spaars_tqc": Method("spaars_tqc", "spaars_tqc.yml", uses_skill_model=True),
    "spaars_crossq": Method("spaars_crossq", "spaars_crossq.yml", uses_skill_model=True),
    "supe": Method("supe", "supe.yml", uses_skill_model=True),  # its OPAL is the YAML's LatentActionWrapper's
    # SPAARS-SUPE (gate) on maze2d as the paper has it: spaars_gate_unguarded.yml's maze2d entries, over the OPAL SUPE
    # uses, pi_z from OPAL-IQL; `spaars` is its schedule variant (spaars_sac.yml's entries). The `spaars_supe+` rows
    # change settings of it; on the maze tasks `spaars_gate` trains the one measured best, spaars_supe+guarded_early.
    "spaars_supe": Method("spaars_sac", _GATE_UNGUARDED, uses_skill_model=True),
    # ... updating once per H-step decision (train_freq = H = 4 env steps, one gradient step each), as SUPE's high level
    # does: a quarter of the updates. Rejected: 3.6-3.9x faster, dips as deep, and at 100k env steps (25k updates)
    # scores what the every-step row scores at 20-30k (medium 25.7, n=2; large -2.5): the per-step critic is
    # update-bound, where SUPE's rates whole H-step windows (RESULTS.md).
    "spaars_supe+decision_updates": Method("spaars_sac", _GATE_UNGUARDED, True, (("train_freq", 4),)),
    # Its optimism on SUPE's scale: SUPE adds one bonus per H-step window, SPAARS-SUPE labels every step, so at the same
    # coefficient its offline rows are H times as optimistic per unit time (Q ~ 117 against a Monte Carlo return of 6 at
    # 20k, RESULTS.md); 1/H = 0.25 for the maze entries' H = 4 OPAL.
    "spaars_supe+window_bonus": Method("spaars_sac", _GATE_UNGUARDED, True, (("optimistic_rnd_coef", 0.25),)),
    # ... with no novelty paid at all (the dataset's own rewards on its rows, not SUPE's optimistic labels, and no RND
    # bonus over (s, z)): both pay pi_z for leaving what it inherited, and OPAL-IQL's pi_z already reaches the goal in
    # every evaluation at step 0, while SUPE, which starts from the prior, needs them to explore. At 10k the paper's
    # settings read -5 / 7 / -1 from 57 / 51 / 46 (RESULTS.md).
    "spaars_supe+no_novelty": Method("spaars_sac", _GATE_UNGUARDED, True, (("offline_reward", "dataset"), ("rnd_coef", 0.0))),
    # Its soft target pays pi_z's density once per H-step decision, not at every raw step (Q 120 against a soft return
    # of 18 at 20k: the per-step entropy bonus at the early temperature, RESULTS.md).
    "spaars_supe+charge_per_decision": Method("spaars_sac", _GATE_UNGUARDED, True, (("latent_charge_per_decision", True),)),
    # pi_z's SAC charged its KL to the pi_z it inherited, not its entropy: by 10k the entropy's charge at SB3's starting
    # temperature has pulled pi_z's mode from OPAL-IQL's (0.06 -> 7.9-10.4) toward the prior's centre (RESULTS.md).
    "spaars_supe+start_kl": Method("spaars_sac", _GATE_UNGUARDED, True, (("latent_divergence", "start_kl"),)),
    # With the locomotion gate entry's lockout (pi_z's KL trust region on mode episodes and its rollback, which hold
    # pi_z until a window of probes has measured it), not its frozen pi_z: here pi_z, not pi_raw, is what improves.
    "spaars_supe+safe_latent": Method("spaars_sac", _GATE_UNGUARDED, True, _SAFE_LATENT),
    # ... with pi_z's temperature starting at OPAL-IQL's AWR temperature 1 / beta, where the inherited policy is already
    # its loss's optimum, not SB3's 1.0: the safe_latent rows' dip comes the moment pi_z starts training (RESULTS.md).
    "spaars_supe+safe_latent_inherit": Method("spaars_sac", _GATE_UNGUARDED, True,
                                              (*_SAFE_LATENT, ("latent_ent_coef", "auto_inherit"))),
    # ... with the trust region still deciding after the lockout (gate_latent='guarded'): pi_z trains under the gate,
    # each window of probes accepts or rolls it back, and evaluations play the accepted pi_z.
    "spaars_supe+guarded_latent": Method("spaars_sac", _GATE_UNGUARDED, True, (*_SAFE_LATENT, ("gate_latent", "guarded"))),
    # ... with pi_z learning by advantage-weighted regression onto the buffer's latents instead of SAC at its own samples
    # (latent_actor_loss='awr'): by 20k the critic ranks pi_z's drifted mode above OPAL-IQL's at 88-97% of states, and
    # OPAL-IQL fine-tuned by its own in-sample update holds its success (RESULTS.md).
    "spaars_supe+awr_latent": Method("spaars_sac", _GATE_UNGUARDED, True,
                                     (*_SAFE_LATENT, ("gate_latent", "guarded"), ("latent_actor_loss", "awr"))),
    # ... with pi_z's temperature held at OPAL-IQL's 1 / beta, where the inherited policy is AWR's fixed point: the row
    # above's learned temperature ran from 1 to 12 by 20k and flattened AWR's weights into cloning the buffer.
    "spaars_supe+awr_latent_inherit": Method("spaars_sac", _GATE_UNGUARDED, True,
                                             (*_SAFE_LATENT, ("gate_latent", "guarded"), ("latent_actor_loss", "awr"),
                                              ("latent_ent_coef", "inherit"))),
    # ... with each row weighed by the advantage of the H-step chunk whose latent it regresses onto (its summed rewards
    # and V after it, OPAL-IQL's window-level quantity), not its first step's: the row above's probes all fell to 0 from
    # 20k to 30k on three seeds (RESULTS.md).
    "spaars_supe+awr_window": Method("spaars_sac", _GATE_UNGUARDED, True,
                                     (*_SAFE_LATENT, ("gate_latent", "guarded"), ("latent_actor_loss", "awr"),
                                      ("latent_ent_coef", "inherit"), ("latent_awr_advantage", "window"))),
    # ... pi_z's SAC against a critic over its own H-step decisions, Q_H(s, z) (latent_critic='window', SUPE's high-level
    # critic beside the shared one), not the shared Q(s, a): at the lockout's end the shared critic ranks OPAL-IQL's
    # mode above the prior's mean at only 45-51% of states, though one reaches the goal and the other does not.
    "spaars_supe+window_critic": Method("spaars_sac", _GATE_UNGUARDED, True, (*_SAFE_LATENT, ("latent_critic", "window"))),
    # ... both fixes at once: AWR's in-sample update (pi_z never reads a critic where it has no data) weighed by the
    # window critic, Q_H(s, z_chunk) - Q_H(s, mode) (awr_latent_inherit with latent_critic='window'): by 20k Q_H ranks
    # OPAL-IQL's mode above the prior's mean at 71-85% of states but SAC climbs it at pi_z's own drifted samples.
    "spaars_supe+awr_window_critic": Method("spaars_sac", _GATE_UNGUARDED, True,
                                            (*_SAFE_LATENT, ("gate_latent", "guarded"), ("latent_actor_loss", "awr"),
                                             ("latent_ent_coef", "inherit"), ("latent_critic", "window"))),
    # ... with Q_H starting as the critic OPAL-IQL's policy was extracted from (latent_init_critic), fitted on the task's
    # own reward as that critic was (no optimistic labels, no RND bonus): at the lockout's end the shared critic reads
    # ~170 at every distance from the goal, or falls toward it, where OPAL-IQL's Q rises toward it (RESULTS.md). WSRL's
    # recipe: a fine-tuned policy keeps the value function it was trained against.
    "spaars_supe+inherited_critic": Method("spaars_sac", _GATE_UNGUARDED, True,
                                           (*_SAFE_LATENT, ("gate_latent", "guarded"), ("latent_actor_loss", "awr"),
                                            ("latent_ent_coef", "inherit"), ("latent_critic", "window"),
                                            ("latent_init_critic", True), ("offline_reward", "dataset"), ("rnd_coef", 0.0))),
    # ... with the locomotion gate entry's hand-over too (_GATE_FROZEN): pi_z frozen after the lockout, and where the
    # gate fires it executes the blend at the hand-over guard's alpha, raised from 0 only as probe windows show the
    # blend loses nothing (what predict plays; training's fired windows run at the guard's scheduled alpha). With the
    # gate held shut the ten 20-30k gate models read play 49.6-51.7 (39.1 on two) at 100% success; as trained the
    # gate's picks cost 4-57 points in 7, gain 24 in 1 and do nothing in 2 (benchmarks/results/gate_cost, RESULTS.md).
    "spaars_supe+guarded_gate": Method("spaars_sac", _GATE_UNGUARDED, True, _GATE_FROZEN),
    # ... with the soft target charging pi_z's density only while pi_z trains (latent_charge_training_only): here never,
    # as pi_z holds still through the lockout's reference window and is frozen after it, so the target charges pi_raw's
    # density alone, where the gate gave pi_raw the window. Held open, the gate models' pi_raw scores -5.0 (0% success)
    # at 20-30k, where RLPD scores 107 / 156 at 30k: their critic charges ~2.3 per step for pi_z's KL, above the goal's
    # reward of 1, and rates the goal below the start (RESULTS.md).
    "spaars_supe+guarded_gate_raw_charge": Method("spaars_sac", _GATE_UNGUARDED, True,
                                                  (*_GATE_FROZEN, ("latent_charge_training_only", True))),
    # ... fitted on the dataset's own rewards (no SUPE optimistic labels, no RND bonus), as RLPD's critic is: held open,
    # the row above's pi_raw navigates from none of ten starts at 30k (its 20% are two starts beside the goal), and its
    # shared critic rates states ten cells from the goal above those three to six away (RESULTS.md).
    "spaars_supe+raw_charge_no_novelty": Method("spaars_sac", _GATE_UNGUARDED, True,
                                                (*_GATE_FROZEN, ("latent_charge_training_only", True),
                                                 ("offline_reward", "dataset"), ("rnd_coef", 0.0))),
    # ... with the soft target bootstrapping from the better of the two actors' actions at s' (gate_target="greedy"), not
    # the margin-gated pick: at 30-60k the row above's critic values a still state on the goal at 19-64 (staying for
    # good is worth 100) and ranks pi_raw's full-throttle action above braking there on 85-92% of states; at 60k no
    # action clears the margin over pi_z's on any of them (benchmarks/results/goal_values, RESULTS.md).
    "spaars_supe+greedy_target": Method("spaars_sac", _GATE_UNGUARDED, True,
                                        (*_GATE_FROZEN, ("latent_charge_training_only", True),
                                         ("offline_reward", "dataset"), ("rnd_coef", 0.0), ("gate_target", "greedy"))),
    # ... with the gate picking each training window by one ensemble member drawn at random (gate_exploration=
    # "thompson"), pi_raw executing its own action where that member rates it better (no hand-over guard, whose fired
    # windows run the blend at the guard's alpha, 0.17 at 30k): the row above's pi_raw acts on 1-2% of windows and
    # mostly through a blend, and at 30k still does not stop on the goal; the critic's Q range over 256 actions there is
    # 2-5 (benchmarks/results/goal_values, RESULTS.md). predict keeps the paper's margin and veto.
    "spaars_supe+thompson_gate": Method("spaars_sac", _GATE_UNGUARDED, True, _THOMPSON),
    # ... acting by the unanimous rule (gate_rule="unanimous": pi_raw's window where every member rates it better): at
    # 30k the row above's pi_raw alone scores 127.8 (9/10 at the goal) against pi_z's 49.6, its mean advantage over
    # pi_z is positive on 93% of predict's states and above m = 3 on none (benchmarks/results/gate_stats, RESULTS.md).
    # Training is the row above's, step for step: the rule only decides predict's windows.
    "spaars_supe+thompson_unanimous": Method("spaars_sac", _GATE_UNGUARDED, True, _THOMPSON_UNANIMOUS),
    # ... with the hand-over guard over predict alone (handover_guard_scope="predict"): predict plays pi_z until a window
    # of probes, the unanimous gate by both modes with a frozen pi_raw, scores no worse than pi_z's own probes, then
    # the last candidate that passed; training explores as the row above, every other episode a probe. The row above
    # loses the goal at 20k on all three seeds (success 30-60%) as the critic's vote alone hands pi_raw windows.
    "spaars_supe+guarded_unanimous": Method("spaars_sac", _GATE_UNGUARDED, True, _GUARDED_UNANIMOUS),
    # ... with a window that clears pi_z's reference by two standard errors passing before it is full
    # (handover_early_pass): the row above accepts every candidate, 235-485 against pi_z's 126-147, but only at a
    # window's end, so predict plays a pi_raw up to 12k steps old (150.9 against pi_raw's own 174.5 at 60k, RESULTS.md).
    # spaars_gate.yml's maze2d entries (test_the_default_maze_gate_entry_is_the_measured_guarded_early_row).
    "spaars_supe+guarded_early": Method("spaars_sac", _GATE_UNGUARDED, True,
                                        (*_GUARDED_UNANIMOUS, ("handover_early_pass", True))),
    # Issue 17's ablation: the first table's entry (spaars_unguarded.yml) with one setting that is not the paper's on.
    "spaars+offline_ratio": Method("spaars_sac", _UNGUARDED, True, (("offline_ratio", 0.5),)),
    "spaars+prior_kl": Method("spaars_sac", _UNGUARDED, True, (("latent_divergence", "prior_kl"),)),
    # A diagnostic, not a candidate default: 0.2 nats was chosen on hopper-medium's first 15k steps (RESULTS.md).
    "spaars+kl0.2": Method("spaars_sac", _UNGUARDED, True, (("latent_divergence", "prior_kl"), ("latent_target_kl", 0.2))),
    "spaars+kl_ramp": Method("spaars_sac", _UNGUARDED, True, (("latent_divergence", "prior_kl"), ("latent_kl_ramp", True))),
    "spaars+kl_trust": Method("spaars_sac", _UNGUARDED, True, (("latent_divergence", "prior_kl"), ("latent_kl_ramp", "returns"))),
    "spaars+kl_trust2se": Method("spaars_sac", _UNGUARDED, True,
                                 (("latent_divergence", "prior_kl"), ("latent_kl_ramp", "returns"), ("latent_kl_tolerance", 2.0))),
    "spaars+kl_trust_mode": Method("spaars_sac", _UNGUARDED, True, _TRUST_MODE),
    "spaars+kl_rollback": Method("spaars_sac", _UNGUARDED, True, (*_TRUST_MODE, ("latent_kl_rollback", True))),
    "spaars+handover_guard": Method("spaars_sac", _UNGUARDED, True, (("handover_guard", True),)),
    "spaars+rollback_guard": Method("spaars_sac", _UNGUARDED, True, _ROLLBACK_GUARD),
    # ... with pi_raw anchored during the hand-over: toward Dec(pi_z(s), s), fading with (1 - alpha) ...
    "spaars+rollback_guard_anchor": Method("spaars_sac", _UNGUARDED, True, (*_ROLLBACK_GUARD, ("raw_anchor_coef", 0.4))),
    # ... or, at full weight, toward the blend the guard last accepted (the replays in benchmarks/results/handover/):
    # the default until the ratchet, which the `spaars` rows up to ec5e7ac were run with.
    "spaars+rollback_guard_accepted": Method("spaars_sac", _UNGUARDED, True, _GUARD_ACCEPTED),
    # ... with the guard's windows tested against the last accepted candidate's return: spaars_sac.yml's locomotion
    # default, so this row and `spaars` train the same model.
    "spaars+accepted_reference": Method("spaars_sac", _UNGUARDED, True, _RATCHET),
    "spaars+mc_floor": Method("spaars_sac", _UNGUARDED, True, (("critic_mc_floor", True),)),
    "spaars+bc_latent": Method("spaars_sac", _UNGUARDED, True, (("bc_target", "latent_actor"),)),
    "spaars+blend_critic": Method("spaars_sac", _UNGUARDED, True, (("raw_critic_input", "blend"),)),
    "spaars+awr_latent": Method("spaars_sac", _UNGUARDED, True, (("latent_actor_loss", "awr"),)),
}


def skill_model_path(task: str) -> Path:
    """The task's frozen CVAE, shared by every method that decodes latents and by the manifold-distance column."""
    path = SKILLS_DIR / f"{task}_cvae.pt"
    if not path.is_file():
        from sb3_spaars.skills.pretrain import pretrain

        try:
            skill_kwargs = load_hyperparams("spaars_sac", task).get("skill_kwargs", {})
        except HyperparameterError:  # a task spaars_sac.yml does not list (maze2d: its methods use OPAL) gets the defaults
            skill_kwargs = {}
        if skill_kwargs.get("kind", "cvae") != "cvae":  # the column's model is a CVAE, whatever the methods decode with
            skill_kwargs = {}
        print(f"[benchmarks] pretraining the CVAE for {task} -> {path}", flush=True)
        model, _ = pretrain(task, "cvae", progress_bar=False, **skill_kwargs)
        path.parent.mkdir(parents=True, exist_ok=True)
        model.save(path)
    return path


class BenchmarkCallback(BaseCallback):
    """Evaluates every ``eval_every`` env steps (and at step 0), appends a row to the run's CSV and checkpoints the run.

    :param checkpoint_folder: where :func:`~benchmarks.checkpoints.save_checkpoint` writes (``None``: no checkpoints).
    :param resume_state: a checkpoint's ``counters`` to continue from (the CSV already holds its rows).
    :param run_state: what else the checkpoint records (provenance of each segment, wall time so far).
    """

    COUNTERS = ("env_steps", "next_eval", "falls", "worst_return")

    def __init__(self, task: str, eval_env: gym.Env, csv_path: Path, eval_every: int, eval_episodes: int, skill_model: SkillModel | None,
                 checkpoint_folder: Path | None = None, resume_state: dict[str, Any] | None = None, run_state: dict[str, Any] | None = None) -> None:
        super().__init__()
        self.task, self.eval_env, self.csv_path = task, eval_env, csv_path
        self.eval_every, self.eval_episodes, self.skill_model = eval_every, eval_episodes, skill_model
        self.env_steps, self.next_eval, self.falls, self.worst_return = 0, 0, 0, float("inf")
        self.resumed = resume_state is not None
        for key, value in (resume_state or {}).items():
            setattr(self, key, value)
        self.checkpoint_folder, self.run_state = checkpoint_folder, run_state or {}
        self.segment_start = time.perf_counter()
        self.executed: list[tuple[np.ndarray, np.ndarray]] = []
        self.episodes: list[dict[str, Any]] = []  # training episodes since the last evaluation (seed<k>_episodes.csv)
        self.clock, self.steps_at_clock = time.perf_counter(), self.env_steps
        self.gate_rate = GateRate()
        self.action_dim = eval_env.unwrapped.action_space.shape[0]  # raw actions, also under a latent wrapper

    def _on_training_start(self) -> None:
        self.clock = time.perf_counter()
        self.start_episodes()
        if self.resumed:
            return
        with self.csv_path.open("w", newline="") as f:
            csv.writer(f).writerow(COLUMNS)
        self.evaluate()

    def _on_step(self) -> bool:
        obs = self.model._last_obs  # the observation the actions were taken at (updated after this callback)
        actions = self.locals["actions"]
        for i, info in enumerate(self.locals["infos"]):
            self.env_steps += int(info.get("env_steps", 1))
            self.falls += int(info.get("collisions", 0))  # the task's own unsafe events (maze2d's wall strikes), if any
            raw = info.get("raw_actions", actions[i])
            self.executed.append((np.asarray(obs[i]), np.asarray(raw).reshape(-1, self.action_dim)[0]))
            if self.locals["dones"][i]:
                fell = not info.get("TimeLimit.truncated", False)
                self.falls += int(fell)
                if "episode" in info:
                    self.worst_return = min(self.worst_return, float(info["episode"]["r"]))
                    self.episodes.append(self.episode_row(info["episode"], fell, i))
        if self.env_steps >= self.next_eval:
            self.evaluate()
        return True

    def finish(self) -> None:
        """Evaluate the last stretch when the run's steps are not a multiple of ``eval_every``."""
        if self.env_steps > self.steps_at_clock:
            self.evaluate()

    def wall_s(self) -> float:
        """Wall time of the whole run so far: earlier segments plus this one."""
        return float(self.run_state.get("wall_s", 0.0)) + time.perf_counter() - self.segment_start

    def manifold_distance(self) -> float:
        if self.skill_model is None or not self.executed:
            return float("nan")
        obs = th.as_tensor(np.stack([o for o, _ in self.executed]), dtype=th.float32)
        actions = th.as_tensor(np.stack([a for _, a in self.executed]), dtype=th.float32)
        with th.no_grad():
            return float(self.skill_model.reconstruction_error(obs, actions).sqrt().mean())

    def episode_row(self, episode: dict[str, Any], fell: bool, env: int) -> dict[str, Any]:
        """One finished training episode of env ``env``, with what SPAARS's curriculum and KL budget stood at when it
        ended (``probe``: the policy played it by its mode for the windows of the phase it ended in: the KL trust
        region's in Phase 1, ``handover_guard``'s after)."""
        model = self.model
        row: dict[str, Any] = {"step": self.env_steps, "return": float(episode["r"]), "length": int(episode["l"]), "fell": int(fell),
                               "phase": getattr(model, "phase", ""), "alpha": getattr(model, "alpha", ""),
                               "latent_target_kl": "", "kl_reference": "", "probe": ""}
        if getattr(model, "latent_divergence", None) == "prior_kl" and model.target_latent_entropy is not None:
            region = model.kl_trust_region
            row["latent_target_kl"] = -float(model.target_latent_entropy)
            row["kl_reference"] = "" if region.reference is None else region.reference
        windows = getattr(model, "probe_windows", None)
        if windows is not None and windows.evidence == "mode":  # the ended episode's kind: the model flips it after this callback
            row["probe"] = int(windows.counts(env))
        return row

    @property
    def episodes_path(self) -> Path:
        return self.csv_path.with_name(self.csv_path.stem + "_episodes.csv")

    def start_episodes(self) -> None:
        """A fresh run starts ``seed<k>_episodes.csv``; a resumed one drops the rows after its checkpoint, which it redoes."""
        kept = [r for r in csv.DictReader(self.episodes_path.open())] if self.resumed and self.episodes_path.exists() else []
        with self.episodes_path.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=EPISODE_COLUMNS)
            writer.writeheader()
            writer.writerows(r for r in kept if int(r["step"]) <= self.env_steps)

    def write_episodes(self) -> None:
        """Appends the training episodes since the last evaluation to ``seed<k>_episodes.csv``."""
        with self.episodes_path.open("a", newline="") as f:
            csv.DictWriter(f, fieldnames=EPISODE_COLUMNS).writerows(self.episodes)
        self.episodes.clear()

    def write_curriculum(self, model: Any) -> None:
        """SPAARS's exit-test inputs at this evaluation, beside the run's CSV (``seed<k>_curriculum.csv``)."""
        path = self.csv_path.with_name(self.csv_path.stem + "_curriculum.csv")
        row = {"step": self.env_steps, "phase": model.phase, "bc_loss_ema": model.bc_loss_ema,
               "epsilon_bc": model.epsilon_bc, "rnd_ema": model.plateau_detector.ema,
               "rnd_relative_change": model.plateau_detector.relative_change, "plateau_tau": model.plateau_detector.tau,
               "latent_ent_coef": float(model.log_latent_ent_coef.detach().exp()),
               "latent_target_entropy": model.target_latent_entropy,
               "ent_coef": float(model.log_ent_coef.detach().exp())}
        # A resumed run redoes the steps after its checkpoint: their rows are replaced, as in the run's CSV.
        kept = [r for r in csv.DictReader(path.open())] if path.exists() else []
        kept = [r for r in kept if int(r["step"]) < self.env_steps]
        with path.open("w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(row))
            writer.writeheader()
            writer.writerows([*kept, row])

    def evaluate(self) -> None:
        elapsed = time.perf_counter() - self.clock
        speed = (self.env_steps - self.steps_at_clock) / elapsed if self.env_steps > self.steps_at_clock else float("nan")
        returns, success = evaluate_episodes(self.model, self.eval_env, self.eval_episodes)
        mean, std = float(np.mean(returns)), float(np.std(returns))  # evaluate_policy's own mean and std
        model = self.model
        row = {
            "step": self.env_steps,
            "normalized": float(sb3_spaars.get_normalized_score(self.task, mean)),
            "return": float(mean),
            "return_std": float(std),
            "falls": self.falls,
            "worst_train_return": self.worst_return if np.isfinite(self.worst_return) else float("nan"),
            "manifold_distance": self.manifold_distance(),
            "steps_per_s": speed,
            "phase": getattr(model, "phase", ""),
            "alpha": getattr(model, "alpha", ""),
            "gate_fire_rate": self.gate_rate.read(model),
            "success": success,
        }
        with self.csv_path.open("a", newline="") as f:
            csv.writer(f).writerow([row[c] for c in COLUMNS])
        if isinstance(model, sb3_spaars.SPAARS):
            self.write_curriculum(model)
        self.write_episodes()
        print(f"[benchmarks] {self.csv_path}: step {row['step']} normalized {row['normalized']:.1f} falls {row['falls']} "
              f"{speed:.1f} steps/s", flush=True)
        self.executed.clear()
        self.next_eval = (self.env_steps // self.eval_every + 1) * self.eval_every
        if self.checkpoint_folder is not None and self.env_steps > 0:
            counters = {key: getattr(self, key) for key in self.COUNTERS}
            state = {**self.run_state, "counters": counters, "wall_s": self.wall_s()}
            save_checkpoint(self.checkpoint_folder, self.model, state)
        self.clock, self.steps_at_clock = time.perf_counter(), self.env_steps


def evaluate_episodes(model: BaseAlgorithm, env: gym.Env, episodes: int) -> tuple[list[float], float]:
    """``episodes`` deterministic episodes: their returns and the share whose last ``info["success"]`` is true (the
    maze2d tasks; ``nan`` where the env reports none)."""
    successes: list[float] = []

    def record_success(local: dict[str, Any], _: dict[str, Any]) -> None:
        if local["done"] and "success" in local["info"]:
            successes.append(float(local["info"]["success"]))

    returns, _ = evaluate_policy(model, env, n_eval_episodes=episodes, deterministic=True, callback=record_success,
                                 return_episode_rewards=True, warn=False)  # fmt: skip
    return [float(r) for r in returns], float(np.mean(successes)) if successes else float("nan")


def evaluation_env(env: gym.Env, seed: int, from_step: int) -> Monitor:
    """A run's evaluation env, seeded from its seed and the step it (re)starts at, so a repeated run repeats its evaluations."""
    eval_env = Monitor(env)
    eval_env.reset(seed=seed + 10_000 + from_step)
    return eval_env


def dataset_provenance(dataset: dict[str, Any] | None) -> dict[str, Any] | None:
    """The generator's provenance record of a dataset (from its Minari metadata on disk), or what is known without it."""
    if not dataset:
        return None
    metadata = Path(str(dataset.get("path", ""))) / "data" / "metadata.json"
    if metadata.is_file():
        record = json.loads(metadata.read_text()).get("sb3_spaars")
        if record:
            return record
    return {"source": dataset.get("source"), "dataset_id": dataset.get("dataset_id")}


def run_paths(out: Path, task: str, method: str, seed: int) -> tuple[Path, Path]:
    folder = out / task / method
    return folder / f"seed{seed}.csv", folder / f"seed{seed}.json"


def is_finished(out: Path, task: str, method: str, seed: int, steps: int) -> bool:
    _, meta_path = run_paths(out, task, method, seed)
    if not meta_path.is_file():
        return False
    meta = json.loads(meta_path.read_text())
    return meta.get("status") == "finished" and meta.get("steps", 0) >= steps


SETTING_NAMES = {"hyperparams": "hyperparameters (hyperparams/)", "eval_every": "--eval-every", "eval_episodes": "--eval-episodes"}


class RunError(RuntimeError):
    """A run the harness will not start without being told to (it would replace a result or a checkpoint)."""


def resumable(folder: Path, settings: dict[str, Any], csv_path: Path) -> tuple[Path, dict[str, Any]] | None:
    """The run's latest checkpoint if its CSV holds its rows.

    :raises RunError: the checkpoint was made with other settings (hyperparameters, evaluation).
    """
    found = latest_checkpoint(folder)
    if found is None or not csv_path.is_file():
        return None
    path, state = found
    changed = [SETTING_NAMES[key] for key, value in settings.items() if state.get(key) != value]
    if changed:  # its steps are not discarded silently: the user chooses between them and the new settings
        raise RunError(f"{path} was made with other {' and '.join(changed)} than this run now has")
    step = checkpoint_step(state)
    with csv_path.open(newline="") as f:
        rows = list(csv.reader(f))
    header = tuple(rows[0])
    if header != COLUMNS[: len(header)]:
        return None
    missing = ["nan"] * (len(COLUMNS) - len(header))  # columns an older harness did not write
    kept = [list(COLUMNS), *(r + missing for r in rows[1:] if int(r[0]) <= step)]  # rows after the checkpoint are redone
    if int(kept[-1][0]) != step:
        return None
    with csv_path.open("w", newline="") as f:
        csv.writer(f).writerows(kept)
    return path, state


def run_one(out: Path, task: str, method_name: str, seed: int, steps: int, eval_every: int, eval_episodes: int,
            checkpoints: Path | None = CHECKPOINTS_DIR, restart: bool = False) -> Path:
    """Train one method on one task and seed, from its last checkpoint if it has one, writing its CSV and (at the end) its JSON.

    A finished run's JSON stays while the run is extended: it vouches for the CSV's rows up to its ``steps``.

    :param restart: start from step 0 even if a checkpoint exists (deleting it), replacing a finished run's CSV and JSON.
    :raises RunError: the run finished with fewer steps, has no checkpoint to extend from, and ``restart`` is off.
    """
    th.set_num_threads(1)
    method = METHODS[method_name]
    csv_path, meta_path = run_paths(out, task, method_name, seed)
    csv_path.parent.mkdir(parents=True, exist_ok=True)
    skill_path = skill_model_path(task)
    hyperparams = method.hyperparams(task)
    kwargs, wrapper = constructor_kwargs(hyperparams)
    if method.uses_skill_model and method.algo.startswith("spaars_") and not kwargs.get("skill_model"):
        kwargs["skill_model"] = str(skill_path)  # the task's CVAE, unless the entry names its own (OPAL on maze2d)
    settings = {"hyperparams": {k: repr(v) for k, v in hyperparams.items()}, "eval_every": eval_every, "eval_episodes": eval_episodes}

    def make_env() -> gym.Env:
        env = gym.make(task)
        return wrapper(env) if wrapper is not None else env

    # The code and the CVAE this run (or segment) starts from: HEAD may move while it runs, and each session refits
    # the CVAE (logs/ does not travel), so its hash is taken here, per segment, not when the JSON is written.
    # The files the entry itself names (SPAARS-SUPE's OPAL and OPAL-IQL), which the run decodes with and inherits from.
    named = {str(kwargs[key]) for key in ("skill_model", "latent_init") if isinstance(kwargs.get(key), str | Path)}
    entry_files = sorted(f for f in named - {str(skill_path)} if Path(f).is_file())  # a missing one: SPAARS names the fix
    origin = provenance(
        skill_model_sha256=sha256(skill_path),
        **({"entry_files_sha256": {f: sha256(f) for f in entry_files}} if entry_files else {}),
    )
    folder = checkpoint_dir(checkpoints, task, method_name, seed) if checkpoints is not None else None
    if restart and folder is not None:
        shutil.rmtree(folder, ignore_errors=True)
    try:
        found = resumable(folder, settings, csv_path) if folder is not None else None
    except RunError as exc:
        raise RunError(f"{exc}; restore them to resume it, or discard it and {csv_path} and run from step 0 with "
                       f"`python -m benchmarks.run --tasks {task} --methods {method_name} --seeds {seed} --steps {steps} "
                       f"--eval-every {eval_every} --eval-episodes {eval_episodes} --restart`.") from None
    if found is None:
        finished = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
        if finished.get("status") == "finished" and not restart:
            raise RunError(f"{meta_path} finished {finished.get('steps')} steps and has no usable checkpoint in {folder} to extend it "
                           f"to {steps}; pass --restart to run it again from step 0 (its CSV and JSON will be replaced).")
        meta_path.unlink(missing_ok=True)  # an old record must not vouch for the new CSV
        model = ALGOS[method.algo](env=Monitor(make_env()), seed=seed, device="cpu", verbose=0, **kwargs)
        run_state = {**settings, "segments": [{"from_step": 0, **origin}], "wall_s": 0.0}
        resume_state = None
    else:
        path, state = found
        print(f"[benchmarks] resuming {csv_path} from step {checkpoint_step(state)} ({path})", flush=True)
        reattach = {"offline_data": kwargs["offline_data"]} if "offline_data" in kwargs else {}
        model = load_checkpoint(path, ALGOS[method.algo], Monitor(make_env()), seed, **reattach)
        run_state = {**state, "segments": [*state["segments"], {"from_step": checkpoint_step(state), **origin}]}
        resume_state = state["counters"]
    skill_model = SkillModel.load(skill_path)
    eval_env = evaluation_env(make_env(), seed, (resume_state or {}).get("env_steps", 0))
    callback = BenchmarkCallback(task, eval_env, csv_path, eval_every, eval_episodes, skill_model, folder, resume_state, run_state)
    try:
        horizon = int(model.get_env().get_attr("horizon")[0])  # agent steps are H-step windows under a latent wrapper
    except AttributeError:
        horizon = 1
    model.learn(total_timesteps=max(-(-steps // horizon) - model.num_timesteps, 0), callback=callback,
                reset_num_timesteps=found is None)
    callback.finish()
    dataset = getattr(model, "dataset_metadata", None)
    segments = run_state["segments"]
    record = dict(
        segments[0],
        segments=segments if len(segments) > 1 else None,
        status="finished", task=task, method=method_name, algo=method.algo, conf=f"hyperparams/{method.conf}",
        overrides=dict(method.overrides), seed=seed,
        steps=callback.env_steps, eval_every=eval_every, eval_episodes=eval_episodes, wall_s=round(callback.wall_s(), 1),
        command=f"python -m benchmarks.run --tasks {task} --methods {method_name} --seeds {seed} --steps {steps} "
                f"--eval-every {eval_every} --eval-episodes {eval_episodes}",
        hyperparams=settings["hyperparams"], skill_model=str(skill_path),
        skill_model_fit={k: v for k, v in skill_model.train_report.items() if k not in ("dataset", "task_id")},
        skill_model_dataset=skill_model.train_report.get("dataset"),
        dataset_provenance=dataset_provenance(dataset or skill_model.train_report.get("dataset")),
        replay_buffer_dataset={k: v for k, v in dataset.items() if k != "minari_metadata"} if dataset else None,
        phase_log=getattr(model, "phase_log", None),
        latent_init_report=getattr(model, "latent_init_report", None),
    )
    meta_path.write_text(json.dumps(record, indent=2, default=str))
    return csv_path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.run", description=__doc__.split("\n")[0])
    parser.add_argument("--tasks", nargs="+", default=["hopper-medium", "walker2d-medium"])
    parser.add_argument("--methods", nargs="+", default=list(METHODS), choices=list(METHODS))
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    parser.add_argument("--steps", type=positive_int, default=100_000)
    parser.add_argument("--eval-every", type=positive_int, default=10_000)
    parser.add_argument("--eval-episodes", type=positive_int, default=10)
    parser.add_argument("--out", type=Path, default=RESULTS_DIR, help="results folder")
    parser.add_argument("--jobs", type=positive_int, default=1, help="runs in parallel, one process and one torch thread each")
    parser.add_argument("--checkpoints", type=Path, default=CHECKPOINTS_DIR, help="where runs checkpoint after every evaluation")
    parser.add_argument("--restart", action="store_true", help="run the unfinished runs again from step 0, deleting their checkpoints")
    args = parser.parse_args(argv)
    for task in args.tasks:
        sb3_spaars.get_task(task)  # unknown ids fail here, before anything runs
        skill_model_path(task)  # pretrain once, not once per job
    todo = [(t, m, s) for s in args.seeds for t in args.tasks for m in args.methods if not is_finished(args.out, t, m, s, args.steps)]
    stuck = [run_paths(args.out, *run)[1] for run in todo
             if is_finished(args.out, *run, 0) and latest_checkpoint(checkpoint_dir(args.checkpoints, *run)) is None]
    if stuck and not args.restart:
        print("[benchmarks] these runs finished with fewer steps and have no checkpoint to extend from: "
              f"{', '.join(map(str, stuck))}. Pass --restart to run them again from step 0 (replacing their results), "
              "or leave them out of --tasks/--methods/--seeds.", file=sys.stderr)
        return 2
    print(f"[benchmarks] {len(todo)} runs to do", flush=True)
    if args.jobs <= 1:
        refused = 0
        for task, method, seed in todo:
            try:
                run_one(args.out, task, method, seed, args.steps, args.eval_every, args.eval_episodes, args.checkpoints, args.restart)
            except RunError as error:  # the other runs go on, as with --jobs > 1
                print(f"[benchmarks] {error}", file=sys.stderr)
                refused += 1
        return 2 if refused else 0
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    running: list[subprocess.Popen] = []
    failed = 0
    for task, method, seed in todo:
        while len(running) >= args.jobs:
            time.sleep(5)
            failed += sum(p.returncode != 0 for p in running if p.poll() is not None)
            running = [p for p in running if p.returncode is None]
        cmd = [sys.executable, "-m", "benchmarks.run", "--tasks", task, "--methods", method, "--seeds", str(seed), "--out", str(args.out),
               "--steps", str(args.steps), "--eval-every", str(args.eval_every), "--eval-episodes", str(args.eval_episodes),
               "--checkpoints", str(args.checkpoints), *(["--restart"] if args.restart else [])]
        running.append(subprocess.Popen(cmd, env=env))
    failed += sum(p.wait() != 0 for p in running)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
