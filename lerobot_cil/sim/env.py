"""The Gymnasium environment: the ego car drives a planned route in a town, seen through cameras.

Observations follow LeRobot's env layout, so stock `lerobot-eval` maps them onto the dataset
contract: `pixels/<camera>` becomes `observation.images.<camera>` and `agent_pos` (speed.vel,
command.pos) becomes `observation.state`. Actions are (steering.pos, throttle.pos) in [-1, 1].
`info["is_success"]` is true once the car is within 2 m of the goal. With `goal_in_state`,
`agent_pos` also holds the goal vector (`goal.x`, `goal.y`), as `lerobot-cil collect
--goal_columns=true` records it, for the goal-conditional baseline of the paper's Table 1.
"""

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from lerobot_cil.contract import COMMAND_NAMES
from lerobot_cil.sim.town import make_town
from lerobot_cil.sim.weather import weather, weather_names
from lerobot_cil.sim.world import TASKS, Simulation, task_route

DYNAMIC_VEHICLES = 15  # other cars in the dynamic-obstacles task
DYNAMIC_PEDESTRIANS = 25  # and pedestrians
# State columns of the goal-conditional baseline: the goal in the car's frame, metres.
GOAL_COLUMNS = ("goal.x", "goal.y")


def goal_in_car_frame(x: float, y: float, yaw: float, goal: np.ndarray) -> np.ndarray:
    """The goal relative to the car, in the car's own frame: x forward, y to the left (metres).

    The paper's goal-conditional baseline gets "a vector pointing to the goal, in the car's
    coordinate system"; collect and the environment both compute it here so they agree.
    """
    dx, dy = float(goal[0]) - x, float(goal[1]) - y
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([c * dx + s * dy, -s * dx + c * dy], dtype=np.float32)


class CilTownEnv(gym.Env):
    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        task: str = "town1",
        route_task: str = "navigation",
        weather_split: str = "train",
        vehicles: int | None = None,
        pedestrians: int | None = None,
        cameras: tuple[str, ...] = ("center",),
        image_size: tuple[int, int] = (88, 200),
        fps: int = 10,
        episode_length: int = 1500,
        terminate_on_collision: bool = False,
        goal_in_state: bool = False,
        town_overrides: dict[str, Any] | None = None,
    ):
        super().__init__()
        if route_task not in TASKS:
            raise ValueError(f"unknown route_task {route_task!r}; tasks: {', '.join(TASKS)}")
        if episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {episode_length}")
        self.town = make_town(task, **(town_overrides or {}))
        self.task = task
        self.task_description = "drive to the goal, following the navigation commands"
        self.route_task = route_task
        self.weathers = weather_names(weather_split)
        dynamic = route_task == "navigation_dynamic"
        self.vehicles = (DYNAMIC_VEHICLES if dynamic else 0) if vehicles is None else vehicles
        self.pedestrians = (DYNAMIC_PEDESTRIANS if dynamic else 0) if pedestrians is None else pedestrians
        self.cameras = tuple(cameras)
        self.image_size = tuple(image_size)
        self.fps = fps
        self.metadata = {**self.metadata, "render_fps": fps}
        self._max_episode_steps = episode_length  # read by lerobot-eval
        self.terminate_on_collision = terminate_on_collision
        self.goal_in_state = goal_in_state
        h, w = self.image_size
        self.observation_space = gym.spaces.Dict(
            {
                "pixels": gym.spaces.Dict(
                    {c: gym.spaces.Box(0, 255, (h, w, 3), dtype=np.uint8) for c in self.cameras}
                ),
                "agent_pos": gym.spaces.Box(-np.inf, np.inf, (4 if goal_in_state else 2,), dtype=np.float32),
            }
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self._renderer = None
        self._rng = np.random.default_rng()
        self.sim: Simulation | None = None
        self._frames: dict[str, np.ndarray] = {}
        self._steps = 0

    def _observe(self) -> dict[str, Any]:
        self._renderer.set_traffic(self.sim.traffic.poses(), [c.color for c in self.sim.traffic.cars])
        self._renderer.set_pedestrians(self.sim.walkers.positions())
        s = self.sim.ego.state
        self._frames = self._renderer.render(s.x, s.y, s.yaw)
        state = np.array([s.speed, self.sim.command], dtype=np.float32)
        if self.goal_in_state:  # the goal stays put when the planner replans
            state = np.concatenate([state, goal_in_car_frame(s.x, s.y, s.yaw, self.sim.route.goal)])
        return {"pixels": dict(self._frames), "agent_pos": state}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        route = task_route(self.town, self.route_task, self._rng)
        name = self.weathers[int(self._rng.integers(len(self.weathers)))]
        self.sim = Simulation(
            self.town,
            route,
            self.vehicles,
            seed=int(self._rng.integers(2**31)),
            fps=self.fps,
            pedestrians=self.pedestrians,
        )
        self._steps = 0
        if self._renderer is None:
            from lerobot_cil.sim.render import TownRenderer

            self._renderer = TownRenderer(self.town, self.cameras, self.image_size)
        self._renderer.set_weather(weather(name))
        obs = self._observe()
        return obs, {"weather": name, "route_length": route.length, "is_success": False}

    def step(self, action):
        if self.sim is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (2,):
            raise ValueError(f"action must be (steering.pos, throttle.pos), got shape {action.shape}")
        result = self.sim.step(float(action[0]), float(action[1]))
        self._steps += 1
        obs = self._observe()
        hits = result.infractions
        collided = hits.collision_vehicle or hits.collision_pedestrian or hits.collision_static
        terminated = result.success or (self.terminate_on_collision and collided)
        truncated = (not terminated) and (result.timed_out or self._steps >= self._max_episode_steps)
        info = {
            "is_success": bool(result.success),
            "command": COMMAND_NAMES[self.sim.command],
            "distance_to_goal": self.sim.distance_to_goal(),
            **result.infractions.as_dict(),
        }
        return obs, float(result.success), bool(terminated), bool(truncated), info

    def render(self) -> np.ndarray:
        """The cameras side by side (left, center, right where present), for videos."""
        order = [c for c in ("left", "center", "right") if c in self._frames]
        return np.concatenate([self._frames[c] for c in order], axis=1)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
