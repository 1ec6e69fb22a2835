"""The skill-model interface shared by the CVAE and OPAL: a frozen decoder from a bounded latent z to raw actions."""

from __future__ import annotations

import abc
import hashlib
import json
import math
import warnings
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from torch import nn

from sb3_spaars.common.networks import GAUSSIAN_LOG_STD_BOUNDS

# PLAS's latent range: the latent policy acts in [-2, 2]^k, where a N(0, 1) prior puts almost all its mass.
DEFAULT_LATENT_BOUND = 2.0


class SkillShapeError(ValueError):
    """A skill model used with data or an env of other shapes; the message names the numbers."""


def gaussian_params(out: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """Split a network's ``2k`` outputs into a Gaussian's mean and (clamped) log-std."""
    mean, log_std = out.chunk(2, dim=-1)
    return mean, log_std.clamp(*GAUSSIAN_LOG_STD_BOUNDS)


def constructor_config(arguments: dict[str, Any]) -> dict[str, Any]:
    """A subclass's constructor arguments (``locals()``) as plain data, so ``save`` can rebuild the model."""
    config = {k: v for k, v in arguments.items() if k not in ("self", "__class__")}
    for key in ("action_low", "action_high"):
        config[key] = np.asarray(config[key], dtype=np.float32).tolist()
    if "hidden" in config:
        config["hidden"] = tuple(int(h) for h in config["hidden"])
    return config


def gaussian_kl_per_dim(mu_q: th.Tensor, log_std_q: th.Tensor, mu_p: th.Tensor, log_std_p: th.Tensor) -> th.Tensor:
    """KL(N(mu_q, std_q^2) || N(mu_p, std_p^2)) per latent dimension (last axis kept)."""
    var_q, var_p = (2 * log_std_q).exp(), (2 * log_std_p).exp()
    return log_std_p - log_std_q + (var_q + (mu_q - mu_p) ** 2) / (2 * var_p) - 0.5


def check_latent_dim(latent_dim: int, limit: int, what: str, allow_large_latent: bool) -> None:
    """The paper assumes k < d: a latent as large as what it encodes compresses nothing."""
    if latent_dim < 1:
        raise SkillShapeError(f"latent_dim must be at least 1, got {latent_dim}.")
    if latent_dim >= limit and not allow_large_latent:
        raise SkillShapeError(
            f"latent_dim {latent_dim} >= {what} {limit}: the latent space would not be smaller than what it "
            "encodes (the paper assumes k < d). Pass a smaller latent_dim, or allow_large_latent=True to insist."
        )


class SkillModel(nn.Module, abc.ABC):
    """A latent action space: ``decode(z, obs)`` maps z in ``[-latent_bound, latent_bound]^k`` to raw actions.

    Subclasses set :attr:`horizon` (1 for the CVAE, H for OPAL) and implement :meth:`encode`,
    :meth:`decode` and :meth:`prior`. After :meth:`freeze` the model is a fixed, differentiable map: gradients
    flow through ``decode`` into ``z`` (and so into a latent policy) but never into the model's weights.

    :param obs_dim: observation size.
    :param action_dim: raw action size.
    :param latent_dim: k.
    :param action_low: lower bound of the raw action space (decoded actions stay inside it).
    :param action_high: upper bound of the raw action space.
    :param latent_bound: the latent action space is ``[-latent_bound, latent_bound]^k``.
    """

    kind: ClassVar[str] = "skill"
    horizon: int = 1
    registry: ClassVar[dict[str, type[SkillModel]]] = {}
    # Registered buffers and the subclass's networks, declared for the type checker.
    action_low: th.Tensor
    action_high: th.Tensor
    prior_net: nn.Module

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        SkillModel.registry[cls.kind] = cls

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        latent_dim: int,
        action_low: np.ndarray | list[float],
        action_high: np.ndarray | list[float],
        latent_bound: float = DEFAULT_LATENT_BOUND,
    ) -> None:
        super().__init__()
        self.obs_dim, self.action_dim, self.latent_dim = int(obs_dim), int(action_dim), int(latent_dim)
        self.latent_bound = float(latent_bound)
        low = th.as_tensor(np.asarray(action_low, dtype=np.float32).reshape(action_dim))
        high = th.as_tensor(np.asarray(action_high, dtype=np.float32).reshape(action_dim))
        if not (th.isfinite(low).all() and th.isfinite(high).all()):
            raise SkillShapeError("The action space must be bounded: decoded actions are squashed into it.")
        self.register_buffer("action_low", low)
        self.register_buffer("action_high", high)
        self.config: dict[str, Any] = {}
        self.train_report: dict[str, Any] = {}

    # -- the interface -------------------------------------------------------------------------------------
    @abc.abstractmethod
    def encode(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Posterior q(z | ...) as ``(mean, log_std)``."""

    @abc.abstractmethod
    def decode(self, z: th.Tensor, obs: th.Tensor) -> th.Tensor:
        """Deterministic mode Dec(z, s), inside the action bounds; differentiable in ``z``."""

    def prior(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Learned prior p(z | s) as ``(mean, log_std)``, from the subclass's ``prior_net``."""
        return gaussian_params(self.prior_net(obs))

    def prior_obs(self, obs: th.Tensor) -> th.Tensor:
        """The observation the prior conditions on, from a training item's observations."""
        return obs

    def elbo_terms(self, obs: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor, tuple[th.Tensor, th.Tensor]]:
        """The two ELBO terms per item: squared reconstruction error ``(B,)`` (summed over a chunk's steps)
        and KL(q || p) per latent dimension ``(B, k)``; and the prior ``(mean, log_std)`` they used."""
        mean, log_std = self.encode(obs, actions)
        z = mean + log_std.exp() * th.randn_like(mean)
        recon = ((self.decode(z, obs) - actions) ** 2).sum(-1)
        recon = recon.sum(-1) if recon.ndim == 2 else recon
        prior = self.prior(self.prior_obs(obs))
        return recon, gaussian_kl_per_dim(mean, log_std, *prior), prior

    def reconstruction_error(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """``||a - Dec(Enc(...), s)||^2`` per step, with the posterior mean as Enc (Proposition 2's eps_rec)."""
        mean, _ = self.encode(obs, actions)
        return ((self.decode(mean, obs) - actions) ** 2).sum(-1).reshape(-1)

    @abc.abstractmethod
    def embed_step(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """The posterior mean of one step ``(s, a)``: where an executed action sits in the latent space."""

    # -- shared machinery ----------------------------------------------------------------------------------
    def squash_action(self, pre_tanh: th.Tensor) -> th.Tensor:
        """Map an unbounded decoder output into ``[action_low, action_high]``."""
        return self.action_low + 0.5 * (th.tanh(pre_tanh) + 1.0) * (self.action_high - self.action_low)

    @property
    def latent_space(self) -> spaces.Box:
        """The bounded latent action space, as a Gymnasium Box."""
        return spaces.Box(-self.latent_bound, self.latent_bound, shape=(self.latent_dim,), dtype=np.float32)

    def freeze(self) -> SkillModel:
        """Stop all weight updates and switch to evaluation mode (fixed batch-norm statistics)."""
        self.eval()
        for param in self.parameters():
            param.requires_grad_(False)
            param.grad = None
        outside = float(self.train_report.get("outside_latent_bound", 0.0))
        if outside > 2.0 * self.tolerated_outside_share():
            warnings.warn(
                f"{outside:.0%} of this {self.kind.upper()}'s held-out latents lie outside its latent box "
                f"[-{self.latent_bound:g}, {self.latent_bound:g}]^{self.latent_dim}, where latent actors act: they cannot "
                "reproduce those actions. Refit it with python -m sb3_spaars.skills.pretrain (whose prior anchor keeps "
                "the latents near N(0, I)), or give a larger latent_bound.",
                stacklevel=2,
            )
        return self

    def tolerated_outside_share(self) -> float:
        """The share of N(0, I) latents outside the default box ``[-2, 2]^k``, what a latent box may leave out:
        ``freeze()`` warns when the training report's share is more than twice it (the latents have left the box),
        and a fit widens a box that leaves out more (:func:`~sb3_spaars.skills.train.widened_latent_bound`)."""
        return 1.0 - math.erf(DEFAULT_LATENT_BOUND / math.sqrt(2.0)) ** self.latent_dim

    @property
    def frozen(self) -> bool:
        return not any(p.requires_grad for p in self.parameters())

    def check_spaces(self, observation_space: spaces.Space, action_space: spaces.Space, what: str = "the env") -> None:
        """Raise :class:`SkillShapeError` naming the numbers if this model does not fit ``what``'s spaces."""
        if not isinstance(action_space, spaces.Box):
            raise SkillShapeError(f"{what} has a {type(action_space).__name__} action space; skills need a Box.")
        obs_shape, act_shape = tuple(observation_space.shape or ()), tuple(action_space.shape)
        if obs_shape != (self.obs_dim,) or act_shape != (self.action_dim,):
            raise SkillShapeError(
                f"The skill model was trained for observations ({self.obs_dim},) and actions ({self.action_dim},), "
                f"but {what} has observations {obs_shape} and actions {act_shape}."
            )

    def save(self, path: str | Path) -> None:
        """Weights and constructor config in one file, loadable by :meth:`load` with no other arguments."""
        th.save(
            {"kind": self.kind, "config": self.config, "state_dict": self.state_dict(), "train_report": self.train_report},
            Path(path),
        )

    @classmethod
    def load(cls, path: str | Path, device: str | th.device = "cpu") -> SkillModel:
        """Load a model written by :meth:`save`; the result is frozen."""
        path = Path(path)
        if not path.is_file():
            raise SkillShapeError(
                f"No skill model at {path}: fit one with `python -m sb3_spaars.skills.pretrain TASK --model cvae|opal "
                f"-o {path}` (hyperparams/supe.yml's comment has SUPE's OPAL settings), or give the path of a saved one."
            )
        try:
            blob = th.load(path, map_location=device, weights_only=False)
            model_cls = SkillModel.registry[blob["kind"]]
        except Exception as exc:
            raise SkillShapeError(f"Cannot load a skill model from {path}: {type(exc).__name__}: {exc}") from exc
        if cls is not SkillModel and not issubclass(model_cls, cls):
            raise SkillShapeError(f"{path} holds a '{blob['kind']}' skill model, not a {cls.__name__}.")
        model = model_cls(**blob["config"])
        model.load_state_dict(blob["state_dict"])
        model.train_report = blob.get("train_report", {})
        return model.to(device).freeze()

    def fingerprint(self) -> str:
        """SHA-256 of the kind, the constructor config and every weight: the same for the same frozen model wherever it
        was saved or loaded, so something trained in this model's latent space can check it is used with it."""
        digest = hashlib.sha256(json.dumps({"kind": self.kind, "config": self.config}, sort_keys=True, default=str).encode())
        for name, tensor in sorted(self.state_dict().items()):
            digest.update(name.encode())
            digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
        return digest.hexdigest()

    @th.no_grad()
    def decode_numpy(self, z: np.ndarray, obs: np.ndarray) -> np.ndarray:
        """``decode`` for one (or a batch of) numpy latent(s) and observation(s)."""
        device = self.action_low.device
        z_t = th.as_tensor(np.asarray(z, dtype=np.float32), device=device)
        obs_t = th.as_tensor(np.asarray(obs, dtype=np.float32), device=device)
        single = obs_t.ndim == 1
        if single:
            z_t, obs_t = z_t[None], obs_t[None]
        action = self.decode(z_t, obs_t).cpu().numpy()
        return action[0] if single else action


def default_latent_dim(action_dim: int) -> int:
    """Half the action dimension, rounded up (2 for Hopper, 3 for Walker2d and HalfCheetah)."""
    return max(1, math.ceil(action_dim / 2))
