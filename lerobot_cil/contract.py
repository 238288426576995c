"""The dataset contract shared by the truck, the simulator and the converters.

Every producer writes these names and every consumer reads them by name, never by position.
"""

from typing import Final

# High-level commands, in the paper's order. The index is what datasets store in `command.pos`.
COMMAND_NAMES: Final = ("follow", "left", "straight", "right")
FOLLOW, LEFT, STRAIGHT, RIGHT = range(4)
NUM_COMMANDS: Final = len(COMMAND_NAMES)

# Columns of `observation.state`.
SPEED_COLUMN: Final = "speed.vel"  # forward speed, m/s
COMMAND_COLUMN: Final = "command.pos"  # command index, see COMMAND_NAMES
# Heading in degrees [0, 360), compass convention: clockwise from north, so a right turn increases
# it (the autopilot's ATTITUDE yaw / VFR_HUD heading; the simulator converts to the same).
HEADING_COLUMN: Final = "heading.pos"
# Which source gave `command.pos` (the truck with --robot.command_source=mission): the index
# into COMMAND_SOURCES. `fallback`: the route was unsure, the driver's switch gave it; `goal`:
# the mission's last waypoint was reached.
COMMAND_SOURCE_COLUMN: Final = "command_source.pos"
COMMAND_SOURCES: Final = ("driver", "mission", "fallback", "goal")
# 1 on frames where a person, not the policy, drove (a takeover); 0 where the policy drove.
INTERVENTION_COLUMN: Final = "intervention"

# Columns of `action`, both in [-1, 1].
STEERING_COLUMN: Final = "steering.pos"  # -1 full left ... +1 full right
THROTTLE_COLUMN: Final = "throttle.pos"  # +1 full forward ... -1 full brake / reverse
ACTION_NAMES: Final = (STEERING_COLUMN, THROTTLE_COLUMN)

# Cameras: `center` is the only one used at test time; `left`/`right` are yawed +-30 degrees.
CAMERA_NAMES: Final = ("center", "left", "right")
# Which way each side camera is turned (+1: left); the steering correction steers the other way.
SIDE_CAMERA_YAW_SIGN: Final = {"left": 1.0, "right": -1.0}
IMAGE_KEY_PREFIX: Final = "observation.images."
STATE_KEY: Final = "observation.state"
ACTION_KEY: Final = "action"


def image_key(camera: str) -> str:
    return f"{IMAGE_KEY_PREFIX}{camera}"
