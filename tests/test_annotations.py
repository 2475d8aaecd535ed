"""`lerobot-oci annotate`: one stored answer per episode, nothing redone on a second run, an interrupted run
resumed without duplicates or gaps, shards merged under `accelerate launch`, and stale annotations refused."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from safetensors.torch import load_file, save_file

from lerobot_oci.annotations import (
    ANNOTATIONS_DIR,
    PARTS_DIR,
    AnnotationMismatchError,
    AnnotationStore,
    annotate_dataset,
    annotations_dir,
)
from lerobot_oci.cli import main as cli_main
from lerobot_oci.data.record_kitchen import RECORDING_FILE
from lerobot_oci.envs.kitchen.tasks import TASKS
from lerobot_oci.instruction import ROBOT_NAME
from lerobot_oci.mllm import BACKENDS, MLLMConfig, weights_identity
from lerobot_oci.mllm.sim import SimulatorBackend
from lerobot_oci.mllm.tiny.backend import EMBEDDED_CHECKPOINT, resolve_checkpoint

BIN = Path(sys.executable).parent
SIM = MLLMConfig(backend="sim", camera="right")


@pytest.fixture
def demos(kitchen_demos, tmp_path) -> Path:
    copy = tmp_path / "demos"
    shutil.copytree(kitchen_demos, copy)
    return copy


class _Interrupted(SimulatorBackend):
    """The real `sim` backend, but the process is interrupted at the third episode; counts its calls."""

    def __init__(self, config, stop_at: int | None = None):
        super().__init__(config)
        self.calls, self.stop_at = 0, stop_at

    def augment(self, images, instruction, environment_state=None):
        self.calls += 1
        if self.calls == self.stop_at:
            raise KeyboardInterrupt
        return super().augment(images, instruction, environment_state)


def _recorded_boxes(root: Path) -> dict[int, dict]:
    episodes = json.loads((root / RECORDING_FILE).read_text())["episodes"]
    return {e["episode_index"]: (e["task"], e["first_boxes"]["right"]) for e in episodes}


def test_annotate_writes_one_answer_per_episode_matching_the_recorded_boxes(demos, capsys):
    assert cli_main(["annotate", f"--dataset.root={demos}", "--mllm.backend=sim", "--mllm.camera=right"]) == 0
    assert "annotated 4 episodes" in capsys.readouterr().out
    store = AnnotationStore.load(demos, SIM)
    assert sorted(store.records) == [0, 1, 2, 3]
    for episode, (task, boxes) in _recorded_boxes(demos).items():
        answer = store.get(episode, TASKS[task].instruction)
        assert [o.name for o in answer.objects] == [TASKS[task].object_name]
        np.testing.assert_allclose(answer.objects[0].box, boxes[TASKS[task].object_name], atol=1e-6)
        np.testing.assert_allclose(answer.robot_box, boxes[ROBOT_NAME], atol=1e-6)
    assert cli_main(["annotate", f"--dataset.root={demos}", "--mllm.backend=sim", "--mllm.camera=right"]) == 0
    assert "nothing to do" in capsys.readouterr().out


def test_an_interrupted_run_resumes_without_duplicates_or_gaps(demos):
    first = _Interrupted(SIM, stop_at=3)
    with pytest.raises(KeyboardInterrupt):
        annotate_dataset(demos, SIM, backend=first)
    folder = annotations_dir(demos, SIM)
    with (folder / PARTS_DIR / "part-0.jsonl").open("a") as part:
        part.write('{"episode_index": 2, "instruc')  # a record cut short by a kill
    second = _Interrupted(SIM)
    report = annotate_dataset(demos, SIM, backend=second)
    assert second.calls == 2, "only the two unfinished episodes are asked again"
    assert report.annotated == 2 and report.episodes == 4
    lines = (folder / "annotations.jsonl").read_text().splitlines()
    assert [json.loads(line)["episode_index"] for line in lines] == [0, 1, 2, 3]
    assert not (folder / PARTS_DIR).exists()


def test_annotations_of_another_config_are_refused_with_the_command_to_redo_them(demos):
    annotate_dataset(demos, SIM)
    left = MLLMConfig(backend="sim", camera="left")
    with pytest.raises(AnnotationMismatchError, match=r"lerobot-oci annotate .*--mllm\.camera=left"):
        AnnotationStore.load(demos, left)
    store = AnnotationStore.load(demos, SIM)
    with pytest.raises(ValueError, match="dataset changed"):
        store.get(0, "open the oven")
    assert annotate_dataset(demos, left, overwrite=True).annotated == 4


def test_annotations_of_other_tiny_weights_at_the_same_path_are_refused(demos, tmp_path):
    """A retrained checkpoint (or a newer shipped one) keeps `--mllm.model`, so the config alone cannot tell."""
    checkpoint = tmp_path / "tiny"
    shutil.copytree(resolve_checkpoint(EMBEDDED_CHECKPOINT), checkpoint)
    config = MLLMConfig(backend="tiny", model=str(checkpoint), camera="right")
    annotate_dataset(demos, config)
    assert json.loads((annotations_dir(demos, config) / "info.json").read_text())["weights"] == weights_identity(config)
    weights = checkpoint / "model.safetensors"
    save_file({k: v + 1e-3 if v.is_floating_point() else v for k, v in load_file(weights).items()}, weights)
    with pytest.raises(AnnotationMismatchError, match=r"weights .*redo them with: lerobot-oci annotate"):
        AnnotationStore.load(demos, config)
    assert annotate_dataset(demos, config, overwrite=True).annotated == 4
    assert AnnotationStore.load(demos, config).records.keys() == {0, 1, 2, 3}


@pytest.mark.slow
def test_accelerate_launch_annotates_shards_into_one_complete_set(demos):
    command = [
        str(BIN / "accelerate"), "launch", "--multi_gpu", "--num_processes=2", "--num_machines=1",
        "--mixed_precision=no", "--dynamo_backend=no", str(BIN / "lerobot-oci"), "annotate", f"--dataset.root={demos}",
        "--mllm.backend=sim", "--mllm.camera=right",
    ]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-3000:]
    assert "[rank 0]:" in result.stderr and "0/2" in result.stderr, "each of the two processes takes two episodes"
    store = AnnotationStore.load(demos, SIM)
    assert sorted(store.records) == [0, 1, 2, 3]
    assert list((demos / ANNOTATIONS_DIR).iterdir()) == [annotations_dir(demos, SIM)]


def _cut(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _rewrite_embeddings(folder: Path, change) -> None:
    path = folder / "embeddings.safetensors"
    save_file({k: change(v) for k, v in load_file(path).items()}, path)


def _cut_last_record(folder: Path) -> None:
    path = folder / "annotations.jsonl"
    path.write_text(path.read_text().rstrip("\n")[:-20])


def _drop_first_record(folder: Path) -> None:
    path = folder / "annotations.jsonl"
    path.write_text("".join(path.read_text().splitlines(keepends=True)[1:]))


def _rewrite_info(folder: Path, **changes) -> None:
    path = folder / "info.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), **changes}))


BROKEN_SETS = {
    "embeddings deleted": (lambda f: (f / "embeddings.safetensors").unlink(), "embeddings.safetensors is missing"),
    "embeddings cut": (lambda f: _cut(f / "embeddings.safetensors"), "embeddings.safetensors cannot be read"),
    "an embedding non-finite": (
        lambda f: _rewrite_embeddings(f, lambda v: v * float("nan")),
        "embeddings.safetensors has non-finite values",
    ),
    "embeddings of another width": (
        lambda f: _rewrite_embeddings(f, lambda v: v[..., :7].contiguous()),
        "embeddings.safetensors has another width",
    ),
    "records cut mid-line": (_cut_last_record, "annotations.jsonl:4 is not a whole annotation record"),
    "records deleted": (lambda f: (f / "annotations.jsonl").unlink(), "annotations.jsonl is missing"),
    "a record dropped": (_drop_first_record, "annotations.jsonl holds 3 episodes"),
    "info.json cut": (lambda f: _cut(f / "info.json"), "info.json is not valid JSON"),
    "info.json counts other episodes": (lambda f: _rewrite_info(f, episodes=5), "its info.json says 5"),
}


@pytest.mark.parametrize("damage", list(BROKEN_SETS))
def test_a_damaged_annotation_set_is_one_line_naming_the_file_and_the_repair(demos, capsys, monkeypatch, damage):
    """Never an answer read wrong nor zeros for a lost embedding: the store refuses with the command that makes
    the set again, and `annotate` without `--overwrite` says so in one line and deletes nothing."""
    from faulty_backend import FAULTS, FaultyBackend

    config = MLLMConfig(backend="faulty")
    backend = FaultyBackend(config)
    backend.asked = len(FAULTS)  # good answers, each with an embedding
    annotate_dataset(demos, config, backend=backend)
    folder = annotations_dir(demos, config)
    breaks, words = BROKEN_SETS[damage]
    breaks(folder)
    files = sorted(p.name for p in folder.iterdir())
    with pytest.raises((FileNotFoundError, AnnotationMismatchError), match="--overwrite=true") as error:
        AnnotationStore.load(demos, config)
    assert words in str(error.value) and "\n" not in str(error.value)
    monkeypatch.setitem(BACKENDS, "faulty", lambda: FaultyBackend)
    capsys.readouterr()  # the first annotation's progress bar
    assert cli_main(["annotate", f"--dataset.root={demos}", "--mllm.backend=faulty"]) == 1
    message = capsys.readouterr().err.strip().splitlines()
    assert len(message) == 1 and words in message[0]
    assert sorted(p.name for p in folder.iterdir()) == files, "nothing was deleted or made"
