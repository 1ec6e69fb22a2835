"""d3rlpy's IQL on a dataset exported by ``benchmarks.peer``: run by the peer venv's Python, not this project's.

    <peer venv>/bin/python benchmarks/peer_d3rlpy.py DATA.npz OUT_DIR --seed 0 --steps 100000 --save-every 10000

It imports only numpy, torch and d3rlpy (d3rlpy pins gymnasium 1.0.0, which this project's environment does not
have), trains with d3rlpy's own D4RL locomotion settings (its ``reproductions/offline/iql.py``: expectile 0.7,
temperature 3, AWR weights clipped at 100, rewards scaled by 1000 / the return range, Adam 3e-4, the actor's learning
rate on a cosine schedule over the run, batch 256), and every ``--save-every`` gradient steps writes the greedy
policy as TorchScript, ``OUT_DIR/policy_<step>.pt``, for ``benchmarks.peer`` to evaluate in this project's envs.
``OUT_DIR/settings.json`` records d3rlpy's version and the settings.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

SETTINGS = dict(
    actor_learning_rate=3e-4,
    critic_learning_rate=3e-4,
    batch_size=256,
    gamma=0.99,
    tau=0.005,
    n_critics=2,
    expectile=0.7,
    weight_temp=3.0,
    max_weight=100.0,
)


def build_iql(steps: int) -> tuple[Any, dict[str, Any]]:
    """d3rlpy's IQL with its D4RL locomotion settings (the actor's cosine schedule over ``steps``), made on the CPU,
    and the settings as recorded."""
    import d3rlpy

    iql = d3rlpy.algos.IQLConfig(
        **SETTINGS,
        actor_optim_factory=d3rlpy.optimizers.AdamFactory(
            lr_scheduler_factory=d3rlpy.optimizers.CosineAnnealingLRFactory(T_max=steps)
        ),
        reward_scaler=d3rlpy.preprocessing.ReturnBasedRewardScaler(multiplier=1000.0),
    ).create(device="cpu:0")
    return iql, dict(SETTINGS)


def load_mdp_dataset(path: Path) -> Any:
    """The exported ``.npz`` as d3rlpy's ``MDPDataset`` (episodes split at terminals and timeouts)."""
    import d3rlpy
    import numpy as np

    data = np.load(path)
    return d3rlpy.dataset.MDPDataset(
        observations=data["observations"],
        actions=data["actions"],
        rewards=data["rewards"],
        terminals=data["terminals"].astype(np.float32),
        timeouts=data["timeouts"].astype(np.float32),
        action_space=d3rlpy.ActionSpace.CONTINUOUS,
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="peer_d3rlpy.py", description=__doc__.split("\n")[0])
    parser.add_argument("data", type=Path, help="the .npz benchmarks.peer exported")
    parser.add_argument("out", type=Path, help="folder for the saved policies")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--steps", type=int, default=100_000)
    parser.add_argument("--save-every", type=int, default=10_000)
    args = parser.parse_args(argv)

    import d3rlpy
    import torch

    torch.set_num_threads(1)
    d3rlpy.seed(args.seed)
    dataset = load_mdp_dataset(args.data)
    iql, settings = build_iql(args.steps)
    args.out.mkdir(parents=True, exist_ok=True)
    record = {
        "d3rlpy": d3rlpy.__version__,
        "torch": torch.__version__,
        "seed": args.seed,
        "steps": args.steps,
        "settings": {
            **settings,
            "actor_lr_schedule": f"cosine, T_max={args.steps}",
            "reward_scaler": "return-based x1000",
            "hidden_units": "d3rlpy default (256, 256)",
        },
    }
    (args.out / "settings.json").write_text(json.dumps(record, indent=2))

    def save(algo: object, epoch: int, total_step: int) -> None:
        iql.save_policy(str(args.out / f"policy_{total_step:07d}.pt"))
        print(f"[peer_d3rlpy] step {total_step}: saved policy", flush=True)

    iql.fit(
        dataset,
        n_steps=args.steps,
        n_steps_per_epoch=args.save_every,
        show_progress=False,
        logger_adapter=d3rlpy.logging.NoopAdapterFactory(),
        save_interval=args.steps + 1,
        epoch_callback=save,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
