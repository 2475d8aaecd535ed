"""Object-Centric Instruction augmentation (OCI) for LeRobot.

Importing this package registers the `oci` policy type, its processor steps and the `kitchen` env type with
LeRobot; the `lerobot_policy_oci` module LeRobot auto-imports does exactly that.
"""

from lerobot_oci.configuration_oci import OCIConfig
from lerobot_oci.envs.kitchen.config import KitchenEnvConfig
from lerobot_oci.instruction import AugmentedInstruction, GroundedObject, InstructionFormatError
from lerobot_oci.modeling_oci import OCIPolicy
from lerobot_oci.processor_oci import make_oci_pre_post_processors

__all__ = [
    "AugmentedInstruction",
    "GroundedObject",
    "InstructionFormatError",
    "KitchenEnvConfig",
    "OCIConfig",
    "OCIPolicy",
    "make_oci_pre_post_processors",
]
