"""lerobot-cil: conditional imitation learning for end-to-end driving, as a LeRobot plugin.

Importing this package registers the project's LeRobot types. Registration imports only
configuration modules; heavy dependencies (cv2, pymavlink, panda3d) load when a type is used.
"""

import lerobot_cil.sim.config_env
import lerobot_cil.truck  # noqa: F401  (traxxas robot, traxxas_rc teleoperator: configs only)
from lerobot_cil.policies import BranchedCILConfig, CommandInputCILConfig

__all__ = ["BranchedCILConfig", "CommandInputCILConfig"]
__version__ = "0.1.0"
