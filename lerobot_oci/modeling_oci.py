"""`OCIPolicy`: image tokens + augmented-instruction features + proprioception, feature reuse, MLP head.

The network (paper, "Overview of the Framework" and "Feature Reuse Mechanism"):

    M   = concat(image tokens of every view, text tokens, state token
                 [, one token per grounded box: box_tokens, beyond the paper])  (B, N, D')
    R   = CrossAttention(learned readout queries -> M)                       (B, n_readout, D')
    F   = FeatureReuse(E_mllm, M), mean over its tokens     [use_feature_reuse] (B, D')
    a   = MLP3_ReLU(concat(R, F, state token))                               (B, chunk * action_dim)

M is held as segments (`memory.py`), so that frames sharing an instruction merge its tokens once.

The network sees tensors only: the MLLM embedding arrives in the batch as `observation.mllm_embedding`
(put there by the preprocessor), so the policy knows no MLLM backend and no environment.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import asdict
from importlib.resources import files
from pathlib import Path

import torch
import torch.nn.functional as F
from huggingface_hub import ModelCard, ModelCardData
from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.train import TrainPipelineConfig
from lerobot.datasets import LeRobotDatasetMetadata
from lerobot.policies.act.modeling_act import ACTTemporalEnsembler
from lerobot.policies.pretrained import (  # private in LeRobot: pinned by tests/test_policy.py's card test
    PreTrainedPolicy,
    _build_card_context,
)
from lerobot.utils.constants import ACTION, OBS_LANGUAGE_ATTENTION_MASK, OBS_LANGUAGE_TOKENS, OBS_STATE
from torch import Tensor, nn

from lerobot_oci.augmentation import random_shift
from lerobot_oci.box_tokens import BoxTokens
from lerobot_oci.configuration_oci import OCIConfig
from lerobot_oci.constants import OBS_GROUNDED_BOXES, OBS_MLLM_EMBEDDING
from lerobot_oci.encoders import ImageEncoder, TextEncoder
from lerobot_oci.episodes import start_rollout
from lerobot_oci.feature_reuse import CrossAttentionBlock, FeatureReuse
from lerobot_oci.memory import Memory, Segment, distinct_rows
from lerobot_oci.mllm_override import offer_mllm_override

ACTION_IS_PAD = "action_is_pad"
_HUB_ARGUMENTS = ("force_download", "resume_download", "proxies", "token", "cache_dir", "local_files_only", "revision")


def _mlp_head(in_dim: int, hidden: int, out_dim: int) -> nn.Sequential:
    """The paper's policy head: three linear layers with ReLU between them."""
    return nn.Sequential(
        nn.Linear(in_dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, out_dim)
    )


class OCIPolicy(PreTrainedPolicy):
    """Object-Centric Instruction augmentation policy (Wen et al.)."""

    config_class = OCIConfig
    name = "oci"

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path: str | Path, *, config: OCIConfig | None = None, **kwargs):
        """LeRobot's loading; in addition, `--policy.mllm.*` flags that differ from the checkpoint's MLLM config
        are handed to the preprocessor built next (`mllm_override.py`), which would otherwise keep the
        checkpoint's own."""
        if config is not None:
            hub = {k: v for k, v in kwargs.items() if k in _HUB_ARGUMENTS}
            saved = PreTrainedConfig.from_pretrained(pretrained_name_or_path, **hub)
            if isinstance(saved, OCIConfig) and asdict(saved.mllm) != asdict(config.mllm):
                offer_mllm_override(asdict(config.mllm))
        return super().from_pretrained(pretrained_name_or_path, config=config, **kwargs)

    def __init__(self, config: OCIConfig, **kwargs) -> None:
        if not isinstance(config, OCIConfig):
            raise ValueError(
                f"this checkpoint holds a '{getattr(config, 'type', type(config).__name__)}' policy, not an "
                "'oci' one; load it with its own policy class (lerobot.policies.get_policy_class)"
            )
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.camera_keys = sorted(config.image_features)
        dim = config.dim_model

        self.image_encoder = ImageEncoder(
            config.image_encoder,
            config.image_encoder_weights,
            dim,
            config.image_token_grid,
            config.freeze_image_encoder,
            config.finetune_last_stage,
            config.image_feature_cache_size if config.cache_image_features else 0,
        )
        self.text_encoder = TextEncoder(config.text_encoder, dim) if config.use_language else None
        n_image_tokens = config.image_token_grid**2
        self.image_pos_embed = nn.Parameter(torch.zeros(1, n_image_tokens, dim))
        self.view_embed = nn.Parameter(torch.zeros(len(self.camera_keys), 1, dim))
        self.text_type_embed = nn.Parameter(torch.zeros(1, 1, dim)) if config.use_language else None
        state = config.robot_state_feature
        self.state_dim = state.shape[0] if state is not None else 0
        self.state_proj = nn.Linear(self.state_dim, dim) if self.state_dim else None
        for p in (self.image_pos_embed, self.view_embed, self.text_type_embed):
            if p is not None:
                nn.init.trunc_normal_(p, std=0.02)

        self.readout_queries = nn.Parameter(torch.randn(1, config.n_readout_tokens, dim) * 0.02)
        self.readout = CrossAttentionBlock(dim, config.attention_rates, config.dropout, config.msc_to_head_width)
        self.feature_reuse = (
            FeatureReuse(
                config.mllm_embedding_dim, dim, config.attention_rates, config.dropout, config.msc_to_head_width
            )
            if config.use_feature_reuse
            else None
        )
        self.box_tokens = (
            BoxTokens(1 + config.max_grounded_objects, dim, config.box_token_frequencies) if config.box_tokens else None
        )
        n_tokens_in = config.n_readout_tokens + int(config.use_feature_reuse) + int(self.state_dim > 0)
        self.action_dim = config.action_feature.shape[0]
        self.head = _mlp_head(n_tokens_in * dim, config.head_hidden_dim, config.chunk_size * self.action_dim)
        self.reset()

    # ----------------------------------------------------------------------------------- LeRobot API

    def get_optim_params(self) -> list[dict]:
        backbone = [p for p in self.image_encoder.backbone.parameters() if p.requires_grad]
        backbone_ids = {id(p) for p in backbone}
        rest = [p for p in self.parameters() if p.requires_grad and id(p) not in backbone_ids]
        groups = [{"params": rest}]
        if backbone:
            groups.append({"params": backbone, "lr": self.config.optimizer_lr_backbone})
        return groups

    def reset(self) -> None:
        """Start a new episode: empty the action queue and the per-episode text-feature cache, and tell the
        preprocessor (through the rollout clock) to ask the MLLM again at the next frame."""
        start_rollout()
        self._action_queue: deque[Tensor] = deque(maxlen=self.config.n_action_steps)
        self._ensembler = (
            ACTTemporalEnsembler(self.config.temporal_ensemble_coeff, self.config.chunk_size)
            if self.config.temporal_ensemble_coeff is not None
            else None
        )
        if self.text_encoder is not None:
            self.text_encoder.clear_cache()

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """(B, chunk_size, action_dim) normalised actions."""
        self.eval()
        return self._predict(batch)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """The next action: a new chunk once the previous one's first n_action_steps ran or, with temporal
        ensembling, the weighted mean of every chunk predicted for this step (a new chunk each step)."""
        self.eval()
        if self._ensembler is not None:
            return self._ensembler.update(self._predict(batch))
        if not self._action_queue:
            chunk = self._predict(batch)[:, : self.config.n_action_steps]
            self._action_queue.extend(chunk.transpose(0, 1))
        return self._action_queue.popleft()

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        """Regression loss on normalised actions (padded steps of a chunk excluded)."""
        if ACTION not in batch:
            raise ValueError("the training batch has no 'action'")
        prediction = self._predict(batch)
        target = batch[ACTION]
        if target.ndim == 2:
            target = target.unsqueeze(1)
        if target.shape != prediction.shape:
            raise ValueError(
                f"action target shape {tuple(target.shape)} does not match the prediction "
                f"{tuple(prediction.shape)} (chunk_size={self.config.chunk_size}, action_dim={self.action_dim})"
            )
        loss_fn = F.mse_loss if self.config.loss == "mse" else F.l1_loss
        error = loss_fn(prediction, target, reduction="none")
        weight = torch.ones(error.shape[:2], device=error.device)
        if ACTION_IS_PAD in batch:
            weight = weight * ~batch[ACTION_IS_PAD].reshape(weight.shape)
        if self.config.approach_loss_weight != 1.0:
            weight = weight * self._approach_weights(batch, weight.shape[0]).to(weight.device)[:, None]
        # A weighted mean: the loss keeps its scale whatever the weights, so the learning rate means the same.
        loss = (error.mean(-1) * weight).sum() / weight.sum().clamp(min=1)
        return loss, {"loss": loss.item()}

    def _approach_weights(self, batch: dict[str, Tensor], batch_size: int) -> Tensor:
        """(B,) `approach_loss_weight` for the frames of an episode's approach, 1 for the rest."""
        if "timestamp" not in batch:
            raise ValueError(
                "policy.approach_loss_weight needs each training frame's 'timestamp' (LeRobot datasets carry it); "
                "this batch has none: set --policy.approach_loss_weight=1 for data without it"
            )
        in_approach = torch.as_tensor(batch["timestamp"]).reshape(batch_size) < self.config.approach_seconds
        return torch.where(in_approach, self.config.approach_loss_weight, 1.0)

    def generate_model_card(
        self,
        dataset_repo_id: str,
        model_type: str,
        license: str | None,
        tags: list[str] | None,
        cfg: TrainPipelineConfig | None = None,
        dataset_meta: LeRobotDatasetMetadata | None = None,
    ) -> ModelCard:
        """The card `push_to_hub` uploads: LeRobot's metadata with OCI's own template (the Hub validates it)."""
        card_data = ModelCardData(
            license=license or "apache-2.0",
            library_name="lerobot",
            pipeline_tag="robotics",
            tags=sorted(set(tags or []) | {"robotics", "lerobot", model_type, "oci"}),
            model_name=model_type,
            datasets=dataset_repo_id,
        )
        context = _build_card_context(cfg, dataset_meta, self.config.input_features, self.config.output_features)
        template = files("lerobot_oci.templates").joinpath("model_card.md").read_text(encoding="utf-8")
        return ModelCard.from_template(
            card_data, template_str=template, oci=self.config, policy_repo_id=self.config.repo_id, **context
        )

    # ------------------------------------------------------------------------------------- network

    def _check_batch(self, batch: dict[str, Tensor]) -> None:
        language = [OBS_LANGUAGE_TOKENS] if self.text_encoder is not None else []
        missing = [key for key in (*self.camera_keys, *language) if key not in batch]
        if missing:
            hint = (
                " (the task string is tokenised by the OCI preprocessor: run batches through it)"
                if OBS_LANGUAGE_TOKENS in missing
                else ""
            )
            raise ValueError(
                f"the batch is missing {missing}; this policy was configured with cameras {self.camera_keys}{hint}"
            )
        if self.state_dim:
            if OBS_STATE not in batch:
                raise ValueError(f"the batch has no '{OBS_STATE}' (expected {self.state_dim} values)")
            if batch[OBS_STATE].shape[-1] != self.state_dim:
                raise ValueError(
                    f"'{OBS_STATE}' has {batch[OBS_STATE].shape[-1]} values per step, the policy was built "
                    f"for {self.state_dim}"
                )
        if self.box_tokens is not None and OBS_GROUNDED_BOXES not in batch:
            raise ValueError(
                f"box_tokens=true needs '{OBS_GROUNDED_BOXES}' in the batch (the preprocessor's MLLM step adds it)"
            )
        if self.feature_reuse is not None:
            if OBS_MLLM_EMBEDDING not in batch:
                raise ValueError(
                    f"use_feature_reuse=true needs '{OBS_MLLM_EMBEDDING}' in the batch (the preprocessor's MLLM "
                    "step adds it); use a backend with embeddings or set use_feature_reuse=false"
                )
            width = batch[OBS_MLLM_EMBEDDING].shape[-1]
            if width != self.config.mllm_embedding_dim:
                raise ValueError(
                    f"the MLLM embedding has width {width}, the policy was built for "
                    f"mllm_embedding_dim={self.config.mllm_embedding_dim}"
                )

    def _tokens(self, batch: dict[str, Tensor]) -> tuple[Memory, Tensor | None]:
        """The multimodal sequence M as segments (the instruction's once per distinct text), and the state token."""
        images = torch.stack([batch[key] for key in self.camera_keys], dim=1)  # (B, V, 3, H, W)
        b, v = images.shape[:2]
        images = images.flatten(0, 1)
        if self.training and self.config.random_shift:
            images = random_shift(images, self.config.random_shift)
        image_tokens = self.image_encoder(images).unflatten(0, (b, v))
        image_tokens = (image_tokens + self.image_pos_embed.unsqueeze(0) + self.view_embed.unsqueeze(0)).flatten(1, 2)
        # Image and state tokens are always present; only the text has padding.
        always = torch.ones(b, image_tokens.shape[1], dtype=torch.bool, device=image_tokens.device)
        memory = [Segment(image_tokens, always)]
        if self.text_encoder is not None:
            token_ids, text_mask = self._trim_text_padding(
                batch[OBS_LANGUAGE_TOKENS], batch[OBS_LANGUAGE_ATTENTION_MASK].bool()
            )
            # Frames of one episode share its instruction: project and merge each distinct text once.
            first, rows = distinct_rows(token_ids, text_mask)
            distinct_mask = text_mask[first]
            text = self.text_encoder(token_ids[first], distinct_mask) + self.text_type_embed
            memory.append(Segment(text, distinct_mask, rows))
        tail, tail_valid, state_token = [], [], None
        if self.state_proj is not None:
            state_token = self.state_proj(batch[OBS_STATE]).unsqueeze(1)
            tail.append(state_token)
            tail_valid.append(always[:, :1])  # the state token: one more position that is never padding
        if self.box_tokens is not None:
            boxes, boxes_valid = self.box_tokens(batch[OBS_GROUNDED_BOXES].to(image_tokens.dtype))
            tail.append(boxes)
            tail_valid.append(boxes_valid)
        if tail:
            memory.append(Segment(torch.cat(tail, dim=1), torch.cat(tail_valid, dim=1)))
        return tuple(memory), state_token

    def _trim_text_padding(self, token_ids: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        """Drop the tail of instruction tokens that is padding in every row, as far as that changes nothing.

        The tokenizer pads to `tokenizer_max_length` (96) while Kitchen's augmented instructions hold ~60-72
        tokens, so most of M would be padding that every attention head still merges and projects. Cutting
        whole runs of lcm(attention_rates) tokens keeps every later token (the state token) on the same run
        boundaries, and keeping at least one all-padding run of the widest rate after the longest row keeps
        each head's depth-wise convolution seeing zeros there, as at full length: the output is the same.
        """
        rates = self.config.attention_rates
        run = math.lcm(*rates)
        filled = mask.any(0).nonzero()
        longest = int(filled.max()) + 1 if len(filled) else 0
        spare = token_ids.shape[1] - longest - max(rates)
        if spare <= 0:
            return token_ids, mask
        keep = token_ids.shape[1] - spare // run * run
        return token_ids[:, :keep], mask[:, :keep]

    def _predict(self, batch: dict[str, Tensor]) -> Tensor:
        self._check_batch(batch)
        memory, state_token = self._tokens(batch)
        b = memory[0].tokens.shape[0]
        features = [self.readout(self.readout_queries.expand(b, -1, -1), memory)]
        if self.feature_reuse is not None:
            embedding = batch[OBS_MLLM_EMBEDDING].to(memory[0].tokens.dtype)
            embedding = embedding.unsqueeze(1) if embedding.ndim == 2 else embedding
            reused = self.feature_reuse(embedding, memory).mean(1, keepdim=True)
            if self.training and self.config.feature_reuse_dropout:
                # Whole rows left out, not rescaled: at evaluation the head sees the feature as trained with it.
                kept = torch.rand(b, 1, 1, device=reused.device) >= self.config.feature_reuse_dropout
                reused = reused * kept
            features.append(reused)
        if state_token is not None:
            features.append(state_token)
        actions = self.head(torch.cat(features, dim=1).flatten(1))
        # float32 even under autocast (use_amp): lerobot-eval hands the action to numpy, which has no bfloat16.
        return actions.view(b, self.config.chunk_size, self.action_dim).float()
