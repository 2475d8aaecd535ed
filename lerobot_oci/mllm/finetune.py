"""Fine-tune a transformers backend on the tuning sets the paper's way: vision and language frozen, only the
alignment layers trained (`projector`), or those plus LoRA adapters on the language model (`lora`, peft).

The result is saved as a plain transformers folder (LoRA merged in), so `--policy.mllm.model=DIR` loads it
through the backend's ordinary loading path.
"""

from __future__ import annotations

import json
import random
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from tqdm import tqdm

from lerobot_oci.flags import parse_flags
from lerobot_oci.mllm import MLLMConfig, make_backend
from lerobot_oci.mllm.pretrained import PretrainedBackend
from lerobot_oci.mllm.tuning import TuningSample

MODES = ("projector", "lora")
TAKES_DRACCUS_FLAGS = True
REPORT_FILE = "oci_finetune.json"


@dataclass
class FinetuneSettings:
    mode: str = "projector"
    epochs: int = 1
    lr: float = 1e-4
    lora_rank: int = 8
    seed: int = 0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"fine-tuning mode is one of {MODES}, not {self.mode!r}")


@dataclass
class FinetuneReport:
    settings: FinetuneSettings
    samples: int
    trainable_parameters: int
    losses: list[float] = field(default_factory=list)

    def summary(self) -> str:
        tenth = max(len(self.losses) // 10, 1)
        first, last = _mean(self.losses[:tenth]), _mean(self.losses[-tenth:])
        return (
            f"{self.settings.mode} fine-tuning: {self.samples} samples x {self.settings.epochs} epochs, "
            f"{self.trainable_parameters} trainable parameters, loss {first:.3f} -> {last:.3f}"
        )


def finetune(
    backend: PretrainedBackend, samples: list[TuningSample], out: str | Path, settings: FinetuneSettings
) -> FinetuneReport:
    """Train `backend`'s loaded model on `samples` and save it (with its processor) to `out`."""
    if not samples:
        raise ValueError("no tuning samples to fine-tune on")
    torch.manual_seed(settings.seed)
    backend.load_weights()
    model = backend.model
    trainable = backend.freeze_all_but_alignment()
    if settings.mode == "lora":
        from peft import LoraConfig, get_peft_model

        lora = LoraConfig(r=settings.lora_rank, lora_alpha=2 * settings.lora_rank, lora_dropout=0.0,
                          target_modules=list(backend.lora_target_modules))  # fmt: skip
        model = get_peft_model(model, lora)
        trainable = [p for p in model.parameters() if p.requires_grad]
    report = FinetuneReport(settings, len(samples), sum(p.numel() for p in trainable))
    optimizer = torch.optim.AdamW(trainable, lr=settings.lr)
    order = random.Random(settings.seed)
    model.train()
    steps = [s for _ in range(settings.epochs) for s in order.sample(samples, len(samples))]
    for sample in tqdm(steps, desc=f"fine-tuning {backend.name} ({settings.mode})", unit="sample"):
        inputs = {k: v.to(backend.config.device) for k, v in backend.training_inputs(sample).items()}
        loss = model(**inputs).loss
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        report.losses.append(loss.item())
    model.eval()
    if settings.mode == "lora":
        backend.model = model.merge_and_unload()
    out = Path(out)
    backend.model.save_pretrained(out)
    backend.processor.save_pretrained(out)
    (out / REPORT_FILE).write_text(json.dumps({**asdict(report), "backend": backend.name, "base": backend.model_ref}))
    return report


def _mean(values: list[float]) -> float:
    return sum(values) / max(len(values), 1)


@dataclass
class FinetuneConfig:
    """`lerobot-oci finetune-mllm --data=DIR --mllm.backend=llava --mllm.model=... --out=DIR
    [--settings.mode=projector|lora] [--settings.epochs=1] [--kinds=referring,rewrite]`."""

    data: str
    out: str
    mllm: MLLMConfig = field(default_factory=MLLMConfig)
    settings: FinetuneSettings = field(default_factory=FinetuneSettings)
    kinds: str = "referring,rewrite"

    def __post_init__(self) -> None:
        self.mllm.resolve_backend(augments=True)


def run(args) -> int:
    from lerobot_oci.mllm.tuning_data import load_tuning_samples

    config = parse_flags(FinetuneConfig, args.flags, "finetune-mllm")
    backend = make_backend(config.mllm)
    if not isinstance(backend, PretrainedBackend):
        print(
            f"finetune-mllm: --mllm.backend={config.mllm.backend} is not a transformers backend; choose one "
            "(llava, qwen2_5_vl, florence2, blip2) with --mllm.backend (`tiny` is trained by `lerobot-oci train-mllm`)",
            file=sys.stderr,
        )
        return 1
    kinds = tuple(k.strip() for k in config.kinds.split(",") if k.strip())
    report = finetune(backend, load_tuning_samples(config.data, kinds), config.out, config.settings)
    print(f"{report.summary()}\nsaved to {config.out}; use it with --policy.mllm.model={config.out}")
    return 0
