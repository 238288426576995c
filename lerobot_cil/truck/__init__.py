"""The truck: `--robot.type=traxxas` and `--teleop.type=traxxas_rc` over ArduPilot Rover MAVLink.

Importing this package registers both types; only their configuration modules load here, so
pymavlink and cv2 are imported when a truck is actually made.
"""

from lerobot_cil.truck.config_traxxas import TraxxasChannels, TraxxasRobotConfig
from lerobot_cil.truck.config_traxxas_rc import TraxxasRCConfig

__all__ = ["TraxxasChannels", "TraxxasRCConfig", "TraxxasRobotConfig"]
