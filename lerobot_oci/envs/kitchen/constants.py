"""Facts of the Kitchen env that both the simulator (`env.py`) and its LeRobot registration (`config.py`)
need: a leaf, so the registration can import the simulator and never the other way round."""

KITCHEN_FPS = 12
"""Frames per second of the Kitchen env's control steps, as the recorded datasets and videos state it."""
ARM_JOINTS = 9
"""The Franka's 7 arm joints and its 2 finger joints: the width of `agent_pos` and of the action."""
START_NOISE = 0.03
"""How far (m, per axis) the gripper's start is drawn around its point in front of the task's handle."""
