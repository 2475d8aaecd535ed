"""Entry module LeRobot auto-imports (distribution name == module name); importing it registers OCI."""

import lerobot_oci  # noqa: F401
