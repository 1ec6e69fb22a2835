"""``enjoy.py``'s additions to rl-zoo3's enjoy: offscreen mp4 recording and the D4RL normalized score of the rollout."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecVideoRecorder

import sb3_spaars
from sb3_spaars.cli import positive_int
from sb3_spaars.rendering import choose_mujoco_gl


class ScoreReport(VecEnvWrapper):
    """Collects finished episodes' returns and, on ``close()``, prints their mean and the D4RL normalized score.

    :param venv: the test env.
    :param task_id: a registered task id (others get the raw return only).
    """

    def __init__(self, venv: VecEnv, task_id: str) -> None:
        super().__init__(venv)
        self.task_id = task_id
        self.returns: list[float] = []
        self.running = np.zeros(venv.num_envs)

    def reset(self) -> Any:
        self.running[:] = 0.0
        return self.venv.reset()

    def step_wait(self) -> Any:
        obs, rewards, dones, infos = self.venv.step_wait()
        self.running += rewards
        for i in np.flatnonzero(dones):
            episode = infos[i].get("episode")
            self.returns.append(float(episode["r"]) if episode is not None else float(self.running[i]))
            self.running[i] = 0.0
        return obs, rewards, dones, infos

    def summary(self) -> str:
        finished = bool(self.returns)
        values = self.returns if finished else [float(self.running[0])]
        mean, std = float(np.mean(values)), float(np.std(values))
        line = (
            f"{len(values)} episodes: mean return {mean:.2f} +/- {std:.2f}"
            if finished
            else f"partial episode: return {mean:.2f}"
        )
        if self.task_id in sb3_spaars.TASKS:
            line += f", normalized score {float(sb3_spaars.get_normalized_score(self.task_id, mean)):.2f} (D4RL scale)"
        return line if finished else line + "; no episode finished within the rollout (use a larger -n)"

    def close(self) -> None:
        print(self.summary(), flush=True)
        self.venv.close()


def run_folder(folder: str, algo: str, env_id: str, exp_id: int) -> Path:
    """The run folder rl-zoo3's enjoy loads from (``exp_id`` 0 = the latest run)."""
    from rl_zoo3.utils import get_latest_run_id

    if exp_id == 0:
        exp_id = get_latest_run_id(os.path.join(folder, algo), env_id)
    # As rl-zoo3's enjoy: a non-positive id (-1, or no run found) means models saved directly in <folder>/<algo>.
    return Path(folder) / algo / f"{env_id}_{exp_id}" if exp_id > 0 else Path(folder) / algo


def recording_parser() -> argparse.ArgumentParser:
    """``enjoy.py``'s own flags (the rest are rl-zoo3's enjoy flags)."""
    parser = argparse.ArgumentParser(add_help=False)
    group = parser.add_argument_group("recording (sb3_spaars, offscreen; MUJOCO_GL is chosen automatically)")
    group.add_argument("--record", action="store_true", help="write an mp4 of the rollout to the run folder's videos/")
    group.add_argument("--video-folder", default=None, help="write the mp4 here instead (implies --record)")
    return parser


def split_recording_args(argv: list[str]) -> tuple[argparse.Namespace, list[str]]:
    """Take ``--record`` / ``--video-folder`` (ours) out of ``argv``; the rest is rl-zoo3's."""
    parser = argparse.ArgumentParser(add_help=False, parents=[recording_parser()])
    parser.add_argument("--env", default="CartPole-v1")
    parser.add_argument("--algo", default="ppo")
    parser.add_argument("-f", "--folder", default="rl-trained-agents")
    parser.add_argument("--exp-id", type=int, default=0)
    parser.add_argument("-n", "--n-timesteps", type=positive_int, default=1000)
    ours, _ = parser.parse_known_args(argv)
    rest, skip = [], False
    for i, arg in enumerate(argv):
        if skip:
            skip = False
            continue
        if arg == "--record" or arg.startswith("--video-folder="):
            continue
        if arg == "--video-folder":
            skip = i + 1 < len(argv)
            continue
        rest.append(arg)
    return ours, rest


def enjoy_main(argv: list[str]) -> None:
    """rl-zoo3's enjoy on ``argv``, with an mp4 of the rollout when ``--record`` or ``--video-folder`` is given."""
    ours, zoo_argv = split_recording_args(argv)
    if "-h" in argv or "--help" in argv:  # rl-zoo3's help follows, and exits
        print(recording_parser().format_help().split("\n", 2)[-1])
    video_folder = ours.video_folder
    if ours.record and video_folder is None:
        video_folder = str(run_folder(ours.folder, ours.algo, ours.env, ours.exp_id) / "videos")
    if video_folder is not None:
        choose_mujoco_gl()  # before anything imports mujoco
        if "--no-render" not in zoo_argv:
            zoo_argv.append("--no-render")  # frames go to the file, not to a window

    import rl_zoo3.enjoy as zoo_enjoy

    import sb3_spaars.zoo  # noqa: F401  (registers the task ids and this package's algorithms)

    create_test_env = zoo_enjoy.create_test_env

    def create_reporting_env(env_id: str, *args: Any, **kwargs: Any) -> VecEnv:
        if video_folder is not None:
            kwargs["env_kwargs"] = {**(kwargs.get("env_kwargs") or {}), "render_mode": "rgb_array"}
            kwargs["should_render"] = False
        env = create_test_env(env_id, *args, **kwargs)
        if video_folder is not None:
            Path(video_folder).mkdir(parents=True, exist_ok=True)
            env = VecVideoRecorder(
                env,
                video_folder,
                record_video_trigger=lambda step: step == 0,
                video_length=ours.n_timesteps,
                name_prefix=f"{ours.algo}-{env_id}",
            )
            print(f"Recording {ours.n_timesteps} steps to {video_folder} (MUJOCO_GL={os.environ.get('MUJOCO_GL')})")
        return ScoreReport(env, env_id)

    zoo_enjoy.create_test_env = create_reporting_env
    sys.argv = [sys.argv[0], *zoo_argv]
    zoo_enjoy.enjoy()
