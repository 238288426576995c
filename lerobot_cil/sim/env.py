"""The Gymnasium environment: the ego car drives a planned route in a town, seen through cameras.

Observations follow LeRobot's env layout, so stock `lerobot-eval` maps them onto the dataset
contract: `pixels/<camera>` becomes `observation.images.<camera>` and `agent_pos` (speed.vel,
command.pos) becomes `observation.state`. Actions are (steering.pos, throttle.pos) in [-1, 1].
`info["is_success"]` is true once the car is within 2 m of the goal; leaving the map terminates the
episode as a failure (`info["off_map"]`); `info["<infraction>_onset"]` marks the steps where an
infraction is counted (with the benchmark's hysteresis). With `goal_in_state`,
`agent_pos` also holds the goal vector (`goal.x`, `goal.y`), as `lerobot-cil collect
--goal_columns=true` records it, for the goal-conditional baseline of the paper's Table 1.
With `mission` (a QGC WPL 110 file, e.g. from `lerobot-cil town-mission`, placed on the town by
`mission_origin`), every episode drives that mission: the route from its first waypoint to its
last, and the commands from the truck's route follower (sim/mission.py) instead of the planner,
which gives them only while the mission's route is unsure (`info["command_source"]`).
"""

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from lerobot_cil.contract import COMMAND_COLUMN, COMMAND_NAMES, HEADING_COLUMN, SPEED_COLUMN
from lerobot_cil.sim.tasks import TASKS, longest_route, task_route, task_traffic
from lerobot_cil.sim.town import make_town
from lerobot_cil.sim.weather import weather, weather_names
from lerobot_cil.sim.world import GOAL_COLUMNS, TIMEOUT_MARGIN, TIMEOUT_SPEED, Simulation


def episode_cap(town, fps: int) -> int:
    """Steps after which no route of the town can still be running: the CoRL2017 timeout of the
    longest route the planner can make, so `lerobot-eval` never cuts a route the benchmark allows."""
    return int(np.ceil((longest_route(town) / TIMEOUT_SPEED + TIMEOUT_MARGIN) * fps)) + 1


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
        episode_length: int | None = None,
        terminate_on_collision: bool = False,
        goal_in_state: bool = False,
        town_overrides: dict[str, Any] | None = None,
        mission: str | None = None,
        mission_origin: tuple[float, float] | None = None,
    ):
        super().__init__()
        if route_task not in TASKS:
            raise ValueError(f"unknown route_task {route_task!r}; tasks: {', '.join(TASKS)}")
        if episode_length is not None and episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {episode_length}")
        self.town = make_town(task, **(town_overrides or {}))
        self.mission = None
        if mission is not None:
            from lerobot_cil.sim.mission import SITL_HOME
            from lerobot_cil.truck.mission import read_waypoints_file

            self.mission = read_waypoints_file(mission)  # a clear error for a wrong file, at once
            self.mission_origin = tuple(mission_origin or SITL_HOME)
        self._commands = None
        if episode_length is None:
            episode_length = episode_cap(self.town, fps)
        self.task = task
        self.task_description = "drive to the goal, following the navigation commands"
        self.route_task = route_task
        self.weathers = weather_names(weather_split)
        cars, walkers = task_traffic(self.town, route_task)
        self.vehicles = cars if vehicles is None else vehicles
        self.pedestrians = walkers if pedestrians is None else pedestrians
        self.cameras = tuple(cameras)
        self.image_size = tuple(image_size)
        self.fps = fps
        self.metadata = {**self.metadata, "render_fps": fps}
        self._max_episode_steps = episode_length  # read by lerobot-eval
        self.terminate_on_collision = terminate_on_collision
        self.goal_in_state = goal_in_state
        self.state_names = (SPEED_COLUMN, COMMAND_COLUMN, *(GOAL_COLUMNS if goal_in_state else ()))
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
        self._frames = self.sim.frames
        return {"pixels": dict(self._frames), "agent_pos": self.sim.state(self.state_names)}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        if self.mission is not None:
            from lerobot_cil.sim.mission import MissionCommands, mission_route

            route = mission_route(self.town, self.mission, self.mission_origin)
            self._commands = MissionCommands(self.mission, self.mission_origin)
        else:
            route = task_route(self.town, self.route_task, self._rng)
        name = self.weathers[int(self._rng.integers(len(self.weathers)))]
        if self._renderer is None:
            from lerobot_cil.sim.render import TownRenderer

            self._renderer = TownRenderer(self.town, self.cameras, self.image_size)
        self._renderer.set_weather(weather(name))
        self.sim = Simulation(
            self.town,
            route,
            self.vehicles,
            seed=int(self._rng.integers(2**31)),
            fps=self.fps,
            pedestrians=self.pedestrians,
            renderer=self._renderer,
        )
        self._steps = 0
        source = self._mission_command()
        obs = self._observe()
        info = {"weather": name, "route_length": route.length, "is_success": False}
        return obs, info if source is None else {**info, "command_source": source}

    def _mission_command(self) -> str | None:
        """With a mission: its command for the car now (the planner's while it is unsure)."""
        if self._commands is None:
            return None
        state = self.sim.ego.state
        heading = float(self.sim.state((HEADING_COLUMN,))[0])
        result = self._commands.update(state.position, heading)
        self.sim.command_override = result.command
        return "mission" if result.command is not None else "fallback"

    def step(self, action):
        if self.sim is None:
            raise RuntimeError("call reset() before step()")
        action = np.asarray(action, dtype=np.float64).reshape(-1)
        if action.shape != (2,):
            raise ValueError(f"action must be (steering.pos, throttle.pos), got shape {action.shape}")
        result = self.sim.step(float(action[0]), float(action[1]))
        self._steps += 1
        source = self._mission_command()
        obs = self._observe()
        hits = result.infractions
        collided = hits.collision_vehicle or hits.collision_pedestrian or hits.collision_static
        terminated = result.success or result.off_map or (self.terminate_on_collision and collided)
        truncated = (not terminated) and (result.timed_out or self._steps >= self._max_episode_steps)
        info = {
            "is_success": bool(result.success),
            "command": COMMAND_NAMES[self.sim.command],
            "distance_to_goal": self.sim.distance_to_goal(),
            "heading": float(self.sim.state((HEADING_COLUMN,))[0]),  # compass degrees, as the truck's
            "off_map": bool(result.off_map),
            **result.infractions.as_dict(),
            **{f"{name}_onset": bool(v) for name, v in result.onsets.items()},
            **({} if source is None else {"command_source": source}),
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
