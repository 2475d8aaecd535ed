"""Entry module LeRobot auto-imports (distribution name == module name): importing it registers OCI, and
restates LeRobot's own start-up failures on a missing checkpoint or dataset folder in one line."""

import lerobot_oci  # noqa: F401
from lerobot_oci.startup_errors import install_excepthook

install_excepthook()
