"""LeRobot env type `cil_town` (tasks `town1`, `town2`): `lerobot-eval --env.type=cil_town`.

Light on imports: the town generator and Panda3D load only when an environment is created.
"""

from dataclasses import dataclass, field
from functools import partial

import gymnasium as gym
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.envs.configs import EnvConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

TOWN_TASKS = ("town1", "town2")


@EnvConfig.register_subclass("cil_town")
@dataclass
class CilTownEnvConfig(EnvConfig):
    task: str | None = "town1"
    fps: int = 10
    # Steps; default (None): the CoRL2017 timeout of the longest route the town allows, so stock
    # `lerobot-eval` never cuts a route short. Every route also ends at its own timeout.
    episode_length: int | None = None
    route_task: str = "navigation"  # straight, one_turn, navigation, navigation_dynamic
    weather: str = "train"  # train, test (held out), all, or one weather's name
    vehicles: int | None = None  # default: 0, or CoRL2017's density for navigation_dynamic
    pedestrians: int | None = None  # default: 0, or CoRL2017's density for navigation_dynamic
    cameras: str = "center"  # comma-separated, from center,left,right
    observation_height: int = 88
    observation_width: int = 200
    terminate_on_collision: bool = False
    goal_in_state: bool = False  # agent_pos += (goal.x, goal.y), for goal-conditional policies
    # Drive a mission (QGC WPL 110 file, e.g. `lerobot-cil town-mission`) instead of the task's
    # routes: the route and its commands come from it, as on the truck (sim/mission.py).
    mission: str | None = None
    mission_origin: list[float] | None = None  # [lat, lon] of the town's (0, 0); default SITL's home
    features: dict[str, PolicyFeature] = field(default_factory=dict)
    features_map: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.task not in TOWN_TASKS:
            raise ValueError(f"unknown cil_town task {self.task!r}; tasks: {', '.join(TOWN_TASKS)}")
        from lerobot_cil.sim.tasks import TASKS
        from lerobot_cil.sim.weather import weather_names

        if self.route_task not in TASKS:
            raise ValueError(f"unknown cil_town route_task {self.route_task!r}; tasks: {', '.join(TASKS)}")
        weather_names(self.weather)  # raises on an unknown weather or split
        cameras = self.camera_names
        bad = [c for c in cameras if c not in ("center", "left", "right")]
        if bad or not cameras:
            raise ValueError(f"cameras must be chosen from center,left,right, got {self.cameras!r}")
        shape = (self.observation_height, self.observation_width, 3)
        self.features = {
            ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(2,)),
            "agent_pos": PolicyFeature(type=FeatureType.STATE, shape=(4 if self.goal_in_state else 2,)),
            **{f"pixels/{c}": PolicyFeature(type=FeatureType.VISUAL, shape=shape) for c in cameras},
        }
        self.features_map = {
            ACTION: ACTION,
            "agent_pos": OBS_STATE,
            **{f"pixels/{c}": f"{OBS_IMAGES}.{c}" for c in cameras},
        }

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(c.strip() for c in self.cameras.split(",") if c.strip())

    @property
    def gym_kwargs(self) -> dict:
        return {
            "task": self.task,
            "route_task": self.route_task,
            "weather_split": self.weather,
            "vehicles": self.vehicles,
            "pedestrians": self.pedestrians,
            "cameras": self.camera_names,
            "image_size": (self.observation_height, self.observation_width),
            "fps": self.fps,
            "episode_length": self.episode_length,
            "terminate_on_collision": self.terminate_on_collision,
            "goal_in_state": self.goal_in_state,
            "mission": self.mission,
            "mission_origin": None if self.mission_origin is None else tuple(self.mission_origin),
        }

    def create_envs(
        self, n_envs: int, use_async_envs: bool = False
    ) -> dict[str, dict[int, gym.vector.VectorEnv]]:
        from lerobot_cil.sim.env import CilTownEnv

        # A partial, not a closure: AsyncVectorEnv pickles the factories into its workers.
        fns = [partial(CilTownEnv, **self.gym_kwargs) for _ in range(n_envs)]
        autoreset = gym.vector.AutoresetMode.SAME_STEP
        if use_async_envs and n_envs > 1:
            vec = gym.vector.AsyncVectorEnv(fns, context="forkserver", autoreset_mode=autoreset)
        else:
            vec = gym.vector.SyncVectorEnv(fns, autoreset_mode=autoreset)
        return {self.type: {0: vec}}
