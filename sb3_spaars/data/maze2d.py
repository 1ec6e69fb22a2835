"""Maze2d data by D4RL's protocol: a waypoint planner over the maze grid and a PD controller on the point mass.

D4RL's recipe (``scripts/generation/generate_maze2d_datasets.py``, Fu et al., 2020), as reproduced here:

- one run that never resets: the point mass starts in a random free cell and is steered to a goal, a random free cell
  (position noise +-0.1); a new goal is drawn when the controller reaches it or after ``max_episode_steps`` (300 /
  600 / 800), and each such stretch is one episode of the dataset, cut by a time-limit truncation (no terminals);
- the controller plans the shortest path over the grid's free cells (D4RL runs Q-iteration with deterministic
  moves, which gives the same path), steers toward each path cell's centre (jittered by up to +-0.1) and then the
  goal, ``a = clip(10 (waypoint - position) - velocity)``, and moves to the next waypoint within 0.1 of this one;
- Gaussian noise of std 0.5 is added to every action, which is then clipped to [-1, 1];
- the reward is relabelled to the task's: 1 where the step ends within 0.5 of the fixed evaluation goal.

Coordinates are gymnasium-robotics' (maze centred on the origin, y up), not D4RL's, so these are D4RL-protocol data on
the gymnasium-robotics point maze, not D4RL's files.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from sb3_spaars.tasks import TaskSpec
from sb3_spaars.tasks.maze2d_maps import free_cells
from sb3_spaars.tasks.task_env import D4RLTaskEnv

P_GAIN, D_GAIN, SOLVE_THRESHOLD = 10.0, 1.0, 0.1  # D4RL's waypoint controller
ACTION_NOISE, POSITION_NOISE, WAYPOINT_JITTER = 0.5, 0.1, 0.1


def shortest_paths(maze_map: list[list[int]], goal: tuple[int, int]) -> dict[tuple[int, int], tuple[int, int]]:
    """For every free cell, the neighbouring cell one step closer to ``goal`` on a shortest 4-connected path
    (breadth-first search from the goal); the goal maps to itself."""
    free = set(free_cells(maze_map))
    if goal not in free:
        raise ValueError(f"goal cell {goal} is a wall of this maze")
    toward: dict[tuple[int, int], tuple[int, int]] = {goal: goal}
    frontier = deque([goal])
    while frontier:
        cell = frontier.popleft()
        for di, dj in ((-1, 0), (1, 0), (0, -1), (0, 1)):
            nxt = (cell[0] + di, cell[1] + dj)
            if nxt in free and nxt not in toward:
                toward[nxt] = cell
                frontier.append(nxt)
    return toward


def cells_to_goal(maze_map: list[list[int]], goal: tuple[int, int]) -> dict[tuple[int, int], int]:
    """For every free cell, how many 4-connected moves its shortest path to ``goal`` takes (:func:`shortest_paths`)."""
    distance: dict[tuple[int, int], int] = {}
    for cell, step in shortest_paths(maze_map, goal).items():  # breadth-first order: each cell after its next step
        distance[cell] = 0 if cell == step else distance[step] + 1
    return distance


class WaypointController:
    """D4RL's maze2d expert: plans a cell path to the goal and follows it with a PD law.

    :param env: a maze2d task env (its ``inner_env.maze`` converts cells and positions).
    :param rng: draws the waypoints' jitter.
    """

    def __init__(self, env: D4RLTaskEnv, rng: np.random.Generator) -> None:
        self.maze, self.maze_map, self.rng = env.inner_env.maze, env.task.env_kwargs["maze_map"], rng
        self.goal: np.ndarray | None = None
        self.waypoints: list[np.ndarray] = []

    def cell(self, xy: np.ndarray) -> tuple[int, int]:
        i, j = self.maze.cell_xy_to_rowcol(np.asarray(xy))
        return int(i), int(j)

    def set_goal(self, goal_xy: np.ndarray, position: np.ndarray) -> None:
        """Plan from ``position`` to ``goal_xy``: the centres of the path's cells after the current one, then the goal."""
        self.goal = np.asarray(goal_xy, dtype=np.float64)
        toward = shortest_paths(self.maze_map, self.cell(self.goal))
        cell, path = self.cell(position), []
        if cell not in toward:  # pressed into a wall's edge: plan from the nearest free cell
            cell = min(toward, key=lambda c: float(np.linalg.norm(self.maze.cell_rowcol_to_xy(np.asarray(c)) - position)))
        while toward[cell] != cell:
            cell = toward[cell]
            path.append(cell)
        centres = [
            self.maze.cell_rowcol_to_xy(np.asarray(c)) + self.rng.uniform(-WAYPOINT_JITTER, WAYPOINT_JITTER, 2)
            for c in path[:-1]
        ]
        self.waypoints = [*centres, self.goal]

    def reached(self, position: np.ndarray) -> bool:
        assert self.goal is not None
        return bool(np.linalg.norm(np.asarray(position) - self.goal) <= SOLVE_THRESHOLD)

    def action(self, obs: np.ndarray) -> np.ndarray:
        """``clip(P (waypoint - position) - D velocity, -1, 1)`` for the observation ``(x, y, vx, vy)``."""
        position, velocity = obs[:2], obs[2:4]
        while len(self.waypoints) > 1 and np.linalg.norm(self.waypoints[0] - position) <= SOLVE_THRESHOLD:
            self.waypoints.pop(0)
        here, target = self.cell(position), self.cell(self.waypoints[0])
        if abs(here[0] - target[0]) + abs(here[1] - target[1]) > 1:  # noise pushed the mass off its path: plan again
            assert self.goal is not None
            self.set_goal(self.goal, position)
        return np.clip(P_GAIN * (self.waypoints[0] - position) - D_GAIN * velocity, -1.0, 1.0)


def random_goal(env: D4RLTaskEnv, rng: np.random.Generator) -> np.ndarray:
    """D4RL's ``set_target()``: a uniformly drawn free cell's centre with +-0.1 position noise."""
    cell = env.free_cells[int(rng.integers(len(env.free_cells)))]
    return env.inner_env.maze.cell_rowcol_to_xy(np.asarray(cell)) + rng.uniform(-POSITION_NOISE, POSITION_NOISE, 2)


def collect_maze2d(
    task: TaskSpec, n_steps: int, seed: int, noise: float = ACTION_NOISE, progress: bool = True
) -> list[dict[str, Any]]:
    """``n_steps`` transitions of D4RL's maze2d protocol (see the module docstring), as the generator's episodes."""
    env = D4RLTaskEnv(task.task_id)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    controller = WaypointController(env, rng)
    episodes: list[dict[str, Any]] = []

    def new_goal(position: np.ndarray) -> dict[str, Any]:
        goal = random_goal(env, rng)
        env.set_goal(goal)  # drawn in renders; the reward stays the evaluation goal's
        controller.set_goal(goal, position)
        return {"observations": [obs], "actions": [], "rewards": [], "goal": goal}

    episode = new_goal(obs[:2])
    for _ in tqdm(range(n_steps), desc=task.task_id, disable=not progress, mininterval=2.0):
        action = np.clip(controller.action(obs) + noise * rng.standard_normal(2), -1.0, 1.0).astype(np.float32)
        obs, reward, _, _, _ = env.step(action)
        episode["observations"].append(obs)
        episode["actions"].append(action)
        episode["rewards"].append(reward)
        if controller.reached(obs[:2]) or len(episode["actions"]) >= task.max_episode_steps:
            episodes.append(_finish(episode))
            episode = new_goal(obs[:2])
    if episode["actions"]:
        episodes.append(_finish(episode))
    env.close()
    return episodes


def _finish(episode: dict[str, Any]) -> dict[str, Any]:
    n = len(episode["actions"])
    truncations = np.zeros(n, dtype=bool)
    truncations[-1] = True  # a goal switch or the time limit: the run goes on, so no terminal
    return {
        "observations": np.asarray(episode["observations"], dtype=np.float64),
        "actions": np.asarray(episode["actions"], dtype=np.float32),
        "rewards": np.asarray(episode["rewards"], dtype=np.float64),
        "terminations": np.zeros(n, dtype=bool),
        "truncations": truncations,
    }
