"""The tiny VLM as a rollout uses it: a saved checkpoint's files, writing and reading them, and greedy answers.

The backend imports this module and never the trainer (`training.py`), so a rollout loads neither the tuning
data nor the training loop; `training.py` saves through `save_tiny_vlm` so both sides agree on the files.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from lerobot_oci.mllm.tiny.model import TinyVLM, TinyVLMConfig, image_batch, prompt_batch
from lerobot_oci.mllm.tiny.vocabulary import TinyVocabulary

CONFIG_FILE, WEIGHTS_FILE, VOCAB_FILE = "config.json", "model.safetensors", "vocabulary.json"


def save_tiny_vlm(model: TinyVLM, vocab: TinyVocabulary, out_dir: str | Path) -> None:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / CONFIG_FILE).write_text(json.dumps(model.config.to_dict(), indent=1))
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, out_dir / WEIGHTS_FILE)
    vocab.save(out_dir / VOCAB_FILE)


def load_tiny_config(path: str | Path) -> TinyVLMConfig:
    """The architecture saved in `path`, read without the weights (what the policy's config needs to size
    feature reuse), with errors that say which file is wrong."""
    path = Path(path)
    for name in (CONFIG_FILE, WEIGHTS_FILE, VOCAB_FILE):
        if not (path / name).is_file():
            raise FileNotFoundError(f"{path / name} is missing: {path} is not a saved tiny VLM")
    try:
        record = json.loads((path / CONFIG_FILE).read_text())
        known = {f.name for f in fields(TinyVLMConfig)}
        if not isinstance(record, dict) or set(record) - known:
            raise TypeError(f"unknown keys {sorted(set(record) - known) if isinstance(record, dict) else record}")
        return TinyVLMConfig(**record)
    except (json.JSONDecodeError, TypeError) as error:
        raise ValueError(f"{path / CONFIG_FILE} is not a tiny-VLM config ({error})") from None


def load_tiny_vlm(path: str | Path) -> tuple[TinyVLM, TinyVocabulary]:
    """The model (in eval mode) and vocabulary saved in `path`, with errors that say which file is wrong."""
    path = Path(path)
    config = load_tiny_config(path)
    vocab = TinyVocabulary.load(path / VOCAB_FILE)
    if len(vocab) != config.vocab_size or vocab.bins != config.bins:
        raise ValueError(
            f"{path / VOCAB_FILE} has {len(vocab)} tokens and {vocab.bins} bins, but {path / CONFIG_FILE} expects "
            f"{config.vocab_size} tokens and {config.bins} bins"
        )
    try:
        weights = load_file(path / WEIGHTS_FILE)
    except (SafetensorError, OSError, ValueError) as error:
        raise ValueError(f"{path / WEIGHTS_FILE} is corrupt or not a safetensors file ({error})") from None
    model = TinyVLM(config)
    expected = {k: tuple(v.shape) for k, v in model.state_dict().items()}
    found = {k: tuple(v.shape) for k, v in weights.items()}
    if expected != found:
        problems = [f"missing {k}" for k in expected.keys() - found.keys()]
        problems += [f"unexpected {k}" for k in found.keys() - expected.keys()]
        problems += [
            f"{k}: {found[k]} != {expected[k]}" for k in expected.keys() & found.keys() if found[k] != expected[k]
        ]
        raise ValueError(f"{path / WEIGHTS_FILE} does not fit {path / CONFIG_FILE}: {'; '.join(sorted(problems)[:5])}")
    model.load_state_dict(weights)
    return model.eval(), vocab


def predict(
    model: TinyVLM,
    vocab: TinyVocabulary,
    images: Sequence[np.ndarray],
    prompts: Sequence[str],
    kinds: Sequence[str],
) -> tuple[torch.Tensor, torch.Tensor]:
    """Greedy answer ids and encoder states for HWC uint8 images, their prompts and the prompts' answer kinds
    ("referring" or "rewrite"), in one batch."""
    ids, mask = prompt_batch([vocab.encode_prompt(p) for p in prompts], model.config.max_prompt_len)
    return model.generate(image_batch(images), ids, mask, kinds, model.config.max_target_len)
