"""``-optimize`` for ``spaars_sac``: the Optuna search space over SPAARS's own knobs (registered by :mod:`sb3_spaars.zoo`)."""

from __future__ import annotations

from typing import Any

import optuna


def convert_spaars_params(params: dict[str, Any]) -> dict[str, Any]:
    """A trial's sampled values -> constructor keywords (also how ``--trial-id`` reloads a finished trial)."""
    hyperparams = dict(params)
    if "batch_size_pow" in hyperparams:
        hyperparams["batch_size"] = 2 ** hyperparams.pop("batch_size_pow")
    return hyperparams


def sample_spaars_params(trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict) -> dict[str, Any]:
    """Sample the paper's knobs: learning rate, batch size, RND weight, epsilon_BC, plateau tau, ramp length, m, sigma_max.

    The latent dimension is not searched: it is fixed by the skill model the run loads (``skill_kwargs``).
    """
    params = {
        "learning_rate": trial.suggest_float("learning_rate", 1e-4, 1e-3, log=True),
        "batch_size_pow": trial.suggest_int("batch_size_pow", 7, 9),
        "rnd_coef": trial.suggest_float("rnd_coef", 1e-3, 1.0, log=True),
        "epsilon_bc": trial.suggest_float("epsilon_bc", 0.01, 0.2, log=True),
        "plateau_tau": trial.suggest_float("plateau_tau", 0.003, 0.05, log=True),
        "alpha_steps": trial.suggest_categorical("alpha_steps", [10_000, 25_000, 50_000, 100_000]),
        "gate_margin": trial.suggest_float("gate_margin", 0.0, 10.0),
        "gate_sigma_max": trial.suggest_float("gate_sigma_max", 1.0, 30.0, log=True),
    }
    return convert_spaars_params(params)
