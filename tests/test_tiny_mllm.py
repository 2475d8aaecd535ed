"""The embedded tiny VLM: vocabulary grammar, training, resume, save/load and its errors, on a 2-scene set."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from lerobot_oci.instruction import AugmentedInstruction, GroundedObject, InstructionFormatError, relative_direction
from lerobot_oci.mllm.tiny import AnswerGrammar, TinyVLMConfig, TinyVocabulary, load_tiny_vlm, predict
from lerobot_oci.mllm.tiny.command import train_mllm
from lerobot_oci.mllm.tiny.shift import allowed_shift, shifted_answer
from lerobot_oci.mllm.tiny.training import TinyTrainConfig, evaluate_samples, train_tiny_vlm
from lerobot_oci.mllm.tuning_data import load_tuning_samples, make_tuning_data

SMALL_MODEL = TinyVLMConfig(
    bins=32, image_size=64, cnn_channels=[8, 16, 16, 32], d_model=32, heads=2, encoder_layers=1, decoder_layers=1,
    ff_dim=64, max_prompt_len=40, max_target_len=20,
)  # fmt: skip
SMALL_TRAINING = TinyTrainConfig(
    steps=40, images_per_batch=4, prompts_per_image=4, lr=3e-3, warmup_steps=5, referring_warmup=0.25,
    checkpoint_every=20, log_every=5, threads=1,
)  # fmt: skip


@pytest.fixture(scope="module")
def tuning_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("tiny_tuning") / "set"
    make_tuning_data(out, scenes=2, paraphrases=1, image_size=64)
    return out


@pytest.fixture(scope="module")
def samples(tuning_dir):
    return load_tuning_samples(tuning_dir)


@pytest.fixture(scope="module")
def trained(tuning_dir, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("tiny_model")
    return out, train_tiny_vlm(tuning_dir, out, SMALL_MODEL, SMALL_TRAINING)


def _target(vocab: TinyVocabulary, sample) -> list[int]:
    """The token ids the model is trained to answer `sample` with."""
    return [token for token, _ in vocab.answer_tokens(sample.kind, sample.grounded)]


def test_vocabulary_round_trips_every_answer(samples, tmp_path):
    vocab = TinyVocabulary.build(samples, bins=64)
    vocab.save(tmp_path / "vocabulary.json")
    loaded = TinyVocabulary.load(tmp_path / "vocabulary.json")
    assert loaded.tokens == vocab.tokens and loaded.name_ids == vocab.name_ids
    half_bin = 0.5 / vocab.bins + 1e-9
    for sample in samples:
        objects, robot = loaded.decode_answer(_target(loaded, sample), sample.kind)
        truth = sample.grounded.objects
        assert len(objects) == len(truth)
        for (name, box, direction), obj in zip(objects, truth, strict=True):
            assert max(abs(a - b) for a, b in zip(box, obj.box, strict=True)) <= half_bin
            if sample.kind == "rewrite":
                assert (name, direction) == (obj.name, obj.direction)
            else:
                assert (name, direction) == ("", "")
        if sample.kind == "rewrite":
            assert max(abs(a - b) for a, b in zip(robot, sample.grounded.robot_box, strict=True)) <= half_bin
        else:
            assert robot is None
    assert vocab.encode_prompt("Crank the knob!")[0] == vocab.unk  # a held-out verb
    assert vocab.quantise(1.0) == vocab.bins - 1 and vocab.quantise(0.0) == 0


def test_malformed_answers_raise(samples):
    vocab = TinyVocabulary.build(samples, bins=32)
    rewrite = _target(vocab, next(s for s in samples if s.kind == "rewrite"))
    referring = _target(vocab, next(s for s in samples if s.kind == "referring"))
    box_at = rewrite.index(vocab.box)
    word = vocab.index["knob"]
    loc = vocab.first_loc
    broken = {
        "no eos": rewrite[:-1],
        "loc where a name belongs": [loc, *rewrite],
        "word inside a box": [*rewrite[: box_at + 2], word, *rewrite[box_at + 3 :]],
        "no direction": [*rewrite[: box_at + 5], *rewrite[box_at + 6 :]],
        "no robot box": [*rewrite[: box_at + 6], vocab.eos],
        "inverted box": [*rewrite[: box_at + 1], loc + 20, loc, loc + 10, loc + 5, *rewrite[box_at + 5 :]],
        "tokens after the robot box": [*rewrite[:-1], word, vocab.eos],
        "unknown name": [vocab.unk, *rewrite[rewrite.index(vocab.box) :]],
    }
    for ids in broken.values():
        with pytest.raises(InstructionFormatError):
            vocab.decode_answer(ids, "rewrite")
    for ids in ([*referring[:3], vocab.eos], [vocab.eos], [*referring[:-1], loc, vocab.eos], rewrite):
        with pytest.raises(InstructionFormatError):
            vocab.decode_answer(ids, "referring")


def test_grammar_only_allows_legal_next_tokens(samples):
    vocab = TinyVocabulary.build(samples, bins=32)
    grammar = AnswerGrammar(len(vocab), vocab.bins, vocab.name_ids)
    for kind in ("rewrite", "referring"):  # the true answer is legal at every step
        answer = _target(vocab, next(s for s in samples if s.kind == kind))
        for at, token in enumerate(answer):
            rule, lowest = grammar.next_rule(answer[:at], kind)
            assert grammar.masks[rule][token] and (not vocab.is_loc(token) or token - vocab.first_loc >= lowest)
    rewrite = _target(vocab, next(s for s in samples if s.kind == "rewrite"))
    box_at = rewrite.index(vocab.box)
    assert grammar.next_rule(rewrite[: box_at + 1], "rewrite") == ("loc", 0)
    assert grammar.next_rule(rewrite[: box_at + 3], "rewrite") == ("loc", rewrite[box_at + 1] - vocab.first_loc)
    assert grammar.next_rule(rewrite[: box_at + 5], "rewrite")[0] == "direction"
    assert grammar.next_rule(rewrite, "rewrite") == ("pad", 0)
    opening = grammar.masks[grammar.next_rule([], "rewrite")[0]]  # a rewrite cannot open with a bare box
    assert not any(opening[vocab.first_loc : vocab.first_loc + vocab.bins]) and opening[vocab.robot]
    assert grammar.next_rule([], "referring") == ("loc", 0)
    with pytest.raises(ValueError, match="unknown answer kind"):
        grammar.next_rule([], "caption")


def test_augmentation_moves_boxes_with_the_image_and_recomputes_directions():
    knob = GroundedObject("knob", (0.50, 0.30, 0.54, 0.34), "bottom")  # stale: recomputed from the moved boxes
    answer = AugmentedInstruction("turn the knob", [knob], (0.45, 0.36, 0.90, 0.90))
    moved = shifted_answer(answer, 0.05, -0.04)
    assert moved.objects[0].box == pytest.approx((0.55, 0.26, 0.59, 0.30))
    assert moved.robot_box == pytest.approx((0.50, 0.32, 0.95, 0.86))
    assert moved.objects[0].direction == relative_direction(moved.objects[0].box, moved.robot_box) == "top"
    edge = AugmentedInstruction("turn the knob", [GroundedObject("knob", (0.97, 0.3, 1.0, 0.34), "top")], (0, 0, 1, 1))
    assert shifted_answer(edge, 0.03, 0.0) is None  # half of the knob would leave the picture
    assert allowed_shift(5, low_cut=True, high_cut=False) == -5  # cut on the left: move left
    assert allowed_shift(-5, low_cut=True, high_cut=False) == -5
    assert allowed_shift(5, low_cut=True, high_cut=True) == 0


def test_training_lowers_the_loss_and_the_saved_model_answers_the_same(trained, samples):
    out, report = trained
    history = json.loads((out / "training.json").read_text())["history"]
    assert report["steps"] == SMALL_TRAINING.steps
    assert history[-1]["loss"] < 0.8 * history[0]["loss"]
    model, vocab = load_tiny_vlm(out)
    chosen = [*samples[:6], *[s for s in samples if s.kind == "rewrite"][:6]]
    images, prompts, kinds = [s.image for s in chosen], [s.prompt for s in chosen], [s.kind for s in chosen]
    assert set(kinds) == {"referring", "rewrite"}
    first, states = predict(model, vocab, images, prompts, kinds)
    again, _ = predict(model, vocab, images, prompts, kinds)
    assert torch.equal(first, again)
    assert states.shape[0] == 12 and states.shape[2] == SMALL_MODEL.d_model
    reloaded, _ = load_tiny_vlm(out)
    assert torch.equal(predict(reloaded, vocab, images, prompts, kinds)[0], first)
    for answer, kind in zip(first.tolist(), kinds, strict=True):  # the grammar keeps each answer its kind's form
        assert vocab.is_loc(answer[0]) == (kind == "referring")
        assert vocab.eos in answer, f"a {kind} answer is cut before its <eos>: {vocab.describe(answer)}"
        objects, robot = vocab.decode_answer(answer, kind)  # raises if the answer is not in its kind's form
        if kind == "referring":
            assert len(objects) == 1 and robot is None, "a referring answer is one box and nothing else"
        else:
            assert objects and robot is not None, "a rewrite names at least one object, then the robot's box"
    # Over every sample, the saved model scores exactly as the trained one, and every answer parses.
    scores = evaluate_samples(model, vocab, samples)
    assert evaluate_samples(reloaded, vocab, samples) == scores
    assert scores["rewrite_parse_rate"] == scores["referring_parse_rate"] == 1.0
    assert scores["rewrite_samples"] + scores["referring_samples"] == len(samples)


def test_the_saved_model_is_the_average_of_the_weights_not_the_last_step(trained):
    out, _ = trained
    last = torch.load(sorted((out / "checkpoints").glob("step_*.pt"))[-1], weights_only=False)
    saved, live, average = load_file(out / "model.safetensors"), last["model"], last["average"]
    assert last["step"] == SMALL_TRAINING.steps and average["updates"] == SMALL_TRAINING.steps
    differ = [k for k, v in saved.items() if v.is_floating_point() and not torch.equal(v, live[k])]
    assert len(differ) > len(saved) // 2, "the last step's weights were saved"
    for name, tensor in saved.items():
        torch.testing.assert_close(tensor, average["state"][name], msg=name)


def test_resume_finishes_like_an_uninterrupted_run(trained, tuning_dir, tmp_path):
    uninterrupted, _ = trained
    stopped = train_tiny_vlm(tuning_dir, tmp_path, SMALL_MODEL, SMALL_TRAINING, stop_at_step=1)
    assert stopped == {"steps": SMALL_TRAINING.checkpoint_every, "stopped": True, "resumed_from": []}
    assert not (tmp_path / "model.safetensors").exists()
    report = train_tiny_vlm(tuning_dir, tmp_path, SMALL_MODEL, SMALL_TRAINING)
    assert report["steps"] == SMALL_TRAINING.steps
    assert report["resumed_from"] == [SMALL_TRAINING.checkpoint_every]
    steps = [h["step"] for h in json.loads((tmp_path / "training.json").read_text())["history"]]
    assert steps == list(range(SMALL_TRAINING.log_every, SMALL_TRAINING.steps + 1, SMALL_TRAINING.log_every))
    resumed, reference = load_file(tmp_path / "model.safetensors"), load_file(uninterrupted / "model.safetensors")
    for name, tensor in reference.items():
        torch.testing.assert_close(resumed[name], tensor, msg=name)
    with pytest.raises(ValueError, match="other settings"):
        train_tiny_vlm(tuning_dir, tmp_path, SMALL_MODEL, replace(SMALL_TRAINING, lr=1e-3))


def _copy(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for name in ("config.json", "model.safetensors", "vocabulary.json"):
        (dst / name).write_bytes((src / name).read_bytes())
    return dst


def test_broken_checkpoints_give_clear_errors(trained, tmp_path):
    out, _ = trained
    missing = _copy(out, tmp_path / "missing")
    (missing / "vocabulary.json").unlink()
    with pytest.raises(FileNotFoundError, match=r"vocabulary\.json"):
        load_tiny_vlm(missing)
    corrupt = _copy(out, tmp_path / "corrupt")
    (corrupt / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(ValueError, match="corrupt"):
        load_tiny_vlm(corrupt)
    shapes = _copy(out, tmp_path / "shapes")
    config = json.loads((shapes / "config.json").read_text())
    (shapes / "config.json").write_text(json.dumps({**config, "d_model": 48, "ff_dim": 96}))
    with pytest.raises(ValueError, match="does not fit"):
        load_tiny_vlm(shapes)
    words = _copy(out, tmp_path / "words")
    vocab = json.loads((words / "vocabulary.json").read_text())
    (words / "vocabulary.json").write_text(json.dumps({**vocab, "words": vocab["words"][:-1]}))
    with pytest.raises(ValueError, match="tokens"):
        load_tiny_vlm(words)
    bad_json = _copy(out, tmp_path / "bad_json")
    (bad_json / "config.json").write_text("{")
    with pytest.raises(ValueError, match="config"):
        load_tiny_vlm(bad_json)


def test_train_mllm_refuses_a_data_folder_made_with_other_settings(tmp_path):
    train = tmp_path / "data" / "train"
    train.mkdir(parents=True)
    made = {"scenes": 1200, "paraphrases": 4, "seed": 1, "held_out_wordings": False, "randomisation": None}
    (train / "info.json").write_text(json.dumps(made))  # fixed scenes, where train-mllm wants randomised ones
    with pytest.raises(ValueError, match="other settings"):
        train_mllm(tmp_path, scenes=1200, heldout_scenes=500, paraphrases=4, steps=None, seed=1)
