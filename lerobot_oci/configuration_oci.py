"""`OCIConfig`: the OCI policy's settings, registered with LeRobot as policy type `oci`."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from lerobot.configs import FeatureType, NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig, OptimizerConfig
from lerobot.utils.constants import OBS_IMAGES

from lerobot_oci.constants import EMBEDDED_IMAGE_WEIGHTS, EMBEDDED_TEXT_ENCODER
from lerobot_oci.flags import FlagError, checked
from lerobot_oci.mllm import MLLMConfig, has_embedding, make_backend


def _embedding_width(mllm: MLLMConfig) -> int:
    """The backend's embedding width, read from its config, not its weights."""
    return make_backend(mllm).embedding_dim


@OptimizerConfig.register_subclass("adamw_fused")
@dataclass
class FusedAdamWConfig(AdamWConfig):
    """LeRobot's AdamW with torch's fused kernel: the same update in one pass over all parameters (on the
    2-core machine ~4 ms a step for OCI's 5 M trainable parameters, against ~15 ms for the per-tensor loop)."""

    def build(self, params) -> torch.optim.Optimizer:
        kwargs = asdict(self)
        kwargs.pop("grad_clip_norm")
        return torch.optim.AdamW(params, fused=True, **kwargs)


@PreTrainedConfig.register_subclass("oci")
@dataclass
class OCIConfig(PreTrainedConfig):
    """Configuration of the Object-Centric Instruction augmentation policy.

    Inputs are the camera images (`observation.images.*`, one shared encoder), the proprioception
    (`observation.state`, optional) and the task string, which the preprocessor augments through the
    MLLM backend and tokenises. The output is `action`, regressed in normalised units.

    `--policy.type=oci` alone is the paper's method: the embedded `tiny` MLLM rewrites each episode's instruction
    once, and its embedding enters through feature reuse at the width the backend has. The plain-instruction
    baseline is `--policy.augment_instruction=false`; each ablation is one flag too. The defaults load only
    weights that ship inside PyPI packages (ImageNet EfficientNet-Lite0, all-MiniLM-L6-v2, the `tiny` MLLM), so
    it trains offline. Set `text_encoder=google-t5/t5-small` (or a local folder) for the paper's T5-small.

    Three settings follow the others unless given (None), and a checkpoint's `config.json` stores what they
    became: `augment_instruction` follows `use_language`; `mllm.backend` is `tiny` with augmentation and `none`
    without; `use_feature_reuse` is on when the backend has an embedding, and `mllm_embedding_dim` is then read
    from the backend's config.

    Args:
        chunk_size: actions predicted per call (1 = the paper's single-step head).
        n_action_steps: actions of a chunk executed before the policy is queried again.
        image_encoder: `efficientnet_lite0` (RT-1's family), `resnet18` (torchvision) or `timm:<name>`.
        image_encoder_weights: `embedded` (PyPI-shipped ImageNet EfficientNet-Lite0), a weights file, a
            folder with `model.safetensors`, a Hub repo id, or None for random initialisation.
        cameras: the views the policy reads (e.g. `["left"]`); empty reads every `observation.images.*`.
        freeze_image_encoder: keep the pre-trained trunk fixed (False fine-tunes it at
            `optimizer_lr_backbone`).
        finetune_last_stage: with a frozen trunk, still fine-tune its last stage (at `optimizer_lr_backbone`).
        cache_image_features: during training, memoise the frozen part of the trunk by image content (the
            same frames come back every epoch); at most `image_feature_cache_size` images are kept.
        random_shift: DrQ's augmentation during training: pad each image by this many pixels and crop it
            back at a random offset (0 = off).
        image_token_grid: each view's feature map is pooled to grid x grid tokens.
        use_language: read the instruction at all (False gives an R3M-style policy: images and state only).
        text_encoder: `embedded:all-MiniLM-L6-v2`, a Hub id or a local transformers folder; T5 models use
            their encoder only. The same reference names the tokenizer.
        tokenizer_max_length: token budget of the (augmented) instruction.
        dim_model: width D' of every token of the multimodal sequence M.
        attention_rates: one down-sampling rate r_i per head of the multi-scale cross-attention.
        msc_to_head_width: each rate group's MSC merges its runs to its own heads' width instead of
            dim_model: a leaner network, about half the training step, less accurate so far (`feature_reuse.py`).
        temporal_ensemble_coeff: ACT's temporal ensembling of overlapping chunks (needs n_action_steps=1;
            ACT uses 0.01); None executes chunks as they come.
        n_readout_tokens: learned queries that read M for the action head (an MLP needs a fixed-size input).
        head_hidden_dim: width of the 3-layer ReLU MLP action head.
        use_feature_reuse: inject the MLLM embedding through the Feature Reuse Mechanism. Off, the policy
            has no MLLM embedding path at all.
        mllm_embedding_dim: width D of the MLLM embedding (used only with feature reuse; None: the backend's).
        feature_reuse_dropout: beyond the paper: in training, leave out each sample's feature-reuse feature
            (zeros) with this probability, so the readout of image, text and state must also act without the
            MLLM embedding, which should then add to it rather than stand in for it (0 = the paper's).
            Evaluation always reads it. At 0.3 in moved/10 it cost OCI 5.5 points over six seeds (the
            standard budget's notes, "Feature-reuse dropout").
        augment_instruction: rewrite the task with the MLLM backend; off gives the paper's plain baseline.
        use_absolute_position / use_relative_position: keep the boxes / the direction sentences in the
            augmented text (the paper's ablations).
        mllm: which backend augments the instruction (`--policy.mllm.backend=...`).
        box_tokens: beyond the paper: also give the policy the augmented instruction's boxes as numbers, one
            Fourier-encoded token per box (the robot's and up to `max_grounded_objects` objects'), beside the
            text (`box_tokens.py`).
        box_token_frequencies: octaves of the boxes' Fourier encoding.
        loss: `mse` or `l1` over the normalised actions.
        approach_loss_weight: beyond the paper: weigh the loss of every frame in an episode's first
            `approach_seconds` by this (1 = the paper's uniform loss). There the arm aims at a handle it has not
            reached, the one phase in which the object's position says more than the state
            (examples/results/benchmark_standard_notes.md, "Why the positions barely reach the action").
            Training frames need LeRobot's `timestamp`.
        approach_seconds: where the approach ends, in seconds of episode time (0.8: Kitchen's first 10 frames
            at 12 fps).
    """

    n_obs_steps: int = 1
    chunk_size: int = 1
    n_action_steps: int = 1

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MEAN_STD,
        }
    )

    image_encoder: str = "efficientnet_lite0"
    image_encoder_weights: str | None = EMBEDDED_IMAGE_WEIGHTS
    cameras: tuple[str, ...] = ()
    freeze_image_encoder: bool = True
    finetune_last_stage: bool = False
    cache_image_features: bool = False
    image_feature_cache_size: int = 20000
    random_shift: int = 0
    image_token_grid: int = 4

    use_language: bool = True

    text_encoder: str = EMBEDDED_TEXT_ENCODER
    tokenizer_max_length: int = 96

    dim_model: int = 256
    attention_rates: tuple[int, ...] = (1, 1, 2, 2, 4, 4, 8, 8)
    msc_to_head_width: bool = False
    n_readout_tokens: int = 4
    head_hidden_dim: int = 512
    dropout: float = 0.1
    temporal_ensemble_coeff: float | None = None

    use_feature_reuse: bool | None = None
    mllm_embedding_dim: int | None = None
    feature_reuse_dropout: float = 0.0
    augment_instruction: bool | None = None
    use_absolute_position: bool = True
    use_relative_position: bool = True
    mllm: MLLMConfig = field(default_factory=MLLMConfig)
    box_tokens: bool = False
    max_grounded_objects: int = 3
    box_token_frequencies: int = 8

    loss: str = "mse"
    approach_loss_weight: float = 1.0
    approach_seconds: float = 0.8

    optimizer_lr: float = 1e-4
    optimizer_weight_decay: float = 1e-4
    optimizer_lr_backbone: float = 1e-5

    def __post_init__(self) -> None:
        super().__post_init__()
        self.attention_rates = tuple(self.attention_rates)
        self.cameras = tuple(self.cameras)
        if self.n_obs_steps != 1:
            raise ValueError(f"OCI reads the current observation only; got n_obs_steps={self.n_obs_steps}")
        if not 1 <= self.n_action_steps <= self.chunk_size:
            raise ValueError(
                f"n_action_steps ({self.n_action_steps}) must be between 1 and chunk_size ({self.chunk_size})"
            )
        if self.dim_model % len(self.attention_rates):
            raise ValueError(
                f"dim_model ({self.dim_model}) must be divisible by the number of attention heads "
                f"(len(attention_rates) = {len(self.attention_rates)})"
            )
        if self.loss not in ("mse", "l1"):
            raise ValueError(f"loss must be 'mse' or 'l1', got {self.loss!r}")
        if self.approach_loss_weight <= 0 or self.approach_seconds <= 0:
            raise ValueError(
                f"approach_loss_weight ({self.approach_loss_weight}) and approach_seconds ({self.approach_seconds}) "
                "must be positive (approach_loss_weight=1 is the paper's uniform loss)"
            )
        if self.temporal_ensemble_coeff is not None and self.n_action_steps != 1:
            raise ValueError(
                "temporal_ensemble_coeff averages a new chunk at every step, so it needs n_action_steps=1 "
                f"(got {self.n_action_steps})"
            )
        if self.cache_image_features and (not self.freeze_image_encoder or self.random_shift):
            raise ValueError(
                "cache_image_features memoises a frozen trunk's output for an unchanged image; it cannot be "
                "combined with freeze_image_encoder=false or random_shift > 0"
            )
        if self.finetune_last_stage and not self.freeze_image_encoder:
            raise ValueError("finetune_last_stage=true only applies to a frozen trunk (freeze_image_encoder=true)")
        self._resolve_method_settings()
        if not 0 <= self.feature_reuse_dropout < 1:
            raise FlagError(
                "policy.feature_reuse_dropout", f"is {self.feature_reuse_dropout}; give a probability in [0, 1)"
            )
        if self.feature_reuse_dropout and not self.use_feature_reuse:
            raise FlagError(
                "policy.feature_reuse_dropout",
                "drops the feature-reuse feature, but this policy has no feature reuse; drop the flag, or use an "
                "MLLM backend with an embedding (e.g. tiny)",
            )
        if self.box_tokens and not self.augment_instruction:
            raise FlagError(
                "policy.box_tokens",
                "reads the boxes of the augmented instruction; drop --policy.augment_instruction=false (or "
                "--policy.use_language=false)",
            )

    def _resolve_method_settings(self) -> None:
        """Fill the unset MLLM settings from the others (see the class docstring), and refuse a combination in
        which a setting would be silently unused."""
        if self.augment_instruction is None:
            self.augment_instruction = self.use_language
        elif self.augment_instruction and not self.use_language:
            raise FlagError("policy.augment_instruction", "is true, but use_language=false never reads the instruction")
        if not self.augment_instruction and self.mllm.backend not in (None, "none"):
            raise FlagError(
                "policy.mllm.backend",
                f"is '{self.mllm.backend}', but augment_instruction=false never asks it; drop the flag for the "
                "plain baseline, or drop --policy.augment_instruction=false for OCI",
            )
        self.mllm.resolve_backend(augments=self.augment_instruction)
        if self.augment_instruction and self.mllm.backend == "none":
            raise FlagError(
                "policy.mllm.backend",
                "is 'none', which passes the plain instruction through; choose a backend (e.g. tiny, sim), or "
                "set --policy.augment_instruction=false for the plain baseline",
            )
        if self.use_feature_reuse is False:
            return
        with_embedding = checked("policy.mllm.backend", has_embedding, self.mllm.backend)
        if self.use_feature_reuse is None:
            self.use_feature_reuse = with_embedding
        elif not with_embedding:
            raise FlagError(
                "policy.use_feature_reuse",
                f"is true, but backend '{self.mllm.backend}' answers without an embedding; use a backend that has "
                "one (e.g. tiny), or set --policy.use_feature_reuse=false",
            )
        if self.use_feature_reuse and self.mllm_embedding_dim is None:
            self.mllm_embedding_dim = checked("policy.mllm.model", _embedding_width, self.mllm)

    def get_optimizer_preset(self) -> FusedAdamWConfig:
        return FusedAdamWConfig(lr=self.optimizer_lr, weight_decay=self.optimizer_weight_decay)

    def get_scheduler_preset(self) -> None:
        return None

    def validate_features(self) -> None:
        """Checks the features and, when `cameras` is set, drops the other views from `input_features`."""
        if self.cameras:
            wanted = {f"{OBS_IMAGES}.{name}" for name in self.cameras}
            missing = sorted(wanted - set(self.image_features))
            if missing:
                raise ValueError(f"cameras {missing} are not among the inputs {sorted(self.image_features)}")
            self.input_features = {
                key: ft for key, ft in self.input_features.items() if ft.type is not FeatureType.VISUAL or key in wanted
            }
        if not self.image_features:
            raise ValueError("OCI needs at least one camera among the inputs (observation.images.*)")
        if self.action_feature is None:
            raise ValueError("OCI needs an 'action' output feature")
        shapes = {tuple(ft.shape) for ft in self.image_features.values()}
        if len(shapes) != 1:
            raise ValueError(f"all camera views must share one image shape; got {sorted(shapes)}")

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None
