"""Shared fixtures: tiny randomly-initialised encoders of the real architectures, saved the real way."""

from __future__ import annotations

import json
import random
from importlib.resources import files
from pathlib import Path

import pytest
import torch
from lerobot.configs import FeatureType, PolicyFeature
from lerobot.utils.constants import ACTION, OBS_STATE
from tokenizers import Tokenizer, decoders, models, normalizers, pre_tokenizers, trainers
from transformers import BertConfig, BertModel, PreTrainedTokenizerFast, T5Config, T5EncoderModel

from lerobot_oci import AugmentedInstruction
from lerobot_oci.mllm import MLLMConfig

CAMERAS = ("observation.images.left", "observation.images.right")
STATE_DIM = 9
ACTION_DIM = 9


def _tokenizer_corpus() -> list[str]:
    rng = random.Random(0)
    words = "open the microwave slide cabinet door turn on light switch knob burner hinge robotic arm is of"
    lines = [words]
    for _ in range(300):
        box = [round(rng.random(), 3) for _ in range(4)]
        lines.append(f"Pick up the cube [{box[0]:.3f}, {box[1]:.3f}, {box[2]:.3f}, {box[3]:.3f}] left right top")
    return lines


def make_tokenizer(folder: Path) -> PreTrainedTokenizerFast:
    """A small BPE tokenizer trained here, so digits and brackets become real tokens."""
    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.normalizer = normalizers.Lowercase()
    tok.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.Whitespace(), pre_tokenizers.Digits(True)])
    tok.decoder = decoders.BPEDecoder()
    trainer = trainers.BpeTrainer(vocab_size=300, special_tokens=["<pad>", "</s>", "<unk>"])
    tok.train_from_iterator(_tokenizer_corpus(), trainer)
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", eos_token="</s>", unk_token="<unk>")
    fast.save_pretrained(folder)
    return fast


def save_tiny_text_encoder(folder: Path, architecture: str) -> Path:
    """A 2-layer `t5` encoder (T5-small's architecture) or `bert` (MiniLM's) at toy width, plus tokenizer,
    written with `save_pretrained` so the real loading path reads it."""
    vocab_size = len(make_tokenizer(folder))
    if architecture == "t5":
        config = T5Config(vocab_size=vocab_size, d_model=32, d_kv=8, d_ff=64, num_layers=2, num_heads=4)
        model_cls = T5EncoderModel
    else:
        config = BertConfig(
            vocab_size=vocab_size, hidden_size=32, num_hidden_layers=2, num_attention_heads=4, intermediate_size=64
        )
        model_cls = BertModel
    torch.manual_seed(0)
    model_cls(config).save_pretrained(folder)
    return folder


@pytest.fixture(scope="session")
def tiny_t5(tmp_path_factory) -> Path:
    return save_tiny_text_encoder(tmp_path_factory.mktemp("tiny_t5"), "t5")


@pytest.fixture(scope="session")
def tiny_bert(tmp_path_factory) -> Path:
    return save_tiny_text_encoder(tmp_path_factory.mktemp("tiny_bert"), "bert")


def features(image_size: int = 32) -> tuple[dict[str, PolicyFeature], dict[str, PolicyFeature]]:
    inputs = {key: PolicyFeature(FeatureType.VISUAL, (3, image_size, image_size)) for key in CAMERAS}
    inputs[OBS_STATE] = PolicyFeature(FeatureType.STATE, (STATE_DIM,))
    return inputs, {ACTION: PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}


TINY_MLLM_WIDTH = json.loads((Path(str(files("lerobot_oci.mllm.tiny"))) / "checkpoint" / "config.json").read_text())[
    "d_model"
]
"""The shipped tiny MLLM's embedding width, from its checkpoint's own config file."""

TINY_MLLM = {"augment_instruction": True, "mllm": MLLMConfig(backend="tiny")}
"""The method's settings on the embedded tiny MLLM (feature reuse follows: the backend has an embedding)."""


def tiny_config_kwargs(text_encoder: Path, image_size: int = 32) -> dict:
    """An OCIConfig small enough for CPU tests, with real architectures and random image weights: the plain
    baseline, so that a test of the method turns augmentation on (and names its backend) itself."""
    inputs, outputs = features(image_size)
    return dict(
        augment_instruction=False,
        input_features=inputs,
        output_features=outputs,
        device="cpu",
        image_encoder="resnet18",
        image_encoder_weights=None,
        text_encoder=str(text_encoder),
        tokenizer_max_length=48,
        dim_model=32,
        attention_rates=(1, 2, 4, 8),
        head_hidden_dim=64,
        image_token_grid=2,
        dropout=0.0,
    )


def raw_batch(batch_size: int = 2, image_size: int = 32, seed: int = 0, tasks: list[str] | None = None) -> dict:
    """An unprocessed batch as the dataloader gives it: images in [0, 1], state, action and task strings."""
    g = torch.Generator().manual_seed(seed)
    batch = {key: torch.rand(batch_size, 3, image_size, image_size, generator=g) for key in CAMERAS}
    batch[OBS_STATE] = torch.randn(batch_size, STATE_DIM, generator=g)
    batch[ACTION] = torch.randn(batch_size, ACTION_DIM, generator=g)
    batch["task"] = tasks or [f"open the microwave {i}" for i in range(batch_size)]
    return batch


def box_instruction(box: tuple[float, float, float, float]) -> str:
    """The augmented text for one cube at `box`, robot at the top of the image."""
    return AugmentedInstruction.from_boxes("pick up the cube", {"cube": box}, (0.3, 0.0, 0.7, 0.3)).to_text()


def make_lerobot_dataset(root: Path, n_episodes: int = 3, n_frames: int = 6, image_size: int = 32, seed: int = 0):
    """A LeRobot v3 dataset with two camera views, 9-d state and action, and one task per episode."""
    from lerobot.datasets import LeRobotDataset

    image = {"dtype": "image", "shape": (image_size, image_size, 3), "names": ["height", "width", "channels"]}
    vector = {"dtype": "float32", "shape": (STATE_DIM,), "names": [f"q{i}" for i in range(STATE_DIM)]}
    dataset = LeRobotDataset.create(
        repo_id="local/oci_tiny",
        fps=10,
        root=root,
        features={CAMERAS[0]: image, CAMERAS[1]: image, OBS_STATE: vector, ACTION: dict(vector)},
        use_videos=False,
    )
    g = torch.Generator().manual_seed(seed)
    tasks = ["open the microwave", "turn on the light switch", "slide the cabinet door open"]
    for episode in range(n_episodes):
        for _ in range(n_frames):
            frame = {key: (torch.rand(image_size, image_size, 3, generator=g) * 255).byte().numpy() for key in CAMERAS}
            frame[OBS_STATE] = torch.randn(STATE_DIM, generator=g).numpy()
            frame[ACTION] = torch.randn(ACTION_DIM, generator=g).numpy()
            frame["task"] = tasks[episode % len(tasks)]
            dataset.add_frame(frame)
        dataset.save_episode()
    dataset.finalize()
    return dataset


PLAIN_INSTRUCTION = ("--policy.augment_instruction=false",)
"""The plain baseline's one flag: `--policy.type=oci` alone is the method, which annotates the dataset it trains on."""


def tiny_train_args(
    root: Path,
    text_encoder: Path,
    output: Path,
    steps: int,
    batch_size: int,
    repo_id: str = "local/oci_tiny",
    method: tuple[str, ...] = PLAIN_INSTRUCTION,
) -> list[str]:
    """`lerobot-train` arguments for a tiny OCI (real architectures, random image weights) on `root`; `method` are
    the flags that choose the variant (`()`: the defaults, OCI on the embedded `tiny` MLLM)."""
    return [
        f"--dataset.repo_id={repo_id}",
        f"--dataset.root={root}",
        "--policy.type=oci",
        *method,
        f"--policy.text_encoder={text_encoder}",
        "--policy.image_encoder=resnet18",
        "--policy.image_encoder_weights=null",
        "--policy.dim_model=32",
        "--policy.attention_rates=[1,2,4,8]",
        "--policy.head_hidden_dim=64",
        "--policy.tokenizer_max_length=48",
        "--policy.push_to_hub=false",
        "--policy.device=cpu",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        f"--save_freq={steps}",
        "--num_workers=0",
        f"--output_dir={output}",
        "--wandb.enable=false",
    ]


KITCHEN_DEMO_TASKS = ["light_switch", "bottom_burner"]


@pytest.fixture(scope="session")
def kitchen_demos(tmp_path_factory) -> Path:
    """Two expert demonstrations of two tasks at 32 px, recorded by the CLI on both cores (read-only: copy it
    before writing annotations)."""
    from lerobot_oci.cli import main as cli_main

    root = tmp_path_factory.mktemp("kitchen") / "demos"
    argv = ["record-kitchen", "--tasks", ",".join(KITCHEN_DEMO_TASKS), "--episodes-per-task", "2", "--root", str(root)]
    assert cli_main([*argv, "--image-size", "32", "--workers", "2"]) == 0
    return root


MEMORISE_STEPS = 500
"""`memorise`'s bound: the tiny backends here fit their sample in 87 (LLaVA) to 129 (Qwen2.5-VL) steps."""


def memorise(model: torch.nn.Module, inputs: dict, lr: float, max_steps: int = MEMORISE_STEPS) -> float:
    """Train every parameter of a tiny model on one batch until its loss is below 0.05 (or `max_steps` optimizer
    steps are spent, whatever the machine's speed); the last loss. Proves a backend's training inputs and its
    generation agree."""
    model.train()
    optimizer = torch.optim.AdamW(model.parameters(), lr=lr)
    loss, steps = float("inf"), 0
    while loss > 0.05 and steps < max_steps:
        step_loss = model(**inputs).loss
        optimizer.zero_grad()
        step_loss.backward()
        optimizer.step()
        loss, steps = step_loss.item(), steps + 1
    model.eval()
    return loss


def assert_only_alignment_trainable(backend) -> None:
    """Projector-only tuning: some parameters train, every one inside the backend's alignment layers."""
    trainable = {id(p) for p in backend.freeze_all_but_alignment()}
    inside = {id(p) for module in backend.alignment_modules() for p in module.parameters()}
    assert trainable and trainable <= inside
    assert len(trainable) < len(list(backend.model.parameters()))
