"""Training the tiny VLM from scratch on a tuning set, as the paper's two stages, and scoring it on held-out data.

Stage 1 is referring detection only (every object of every scene: where is X -> box); stage 2 mixes in the
instruction rewrites. Each step draws a few images and several of each image's prompts, so one CNN pass
serves several prompts. Augmentation moves the image and its boxes together and recomputes the directions,
so the answers stay true to the picture. Checkpoints keep model, optimizer, schedule and every random state:
a resumed run ends exactly where an uninterrupted one would.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import time
from collections import defaultdict
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.nn.attention import SDPBackend, sdpa_kernel
from tqdm import tqdm

from lerobot_oci.instruction import (
    ROBOT_NAME,
    AugmentedInstruction,
    InstructionFormatError,
    box_iou,
)
from lerobot_oci.mllm.prompts import referring_prompt
from lerobot_oci.mllm.tiny.inference import predict, save_tiny_vlm
from lerobot_oci.mllm.tiny.model import TinyVLM, TinyVLMConfig, image_batch, prompt_batch
from lerobot_oci.mllm.tiny.shift import allowed_shift, reaches_edge, shifted_answer
from lerobot_oci.mllm.tiny.vocabulary import TinyVocabulary
from lerobot_oci.mllm.tuning import TuningSample
from lerobot_oci.mllm.tuning_data import load_tuning_samples

TRAINING_FILE = "training.json"
CHECKPOINTS_DIR = "checkpoints"


@dataclass
class TinyTrainConfig:
    steps: int = 4000
    images_per_batch: int = 16
    prompts_per_image: int = 4
    lr: float = 1e-3
    min_lr_ratio: float = 0.05
    warmup_steps: int = 150
    weight_decay: float = 0.05
    grad_clip: float = 1.0
    referring_warmup: float = 0.2
    """Share of the steps that are stage 1 (referring only)."""
    rewrite_share: float = 0.5
    """Share of stage 2's prompts that are rewrites (the rest stay referring)."""
    robot_referring: bool = True
    """Also ask for the robot's own box as a referring pair, once per image (see `_Pool.build`)."""
    shift: float = 0.06
    brightness: float = 0.25
    contrast: float = 0.25
    colour: float = 0.1
    soft_sigma: float = 0.75
    """Width, in bins, of the Gaussian soft target around each box coordinate."""
    weight_average: float = 0.998
    """Decay of the exponential moving average of the weights that becomes the saved model (0: the last
    step's weights): step-to-step noise in the weights is noise in the boxes' last pixel."""
    bf16: bool | None = None
    """bfloat16 autocast for the forward pass; None: where the CPU has AMX."""
    checkpoint_every: int = 250
    log_every: int = 25
    seed: int = 0
    threads: int = 2


# Data ---------------------------------------------------------------------------------------------------------


@dataclass
class _Pool:
    """The training set with every distinct image stored once."""

    images: torch.Tensor  # (N, 3, H, W) uint8
    kinds: list[str]
    prompts: list[list[int]]
    grounded: list[AugmentedInstruction]
    by_image: list[dict[str, list[int]]]  # image -> kind -> sample indices
    cut: list[list[bool]]  # image -> whether a box reaches its left, top, right, bottom edge

    @classmethod
    def build(cls, samples: Sequence[TuningSample], vocab: TinyVocabulary, robot_referring: bool) -> _Pool:
        """With `robot_referring`, each image also gets the referring pair "Where is the robotic arm in the
        image?" -> the robot's box: every rewrite answer ends with that box and every direction hinges on
        its edges, yet the tuning sets only ask for it inside rewrites."""
        index: dict[bytes, int] = {}
        images: list[np.ndarray] = []
        pool = cls(torch.empty(0), [], [], [], [], [])
        for sample in samples:
            key = hashlib.blake2b(sample.image.tobytes(), digest_size=16).digest() + bytes(sample.image.shape)
            if key not in index:
                index[key] = len(images)
                images.append(sample.image)
                pool.by_image.append(defaultdict(list))
                pool.cut.append([False] * 4)
                if robot_referring and sample.grounded.robot_box is not None:
                    robot = sample.grounded.robot_box
                    grounded = AugmentedInstruction.from_boxes(ROBOT_NAME, {ROBOT_NAME: robot}, robot)
                    pool.add(index[key], "referring", referring_prompt(ROBOT_NAME), grounded, vocab)
            pool.add(index[key], sample.kind, sample.prompt, sample.grounded, vocab)
        pool.images = image_batch(images).mul_(255).to(torch.uint8)
        pool.by_image = [dict(kinds) for kinds in pool.by_image]
        return pool

    def add(self, image: int, kind: str, prompt: str, grounded: AugmentedInstruction, vocab: TinyVocabulary) -> None:
        for box in [grounded.robot_box, *(o.box for o in grounded.objects)]:
            if box is not None:
                self.cut[image] = [a or b for a, b in zip(self.cut[image], reaches_edge(box), strict=True)]
        self.by_image[image][kind].append(len(self.kinds))
        self.kinds.append(kind)
        self.prompts.append(vocab.encode_prompt(prompt))
        self.grounded.append(grounded)


class _Batcher:
    """Draws and augments one training batch from the pool, all randomness from one seeded generator."""

    def __init__(
        self,
        pool: _Pool,
        vocab: TinyVocabulary,
        config: TinyTrainConfig,
        max_prompt_len: int,
        generator: torch.Generator,
    ):
        self.pool, self.vocab, self.config, self.generator = pool, vocab, config, generator
        self.max_prompt_len = max_prompt_len
        self.with_referring = [i for i, kinds in enumerate(pool.by_image) if "referring" in kinds]

    def _uniform(self, n: int, low: float = 0.0, high: float = 1.0) -> torch.Tensor:
        return torch.rand(n, generator=self.generator) * (high - low) + low

    def _pick(self, options: Sequence[int]) -> int:
        return options[int(torch.randint(len(options), (1,), generator=self.generator))]

    def draw(self, stage_one: bool) -> dict[str, torch.Tensor | list[str]]:
        c = self.config
        candidates = self.with_referring if stage_one else range(len(self.pool.by_image))
        order = torch.randperm(len(candidates), generator=self.generator)[: c.images_per_batch]
        image_ids = [candidates[int(i)] for i in order]
        _, _, h, w = self.pool.images.shape
        limit = round(c.shift * w)
        shifts = torch.randint(-limit, limit + 1, (len(image_ids), 2), generator=self.generator).tolist()
        picked: list[tuple[int, int]] = []  # (row in the image batch, sample)
        answers: list[AugmentedInstruction] = []
        for row, image in enumerate(image_ids):
            kinds, (left, top, right, bottom) = self.pool.by_image[image], self.pool.cut[image]
            shifts[row] = [allowed_shift(shifts[row][0], left, right), allowed_shift(shifts[row][1], top, bottom)]
            chosen = []
            for _ in range(c.prompts_per_image):
                wants_rewrite = not stage_one and float(self._uniform(1)) < c.rewrite_share
                kind = "rewrite" if (wants_rewrite and "rewrite" in kinds) or "referring" not in kinds else "referring"
                chosen.append(self._pick(kinds[kind]))
            dx, dy = shifts[row][0] / w, shifts[row][1] / h
            moved = [shifted_answer(self.pool.grounded[sample], dx, dy) for sample in chosen]
            if any(answer is None for answer in moved):  # keep this image where it is
                shifts[row], moved = [0, 0], [self.pool.grounded[sample] for sample in chosen]
            picked += [(row, sample) for sample in chosen]
            answers += moved
        images = self._augment(self.pool.images[image_ids].float().div_(255.0), shifts)
        prompt_ids, prompt_mask = prompt_batch([self.pool.prompts[s] for _, s in picked], self.max_prompt_len)
        kinds = [self.pool.kinds[s] for _, s in picked]
        target_in, labels, values = self._targets(
            [self.vocab.answer_tokens(k, a) for k, a in zip(kinds, answers, strict=True)]
        )
        return {
            "images": images,
            "image_index": torch.tensor([row for row, _ in picked]),
            "prompt_ids": prompt_ids,
            "prompt_mask": prompt_mask,
            "target_in": target_in,
            "labels": labels,
            "values": values,
            "kinds": kinds,
        }

    def _augment(self, images: torch.Tensor, shifts: list[list[int]]) -> torch.Tensor:
        """Integer-pixel translation (edges repeated) and brightness, contrast and per-channel colour jitter."""
        c, n = self.config, images.shape[0]
        _, _, h, w = images.shape
        theta = torch.zeros(n, 2, 3)
        theta[:, 0, 0] = theta[:, 1, 1] = 1.0
        offsets = torch.tensor(shifts, dtype=torch.float32)
        theta[:, 0, 2] = -2.0 * offsets[:, 0] / w
        theta[:, 1, 2] = -2.0 * offsets[:, 1] / h
        grid = F.affine_grid(theta, list(images.shape), align_corners=False)
        images = F.grid_sample(images, grid, mode="bilinear", padding_mode="border", align_corners=False)
        brightness = self._uniform(n, 1 - c.brightness, 1 + c.brightness).view(n, 1, 1, 1)
        contrast = self._uniform(n, 1 - c.contrast, 1 + c.contrast).view(n, 1, 1, 1)
        colour = self._uniform(n * 3, 1 - c.colour, 1 + c.colour).view(n, 3, 1, 1)
        mean = images.mean(dim=(1, 2, 3), keepdim=True)
        return (((images - mean) * contrast + mean) * brightness * colour).clamp_(0.0, 1.0)

    def _targets(self, answers: list[list[tuple[int, float | None]]]) -> tuple[torch.Tensor, ...]:
        """Teacher-forcing inputs, labels (-100 on padding) and each label's coordinate (NaN off loc tokens)."""
        length = max(len(a) for a in answers)
        target_in = torch.full((len(answers), length), self.vocab.pad, dtype=torch.long)
        labels = torch.full((len(answers), length), -100, dtype=torch.long)
        values = torch.full((len(answers), length), float("nan"))
        for row, answer in enumerate(answers):
            ids = [t for t, _ in answer]
            target_in[row, : len(ids)] = torch.tensor([self.vocab.bos, *ids[:-1]])
            labels[row, : len(ids)] = torch.tensor(ids)
            values[row, : len(ids)] = torch.tensor([math.nan if v is None else v for _, v in answer])
        return target_in, labels, values


def soft_target_loss(
    logits: torch.Tensor, labels: torch.Tensor, values: torch.Tensor, vocab: TinyVocabulary, sigma: float
) -> torch.Tensor:
    """Per-answer mean KL divergence from the target to the prediction (cross-entropy less the target's own
    entropy, so a perfect answer scores 0). A box coordinate's target is a Gaussian over the neighbouring bins
    centred on the exact coordinate: one bin off costs little, and the model learns where within a bin it is."""
    valid = labels >= 0
    target = F.one_hot(labels.clamp(min=0), logits.shape[-1]).float()
    is_loc = valid & ~torch.isnan(values)
    if is_loc.any():
        centre = values[is_loc] * vocab.bins - 0.5
        bins = torch.arange(vocab.bins, dtype=torch.float32)
        weights = torch.exp(-0.5 * ((bins[None, :] - centre[:, None]) / sigma) ** 2)
        soft = torch.zeros(len(centre), logits.shape[-1])
        soft[:, vocab.first_loc : vocab.first_loc + vocab.bins] = weights / weights.sum(1, keepdim=True)
        target[is_loc] = soft
    token_loss = (torch.xlogy(target, target) - target * F.log_softmax(logits, dim=-1)).sum(-1) * valid
    return token_loss.sum(1) / valid.sum(1).clamp(min=1)


# Training -----------------------------------------------------------------------------------------------------


def _schedule(config: TinyTrainConfig):
    def factor(step: int) -> float:
        if step < config.warmup_steps:
            return (step + 1) / config.warmup_steps
        progress = (step - config.warmup_steps) / max(1, config.steps - config.warmup_steps)
        cosine = 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))
        return config.min_lr_ratio + (1 - config.min_lr_ratio) * cosine

    return factor


def _has_amx() -> bool:
    """Whether the CPU multiplies bfloat16 matrices in hardware (AMX), where autocast pays off (~1.5x here)."""
    try:
        return "amx_bf16" in Path("/proc/cpuinfo").read_text()
    except OSError:
        return False


@contextlib.contextmanager
def _precision(bf16: bool) -> Iterator[None]:
    """bfloat16 autocast with the plain attention kernel: the CPU flash-attention kernel is slower in bf16."""
    if not bf16:
        yield
        return
    with torch.autocast("cpu", dtype=torch.bfloat16), sdpa_kernel(SDPBackend.MATH):
        yield


class _WeightAverage:
    """An exponential moving average of a model's state (weights and BatchNorm statistics), its decay ramped up
    over the first steps so that the starting weights do not linger in it."""

    def __init__(self, model: torch.nn.Module, decay: float):
        self.decay, self.updates = decay, 0
        self.state = {k: v.detach().clone() for k, v in model.state_dict().items()}

    def update(self, model: torch.nn.Module) -> None:
        self.updates += 1
        decay = min(self.decay, (1 + self.updates) / (10 + self.updates))
        with torch.no_grad():
            for key, value in model.state_dict().items():
                if value.is_floating_point():
                    self.state[key].lerp_(value, 1 - decay)
                else:
                    self.state[key].copy_(value)

    def to_dict(self) -> dict:
        """What a checkpoint keeps; the decay is not among it, since `train_config` pins it and resuming checks
        that."""
        return {"updates": self.updates, "state": self.state}

    def load(self, record: dict) -> None:
        self.updates, self.state = record["updates"], record["state"]


def _latest_checkpoint(folder: Path) -> Path | None:
    found = sorted(folder.glob("step_*.pt"))
    return found[-1] if found else None


def _save_checkpoint(folder: Path, state: dict, keep: int = 2) -> Path:
    """Written to a temporary name first, so an interrupted write never leaves a half checkpoint as latest."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"step_{state['step']:07d}.pt"
    partial = path.with_suffix(".partial")
    torch.save(state, partial)
    partial.replace(path)
    for old in sorted(folder.glob("step_*.pt"))[:-keep]:
        old.unlink()
    return path


def train_tiny_vlm(
    train_dir: str | Path,
    out_dir: str | Path,
    model_config: TinyVLMConfig | None = None,
    train_config: TinyTrainConfig | None = None,
    stop_at_step: int | None = None,
) -> dict:
    """Train on the tuning set in `train_dir`, resuming from `out_dir/checkpoints/` if a run was cut short, and
    save the model to `out_dir`. Returns the final losses and the wall time (summed over resumed calls).

    `stop_at_step` ends the call at the first checkpoint at or after that step, with the model not yet saved
    (the report says `stopped`): a long training cut into time-boxed runs, each resuming where the last ended."""
    started = time.monotonic()
    train_config = train_config or TinyTrainConfig()
    torch.set_num_threads(train_config.threads)
    out_dir = Path(out_dir)
    samples = load_tuning_samples(train_dir)
    if not samples:
        raise ValueError(f"no tuning samples in {train_dir}")
    vocab = TinyVocabulary.build(samples, (model_config or TinyVLMConfig()).bins)
    model_config = (model_config or TinyVLMConfig()).for_vocabulary(vocab)
    pool = _Pool.build(samples, vocab, train_config.robot_referring)
    del samples

    torch.manual_seed(train_config.seed)
    generator = torch.Generator().manual_seed(train_config.seed)
    model = TinyVLM(model_config)
    decay = [p for n, p in model.named_parameters() if p.ndim >= 2 and "pos" not in n]
    no_decay = [p for n, p in model.named_parameters() if not (p.ndim >= 2 and "pos" not in n)]
    optimizer = torch.optim.AdamW(
        [{"params": decay, "weight_decay": train_config.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
        lr=train_config.lr,
    )
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, _schedule(train_config))
    settings = {"model_config": model_config.to_dict(), "train_config": asdict(train_config), "tokens": vocab.tokens}
    step, history, elapsed, resumed_from = 0, [], 0.0, []
    average = _WeightAverage(model, train_config.weight_average) if train_config.weight_average > 0 else None
    latest = _latest_checkpoint(out_dir / CHECKPOINTS_DIR)
    if latest is not None:
        state = torch.load(latest, weights_only=False)
        if state["settings"] != settings:
            raise ValueError(f"{latest} was made with other settings or data; use a new out_dir to start over")
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        generator.set_state(state["generator"])
        torch.set_rng_state(state["torch_rng"])
        if average is not None:
            average.load(state["average"])
        step, history, elapsed = state["step"], state["history"], state["elapsed"]
        resumed_from = [*state["resumed_from"], step]

    bf16 = train_config.bf16 if train_config.bf16 is not None else _has_amx()
    batcher = _Batcher(pool, vocab, train_config, model_config.max_prompt_len, generator)
    stage_one_steps = round(train_config.referring_warmup * train_config.steps)
    window: dict[str, list[float]] = defaultdict(list)
    model.train()
    bar = tqdm(total=train_config.steps, initial=step, desc="training tiny VLM", unit="step")
    while step < train_config.steps:
        batch = batcher.draw(stage_one=step < stage_one_steps)
        with _precision(bf16):
            logits = model(
                batch["images"], batch["prompt_ids"], batch["prompt_mask"], batch["target_in"], batch["image_index"]
            )
        per_answer = soft_target_loss(logits.float(), batch["labels"], batch["values"], vocab, train_config.soft_sigma)
        loss = per_answer.mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), train_config.grad_clip)
        optimizer.step()
        scheduler.step()
        if average is not None:
            average.update(model)
        step += 1
        window["loss"].append(loss.item())
        for kind in ("referring", "rewrite"):
            chosen = [v for v, k in zip(per_answer.tolist(), batch["kinds"], strict=True) if k == kind]
            if chosen:
                window[kind].append(sum(chosen) / len(chosen))
        if step % train_config.log_every == 0 or step == train_config.steps:
            history.append({"step": step, **{k: sum(v) / len(v) for k, v in window.items()}})
            window.clear()
            bar.set_postfix(loss=f"{history[-1]['loss']:.3f}")
        bar.update(1)
        if step % train_config.checkpoint_every == 0 or step == train_config.steps:  # the last: a re-call is a no-op
            state = {
                "model": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "generator": generator.get_state(),
                "torch_rng": torch.get_rng_state(),
                "step": step,
                "history": history,
                "elapsed": elapsed + time.monotonic() - started,
                "resumed_from": resumed_from,
                "settings": settings,
                "average": average.to_dict() if average is not None else None,
            }
            _save_checkpoint(out_dir / CHECKPOINTS_DIR, state)
            if stop_at_step is not None and stop_at_step <= step < train_config.steps:
                bar.close()
                return {"steps": step, "stopped": True, "resumed_from": resumed_from}
    bar.close()

    wall = elapsed + time.monotonic() - started
    final = history[-1] if history else {}
    report = {
        "steps": step,
        "final_loss": final.get("loss"),
        "final_referring_loss": final.get("referring"),
        "final_rewrite_loss": final.get("rewrite"),
        "wall_time_s": wall,
        "parameters": sum(p.numel() for p in model.parameters()),
        "resumed_from": resumed_from,
    }
    if average is not None:
        model.load_state_dict(average.state)
    save_tiny_vlm(model, vocab, out_dir)
    record = {**report, "train_dir": str(train_dir), **settings, "history": history}
    del record["tokens"]
    (out_dir / TRAINING_FILE).write_text(json.dumps(record, indent=1))
    return report


# Evaluation ---------------------------------------------------------------------------------------------------


@torch.no_grad()
def evaluate_samples(
    model: TinyVLM, vocab: TinyVocabulary, samples: Sequence[TuningSample], batch_size: int = 128
) -> dict:
    """Rewrites: parse rate, mean IoU of the referred objects' boxes (an object the answer does not name, or an
    answer that does not parse, scores 0), direction accuracy over parsed answers (a missing object counts as
    wrong), robot-box IoU (0 unparsed), and the box IoU per object. Referring: parse rate and mean IoU."""
    scores: dict[str, list[float]] = defaultdict(list)
    for kind in ("rewrite", "referring"):
        chosen = [s for s in samples if s.kind == kind]
        for start in range(0, len(chosen), batch_size):
            batch = chosen[start : start + batch_size]
            answers, _ = predict(model, vocab, [s.image for s in batch], [s.prompt for s in batch], [kind] * len(batch))
            for sample, answer in zip(batch, answers.tolist(), strict=True):
                try:
                    objects, robot = vocab.decode_answer(answer, kind)
                except InstructionFormatError:
                    objects, robot = None, None
                scores[f"{kind}_parse_rate"].append(float(objects is not None))
                if kind == "referring":
                    truth = sample.grounded.objects[0].box
                    scores["referring_iou"].append(box_iou(objects[0][1], truth) if objects else 0.0)
                    continue
                predicted = {name: (box, direction) for name, box, direction in objects or []}
                for obj in sample.grounded.objects:
                    box, direction = predicted.get(obj.name, (None, None))
                    iou = box_iou(box, obj.box) if box else 0.0
                    scores["rewrite_box_iou"].append(iou)
                    scores[f"rewrite_box_iou/{obj.name}"].append(iou)
                    if objects is not None:
                        scores["rewrite_direction_accuracy"].append(float(direction == obj.direction))
                scores["rewrite_robot_iou"].append(box_iou(robot, sample.grounded.robot_box) if robot else 0.0)
    result: dict[str, float | int] = {k: sum(v) / len(v) for k, v in sorted(scores.items())}
    result["rewrite_samples"] = sum(s.kind == "rewrite" for s in samples)
    result["referring_samples"] = sum(s.kind == "referring" for s in samples)
    return result
