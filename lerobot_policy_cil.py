"""Entry module for LeRobot's plugin discovery, which imports the distribution name as a module."""

import lerobot_cil  # noqa: F401  (importing registers every type the project adds)
