"""DrQ's random-shift image augmentation (Kostrikov et al.): small translations, edges replicated."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def random_shift(images: Tensor, pad: int, generator: torch.Generator | None = None) -> Tensor:
    """(N, C, H, W) -> the same images padded by `pad` pixels (edge replicated) and cropped back at a random
    integer offset of their own, so each moves by up to `pad` pixels on each axis."""
    n, c, h, w = images.shape
    padded = F.pad(images, (pad, pad, pad, pad), mode="replicate")
    dx, dy = torch.randint(0, 2 * pad + 1, (2, n, 1), generator=generator).to(images.device)
    rows = (torch.arange(h, device=images.device) + dy)[:, None, :, None]
    cols = (torch.arange(w, device=images.device) + dx)[:, None, None, :]
    batch = torch.arange(n, device=images.device)[:, None, None, None]
    channels = torch.arange(c, device=images.device)[None, :, None, None]
    return padded[batch, channels, rows, cols]
