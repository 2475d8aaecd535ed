"""A small position-aware VLM trained here from scratch, for when no pre-trained MLLM can be downloaded."""

from lerobot_oci.mllm.tiny.model import TinyVLM, TinyVLMConfig, image_batch, prompt_batch
from lerobot_oci.mllm.tiny.training import (
    TinyTrainConfig,
    evaluate_samples,
    load_tiny_vlm,
    predict,
    save_tiny_vlm,
    train_tiny_vlm,
)
from lerobot_oci.mllm.tiny.vocabulary import AnswerGrammar, TinyVocabulary

__all__ = [
    "AnswerGrammar",
    "TinyTrainConfig",
    "TinyVLM",
    "TinyVLMConfig",
    "TinyVocabulary",
    "evaluate_samples",
    "image_batch",
    "load_tiny_vlm",
    "predict",
    "prompt_batch",
    "save_tiny_vlm",
    "train_tiny_vlm",
]
