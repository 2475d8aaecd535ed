"""The multimodal sequence M as segments, so that the instruction's tokens, which many frames of a batch share,
go through the cross-attention's merges and K/V projections once per distinct instruction.

M is [image tokens | instruction tokens | state (and box) tokens]. The instruction is constant over an episode,
and a training batch holds few of them: the plain baseline's five, OCI's in the fixed layout about as few. Up
to its K/V projections, the multi-scale cross-attention works on each token (layer norm, W^K, W^V) or on each
run of lcm(rates) tokens (the MSC merges), never across runs; so a segment that starts on a run boundary can
go through that part alone, on its distinct rows, and be gathered to the batch afterwards, before the
depth-wise convolution and the attention, which mix tokens across segments. The result is the flat sequence's;
only the repeated rows' work is skipped.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch
import torch.nn.functional as F
from torch import Tensor


@dataclass(frozen=True)
class Segment:
    """Consecutive tokens of M: R rows of n tokens, each sample reading row `rows[sample]` (or its own)."""

    tokens: Tensor  # (R, n, D)
    valid: Tensor  # (R, n) bool
    rows: Tensor | None = None  # (B,) long; None: one row per sample, R == B

    def per_sample(self, values: Tensor) -> Tensor:
        """(R, ...) values computed on this segment's rows -> (B, ...), one per sample."""
        return values if self.rows is None else values.index_select(0, self.rows)


Memory = tuple[Segment, ...]


def distinct_rows(*columns: Tensor) -> tuple[Tensor, Tensor | None]:
    """(B, L) tensors read together -> the first sample holding each distinct row (U,), and each sample's index
    into those (B,); where no two samples share a row, nothing is shared: every sample in order, and None."""
    rows = torch.cat([c.long() for c in columns], dim=1)
    distinct, inverse = torch.unique(rows, dim=0, return_inverse=True)
    if len(distinct) == len(inverse):
        return torch.arange(len(inverse), device=inverse.device), None
    # The first occurrence of each distinct row: the smallest sample index among those mapping to it.
    first = torch.full((len(distinct),), len(inverse), dtype=torch.long, device=inverse.device)
    first.scatter_reduce_(0, inverse, torch.arange(len(inverse), device=inverse.device), reduce="amin")
    return first, inverse


def in_runs(memory: Memory, run: int) -> Memory:
    """The memory with its invalid tokens zeroed, in segments of whole runs of `run` tokens so that no merge
    straddles two (the last padded with invalid zeros; where an earlier one is not whole, every segment per
    sample), consecutive per-sample segments joined: each merge is then one matrix product over them."""
    if any(s.tokens.shape[1] % run for s in memory[:-1]):
        memory = tuple(Segment(s.per_sample(s.tokens), s.per_sample(s.valid)) for s in memory)
    zeroed = [replace(s, tokens=s.tokens * s.valid.unsqueeze(-1)) for s in memory]
    last, pad = zeroed[-1], -sum(s.tokens.shape[1] for s in memory) % run  # the earlier segments are whole runs
    if pad:
        zeroed[-1] = replace(last, tokens=F.pad(last.tokens, (0, 0, 0, pad)), valid=F.pad(last.valid, (0, pad)))
    joined: list[Segment] = []
    for segment in zeroed:
        if joined and joined[-1].rows is None and segment.rows is None:
            previous = joined.pop()
            segment = Segment(
                torch.cat([previous.tokens, segment.tokens], dim=1), torch.cat([previous.valid, segment.valid], dim=1)
            )
        joined.append(segment)
    return tuple(joined)
