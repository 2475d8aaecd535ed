"""Batch keys the OCI processors write and the network reads: one place, so neither imports the other."""

OBS_MLLM_EMBEDDING = "observation.mllm_embedding"
"""The MLLM's final-layer embedding of the episode's first frame, (B, embedding_tokens, width)."""

OBS_GROUNDED_BOXES = "observation.grounded_boxes"
"""The augmented instruction's boxes as numbers, (B, 1 + max_grounded_objects, 5): per slot a validity flag
and [x_min, y_min, x_max, y_max]; slot 0 is the robotic arm, the others the grounded objects in order."""
