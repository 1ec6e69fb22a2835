"""Is this project's IQL d3rlpy's update, step for step? Both fed the same batches from the same initial weights.

    python -m benchmarks.peer_lockstep hopper-medium --steps 3000

``benchmarks.peer`` compares the two implementations by their scores, which swing by tens of points between seeds.
This compares the updates themselves. It draws ``--steps`` batches of 256 from the dataset ``load_dataset(TASK)``
returns (rewards scaled by IQL's 1000 / return range), has d3rlpy's IQL (``peer_lockstep_d3rlpy.py``, in the peer venv)
save its initial weights and train on them, then trains this project's IQL with every one of d3rlpy's settings (the
peer arm ``sb3_spaars_d3rlpy_settings``) from those weights on the same batches, and at each checkpoint reports the
largest parameter difference (relative to that parameter's largest entry) and the largest difference of the actor's
mean, log sigma, V and Q on 2048 probe states. Three comparisons:

- ``as_is``: this project's code against d3rlpy's;
- ``d3rlpy_float_order``: the same, with this project's operations done in d3rlpy's order (each critic member through
  its own ``linear`` instead of one batched matmul; ``r + gamma V(s') (1 - d)`` rather than ``r + (1 - d) gamma V(s')``;
  each member's MSE summed, without SB3's 0.5; d3rlpy's Polyak arithmetic) by :func:`d3rlpy_float_order`, which
  changes no mathematics: if the updates are the same, this is bit for bit d3rlpy's;
- ``one_ulp_perturbation``: this project's code against itself started from weights moved by about one float32 ulp
  (1e-7 relative): how fast rounding noise alone grows in this training.

Beside it, the evaluation: d3rlpy's last weights played as ``benchmarks.peer`` plays d3rlpy's policies (its saved
TorchScript) and by this IQL carrying them, on the same start states. And the data each trains on in
``benchmarks.peer``: the transitions d3rlpy's replay buffer holds (from the dataset as exported) against this IQL's
buffer, by count, falls and sums, and each one's reward scale.

Writes ``benchmarks/results/peer_lockstep.json`` (with the command, commit, d3rlpy's version and the dataset's
provenance) and ``.md``; the batches and d3rlpy's snapshots go to ``logs/peer/lockstep/``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.logger import configure
from stable_baselines3.common.type_aliases import ReplayBufferSamples

import sb3_spaars
from benchmarks.peer import DEFAULT_VENV, PROJECT_ARMS, TorchScriptPolicy, ensure_venv, evaluate, export_dataset
from benchmarks.peer_float_order import d3rlpy_float_order
from benchmarks.run import dataset_provenance, evaluation_env
from sb3_spaars.cli import positive_int
from sb3_spaars.data import OfflineDataset, load_dataset
from sb3_spaars.iql import IQL
from sb3_spaars.iql.iql import return_range_scale
from sb3_spaars.provenance import provenance

WORKER = Path(__file__).with_name("peer_lockstep_d3rlpy.py")
WORK_DIR = Path("logs/peer/lockstep")
OUT = Path("benchmarks/results/peer_lockstep.json")
ARM = "sb3_spaars_d3rlpy_settings"
D3RLPY_LAYERS = ("_encoder._layers.0", "_encoder._layers.2")  # d3rlpy's hidden Linear layers (ReLU between)
PROBES = ("mean", "log_std", "v", "q")


def make_batches(dataset: OfflineDataset, steps: int, batch_size: int = 256, seed: int = 0) -> dict[str, np.ndarray]:
    """``steps`` uniform batches of ``(s, a, r * scale, s', terminal)``, shaped ``(steps, batch_size, ...)``, and 2048
    probe state-action pairs."""
    rng = np.random.default_rng(seed)
    rows = rng.integers(0, dataset.n_transitions, size=(steps, batch_size))
    probe = rng.integers(0, dataset.n_transitions, size=2048)
    as32 = lambda key, index: dataset[key][index].astype(np.float32)  # noqa: E731
    return {
        "obs": as32("observations", rows),
        "act": as32("actions", rows),
        "rew": (dataset["rewards"][rows] * return_range_scale(dataset)).astype(np.float32),
        "next_obs": as32("next_observations", rows),
        "term": as32("terminals", rows),
        "probe_obs": as32("observations", probe),
        "probe_act": as32("actions", probe),
    }


def kept_rows(model: IQL) -> tuple[slice, np.ndarray, np.ndarray]:
    """The buffer's filled rows, which of them d3rlpy keeps (all but the last transition of each time-limited episode:
    it has no s' for it), and which of the kept ones fell."""
    buffer = model.replay_buffer
    assert buffer is not None
    rows = slice(0, buffer.pos)
    keep = buffer.timeouts[rows, 0] == 0
    return rows, keep, (buffer.dones[rows, 0] * (1 - buffer.timeouts[rows, 0]))[keep]


def buffer_fingerprint(model: IQL) -> dict[str, Any]:
    """:func:`peer_lockstep_d3rlpy.data_fingerprint`'s numbers for this IQL's replay buffer, less the rows d3rlpy drops
    (:func:`kept_rows`), and this IQL's return range."""
    buffer = model.replay_buffer
    assert buffer is not None
    rows, keep, falls = kept_rows(model)
    as64 = lambda array: array[rows, 0][keep].astype(np.float64)  # noqa: E731
    return {
        "transitions": int(keep.sum()),
        "terminals": float(falls.sum()),
        "reward_sum": float(as64(buffer.rewards).sum()),
        "observation_sum": list(as64(buffer.observations).sum(0)),
        "action_sum": list(as64(buffer.actions).sum(0)),
        "next_observation_sum": list(as64(buffer.next_observations)[falls == 0].sum(0)),
        "return_range": 1000.0 / model.reward_scale,
    }


def buffer_transitions(model: IQL) -> np.ndarray:
    """This IQL's replay buffer as d3rlpy's transition picker reads the same data: one float32 row ``(s, a, r, s',
    fell)`` per kept transition (:func:`kept_rows`), in buffer order, s' zero where it fell (d3rlpy's terminal s')."""
    buffer = model.replay_buffer
    assert buffer is not None
    rows, keep, falls = kept_rows(model)
    n = int(keep.sum())
    column = lambda array: array[rows, 0][keep].astype(np.float32).reshape(n, -1)  # noqa: E731
    fell = falls.astype(np.float32).reshape(n, 1)
    next_obs = np.where(fell == 1, np.float32(0), column(buffer.next_observations))
    return np.concatenate([column(buffer.observations), column(buffer.actions), column(buffer.rewards), next_obs, fell], 1)


def transition_agreement(ours: np.ndarray, theirs: np.ndarray) -> dict[str, int | None]:
    """How many rows of two transition tables differ, read in order (``None`` if their shapes differ): sums agree
    for data whose s, a, r and s' were paired differently, rows in order do not."""
    differing = int((ours != theirs).any(axis=1).sum()) if ours.shape == theirs.shape else None
    return {"rows": len(ours), "rows_d3rlpy": len(theirs), "rows_differing": differing}


def fingerprint_difference(ours: dict[str, Any], theirs: dict[str, Any]) -> dict[str, float]:
    """Each fingerprint entry's largest relative difference."""
    return {
        key: float(np.max(np.abs(np.subtract(ours[key], theirs[key])) / (np.abs(np.asarray(theirs[key])) + 1e-12)))
        for key in ours
    }


def evaluation_check(task: str, policy_path: Path, weights: Any, episodes: int = 3) -> dict[str, list[float]]:
    """d3rlpy's saved policy (as ``benchmarks.peer`` evaluates it) and this IQL carrying the same weights, each played
    on the same start states: the returns, which must agree if the two evaluation paths are one."""
    model = project_iql(task, 1)
    load_d3rlpy_named(model, weights)
    returns = {}
    for name, policy in (("d3rlpy_torchscript", TorchScriptPolicy(policy_path)), ("sb3_spaars", model)):
        env = evaluation_env(gym.make(task), 0, 0)
        returns[name] = [evaluate(policy, task, env, 1)["return"] for _ in range(episodes)]
    return returns


def d3rlpy_named(model: IQL) -> dict[str, np.ndarray]:
    """The model's weights under d3rlpy's IQL names and layouts (``policy/``, ``q/<k>.``, ``qt/<k>.``, ``v/``)."""
    out: dict[str, th.Tensor] = {}
    for module, prefix, last in ((model.actor.mean_net, "policy/", "_mu"), (model.value, "v/", "_fc")):
        for index, name in zip((0, 2, 4), (*D3RLPY_LAYERS, last), strict=True):
            out[f"{prefix}{name}.weight"], out[f"{prefix}{name}.bias"] = module[index].weight, module[index].bias
    out["policy/_logstd"] = model.actor.log_std.reshape(1, -1)
    for critic, prefix in ((model.critic, "q/"), (model.critic_target, "qt/")):
        for k in range(critic.n_critics):
            for layer, name in enumerate((*D3RLPY_LAYERS, "_fc")):
                out[f"{prefix}{k}.{name}.weight"] = critic.weights[layer][k].T
                out[f"{prefix}{k}.{name}.bias"] = critic.biases[layer][k].reshape(-1)
    return {key: value.detach().numpy().copy() for key, value in out.items()}


def load_d3rlpy_named(model: IQL, arrays: Any) -> None:
    """Copy weights named as :func:`d3rlpy_named` names them into the model (the inverse of that map)."""
    with th.no_grad():
        for module, prefix, last in ((model.actor.mean_net, "policy/", "_mu"), (model.value, "v/", "_fc")):
            for index, name in zip((0, 2, 4), (*D3RLPY_LAYERS, last), strict=True):
                module[index].weight.copy_(th.as_tensor(arrays[f"{prefix}{name}.weight"]))
                module[index].bias.copy_(th.as_tensor(arrays[f"{prefix}{name}.bias"]))
        model.actor.log_std.copy_(th.as_tensor(arrays["policy/_logstd"]).reshape(-1))
        for critic, prefix in ((model.critic, "q/"), (model.critic_target, "qt/")):
            for layer, name in enumerate((*D3RLPY_LAYERS, "_fc")):
                members = range(critic.n_critics)
                critic.weights[layer].copy_(th.stack([th.as_tensor(arrays[f"{prefix}{k}.{name}.weight"]).T for k in members]))
                critic.biases[layer].copy_(
                    th.stack([th.as_tensor(arrays[f"{prefix}{k}.{name}.bias"]).reshape(1, -1) for k in members])
                )


def probe(model: IQL, obs: np.ndarray, act: np.ndarray) -> dict[str, np.ndarray]:
    """The actor's mean and log sigma, V and every Q member on the probe states, under ``probe/`` names."""
    with th.no_grad():
        o, a = th.as_tensor(obs), th.as_tensor(act)
        dist = model.actor.distribution(o)
        values = {
            "mean": dist.mean,
            "log_std": dist.stddev[0].log(),
            "v": model.value(o).squeeze(-1),
            "q": model.critic(o, a),
        }
    return {f"probe/{k}": v.numpy() for k, v in values.items()}


def project_iql(task: str, horizon: int) -> IQL:
    """This project's IQL with the peer arm's settings (all of d3rlpy's), no data of its own (it is fed batches)."""
    settings = PROJECT_ARMS[ARM][1]
    model = IQL(
        "MlpPolicy",
        gym.make(task),
        offline_data=None,
        offline_steps=horizon,
        reward_scale=1.0,
        seed=0,
        device="cpu",
        **settings,
    )
    model.set_logger(configure(None, [""]))
    return model


def train_on(model: IQL, batches: dict[str, np.ndarray], checkpoints: list[int]) -> dict[int, dict[str, np.ndarray]]:
    """Feed the model's update step one batch per gradient step; its weights (d3rlpy's names) and probe outputs at
    step 0 and every checkpoint."""
    step = {"next": 0}

    def sample(batch_size: int, env: Any = None) -> ReplayBufferSamples:
        i = step["next"]
        step["next"] += 1
        t = lambda key: th.as_tensor(batches[key][i])  # noqa: E731
        return ReplayBufferSamples(t("obs"), t("act"), t("next_obs"), t("term").reshape(-1, 1), t("rew").reshape(-1, 1))

    model.replay_buffer.sample = sample  # type: ignore[method-assign,union-attr]
    snapshots = {0: {**d3rlpy_named(model), **probe(model, batches["probe_obs"], batches["probe_act"])}}
    done = 0
    for checkpoint in sorted(checkpoints):
        model.train(checkpoint - done, batches["obs"].shape[1], prefix="offline")
        model.offline_steps_done += checkpoint - done  # the cosine schedule's step, as learn() counts it
        done = checkpoint
        snapshots[checkpoint] = {**d3rlpy_named(model), **probe(model, batches["probe_obs"], batches["probe_act"])}
    return snapshots


def difference(ours: dict[str, np.ndarray], theirs: Any) -> dict[str, Any]:
    """The largest parameter difference relative to the parameter's largest entry (and where), and the largest
    absolute difference of each probe output beside its mean magnitude."""
    params = [k for k in ours if not k.startswith("probe/")]
    worst = max(params, key=lambda k: np.abs(ours[k] - theirs[k]).max() / (np.abs(theirs[k]).max() + 1e-12))
    row: dict[str, Any] = {
        "parameter_relative": float(np.abs(ours[worst] - theirs[worst]).max() / (np.abs(theirs[worst]).max() + 1e-12)),
        "parameter": worst,
    }
    for name in PROBES:
        key = f"probe/{name}"
        row[f"{name}_abs"] = float(np.abs(ours[key] - theirs[key]).max())
        row[f"{name}_scale"] = float(np.abs(theirs[key]).mean())
    return row


def perturbed(arrays: dict[str, np.ndarray], relative: float = 1e-7, seed: int = 1) -> dict[str, np.ndarray]:
    """Every weight moved by ``relative`` times a standard normal of itself: about one float32 ulp."""
    rng = np.random.default_rng(seed)
    return {k: (v * (1 + relative * rng.standard_normal(v.shape))).astype(np.float32) for k, v in arrays.items()}


def markdown(rows: dict[str, list[dict[str, Any]]]) -> str:
    lines = [
        "| comparison | step | largest parameter difference (relative) | actor mean | log sigma | V | Q |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, per_step in rows.items():
        for r in per_step:
            probes = " | ".join(f"{r[f'{p}_abs']:.1e} (of {r[f'{p}_scale']:.3g})" for p in PROBES)
            lines.append(f"| {name} | {r['step']} | {r['parameter_relative']:.1e} ({r['parameter']}) | {probes} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.peer_lockstep", description=__doc__.split("\n")[0])
    parser.add_argument("task")
    parser.add_argument("--steps", type=positive_int, default=3000, help="gradient steps fed to both")
    parser.add_argument("--horizon", type=positive_int, default=100_000, help="the cosine actor schedule's length")
    parser.add_argument("--venv", type=Path, default=DEFAULT_VENV, help="d3rlpy's venv (made if missing)")
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args(argv)
    if args.task not in sb3_spaars.TASKS:
        parser.error(f"unknown task {args.task!r}; known: {', '.join(sorted(sb3_spaars.TASKS))}.")
    command = shlex.join(["python", "-m", "benchmarks.peer_lockstep", *(argv if argv is not None else sys.argv[1:])])
    checkpoints = sorted({c for c in (1, 10, 100, 1000, args.steps) if c <= args.steps})
    th.set_num_threads(1)
    python = ensure_venv(args.venv)
    dataset = load_dataset(args.task)
    batches = make_batches(dataset, args.steps)
    work = WORK_DIR / args.task
    work.mkdir(parents=True, exist_ok=True)
    np.savez(work / "batches.npz", **batches)
    data = export_dataset(dataset, work / "dataset.npz")
    worker = [str(python), str(WORKER), str(work / "batches.npz"), str(work), "--horizon", str(args.horizon)]
    subprocess.run([*worker, "--data", str(data), "--checkpoints", *map(str, checkpoints)], check=True)
    loaded = IQL("MlpPolicy", gym.make(args.task), offline_data=dataset, offline_steps=0)
    ours_data, theirs_data = buffer_fingerprint(loaded), json.loads((work / "d3rlpy_data.json").read_text())
    rows_agree = transition_agreement(buffer_transitions(loaded), np.load(work / "d3rlpy_transitions.npy"))
    del loaded
    theirs = {step: np.load(work / f"d3rlpy_{step}.npz") for step in (0, *checkpoints)}
    initial = {k: theirs[0][k] for k in theirs[0].files if not k.startswith("probe/")}

    def run(weights: dict[str, np.ndarray], float_order: bool = False) -> dict[int, dict[str, np.ndarray]]:
        model = project_iql(args.task, args.horizon)
        load_d3rlpy_named(model, weights)
        with d3rlpy_float_order() if float_order else contextlib.nullcontext():
            return train_on(model, batches, checkpoints)

    as_is = run(initial)
    rows = {
        "as_is": [{"step": s, **difference(as_is[s], theirs[s])} for s in (0, *checkpoints)],
        "d3rlpy_float_order": [],
        "one_ulp_perturbation": [],
    }
    float_order = run(initial, float_order=True)
    rows["d3rlpy_float_order"] = [{"step": s, **difference(float_order[s], theirs[s])} for s in (0, *checkpoints)]
    nudged = run(perturbed(initial))
    rows["one_ulp_perturbation"] = [{"step": s, **difference(nudged[s], as_is[s])} for s in (0, *checkpoints)]
    record = provenance(
        command=command,
        task=args.task,
        steps=args.steps,
        batch_size=int(batches["obs"].shape[1]),
        arm=ARM,
        arm_settings=repr(PROJECT_ARMS[ARM][1]),
        d3rlpy=json.loads((work / "d3rlpy_settings.json").read_text()),
        dataset_provenance=dataset_provenance(dataset.metadata),
        data={
            "sb3_spaars": ours_data,
            "d3rlpy": theirs_data,
            "relative_difference": fingerprint_difference(ours_data, theirs_data),
            "transitions_in_order": rows_agree,
        },
        comparisons=rows,
        evaluation=evaluation_check(args.task, work / "d3rlpy_policy.pt", theirs[checkpoints[-1]]),
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(record, indent=2, default=str))
    data_line = ", ".join(f"{k} {v:.1e}" for k, v in record["data"]["relative_difference"].items())
    eval_line = "; ".join(f"{k} {', '.join(f'{r:.2f}' for r in v)}" for k, v in record["evaluation"].items())
    args.out.with_suffix(".md").write_text(
        markdown(rows)
        + f"\nData, d3rlpy's buffer against this IQL's (largest relative difference): {data_line}\n"
        + f"\nData row by row, (s, a, r, s', fell) in order: {rows_agree['rows_differing']} of {rows_agree['rows']} rows "
        f"differ (d3rlpy: {rows_agree['rows_d3rlpy']} rows)\n"
        + f"\nEvaluation of d3rlpy's step-{checkpoints[-1]} weights, returns on the same starts: {eval_line}\n"
    )
    print(markdown(rows), end="")
    print(f"[peer_lockstep] data: {record['data']['relative_difference']}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
