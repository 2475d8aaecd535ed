"""The policy learns where things are from the augmented instruction (blank, identical pixels)."""

from __future__ import annotations

import torch
from conftest import CAMERAS, box_instruction, tiny_config_kwargs

from lerobot_oci import OCIConfig, OCIPolicy, make_oci_pre_post_processors

BOXES = [(0.1, 0.6, 0.2, 0.7), (0.8, 0.6, 0.9, 0.7), (0.1, 0.3, 0.2, 0.4), (0.8, 0.3, 0.9, 0.4)]
IDENTITY_STATS = {key: {"mean": torch.zeros(9), "std": torch.ones(9)} for key in ("observation.state", "action")}


def _targets() -> torch.Tensor:
    """The right action moves towards the cube: its box centre, mapped to [-1.5, 1.5], in two joints."""
    centres = torch.tensor([[b[0] + b[2] - 1.0, b[1] + b[3] - 1.0] for b in BOXES]) * 1.5
    return torch.cat([centres, torch.zeros(len(BOXES), 7)], dim=1)


def _batch(indices: torch.Tensor, augmented: bool) -> dict:
    n = len(indices)
    batch = {key: torch.full((n, 3, 32, 32), 0.5) for key in CAMERAS}
    batch["observation.state"] = torch.zeros(n, 9)
    batch["action"] = _targets()[indices]
    batch["task"] = [box_instruction(BOXES[i]) if augmented else "pick up the cube" for i in indices]
    return batch


def _train(tiny_t5, augmented: bool, steps: int = 60) -> tuple[OCIPolicy, object, float, float]:
    torch.manual_seed(0)
    config = OCIConfig(**tiny_config_kwargs(tiny_t5))
    policy = OCIPolicy(config)
    preprocessor, _ = make_oci_pre_post_processors(config, IDENTITY_STATS)
    optimizer = torch.optim.AdamW([p for g in policy.get_optim_params() for p in g["params"]], lr=3e-3)
    g = torch.Generator().manual_seed(1)
    for _ in range(steps):
        loss, _ = policy.forward(preprocessor(_batch(torch.randint(0, 4, (32,), generator=g), augmented)))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    held_out = torch.arange(4).repeat(8)
    with torch.no_grad():
        final = policy.forward(preprocessor(_batch(held_out, augmented)))[0].item()
    targets = _targets()[held_out]
    mean_prediction = ((targets - targets.mean(0)) ** 2).mean().item()
    return policy, preprocessor, final, mean_prediction


def test_boxes_in_the_text_drive_the_action(tiny_t5):
    policy, preprocessor, loss, mean_loss = _train(tiny_t5, augmented=True)
    assert loss < 0.1 * mean_loss, (loss, mean_loss)

    # The same pixels with two different augmented instructions give the two different right actions.
    policy.reset()
    left, right = (policy.select_action(preprocessor(_batch(torch.tensor([i]), augmented=True)))[0] for i in (0, 1))
    targets = _targets()
    assert torch.dist(left, right) > 0.5 * torch.dist(targets[0], targets[1])
    assert torch.dist(left, targets[0]) < torch.dist(left, targets[1])
    assert torch.dist(right, targets[1]) < torch.dist(right, targets[0])


def test_plain_instruction_cannot_locate_the_cube(tiny_t5):
    _, _, loss, mean_loss = _train(tiny_t5, augmented=False)
    assert loss > 0.8 * mean_loss, (loss, mean_loss)
