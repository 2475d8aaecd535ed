"""A small position-aware VLM trained here from scratch, for when no pre-trained MLLM can be downloaded.

What a rollout needs is exported here; the trainer is `lerobot_oci.mllm.tiny.training`, imported only by
`lerobot-oci train-mllm`, so that loading the backend never loads the tuning data or the training loop.
"""

from lerobot_oci.mllm.tiny.inference import load_tiny_vlm, predict, save_tiny_vlm
from lerobot_oci.mllm.tiny.model import TinyVLM, TinyVLMConfig, image_batch, prompt_batch
from lerobot_oci.mllm.tiny.vocabulary import AnswerGrammar, TinyVocabulary

__all__ = [
    "AnswerGrammar",
    "TinyVLM",
    "TinyVLMConfig",
    "TinyVocabulary",
    "image_batch",
    "load_tiny_vlm",
    "predict",
    "prompt_batch",
    "save_tiny_vlm",
]
