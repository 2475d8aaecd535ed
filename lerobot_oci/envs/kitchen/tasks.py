"""The five Franka Kitchen tasks of the paper: what each is called, what moves, and when it counts as done.

gymnasium-robotics' own success rule is loose (its slide door counts as open after 7 of 44 cm), so each task
here has a stricter threshold on its joint, stated in `datasets/kitchen/README.md`.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class KitchenTask:
    """One task: the joint that must move, the handle the gripper holds, and the objects an instruction names.

    The gripper grasps at `grasp_offset` (in the handle site's frame) from the handle, turned by `approach_yaw`
    and `approach_pitch` (radians) from pointing straight ahead, after a straight approach of `approach_distance`
    metres; these keep the arm clear of its joint limits and of the neighbouring objects."""

    name: str
    instruction: str
    joint: str
    handle_site: str
    success_threshold: float
    object_name: str
    object_bodies: tuple[str, ...]
    max_episode_steps: int
    approach_yaw: float = 0.0
    approach_pitch: float = 0.0
    approach_distance: float = 0.06
    grasp_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def is_success(self, joint_position: float) -> bool:
        """Strict success: the joint has travelled past the threshold, in the direction the task opens it."""
        if self.success_threshold < 0:
            return joint_position <= self.success_threshold
        return joint_position >= self.success_threshold


TASKS: dict[str, KitchenTask] = {
    task.name: task
    for task in (
        KitchenTask(
            name="slide_cabinet",
            instruction="slide the right door of the cabinet open",
            joint="slide_cabinet",
            handle_site="slide_site",
            success_threshold=0.30,
            object_name="sliding cabinet",
            object_bodies=("slidecabinet",),
            max_episode_steps=50,
        ),
        KitchenTask(
            name="hinge_cabinet",
            instruction="open the right door of the hinged cabinet",
            joint="right_hinge_cabinet",
            handle_site="hinge_site2",
            success_threshold=1.20,
            object_name="hinged cabinet",
            object_bodies=("hingecabinet",),
            max_episode_steps=80,
        ),
        KitchenTask(
            name="light_switch",
            instruction="turn on the light switch",
            joint="light_switch",
            handle_site="light_site",
            success_threshold=-0.60,
            object_name="light switch",
            object_bodies=("lightswitchroot",),
            max_episode_steps=50,
        ),
        KitchenTask(
            name="bottom_burner",
            instruction="turn the knob of the bottom burner",
            joint="knob_Joint_2",
            handle_site="knob2_site",
            success_threshold=-0.70,
            object_name="knob",
            object_bodies=("knob 2",),
            max_episode_steps=50,
            grasp_offset=(-0.014, 0.0, 0.032),
            approach_yaw=-0.4,
        ),
        KitchenTask(
            name="microwave",
            instruction="open the microwave door",
            joint="microwave",
            handle_site="microhandle_site",
            success_threshold=-0.70,
            object_name="microwave",
            object_bodies=("microwave",),
            max_episode_steps=70,
            approach_yaw=0.3,
            approach_pitch=-0.3,
            grasp_offset=(0.0, 0.0, 0.05),
        ),
    )
}

ROBOT_BODIES = ("panda0_link0",)


def resolve_tasks(spec: str) -> list[KitchenTask]:
    """`all` or a comma-separated list of task names, each checked against the five tasks."""
    names = list(TASKS) if spec.strip() == "all" else [name.strip() for name in spec.split(",") if name.strip()]
    if not names:
        raise ValueError(f"no Kitchen task in {spec!r}; choose 'all' or some of {sorted(TASKS)}")
    unknown = [name for name in names if name not in TASKS]
    if unknown:
        raise ValueError(f"unknown Kitchen task(s) {unknown}; choose 'all' or some of {sorted(TASKS)}")
    return [TASKS[name] for name in names]
