"""d3rlpy's side of ``benchmarks.peer_lockstep``: run by the peer venv's Python, not this project's.

    <peer venv>/bin/python benchmarks/peer_lockstep_d3rlpy.py BATCHES.npz OUT_DIR --checkpoints 1 10 100 --horizon 100000

Makes d3rlpy's IQL with the settings ``peer_d3rlpy.py`` trains with, saves its initial weights, then feeds its update
step the batches in ``BATCHES.npz`` (rewards already scaled), one per gradient step, and at every checkpoint writes
``OUT_DIR/d3rlpy_<step>.npz``: every parameter under d3rlpy's own names (``policy/``, ``q/``, ``qt/``, ``v/``) and the
networks' outputs on the probe states (``probe/*``). ``d3rlpy_0.npz`` holds the initial weights the project's side
starts from; ``d3rlpy_policy.pt``, the last weights saved as ``peer_d3rlpy.py`` saves the policies it evaluates.
With ``--data`` (the ``.npz`` ``benchmarks.peer`` exports) it also writes ``OUT_DIR/d3rlpy_data.json``, a fingerprint
of the transitions d3rlpy's IQL samples from (:func:`data_fingerprint`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from peer_d3rlpy import build_iql, load_mdp_dataset  # this folder is on sys.path when the script runs


def data_fingerprint(path: Path, rows_out: Path) -> dict[str, object]:
    """What d3rlpy's IQL trains on, from the exported data: every transition its picker gives (count, falls, and the
    sums of r, s, a and of s' where not terminal), and the return range its reward scaler divides by. Writes the
    transitions themselves to ``rows_out`` (``.npy``, one float32 row ``(s, a, r, s', terminal)`` each, in order)."""
    import numpy as np
    from d3rlpy.dataset import BasicTransitionPicker
    from d3rlpy.preprocessing import ReturnBasedRewardScaler

    dataset, picker = load_mdp_dataset(path), BasicTransitionPicker()
    count, falls, rewards = 0, 0.0, 0.0
    obs, act, nxt = 0.0, 0.0, 0.0
    rows = []
    for episode in dataset.episodes:
        for index in range(episode.transition_count):
            t = picker(episode, index)
            count, falls, rewards = count + 1, falls + t.terminal, rewards + float(t.reward[0])
            obs, act = obs + t.observation.astype(np.float64), act + t.action.astype(np.float64)
            nxt = nxt if t.terminal else nxt + t.next_observation.astype(np.float64)
            parts = (t.observation, t.action, np.reshape(t.reward, 1), t.next_observation, [t.terminal])
            rows.append(np.concatenate([np.asarray(x, dtype=np.float32).reshape(-1) for x in parts]))
    np.save(rows_out, np.stack(rows))
    scaler = ReturnBasedRewardScaler(multiplier=1000.0)
    scaler.fit_with_transition_picker(dataset.episodes, picker)
    return {
        "transitions": count,
        "terminals": falls,
        "reward_sum": rewards,
        "observation_sum": list(obs),
        "action_sum": list(act),
        "next_observation_sum": list(nxt),
        "return_range": float(scaler.return_max - scaler.return_min),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="peer_lockstep_d3rlpy.py", description=__doc__.split("\n")[0])
    parser.add_argument("batches", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--checkpoints", type=int, nargs="+", required=True)
    parser.add_argument("--horizon", type=int, default=100_000, help="the actor's cosine schedule's T_max")
    parser.add_argument("--data", type=Path, help="the exported dataset: also fingerprint what d3rlpy trains on")
    args = parser.parse_args(argv)

    import d3rlpy
    import numpy as np
    import torch
    from d3rlpy.torch_utility import TorchMiniBatch

    torch.set_num_threads(1)
    d3rlpy.seed(0)
    batches = np.load(args.batches)
    iql, settings = build_iql(args.horizon)
    obs_dim, action_dim = batches["obs"].shape[-1], batches["act"].shape[-1]
    iql.create_impl((obs_dim,), action_dim)
    modules = iql._impl._modules  # the update step itself, fed our batches instead of its replay buffer's

    def snapshot(step: int) -> None:
        arrays = {}
        for prefix, net in (("policy", modules.policy), ("q", modules.q_funcs), ("qt", modules.targ_q_funcs)):
            arrays.update({f"{prefix}/{k}": v.numpy().copy() for k, v in net.state_dict().items()})
        arrays.update({f"v/{k}": v.numpy().copy() for k, v in modules.value_func.state_dict().items()})
        with torch.no_grad():
            obs, act = torch.from_numpy(batches["probe_obs"]), torch.from_numpy(batches["probe_act"])
            out = modules.policy(obs)
            arrays["probe/mean"] = out.squashed_mu.numpy()
            arrays["probe/log_std"] = out.logstd.numpy().reshape(-1)
            arrays["probe/v"] = modules.value_func(obs).numpy().reshape(-1)
            arrays["probe/q"] = np.stack([q(obs, act).q_value.numpy().reshape(-1) for q in modules.q_funcs])
        np.savez(args.out / f"d3rlpy_{step}.npz", **arrays)

    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "d3rlpy_settings.json").write_text(
        json.dumps({"d3rlpy": d3rlpy.__version__, "torch": torch.__version__, "settings": settings}, indent=2)
    )
    if args.data is not None:
        fingerprint = data_fingerprint(args.data, args.out / "d3rlpy_transitions.npy")
        (args.out / "d3rlpy_data.json").write_text(json.dumps(fingerprint, indent=2))
    snapshot(0)
    n = batches["obs"].shape[1]
    step = 0
    for checkpoint in sorted(args.checkpoints):
        while step < checkpoint:
            row = {k: torch.from_numpy(batches[k][step]) for k in ("obs", "act", "rew", "next_obs", "term")}
            batch = TorchMiniBatch(
                observations=row["obs"],
                actions=row["act"],
                rewards=row["rew"].reshape(-1, 1),
                next_observations=row["next_obs"],
                next_actions=torch.zeros(n, action_dim),
                returns_to_go=torch.zeros(n, 1),
                terminals=row["term"].reshape(-1, 1),
                intervals=torch.ones(n, 1),
                device="cpu:0",
            )
            iql._impl.update(batch, step)
            step += 1
        snapshot(step)
        print(f"[peer_lockstep_d3rlpy] step {step}", flush=True)
    iql.save_policy(str(args.out / "d3rlpy_policy.pt"))  # the last weights as benchmarks.peer evaluates d3rlpy's
    return 0


if __name__ == "__main__":
    sys.exit(main())
