"""A refactor's check that SPAARS still computes the same numbers: seeded tiny runs of each update path, one digest each.

    python -m benchmarks.fingerprint            # run on the code before and after a change: the lines must be equal

Each line is a variant and K, a SHA-256 prefix of every policy tensor after 700 env steps (Phase 1 -> 2 at 300,
schedule -> Phase 3 at 500; gate from 250), the phase log, both temperatures and the gate tally. Equal lines mean the
same random draws and the same float operations in the same order. Hopper-v5, networks of 16 units, one torch thread.
"""

from __future__ import annotations

import hashlib

import gymnasium as gym
import torch as th

from sb3_spaars import SPAARS
from sb3_spaars.skills import CVAE

PATHS = (("schedule", 2, {"raw_anchor_coef": 0.4}), ("schedule", 3, {}), ("gate", 5, {}))


def digest(model: SPAARS) -> str:
    h = hashlib.sha256()
    for name, tensor in sorted(model.policy.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().cpu().numpy().tobytes())
    return h.hexdigest()[:16]


def main() -> None:
    th.set_num_threads(1)
    space = gym.make("hopper-medium").action_space
    th.manual_seed(0)
    cvae = CVAE(11, 3, 2, space.low, space.high, hidden=(16,))
    for variant, n_critics, extra in PATHS:
        model = SPAARS("MlpPolicy", "hopper-medium", skill_model=cvae, variant=variant, seed=3, device="cpu", learning_starts=100,
                       batch_size=32, max_phase1_steps=300, alpha_steps=200, warmup_steps=250,
                       policy_kwargs={"net_arch": [16], "n_critics": n_critics}, **extra)
        model.learn(700)
        temperatures = (float(model.log_ent_coef.detach().exp()), float(model.log_latent_ent_coef.detach().exp()))
        print(variant, n_critics, digest(model), model.phase_log, temperatures, model.gate_tally.tolist(), flush=True)


if __name__ == "__main__":
    main()
