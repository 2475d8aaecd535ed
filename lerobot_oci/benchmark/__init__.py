"""The paper's Kitchen experiments as a resumable grid of LeRobot train and eval runs, and their report."""

from lerobot_oci.benchmark.budgets import BUDGETS, Budget
from lerobot_oci.benchmark.command import benchmark
from lerobot_oci.benchmark.variants import VARIANTS, Variant

__all__ = ["BUDGETS", "VARIANTS", "Budget", "Variant", "benchmark"]
