"""The Feature Reuse Mechanism (paper, "Feature Reuse Method"): LN-MLP and multi-scale cross-attention.

The paper's prose says M gives the queries and the MLLM embedding the values, but its equations take
the query from the embedding and keys and values from M:

    E' = LN-MLP(E_mllm)                      (D -> D')
    Q_i = E' W_i^Q,  K_i = MSC(M, r_i) W_i^K,  V_i = MSC(M, r_i) W_i^V,  V_i = V_i + P(V_i)
    h_i = Softmax(Q_i K_i^T / sqrt(d_h)) V_i

We follow the equations: the MLLM's episode-level knowledge asks the current observation-instruction
tokens what matters now. MSC(M, r) merges each run of r neighbouring tokens with an MLP, so heads with
larger r see a coarser summary and heads with r = 1 keep token-level detail; P is a depth-wise
convolution along the token axis. The softmax closes before V (the printed equation has a typo).

The paper leaves MSC's output width open. By default each rate group merges its runs to the full width D'
and W^K, W^V project from there; `merge_to_head_width` merges to the group's own heads' width instead
(h_i x d_h), which divides the cost of the merges and of W^K, W^V (about 90 % of a block's multiply-adds with
the ~100 memory tokens of an augmented Kitchen instruction) by D' / (h_i x d_h), 4 at the defaults. It is a
different network, hence a switch (`OCIConfig.msc_to_head_width`) with its own benchmark row (`oci_lean`: in the
standard budget it loses the burner in every seed; the README's "Measured figures").
"""

from __future__ import annotations

import math
from dataclasses import replace

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from lerobot_oci.memory import Memory, in_runs


class LayerNormMLP(nn.Module):
    """LayerNorm then a two-layer MLP: the non-linear map of the MLLM embedding into the policy width."""

    def __init__(self, in_dim: int, out_dim: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.LayerNorm(in_dim), nn.Linear(in_dim, out_dim), nn.GELU(), nn.Linear(out_dim, out_dim)
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class TokenDownsampler(nn.Module):
    """MSC(M, r): an MLP over each run of `rate` tokens, so a sequence of N tokens becomes N / r."""

    def __init__(self, dim: int, rate: int, out_dim: int | None = None) -> None:
        super().__init__()
        self.rate = rate
        out_dim = dim if out_dim is None else out_dim
        self.merge = nn.Sequential(nn.Linear(rate * dim, out_dim), nn.LayerNorm(out_dim))

    def forward(self, masked_tokens: Tensor, valid: Tensor) -> tuple[Tensor, Tensor]:
        """(R, N, D) tokens already zeroed where invalid, (R, N) bool, N a multiple of the rate ->
        (R, N/r, out_dim) and which merged tokens hold any valid one."""
        r, n, d = masked_tokens.shape
        merged = self.merge(masked_tokens.reshape(r, n // self.rate, self.rate * d))
        return merged, valid.reshape(r, -1, self.rate).any(-1)


class MultiScaleCrossAttention(nn.Module):
    """Cross-attention whose heads read the memory at their own down-sampling rate.

    Heads sharing a rate share one MSC aggregation; each head group has its own K/V projections and a
    depth-wise convolution P added to V (V = V + P(V)).
    """

    def __init__(
        self,
        dim: int,
        rates: tuple[int, ...],
        dropout: float = 0.0,
        conv_kernel: int = 3,
        merge_to_head_width: bool = False,
    ) -> None:
        super().__init__()
        if dim % len(rates):
            raise ValueError(f"dim_model {dim} is not divisible by the {len(rates)} attention heads")
        if any(r < 1 for r in rates):
            raise ValueError(f"down-sampling rates must be >= 1, got {rates}")
        self.head_dim = dim // len(rates)
        self.run_length = math.lcm(*rates)
        self.rate_groups = sorted({r: rates.count(r) for r in rates}.items())
        self.q_proj = nn.Linear(dim, dim)
        # Each group's merged width: D', or its own heads' width h x d_h (see the module docstring).
        widths = [h * self.head_dim if merge_to_head_width else dim for _, h in self.rate_groups]
        self.downsample = nn.ModuleList(
            TokenDownsampler(dim, r, width) for (r, _), width in zip(self.rate_groups, widths, strict=True)
        )
        self.kv_proj = nn.ModuleList(
            nn.Linear(width, 2 * h * self.head_dim) for (_, h), width in zip(self.rate_groups, widths, strict=True)
        )
        self.value_conv = nn.ModuleList(
            nn.Conv1d(
                h * self.head_dim,
                h * self.head_dim,
                conv_kernel,
                padding=conv_kernel // 2,
                groups=h * self.head_dim,
            )
            for _, h in self.rate_groups
        )
        self.out_proj = nn.Linear(dim, dim)
        self.dropout = dropout

    def forward(self, query: Tensor, memory: Memory) -> Tensor:
        """query (B, Nq, D), memory segments of width D -> (B, Nq, D)."""
        b, nq, _ = query.shape
        q = self.q_proj(query).view(b, nq, -1, self.head_dim).transpose(1, 2)  # (B, H, Nq, dh)
        # Zero the invalid tokens and pad to whole runs once for every rate group (padding is invalid).
        memory = in_runs(memory, self.run_length)
        outputs, head = [], 0
        for (_, n_heads), down, kv_proj, conv in zip(
            self.rate_groups, self.downsample, self.kv_proj, self.value_conv, strict=True
        ):
            # Merges and K/V projections on each segment's own rows (the shared instruction's once), then per sample.
            kv, valid = [], []
            for segment in memory:
                tokens, segment_valid = down(segment.tokens, segment.valid)
                kv.append(segment.per_sample(kv_proj(tokens)))
                valid.append(segment.per_sample(segment_valid))
            k, v = torch.cat(kv, dim=1).chunk(2, dim=-1)  # (B, Nr, h * dh)
            valid = torch.cat(valid, dim=1)
            v = v * valid.unsqueeze(-1)
            v = v + conv(v.transpose(1, 2)).transpose(1, 2)
            split = (b, -1, n_heads, self.head_dim)
            k, v = k.view(split).transpose(1, 2), v.view(split).transpose(1, 2)
            mask = valid[:, None, None, :]
            outputs.append(
                F.scaled_dot_product_attention(
                    q[:, head : head + n_heads],
                    k,
                    v,
                    attn_mask=mask,
                    dropout_p=self.dropout if self.training else 0.0,
                )
            )
            head += n_heads
        return self.out_proj(torch.cat(outputs, dim=1).transpose(1, 2).reshape(b, nq, -1))


class CrossAttentionBlock(nn.Module):
    """Pre-norm residual block: multi-scale cross-attention from queries to memory, then a feed-forward."""

    def __init__(self, dim: int, rates: tuple[int, ...], dropout: float, merge_to_head_width: bool = False) -> None:
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_m = nn.LayerNorm(dim)
        self.attention = MultiScaleCrossAttention(dim, rates, dropout, merge_to_head_width=merge_to_head_width)
        self.norm_ff = nn.LayerNorm(dim)
        self.ff = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(4 * dim, dim))

    def forward(self, query: Tensor, memory: Memory) -> Tensor:
        normed = tuple(replace(segment, tokens=self.norm_m(segment.tokens)) for segment in memory)
        x = query + self.attention(self.norm_q(query), normed)
        return x + self.ff(self.norm_ff(x))


class FeatureReuse(nn.Module):
    """E' = LN-MLP(E_mllm), then E' queries the multimodal tokens M through multi-scale cross-attention."""

    def __init__(
        self, mllm_dim: int, dim: int, rates: tuple[int, ...], dropout: float, merge_to_head_width: bool = False
    ) -> None:
        super().__init__()
        self.ln_mlp = LayerNormMLP(mllm_dim, dim)
        self.block = CrossAttentionBlock(dim, rates, dropout, merge_to_head_width)

    def forward(self, mllm_embedding: Tensor, memory: Memory) -> Tensor:
        """(B, Ne, D) embedding tokens, M's segments of width D' -> (B, Ne, D')."""
        return self.block(self.ln_mlp(mllm_embedding), memory)
