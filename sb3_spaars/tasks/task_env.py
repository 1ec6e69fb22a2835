"""The env a task id makes: the Gymnasium env underneath, a flat observation, and D4RL's conveniences."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, cast

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_spaars.tasks import maze2d_maps
from sb3_spaars.tasks.specs import MAZE2D_GOAL_RADIUS, TaskSpec, get_task

if TYPE_CHECKING:
    from sb3_spaars.data.dataset import OfflineDataset

# :func:`sb3_spaars.data.load_dataset`, set by ``import sb3_spaars``: the data package builds on this one, so this one
# does not import it.
_dataset_loader: Callable[..., Any] | None = None


def set_dataset_loader(loader: Callable[..., Any]) -> None:
    """What ``env.unwrapped.get_dataset(**kwargs)`` calls as ``loader(task_id, **kwargs)``."""
    global _dataset_loader
    _dataset_loader = loader


def flatten_observation(family: str, obs: Any) -> np.ndarray:
    """The flat observation of a task family, shared by the env and the dataset readers.

    - locomotion: unchanged;
    - kitchen: the 59-dim ``observation`` (robot and object state; the task goals are constants);
    - antmaze: ``achieved_goal`` (x, y) + ``observation`` + ``desired_goal``. The first 29 entries are
      D4RL's AntMaze observation (position first), the last two the goal;
    - maze2d: the point mass's ``observation`` (x, y, vx, vy), D4RL's four numbers (the goal is fixed, so not in it;
      gymnasium-robotics' frame: the maze is centred on the origin, y up).

    :param family: task family.
    :param obs: the observation as the underlying env (or a Minari dataset) gives it.
    """
    if family == "locomotion":
        return np.asarray(obs)
    if family == "kitchen":
        return np.asarray(obs["observation"])
    if family == "antmaze":
        return np.concatenate([obs["achieved_goal"], obs["observation"], obs["desired_goal"]], axis=-1)
    if family == "maze2d":  # the env's dict, or the flat array a generated dataset already stores
        return np.asarray(obs["observation"] if isinstance(obs, dict) else obs)
    raise ValueError(f"Unknown task family '{family}'.")


def _flat_space(family: str, space: spaces.Space) -> spaces.Box:
    if family == "locomotion":
        assert isinstance(space, spaces.Box)
        return space
    sample = flatten_observation(family, space.sample())
    return spaces.Box(-np.inf, np.inf, shape=sample.shape, dtype=np.float64)


class D4RLTaskEnv(gym.Env):
    """A task's env, as ``gym.make(task_id)`` returns it under its TimeLimit.

    It holds the underlying Gymnasium env (``inner_env``) and offers what D4RL's envs offer:
    ``get_dataset()`` and ``get_normalized_score(score)`` (D4RL's 0-1 scale; the module function
    :func:`sb3_spaars.get_normalized_score` gives the x100 scale).

    Kitchen: the reward is the number of tasks completed for the first time at this step, so the return
    is the number of distinct tasks completed (0 to 4), as in D4RL; ``info["tasks_completed"]`` holds it.
    AntMaze: sparse reward, the episode terminates at the goal; ``info["success"]`` says whether it was reached.
    Maze2d (D4RL's ``maze2d-*-v1``): the episode starts in a uniformly drawn free cell (the goal's included, position
    noise +-0.1) and never ends early; the reward is 1 at each step that ends within 0.5 of the fixed evaluation goal
    (the centre of D4RL's goal cell), so the return counts the steps spent there; ``info["success"]`` says whether the
    goal has been reached so far in the episode, and ``info["collisions"]`` (0 or 1) whether the point mass struck a
    wall at this step (touches one that it did not touch at the step before): the maze's safety count, where a
    locomotion task's is its falls.

    :param task_id: registered task id.
    :param kwargs: extra keyword arguments for the underlying env (``render_mode``, ...).
    """

    def __init__(self, task_id: str, **kwargs: Any) -> None:
        super().__init__()
        self.task: TaskSpec = get_task(task_id)
        env_kwargs = {**self.task.env_kwargs, **kwargs}
        # The TimeLimit comes from this task's registration, so the inner env gets none of its own.
        self.inner_env: Any = cast(Any, gym.make(self.task.base_env_id, max_episode_steps=None, **env_kwargs).unwrapped)
        self.action_space = self.inner_env.action_space
        self.observation_space = _flat_space(self.task.family, self.inner_env.observation_space)
        self.render_mode = self.inner_env.render_mode
        self.metadata = dict(self.inner_env.metadata)
        self._tasks_completed = 0
        self._reached = self._on_wall = False
        if self.task.family == "maze2d":
            name = self.task.task_id.split("-", 1)[1]
            self.free_cells = maze2d_maps.free_cells(self.task.env_kwargs["maze_map"])
            self.goal_cell = maze2d_maps.EVAL_GOAL_CELLS[name]
            self.goal_xy = np.asarray(self.inner_env.maze.cell_rowcol_to_xy(np.asarray(self.goal_cell)), dtype=np.float64)
            self.inner_env.position_noise_range = 0.1  # D4RL's reset noise (gymnasium-robotics: 0.25)
            model = self.inner_env.model
            names = [model.geom(i).name for i in range(model.ngeom)]
            self._ball_geom = names.index("particle_geom")
            self._is_wall = np.asarray([name.startswith("block_") for name in names])  # indexed by geom id

    def touches_wall(self) -> bool:
        """Maze2d: whether the point mass is in contact with a wall block now (MuJoCo's contacts after the step)."""
        contact = self.inner_env.data.contact  # field arrays over the active contacts: one read each, every step
        first, second = contact.geom1, contact.geom2
        ball_wall = ((first == self._ball_geom) & self._is_wall[second]) | ((second == self._ball_geom) & self._is_wall[first])
        return bool(ball_wall.any())

    def _info(self, info: dict[str, Any]) -> dict[str, Any]:
        info = dict(info)
        if self.task.family == "kitchen":
            info["tasks_completed"] = len(info.get("episode_task_completions", []))
        return info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        if self.task.family == "maze2d" and options is None:
            # D4RL resets in any free cell, the goal's too; gymnasium-robotics would exclude it.
            cell = self.free_cells[int(self.np_random.integers(len(self.free_cells)))]
            options = {"goal_cell": np.asarray(self.goal_cell), "reset_cell": np.asarray(cell)}
        obs, info = self.inner_env.reset(seed=seed, options=options)
        self._tasks_completed = 0
        if self.task.family == "maze2d":
            self.set_goal(self.goal_xy)
            self._reached, self._on_wall = self.at_goal(obs["achieved_goal"]), self.touches_wall()
            info = {**info, "success": self._reached}
        return flatten_observation(self.task.family, obs), self._info(info)

    def set_goal(self, xy: np.ndarray) -> None:
        """Maze2d: put the inner env's goal (its target marker) at ``xy``; the task's reward keeps the evaluation goal."""
        self.inner_env.goal = np.asarray(xy, dtype=np.float64).copy()
        self.inner_env.update_target_site_pos()

    def at_goal(self, xy: np.ndarray) -> bool:
        """Maze2d: whether ``xy`` is within D4RL's 0.5 of the evaluation goal."""
        return bool(np.linalg.norm(np.asarray(xy)[:2] - self.goal_xy) <= MAZE2D_GOAL_RADIUS)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        obs, reward, terminated, truncated, info = self.inner_env.step(action)
        info = self._info(info)
        if self.task.family == "kitchen":
            reward = float(info["tasks_completed"] - self._tasks_completed)
            self._tasks_completed = info["tasks_completed"]
        elif self.task.family == "maze2d":
            at_goal = self.at_goal(obs["achieved_goal"])
            reward, self._reached = float(at_goal), self._reached or at_goal
            on_wall = self.touches_wall()
            info["success"], info["collisions"] = self._reached, int(on_wall and not self._on_wall)
            self._on_wall = on_wall
        return flatten_observation(self.task.family, obs), float(reward), bool(terminated), bool(truncated), info

    def render(self) -> Any:
        return self.inner_env.render()

    def close(self) -> None:
        self.inner_env.close()

    def get_dataset(self, **kwargs: Any) -> OfflineDataset:
        """This task's offline dataset, from :func:`sb3_spaars.data.load_dataset` (same keyword arguments)."""
        if _dataset_loader is None:
            raise RuntimeError("No dataset loader: import sb3_spaars (which connects sb3_spaars.data to the task envs).")
        return _dataset_loader(self.task.task_id, **kwargs)

    def get_normalized_score(self, score: Any) -> Any:
        """D4RL's convention: ``(score - ref_min) / (ref_max - ref_min)``, 0-1 scale."""
        return self.task.normalized_score(score) / 100.0

    @property
    def ref_min_score(self) -> float:
        return self.task.ref_min_score

    @property
    def ref_max_score(self) -> float:
        return self.task.ref_max_score


def make_task_env(task_id: str, **kwargs: Any) -> D4RLTaskEnv:
    """Entry point registered for every task id (a string entry point keeps the spec serializable)."""
    return D4RLTaskEnv(task_id, **kwargs)
