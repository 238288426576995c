"""The CIL policies: `cil_branched` and `cil_command_input`.

Importing this registers both config types with LeRobot and the processor steps that saved
pipelines refer to by name; the networks (`modeling_cil`) load only when a policy is built.
"""

from lerobot_cil.policies import processor_cil  # noqa: F401  (registers the processor steps)
from lerobot_cil.policies.configuration_cil import BranchedCILConfig, CILConfig, CommandInputCILConfig

__all__ = ["BranchedCILConfig", "CILConfig", "CommandInputCILConfig"]
