"""Florence-2: a DaViT image encoder, a projector into a BART encoder-decoder, and location tokens for boxes.

The backend runs transformers' native `Florence2ForConditionalGeneration` and `Florence2Processor`. Florence-2
does not write prose in the paper's form; it grounds phrases. It is asked one `<CAPTION_TO_PHRASE_GROUNDING>`
query whose caption is the user's instruction with the robot appended ("Pick up the cube with the robotic
arm."), and answers each phrase it grounds followed by its box as four of 1000 location bins per axis:

    </s><s>the cube<loc_396><loc_682><loc_516><loc_786>the robotic arm<loc_52><loc_0><loc_552><loc_342></s>

`ground` reads that with the processor's own post-processor; the directions are derived from the boxes.
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np
import torch

from lerobot_oci.instruction import ROBOT_NAME, AugmentedInstruction, Box, InstructionFormatError
from lerobot_oci.mllm.pretrained import PretrainedBackend
from lerobot_oci.mllm.tuning import TuningSample

TASK = "<CAPTION_TO_PHRASE_GROUNDING>"
LOCATION_BINS = 1000
"""Florence-2 quantises each image axis into this many bins, one `<loc_N>` token each."""

CANVAS = 2 * LOCATION_BINS
"""The pixel size the post-processor de-quantises to. It returns whole pixels at bin centres, `(N + 0.5) *
size / 1000`; on a 2000-px canvas those centres are exact integers, so the normalised box is exactly Florence's,
where the camera's real size (say 224 px) would round it by up to four bins."""

_ARTICLE = re.compile(r"^(?:the|a|an)\s+", flags=re.IGNORECASE)
_LOCATION = re.compile(r"<loc_(\d+)>")


def grounding_caption(instruction: str) -> str:
    """The instruction as one caption sentence that also names the robot ("... with the robotic arm.").

    One query grounds the objects and the robot together: one generation, one encoder pass whose states are the
    embedding of the very prompt that placed the boxes, and one target sequence to fine-tune, so training and
    inference ask the same thing. The robot is joined as the sentence's instrument rather than appended bare,
    because Florence-2 grounds the noun phrases of single-sentence captions and would read "the cube robotic
    arm" as one phrase.
    """
    return f"{instruction.strip().rstrip('.!? ')} with the {ROBOT_NAME}."


def grounding_prompt(instruction: str) -> str:
    """The task token and caption; the processor expands it to "Locate the phrases in the caption: ..."."""
    return f"{TASK}{grounding_caption(instruction)}"


class Florence2Backend(PretrainedBackend):
    """Florence-2 phrase grounding of the instruction and the robot, read into an `AugmentedInstruction`."""

    name = "florence2"
    default_model = "florence-community/Florence-2-base"
    """The transformers-native conversion of `microsoft/Florence-2-base` (same weights); Microsoft's own repo
    holds remote-code classes only, which the native classes cannot read without `trust_remote_code`."""

    lora_target_modules = ("q_proj", "k_proj", "v_proj", "out_proj")
    """BART's attention projections; DaViT's attention is named `qkv`/`proj`, so only the language model adapts."""

    def load(self, model_ref: str) -> tuple[Any, Any]:
        """Model and processor; the model's loss is set to the plain per-position cross-entropy of a decoder.

        transformers' Florence-2 (up to its fix in huggingface/transformers#46898) builds the decoder's inputs by
        shifting the labels right and then scores them with the causal-LM loss, which shifts them again: it
        would train each position on the token after next. Its forward calls `loss_function`, so setting that
        to the unshifted loss makes `model(**inputs).loss` the answer's loss on either side of the fix.
        """
        from transformers import Florence2ForConditionalGeneration, Florence2Processor
        from transformers.loss.loss_utils import ForMaskedLMLoss

        model = Florence2ForConditionalGeneration.from_pretrained(model_ref, dtype=self.config.torch_dtype)
        model.loss_function = ForMaskedLMLoss
        return model, Florence2Processor.from_pretrained(model_ref)

    def hidden_size(self, model_config: Any) -> int:
        return model_config.text_config.d_model

    def prompt_inputs(self, image: np.ndarray, instruction: str) -> dict[str, torch.Tensor]:
        """The processor's inputs (image tokens, BOS, prompt, EOS) on the model's device and dtype."""
        return self.on_model(self.processor(images=image, text=grounding_prompt(instruction), return_tensors="pt"))

    def answer(self, image: np.ndarray, instruction: str) -> tuple[str, torch.Tensor]:
        """The grounding answer with its special tokens (the location tokens are special tokens), and the final
        ENCODER layer's states over image and prompt tokens.

        The encoder's states are the embedding because in this encoder-decoder they are where image and
        instruction meet: every decoder step reads them through cross-attention. The decoder's states only cover
        the answer, mostly location tokens whose number varies with what was grounded.
        """
        inputs = self.prompt_inputs(image, instruction)
        output = self.model.generate(
            **inputs,
            do_sample=False,
            num_beams=1,
            max_new_tokens=self.config.max_new_tokens,
            return_dict_in_generate=True,
            output_hidden_states=True,
        )
        text = self.processor.batch_decode(output.sequences, skip_special_tokens=False)[0]
        return text, output.encoder_hidden_states[-1][0]

    def ground(self, answer: str, instruction: str) -> AugmentedInstruction:
        """Each grounded phrase the instruction contains (whole words, any case, leading article dropped) keeps
        its first box; "robotic arm" gives the robot's box; every other phrase is a distractor and dropped.

        Boxes are the post-processor's pixel boxes on `CANVAS`, divided by its size. A bin outside Florence's
        1000 (no such token exists) is malformed rather than clipped; bins inside it always lie in the image.
        """
        if not isinstance(answer, str):
            raise InstructionFormatError(f"the answer is not text: {answer!r}")
        outside = [int(n) for n in _LOCATION.findall(answer) if int(n) >= LOCATION_BINS]
        if outside:
            raise InstructionFormatError(f"location bins {outside} are outside Florence's {LOCATION_BINS}: {answer!r}")
        parsed = self.processor.post_process_generation(answer, task=TASK, image_size=(CANVAS, CANVAS))[TASK]
        boxes: dict[str, Box] = {}
        robot_box: Box | None = None
        for label, pixels in zip(parsed["labels"], parsed["bboxes"], strict=True):
            phrase = _ARTICLE.sub("", label.strip(" .,;:!?"))
            box: Box = tuple(v / CANVAS for v in pixels)  # type: ignore[assignment]
            if phrase.lower() == ROBOT_NAME:
                robot_box = box if robot_box is None else robot_box
            elif phrase and (match := re.search(rf"\b{re.escape(phrase)}\b", instruction, flags=re.IGNORECASE)):
                boxes.setdefault(match.group(), box)
        if robot_box is None:
            raise InstructionFormatError(f"the answer does not ground the {ROBOT_NAME}: {answer!r}")
        if not boxes:
            raise InstructionFormatError(f"the answer grounds none of the phrases of {instruction!r}: {answer!r}")
        return AugmentedInstruction.from_boxes(instruction, boxes, robot_box)

    def location_target(self, grounded: AugmentedInstruction) -> str:
        """What Florence-2 would answer for `grounded`: each object's name then its four location tokens, the
        robot last as its caption names it last.

        Coordinates are quantised by the post-processor's own `quantize` on `CANVAS` (floor, clamped to the 1000
        bins), the inverse of the de-quantisation `ground` reads, so a box comes back within one bin.
        """
        if grounded.robot_box is None:
            raise ValueError(f"a Florence-2 target needs the {ROBOT_NAME}'s box: {grounded.instruction!r}")
        phrases = [(obj.name, obj.box) for obj in grounded.objects] + [(ROBOT_NAME, grounded.robot_box)]
        pixels = torch.tensor([box for _, box in phrases], dtype=torch.float64) * CANVAS
        bins = self.processor.post_processor.quantize(pixels, size=(CANVAS, CANVAS)).tolist()
        return "".join(
            name + "".join(f"<loc_{b}>" for b in box_bins) for (name, _), box_bins in zip(phrases, bins, strict=True)
        )

    def alignment_modules(self) -> list[torch.nn.Module]:
        return [self.model.model.multi_modal_projector]

    def training_inputs(self, sample: TuningSample) -> dict[str, torch.Tensor]:
        """The grounding prompt of the sample's instruction exactly as `answer` builds it, with `location_target`
        as the decoder's labels between BOS and EOS, as Florence-2 emits them.

        Both sample kinds are asked the same way: Florence-2's referring detection is phrase grounding of the
        object's name, so the sample's text prompt (written for text-answering MLLMs) is not used. The labels
        hold only the answer, as this is an encoder-decoder: the prompt is the encoder's input, never a target.
        """
        inputs = self.prompt_inputs(sample.image, sample.grounded.instruction)
        tokenizer = self.processor.tokenizer
        answer = tokenizer(self.location_target(sample.grounded), add_special_tokens=False)["input_ids"]
        labels = [tokenizer.bos_token_id, *answer, tokenizer.eos_token_id]
        inputs["labels"] = torch.tensor([labels], device=self.model.device)
        return inputs
