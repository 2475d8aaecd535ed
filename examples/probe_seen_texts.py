"""Were an evaluation's augmented instructions seen in training? And did the policy fail on the new ones?

A long fit could make a policy fragile to a text it never trained on: in the fixed layout the `tiny` MLLM
writes 1-3 box sets per task, and an evaluation episode whose boxes differ by one in the third decimal gives
the text path a string it has not seen. This reads the texts `lerobot-eval` logged for each episode
("OCI augment: ..." in a cell's eval.log), the texts of the cell's training episodes (the dataset's
annotations, written as the checkpoint writes them), and prints per task how many evaluation episodes had a
text seen in training; with `--records` (cell records evaluated from the same seeds, e.g. the run's record and
the grid's cell of its seed) also each record's successes on the seen and on the unseen texts.

    OUT=outputs/probe_long_tasks/oci_fixed5_e120
    .venv/bin/python examples/probe_seen_texts.py --run $OUT/runs/oci-tiny-fixed-left-25demos-seed0 \\
        --data $OUT/data/kitchen-fixed-left \\
        --records examples/results/probe_long_tasks/oci_fixed5_e120-seed0.json \\
        examples/results/benchmark_standard_cells/oci-tiny-fixed-left-25demos-seed0.json
"""

from __future__ import annotations

import argparse
import json
import re
from collections import defaultdict
from pathlib import Path

from lerobot_oci.annotations import ANNOTATIONS_DIR, RECORDS_FILE
from lerobot_oci.envs.kitchen.tasks import TASKS
from lerobot_oci.instruction import AugmentedInstruction

EVAL_TEXT = re.compile(r"OCI augment: episode \d+ \(env \d+\): (.*)")
TASK_OF_INSTRUCTION = {task.instruction: name for name, task in TASKS.items()}


def task_of(text: str) -> str:
    instruction = AugmentedInstruction.from_text(text).instruction
    if instruction not in TASK_OF_INSTRUCTION:
        raise SystemExit(f"probe_seen_texts: {instruction!r} is no Kitchen task's instruction")
    return TASK_OF_INSTRUCTION[instruction]


def evaluation_texts(eval_log: str) -> dict[str, list[str]]:
    """Each task's episodes' texts in episode order: `lerobot-eval` runs the tasks one after another and
    resets a batch's envs in order, so the n-th text logged for a task is its episode n."""
    texts = defaultdict(list)
    for text in EVAL_TEXT.findall(eval_log):
        texts[task_of(text)].append(text)
    return dict(texts)


def training_texts(annotations: list[dict], use_absolute_position: bool, use_relative_position: bool) -> set[str]:
    return {
        AugmentedInstruction.from_record(record).to_text(use_absolute_position, use_relative_position)
        for record in annotations
    }


def seen_split(texts: dict[str, list[str]], seen: set[str], records: dict[str, dict]) -> dict:
    """Per task: the episodes, how many had a seen text, and each record's successes on seen / unseen texts."""
    split = {}
    for task, episode_texts in texts.items():
        known = [text in seen for text in episode_texts]
        split[task] = {"episodes": len(known), "seen": sum(known)}
        for name, record in records.items():
            successes = record["per_task"][task]["successes"][: len(known)]
            split[task][name] = {
                "seen": sum(s for s, k in zip(successes, known, strict=True) if k),
                "unseen": sum(s for s, k in zip(successes, known, strict=True) if not k),
            }
    return split


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", type=Path, required=True, help="a cell's run folder (eval.log, train/)")
    parser.add_argument("--data", type=Path, required=True, help="the dataset it trained on")
    parser.add_argument("--backend", default="tiny", help="whose annotations the cell trained with")
    parser.add_argument("--records", type=Path, nargs="*", default=[], help="cell records to split by seen text")
    args = parser.parse_args(argv)
    config_path = args.run / "train" / "checkpoints" / "last" / "pretrained_model" / "config.json"
    annotations_path = args.data / ANNOTATIONS_DIR / args.backend / RECORDS_FILE
    for path, what in ((config_path, "--run: a cell's run folder"), (annotations_path, "--data and --backend")):
        if not path.is_file():
            raise SystemExit(f"probe_seen_texts: no {path}; check {what}")
    config = json.loads(config_path.read_text())
    lines = annotations_path.read_text().splitlines()
    seen = training_texts(
        [json.loads(line) for line in lines], config["use_absolute_position"], config["use_relative_position"]
    )
    texts = evaluation_texts((args.run / "eval.log").read_text(errors="replace"))
    records = {path.stem: json.loads(path.read_text()) for path in args.records}
    for name, record in records.items():
        if missing := sorted(texts.keys() - record.get("per_task", {}).keys()):
            raise SystemExit(f"probe_seen_texts: the record {name} holds no episodes of {', '.join(missing)}")
    split = seen_split(texts, seen, records)
    print("| task | episodes | seen text | " + " | ".join(f"{n}: seen / unseen" for n in records) + " |")
    print("|---" * (3 + len(records)) + "|")
    for task, figures in split.items():
        shown = " | ".join(f"{figures[n]['seen']} / {figures[n]['unseen']}" for n in records)
        print(f"| {task} | {figures['episodes']} | {figures['seen']} | {shown} |")
    return split


if __name__ == "__main__":
    main()
