"""The MLLM's tuning sets (referring detection and rewrites with paraphrases) and `lerobot-oci show`."""

from __future__ import annotations

import json
import random
import shutil

import numpy as np
import pytest
from PIL import Image

from lerobot_oci.cli import main as cli_main
from lerobot_oci.envs.kitchen.tasks import TASKS
from lerobot_oci.instruction import ROBOT_NAME, AugmentedInstruction, parse_box
from lerobot_oci.mllm.prompts import rewrite_prompt
from lerobot_oci.mllm.tuning_data import REWRITE_FILE, ParaphraseGrammar, load_tuning_samples, make_tuning_data


@pytest.fixture(scope="module")
def tuning(tmp_path_factory):
    out = tmp_path_factory.mktemp("tuning") / "kitchen_tuning"
    report = make_tuning_data(out, scenes=5, paraphrases=3, image_size=48)
    return out, report


def test_tuning_sets_hold_every_object_box_and_each_rewrite_with_its_paraphrases(tuning):
    out, report = tuning
    assert report.referring == 5 * 2 * len(TASKS), "every object of every scene, in both views"
    assert report.rewrites == 5 * 2 * (1 + 3)
    samples = load_tuning_samples(out)
    referring = [s for s in samples if s.kind == "referring"]
    rewrites = [s for s in samples if s.kind == "rewrite"]
    for sample in referring:
        assert parse_box(sample.target) == pytest.approx(sample.grounded.objects[0].box, abs=5e-4)
        assert sample.image.shape == (48, 48, 3)
    for sample in rewrites:
        parsed = AugmentedInstruction.from_text(sample.target)
        assert sample.prompt == rewrite_prompt(sample.grounded.instruction)
        assert parsed.instruction == sample.grounded.instruction, "the wording is kept"
        assert [o.name for o in parsed.objects] == [o.name for o in sample.grounded.objects]
        assert len(parsed.objects) == 1, "only the task's object: the other four are distractors"
    records = [json.loads(line) for line in (out / REWRITE_FILE).read_text().splitlines()]
    bases = {r["paraphrase_of"] for r in records}
    assert bases == {t.instruction for t in TASKS.values()}
    assert len({r["grounded"]["instruction"] for r in records}) > len(bases) * 2


def test_referring_boxes_frame_the_object_in_the_stored_image(tuning):
    out, _ = tuning
    record = json.loads((out / "referring.jsonl").read_text().splitlines()[0])
    image = np.asarray(Image.open(out / record["image"]))
    x0, y0, x1, y1 = (np.array(record["grounded"]["objects"][0]["box"]) * image.shape[0]).round().astype(int)
    assert 0 <= x0 < x1 <= image.shape[1] and 0 <= y0 < y1 <= image.shape[0]
    assert image[y0:y1, x0:x1].std() > 0, "the box covers rendered structure, not empty space"


def test_held_out_paraphrases_never_appear_in_training_wordings():
    grammar = ParaphraseGrammar.load()
    for task in TASKS:
        seen = set(grammar.paraphrases(task, 10_000, random.Random(0)))
        held_out = set(grammar.paraphrases(task, 10_000, random.Random(0), held_out=True))
        assert len(seen) >= 10 and held_out and not seen & held_out
        assert all(TASKS[task].object_name in wording for wording in seen | held_out)


def test_tuning_data_refuses_to_overwrite(tuning):
    out, _ = tuning
    with pytest.raises(FileExistsError):
        make_tuning_data(out, scenes=1)


def test_show_draws_the_first_frame_with_its_boxes(kitchen_demos, tmp_path, capsys):
    demos = tmp_path / "demos"
    shutil.copytree(kitchen_demos, demos)
    png = tmp_path / "first.png"
    argv = ["show", f"--dataset.root={demos}", "--episode=1", "--mllm.backend=sim", f"--out={png}"]
    assert cli_main(argv) == 0
    text = capsys.readouterr().out.splitlines()[0]
    parsed = AugmentedInstruction.from_text(text)
    assert parsed.instruction == TASKS["bottom_burner"].instruction and parsed.objects[0].name == "knob"
    assert ROBOT_NAME in text
    image = np.asarray(Image.open(png))
    assert image.shape[0] > 300 and image[..., :3].std() > 10
    assert cli_main([*argv[:2], "--episode=9", "--mllm.backend=sim", f"--out={png}"]) == 1


def test_randomised_scenes_move_cameras_and_objects_and_keep_boxes_exact():
    from lerobot_oci.envs.kitchen.env import FrankaKitchenEnv
    from lerobot_oci.envs.kitchen.randomise import SceneRandomisation, SceneRandomiser
    from lerobot_oci.instruction import box_iou

    env = FrankaKitchenEnv(task="all", image_size=96)
    try:
        randomiser = SceneRandomiser(env, SceneRandomisation())
        env.reset(seed=0, options={"task": "microwave"})
        fixed = env.render_views()["left"]
        drawn = [randomiser.apply(np.random.default_rng(seed)) for seed in (3, 3)]
        assert drawn[0] == drawn[1], "the same generator state draws the same scene"
        assert drawn[0]["cameras"]["left"]["azimuth"] != 60.0
        assert not np.array_equal(env.render_views()["left"], fixed)
        for view in ("left", "right"):
            boxes, masks = env.object_boxes(view), env.segmentation_boxes(view)
            assert box_iou(boxes["microwave"], masks["microwave"]) > 0.5, "boxes follow the jittered camera"
    finally:
        env.close()
