"""The tiny position-aware VLM: a CNN trained from scratch, a transformer encoder over image and prompt tokens,
and a transformer decoder that writes the answer grammar of `vocabulary.py` (boxes as location bins).

Sized to train on two CPU cores: the image becomes an 8x8 grid of tokens (128 px, stride 16) and the CNN sees
pixel coordinates as two extra input channels, so a token can say where inside its cell an edge lies. Image
tokens attend only to the image, so one image's tokens are encoded once for all of its prompts.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from lerobot_oci.mllm.tiny.vocabulary import BOS, EOS, PAD, SPECIALS, AnswerGrammar, TinyVocabulary

_BOS, _EOS, _PAD = (SPECIALS.index(t) for t in (BOS, EOS, PAD))


@dataclass
class TinyVLMConfig:
    """The architecture; `vocab_size`, `bins` and `name_token_ids` come from the vocabulary (`for_vocabulary`)."""

    vocab_size: int = 0
    bins: int = 128
    name_token_ids: list[int] = field(default_factory=list)
    image_size: int = 128
    cnn_channels: list[int] = field(default_factory=lambda: [32, 64, 128, 192])
    """One stride-2 stage each: the grid is image_size / 2**len(cnn_channels) on a side."""
    d_model: int = 192
    heads: int = 6
    encoder_layers: int = 3
    decoder_layers: int = 3
    ff_dim: int = 768
    max_prompt_len: int = 32
    """Prompts keep their last `max_prompt_len` tokens: the rewrite prompt's fixed preamble comes first and the
    instruction last, so the tail is what tells one prompt from another."""
    max_target_len: int = 24
    dropout: float = 0.0

    def for_vocabulary(self, vocab: TinyVocabulary) -> TinyVLMConfig:
        return TinyVLMConfig(
            **{**asdict(self), "vocab_size": len(vocab), "bins": vocab.bins, "name_token_ids": vocab.name_ids}
        )

    @property
    def grid(self) -> int:
        return self.image_size // 2 ** len(self.cnn_channels)

    def to_dict(self) -> dict:
        return asdict(self)


def image_batch(images: Sequence[np.ndarray]) -> torch.Tensor:
    """HWC uint8 images (one size) -> (B, 3, H, W) float in [0, 1], what `TinyVLM` takes."""
    array = np.stack([np.asarray(image) for image in images])
    return torch.from_numpy(array).permute(0, 3, 1, 2).float().div_(255.0)


def prompt_batch(prompts: Sequence[Sequence[int]], max_len: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Token lists -> (ids, mask) padded to the longest, each keeping its last `max_len` tokens; mask is True
    on real tokens."""
    tails = [list(p)[-max_len:] for p in prompts]
    width = max(1, *(len(t) for t in tails))
    ids = torch.full((len(tails), width), _PAD, dtype=torch.long)
    mask = torch.zeros((len(tails), width), dtype=torch.bool)
    for row, tail in enumerate(tails):
        ids[row, : len(tail)] = torch.tensor(tail, dtype=torch.long)
        mask[row, : len(tail)] = True
    return ids, mask


class _ConvStage(nn.Sequential):
    def __init__(self, cin: int, cout: int, extra: bool):
        layers: list[nn.Module] = [nn.Conv2d(cin, cout, 3, 2, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU()]
        if extra:
            layers += [nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU()]
        super().__init__(*layers)


class _Attention(nn.Module):
    """Multi-head attention whose keys and values are projected apart from the queries, so that the image
    tokens' keys are computed once per image and shared by every prompt of it, and once per answer in
    generation rather than at every step."""

    def __init__(self, d: int, heads: int, dropout: float):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.query = nn.Linear(d, d)
        self.key_value = nn.Linear(d, 2 * d)
        self.out = nn.Linear(d, d)

    def keys(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, N, D) -> keys and values, each (B, heads, N, D / heads)."""
        keys, values = self.key_value(x).unflatten(-1, (2, self.heads, -1)).permute(2, 0, 3, 1, 4)
        return keys, values

    def forward(
        self,
        x: torch.Tensor,
        keys: torch.Tensor,
        values: torch.Tensor,
        attend: torch.Tensor | None = None,
        causal: bool = False,
    ) -> torch.Tensor:
        query = self.query(x).unflatten(-1, (self.heads, -1)).transpose(1, 2)
        dropout = self.dropout if self.training else 0.0
        out = F.scaled_dot_product_attention(query, keys, values, attend, dropout, is_causal=causal)
        return self.out(out.transpose(1, 2).flatten(2))


def _feed_forward(d: int, ff_dim: int, dropout: float) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d, ff_dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(ff_dim, d))


class _EncoderLayer(nn.Module):
    """A pre-norm transformer layer over [image tokens; prompt tokens] in which the image tokens attend to the
    image only and the prompt tokens to everything. The image's states then do not depend on the prompt, so
    the several prompts of one image share one pass of its tokens; the prompt tokens, and through them the
    decoder, still read the whole image."""

    def __init__(self, d: int, heads: int, ff_dim: int, dropout: float):
        super().__init__()
        self.attn_norm, self.attn = nn.LayerNorm(d), _Attention(d, heads, dropout)
        self.ff_norm, self.ff = nn.LayerNorm(d), _feed_forward(d, ff_dim, dropout)
        self.dropout = nn.Dropout(dropout)

    def forward(
        self, image: torch.Tensor, prompt: torch.Tensor, image_index: torch.Tensor, attend: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        seen_image, seen_prompt = self.attn_norm(image), self.attn_norm(prompt)
        (image_keys, image_values), (prompt_keys, prompt_values) = (
            self.attn.keys(seen_image),
            self.attn.keys(seen_prompt),
        )
        keys = torch.cat([image_keys.index_select(0, image_index), prompt_keys], dim=2)
        values = torch.cat([image_values.index_select(0, image_index), prompt_values], dim=2)
        image = image + self.dropout(self.attn(seen_image, image_keys, image_values))
        prompt = prompt + self.dropout(self.attn(seen_prompt, keys, values, attend))
        image = image + self.dropout(self.ff(self.ff_norm(image)))
        prompt = prompt + self.dropout(self.ff(self.ff_norm(prompt)))
        return image, prompt


class _DecoderLayer(nn.Module):
    """Pre-norm causal self-attention, cross-attention to the encoder states, feed-forward."""

    def __init__(self, d: int, heads: int, ff_dim: int, dropout: float):
        super().__init__()
        self.self_norm, self.self_attn = nn.LayerNorm(d), _Attention(d, heads, dropout)
        self.cross_norm, self.cross_attn = nn.LayerNorm(d), _Attention(d, heads, dropout)
        self.ff_norm, self.ff = nn.LayerNorm(d), _feed_forward(d, ff_dim, dropout)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, memory: tuple[torch.Tensor, torch.Tensor], attend: torch.Tensor) -> torch.Tensor:
        seen = self.self_norm(x)
        x = x + self.dropout(self.self_attn(seen, *self.self_attn.keys(seen), causal=True))
        x = x + self.dropout(self.cross_attn(self.cross_norm(x), *memory, attend))
        return x + self.dropout(self.ff(self.ff_norm(x)))


@dataclass
class _Encoded:
    """The encoder's final states, the image's kept once per image; `attend` is True on real tokens."""

    image: torch.Tensor  # (images, G*G, D)
    prompt: torch.Tensor  # (B, P, D)
    image_index: torch.Tensor  # (B,)
    attend: torch.Tensor  # (B, 1, 1, G*G + P)

    def states(self) -> torch.Tensor:
        return torch.cat([self.image[self.image_index], self.prompt], dim=1)


class TinyVLM(nn.Module):
    def __init__(self, config: TinyVLMConfig):
        super().__init__()
        if config.vocab_size <= 0:
            raise ValueError("TinyVLMConfig.vocab_size is unset: build the config with for_vocabulary(vocab)")
        if config.grid < 1 or config.image_size % 2 ** len(config.cnn_channels):
            raise ValueError(f"image_size {config.image_size} is not a multiple of 2**{len(config.cnn_channels)}")
        self.config = config
        d = config.d_model
        widths = [5, *config.cnn_channels]  # RGB + the x and y coordinate channels
        self.cnn = nn.Sequential(
            *(_ConvStage(a, b, extra=i > 0) for i, (a, b) in enumerate(itertools.pairwise(widths)))
        )
        self.image_proj = nn.Conv2d(widths[-1], d, 1)
        self.row_pos = nn.Parameter(torch.randn(config.grid, d) * 0.02)
        self.col_pos = nn.Parameter(torch.randn(config.grid, d) * 0.02)
        self.embed = nn.Embedding(config.vocab_size, d)
        self.prompt_pos = nn.Parameter(torch.randn(config.max_prompt_len, d) * 0.02)
        self.target_pos = nn.Parameter(torch.randn(config.max_target_len + 1, d) * 0.02)
        self.encoder = nn.ModuleList(
            _EncoderLayer(d, config.heads, config.ff_dim, config.dropout) for _ in range(config.encoder_layers)
        )
        self.encoder_norm = nn.LayerNorm(d)
        self.decoder = nn.ModuleList(
            _DecoderLayer(d, config.heads, config.ff_dim, config.dropout) for _ in range(config.decoder_layers)
        )
        self.decoder_norm = nn.LayerNorm(d)
        self.head = nn.Linear(d, config.vocab_size)
        self.grammar = AnswerGrammar(config.vocab_size, config.bins, config.name_token_ids)
        self._init_embeddings()

    def _init_embeddings(self) -> None:
        """Small random rows, except the location tokens: sinusoids of their coordinate, so that neighbouring
        bins start out alike and the decoder reads the coordinates it wrote as numbers, not as 128 symbols."""
        nn.init.normal_(self.embed.weight, std=0.02)
        first = self.grammar.first_loc
        bins, d = self.config.bins, self.config.d_model
        position = (torch.arange(bins, dtype=torch.float32) + 0.5) / bins
        frequency = torch.exp(torch.arange(0, d, 2, dtype=torch.float32) * (-math.log(200.0) / d)) * math.pi
        angles = position[:, None] * frequency[None, :] * 2
        table = torch.zeros(bins, d)
        table[:, 0::2], table[:, 1::2] = torch.sin(angles), torch.cos(angles)
        with torch.no_grad():
            self.embed.weight[first : first + bins] = table * 0.02 * math.sqrt(2)

    def encode(
        self,
        images: torch.Tensor,
        prompt_ids: torch.Tensor,
        prompt_mask: torch.Tensor,
        image_index: torch.Tensor | None = None,
    ) -> _Encoded:
        """Encoder states over [image tokens; prompt tokens]. `image_index` maps each prompt to its image
        (default: one image per prompt), so that the prompts of one image share one pass of the CNN and of
        the image tokens in training."""
        if images.shape[-2:] != (self.config.image_size, self.config.image_size):
            images = F.interpolate(images, size=(self.config.image_size,) * 2, mode="bilinear", antialias=True)
        b, _, h, w = images.shape
        ys = torch.linspace(-1, 1, h, device=images.device).view(1, 1, h, 1).expand(b, 1, h, w)
        xs = torch.linspace(-1, 1, w, device=images.device).view(1, 1, 1, w).expand(b, 1, h, w)
        features = self.image_proj(self.cnn(torch.cat([images, xs, ys], dim=1)))
        image = features.flatten(2).transpose(1, 2)  # (B, G*G, D), row-major
        image = image + (self.row_pos[:, None, :] + self.col_pos[None, :, :]).flatten(0, 1)
        if image_index is None:
            image_index = torch.arange(b, device=images.device)
        length = prompt_ids.shape[1]
        if length > self.config.max_prompt_len:
            raise ValueError(f"prompt of {length} tokens; the model takes {self.config.max_prompt_len} (prompt_batch)")
        prompt = self.embed(prompt_ids) + self.prompt_pos[:length]
        seen_image = torch.ones((len(image_index), image.shape[1]), dtype=torch.bool, device=images.device)
        attend = torch.cat([seen_image, prompt_mask], dim=1)[:, None, None, :]
        for layer in self.encoder:
            image, prompt = layer(image, prompt, image_index, attend)
        return _Encoded(self.encoder_norm(image), self.encoder_norm(prompt), image_index, attend)

    def _memories(self, encoded: _Encoded) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Each decoder layer's cross-attention keys and values, the image's projected once per image."""
        memories = []
        for layer in self.decoder:
            (image_keys, image_values), (prompt_keys, prompt_values) = (
                layer.cross_attn.keys(encoded.image),
                layer.cross_attn.keys(encoded.prompt),
            )
            index = encoded.image_index
            memories.append(
                (
                    torch.cat([image_keys.index_select(0, index), prompt_keys], dim=2),
                    torch.cat([image_values.index_select(0, index), prompt_values], 2),
                )
            )
        return memories

    def decode(
        self, target_in: torch.Tensor, memories: list[tuple[torch.Tensor, torch.Tensor]], attend: torch.Tensor
    ) -> torch.Tensor:
        hidden = self.embed(target_in) + self.target_pos[: target_in.shape[1]]
        for layer, memory in zip(self.decoder, memories, strict=True):
            hidden = layer(hidden, memory, attend)
        return self.head(self.decoder_norm(hidden))

    def forward(
        self,
        images: torch.Tensor,
        prompt_ids: torch.Tensor,
        prompt_mask: torch.Tensor,
        target_in: torch.Tensor,
        image_index: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Next-token logits (B, T, V) for teacher-forced `target_in` (<bos> + answer without its last token)."""
        encoded = self.encode(images, prompt_ids, prompt_mask, image_index)
        return self.decode(target_in, self._memories(encoded), encoded.attend)

    @torch.no_grad()
    def generate(
        self,
        images: torch.Tensor,
        prompt_ids: torch.Tensor,
        prompt_mask: torch.Tensor,
        kinds: Sequence[str],
        max_len: int,
    ) -> tuple[torch.LongTensor, torch.Tensor]:
        """Greedy answers (B, T), padded with <pad> after <eos>, under the grammar of each prompt's answer kind
        ("referring" or "rewrite"), and the encoder's final-layer states (B, N, D). Runs in eval mode (no
        dropout, BatchNorm's running statistics) whatever the module's mode, so answers are deterministic;
        `max_len` is capped at the answer length the model was built for."""
        was_training = self.training
        self.eval()
        try:
            encoded = self.encode(images, prompt_ids, prompt_mask)
            memories = self._memories(encoded)
            out = torch.full((images.shape[0], 1), _BOS, dtype=torch.long, device=images.device)
            masks = {rule: torch.tensor(m, device=images.device) for rule, m in self.grammar.masks.items()}
            loc_rows = torch.arange(self.config.vocab_size, device=images.device) - self.grammar.first_loc
            for _ in range(min(max_len, self.config.max_target_len)):
                logits = self.decode(out, memories, encoded.attend)[:, -1]
                allowed = []
                for prefix, kind in zip(out[:, 1:].tolist(), kinds, strict=True):
                    rule, lowest = self.grammar.next_rule(prefix, kind)
                    allowed.append(masks[rule] & ~((loc_rows >= 0) & (loc_rows < lowest)))
                token = logits.masked_fill(~torch.stack(allowed), float("-inf")).argmax(-1)
                out = torch.cat([out, token[:, None]], dim=1)
                if bool((out == _EOS).any(dim=1).all()):
                    break
        finally:
            self.train(was_training)
        return out[:, 1:], encoded.states()
