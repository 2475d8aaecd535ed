"""Boxes as numbers beside the text (beyond the paper, `--policy.box_tokens=true`).

The paper writes each box into the instruction and lets the text encoder read its digits. Here the same
boxes also reach the policy as tokens of their own: each coordinate in [0, 1] gets a Fourier encoding
(sin and cos of 2^k * pi * c, k < n_frequencies, beside c itself, as in NeRF's positional encoding), so a
shift of a pixel moves the token smoothly instead of changing a word piece, and a linear layer plus a
slot embedding (robot, first object, ...) makes it a token of M.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from lerobot_oci.instruction import AugmentedInstruction


def boxes_tensor(instruction: AugmentedInstruction, max_objects: int) -> Tensor:
    """(1 + max_objects, 5): [valid, x_min, y_min, x_max, y_max] for the robot, then each grounded object;
    empty slots (and every slot of a plain instruction) are all zeros."""
    slots = torch.zeros(1 + max_objects, 5)
    if instruction.robot_box is None:
        return slots
    boxes = [instruction.robot_box, *(o.box for o in instruction.objects[:max_objects])]
    for slot, box in enumerate(boxes):
        slots[slot] = torch.tensor([1.0, *box])
    return slots


def fourier_features(coordinates: Tensor, n_frequencies: int) -> Tensor:
    """(..., 4) in [0, 1] -> (..., 4 * (1 + 2 * n_frequencies)): c, sin(2^k pi c), cos(2^k pi c)."""
    scales = math.pi * 2.0 ** torch.arange(n_frequencies, device=coordinates.device, dtype=coordinates.dtype)
    angles = coordinates.unsqueeze(-1) * scales  # (..., 4, F)
    return torch.cat([coordinates, angles.sin().flatten(-2), angles.cos().flatten(-2)], dim=-1)


class BoxTokens(nn.Module):
    """Each box slot -> one token of width `dim`, and which slots hold a box."""

    def __init__(self, n_slots: int, dim: int, n_frequencies: int = 8) -> None:
        super().__init__()
        self.n_frequencies = n_frequencies
        self.proj = nn.Linear(4 * (1 + 2 * n_frequencies), dim)
        self.slot_embed = nn.Parameter(torch.zeros(1, n_slots, dim))
        nn.init.trunc_normal_(self.slot_embed, std=0.02)

    def forward(self, slots: Tensor) -> tuple[Tensor, Tensor]:
        """(B, n_slots, 5) -> tokens (B, n_slots, dim) and their validity (B, n_slots) bool."""
        valid = slots[..., 0] > 0.5
        tokens = self.proj(fourier_features(slots[..., 1:], self.n_frequencies)) + self.slot_embed
        return tokens * valid.unsqueeze(-1), valid
