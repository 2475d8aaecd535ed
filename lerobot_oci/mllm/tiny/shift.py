"""Moving a training image and its answer together: the tiny VLM's augmentation keeps every box true to the
picture and recomputes each direction from the moved boxes (the paper's rule, `relative_direction`)."""

from __future__ import annotations

from lerobot_oci.instruction import AugmentedInstruction, Box, GroundedObject, relative_direction


def reaches_edge(box: Box) -> list[bool]:
    """Whether the box touches the image's left, top, right and bottom edge: the object may go on beyond it."""
    return [box[0] <= 0.0, box[1] <= 0.0, box[2] >= 1.0, box[3] >= 1.0]


def allowed_shift(shift: int, low_cut: bool, high_cut: bool) -> int:
    """A box cut by the image's edge goes on beyond it, where a shift would show repeated edge pixels instead
    of the rest of the object: such an image only moves towards that edge (and not at all if cut on both)."""
    if low_cut and high_cut:
        return 0
    if (low_cut and shift > 0) or (high_cut and shift < 0):
        return -shift
    return shift


def _shift_box(box: Box, dx: float, dy: float) -> Box:
    x0, y0, x1, y1 = box
    clip = lambda v: min(max(v, 0.0), 1.0)  # noqa: E731
    return clip(x0 + dx), clip(y0 + dy), clip(x1 + dx), clip(y1 + dy)


def shifted_answer(grounded: AugmentedInstruction, dx: float, dy: float) -> AugmentedInstruction | None:
    """The answer for the image moved by (dx, dy) (fractions of its size), directions recomputed, or None if
    that pushes half of a box out of the picture (the answer would no longer describe the object)."""
    robot = _shift_box(grounded.robot_box, dx, dy)
    objects = [GroundedObject(o.name, _shift_box(o.box, dx, dy), o.direction) for o in grounded.objects]
    for before, after in zip(
        [grounded.robot_box, *(o.box for o in grounded.objects)], [robot, *(o.box for o in objects)], strict=True
    ):
        if _area(after) < 0.5 * _area(before):
            return None
    objects = [GroundedObject(o.name, o.box, relative_direction(o.box, robot)) for o in objects]
    return AugmentedInstruction(grounded.instruction, objects, robot)


def _area(box: Box) -> float:
    return max(box[2] - box[0], 0.0) * max(box[3] - box[1], 0.0)
