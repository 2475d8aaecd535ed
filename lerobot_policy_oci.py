"""Entry module LeRobot auto-imports (distribution name == module name): importing it registers OCI, restates
LeRobot's own start-up failures on a missing checkpoint or dataset folder in one line, and backports LeRobot's
fix for reading action chunks from image datasets (PR #4314) to the pinned 0.6.1."""

import lerobot_oci  # noqa: F401
from lerobot_oci.data.delta_query import install_column_delta_queries
from lerobot_oci.startup_errors import install_excepthook

install_excepthook()
install_column_delta_queries()
