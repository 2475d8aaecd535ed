"""Does an OCI checkpoint's success come from what the MLLM reads in each episode? Evaluate it with one answer per task.

In an evaluation the MLLM answers each episode's first frame: the boxes and directions in the text and the
embedding feature reuse reads carry where this episode's kitchen is. This evaluates a cell's checkpoint again with
`lerobot-eval`, from the same seeds and flags as its record, but with every episode given the answer (text and
embedding) of one training episode of its task: the medoid of that task's answers in the cell's training data (the
one whose boxes, the robot's included, lie nearest all the others'), an answer the policy trained on. The image and
the arm's state still tell the policy where things are; only the MLLM's per-episode reading of the scene is gone.
Each episode pairs with the record's own episode of the same seed: if the success holds, what the MLLM read of the
episode did not make it; if it falls, it did.

    R=examples/results/probe_long_tasks
    .venv/bin/python examples/probe_frozen_answers.py --out outputs/frozen_answers \\
        $R/oci_moved5_amp_pair-seed{3,4}.json --plain $R/plain_moved5_amp_pair-seed{3,4}.json
    # episode by episode against their own records, or plain's
    .venv/bin/python examples/pair_records.py --mine outputs/frozen_answers/cells/*.json \\
        --theirs $R/oci_moved5_amp_pair-seed{3,4}.json

`--freeze text` gives each episode the frozen answer's boxes and directions with its own embedding, `--freeze
embedding` the frozen embedding with its own text, which of the two the success hangs on. Two controls: `--freeze
nearest` gives each episode the training answer whose boxes are nearest its own answer's (a training answer in
place of its own, as with the medoid, but one that fits its kitchen), and `--freeze nothing` its own answer through
the same wrapper, which must reproduce the record episode for episode. Writes
OUT/cells/<cell>.json (a rerun skips those there, so with every record evaluated it only remakes the report, on any
machine), OUT/answers/<cell>.json (the answers given) and OUT/results.{md,png}: each seed's success with its own
answers, frozen and plain's (`--plain`), and the mean differences with a t-test over the seeds. `lerobot-eval`'s
log is OUT/runs/<cell>/eval.log, where each episode's line reads `OCI augment (frozen <part> of training episode N)`.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import statistics
import sys
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from pathlib import Path

import numpy as np
from pair_records import p_relation
from probe_more_episodes import check_checkpoint_here, training_data
from tqdm import tqdm

from lerobot_oci.benchmark.cells import Cell, cell_record, command_flag, write_result
from lerobot_oci.benchmark.paired import seed_t_test
from lerobot_oci.benchmark.provenance import provenance
from lerobot_oci.benchmark.runner import CellFailed, run_evaluation
from lerobot_oci.instruction import AugmentedInstruction

os.environ.setdefault("MUJOCO_GL", "egl")

FREEZE = ("answer", "text", "embedding", "nearest", "nothing")
"""What each episode gets of its task's frozen answer: all of it, its text (boxes and directions) with the
episode's own embedding, its embedding with the episode's own text; or the training answer nearest its own (the
control for a training answer in place of the episode's own), or nothing (the control for the wrapper)."""

EVAL_WITH = "--eval-with"
"""The first argument of this script's own run as `lerobot-eval` (`eval_with_answers`), then the answers file."""


def training_episodes(record: dict) -> list[int]:
    """The recording's episodes the cell trained on, from its `lerobot-train` command."""
    episodes = command_flag(record, "train", "--dataset.episodes")  # "[0,1,...]"
    if episodes is None:
        raise SystemExit(f"probe_frozen_answers: {record['key']}'s training command names no --dataset.episodes")
    return [int(i) for i in episodes.strip("[]").split(",") if i]


def answer_vector(answer: dict) -> np.ndarray:
    """Every box of an annotation (its objects' by name, then the robot's) as one vector."""
    boxes = [o["box"] for o in sorted(answer["objects"], key=lambda o: o["name"])]
    return np.asarray([*boxes, answer["robot_box"]], dtype=float).ravel()


def grounded_candidates(answers: dict[int, dict]) -> dict[str, list[int]]:
    """Per instruction, the episodes whose answer did not fall back and names the task's most common objects (so
    their boxes make vectors of one length): what a frozen answer is drawn from."""
    candidates = {}
    for task in dict.fromkeys(a["instruction"] for a in answers.values()):
        grounded = {i: a for i, a in answers.items() if a["instruction"] == task and a["objects"] and a["robot_box"]}
        if not grounded:
            raise SystemExit(f"probe_frozen_answers: every training answer for {task!r} fell back; nothing to freeze")
        names = {i: object_names(a) for i, a in grounded.items()}
        common = max(set(names.values()), key=list(names.values()).count)
        candidates[task] = [i for i, n in names.items() if n == common]
    return candidates


def object_names(answer: dict) -> tuple[str, ...]:
    return tuple(sorted(o["name"] for o in answer["objects"]))


def medoid_answers(answers: dict[int, dict], candidates: dict[str, list[int]]) -> dict[str, int]:
    """Per instruction, the candidate episode (`grounded_candidates`) whose answer's boxes are nearest all the
    others' (summed L1)."""
    chosen = {}
    for task, episodes in candidates.items():
        vectors = np.stack([answer_vector(answers[i]) for i in episodes])
        distances = np.abs(vectors[:, None] - vectors[None]).sum(axis=(1, 2))
        chosen[task] = episodes[int(distances.argmin())]
    return chosen


def nearest_answer(own: dict, candidates: dict[int, dict]) -> int | None:
    """The candidate whose boxes are nearest (L1) an episode's own answer's, or None where the own answer fell back
    or names other objects than the candidates do (no distance between them)."""
    names = {object_names(a) for a in candidates.values()}
    if not own["objects"] or not own["robot_box"] or names != {object_names(own)}:
        return None
    return min(candidates, key=lambda i: np.abs(answer_vector(candidates[i]) - answer_vector(own)).sum())


def frozen_answers(record: dict, checkpoint: Path) -> dict:
    """What the wrapped evaluation needs: the annotation set the cell trained on and, per task, the episode whose
    answer every evaluation episode of that task gets and the candidates it was chosen from."""
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_oci.annotations import RECORDS_FILE, annotations_dir

    mllm = PreTrainedConfig.from_pretrained(checkpoint).mllm
    root = training_data(record)
    kept = set(training_episodes(record))
    with (annotations_dir(root, mllm) / RECORDS_FILE).open() as lines:
        answers = {a["episode_index"]: a for a in map(json.loads, lines) if a["episode_index"] in kept}
    candidates = grounded_candidates(answers)
    return {
        "annotations_root": str(root),
        "mllm": asdict(mllm),
        "episodes": medoid_answers(answers, candidates),
        "candidates": candidates,
    }


def freeze_answers(
    answers: dict[str, tuple[int, AugmentedInstruction]],
    part: str = "answer",
    candidates: dict[str, dict[int, AugmentedInstruction]] | None = None,
) -> None:
    """From now on in this process, the OCI preprocessor gives every new episode of a task `answers[task]` (the
    training episode it came from, its answer) in place of its MLLM's: the whole answer, or only its text (boxes
    and directions; the episode's own embedding) or only its embedding (the episode's own text); or, for `nearest`,
    the whole answer of the task's candidate nearest the episode's own (`answers[task]` where there is none). Each
    is logged."""
    from lerobot_oci.processor_oci import InstructionAugmentationStep

    logger = logging.getLogger("probe_frozen_answers")
    own_ask = InstructionAugmentationStep._ask

    def frozen_ask(self, row, frame, task, state):
        if task not in answers:
            raise SystemExit(f"probe_frozen_answers: no frozen answer for {task!r}, only for {list(answers)}")
        episode, frozen = answers[task]
        if part == "answer":
            self.episodes += 1
            answer = frozen
        else:
            own = own_ask(self, row, frame, task, state)  # the MLLM answers, and logs, as in any evaluation
            if part == "nearest":
                pool = candidates[task]
                found = nearest_answer(own.to_record(), {i: a.to_record() for i, a in pool.items()})
                episode, answer = (episode, frozen) if found is None else (found, pool[found])
            else:
                text_from, embedding_from = (frozen, own) if part == "text" else (own, frozen)
                answer = AugmentedInstruction(task, text_from.objects, text_from.robot_box, embedding_from.embedding)
        text = answer.to_text(self.use_absolute_position, self.use_relative_position)
        logger.info("OCI augment (frozen %s of training episode %d): episode %d (env %d): %s",
                    part, episode, self.episodes, row, text)  # fmt: skip
        return answer

    InstructionAugmentationStep._ask = frozen_ask


def eval_with_answers(answers_file: Path, lerobot_eval_args: list[str]) -> None:
    """`lerobot-eval` with the answers file's frozen answers (or, freezing nothing, the MLLM's own), in the
    evaluation's own process."""
    from lerobot.scripts import lerobot_eval

    from lerobot_oci.annotations import AnnotationStore
    from lerobot_oci.mllm import MLLMConfig

    spec = json.loads(answers_file.read_text())
    if spec["freeze"] != "nothing":
        store = AnnotationStore.load(spec["annotations_root"], MLLMConfig(**spec["mllm"]))
        answers = {task: (i, store.get(i, task)) for task, i in spec["episodes"].items()}
        candidates = {task: {i: store.get(i, task) for i in pool} for task, pool in spec["candidates"].items()}
        freeze_answers(answers, spec["freeze"], candidates)
    sys.argv = ["lerobot-eval", *lerobot_eval_args]
    lerobot_eval.main()


def evaluate(path: Path, record: dict, out: Path, freeze: str) -> dict:
    """The record's evaluation again, every episode given its task's frozen answer, text or embedding (or,
    freezing nothing, its own)."""
    checkpoint = Path(record["checkpoint"])
    cell = Cell(**record["cell"])
    spec = frozen_answers(record, checkpoint) | {"freeze": freeze}
    answers_file = out / "answers" / f"{cell.key}.json"
    answers_file.parent.mkdir(parents=True, exist_ok=True)
    answers_file.write_text(json.dumps(spec, indent=1))
    folder = out / "runs" / cell.key
    # the record's own lerobot-eval flags (env, seeds, episodes), only the output elsewhere
    flags = [f for f in record["commands"]["eval"].split()[1:] if not f.startswith("--output_dir=")]
    command = ["python", str(Path(__file__).resolve()), EVAL_WITH, str(answers_file), *flags]
    command.append(f"--output_dir={folder / 'eval'}")
    per_task, seconds = run_evaluation(command, folder, threads=1)
    result = cell_record(
        cell,
        per_task,
        eval_seed=record["eval_seed"],
        frozen=freeze,
        frozen_answers=None if freeze == "nothing" else spec["episodes"],
        evaluated_from=str(path),
        eval_seconds=seconds,
        commands={"train": record["commands"]["train"], "eval": " ".join(command)},
        checkpoint=str(checkpoint),
        code=provenance(),
    )
    write_result(out / "cells" / f"{cell.key}.json", result)
    return result


def seed_table(frozen: list[dict], own: list[dict], plain: list[dict]) -> dict:
    """Per training seed, the success (%) with frozen answers, with the episodes' own (the records evaluated
    again) and plain's where a plain record of that seed is given; each one's mean over its seeds; and the mean of
    frozen - own and frozen - plain over the seeds both have, with the t-test's p (the seeds are the sample,
    `paired.py`)."""
    by_seed = {name: {r["cell"]["seed"]: 100 * r["success_rate"] for r in rows} for name, rows in
               (("frozen", frozen), ("own", own), ("plain", plain))}  # fmt: skip
    seeds = sorted(by_seed["frozen"])
    table = {
        "seeds": {s: {name: by_seed[name].get(s) for name in by_seed} for s in seeds},
        "mean": {name: statistics.fmean(rates.values()) if rates else None for name, rates in by_seed.items()},
    }
    for other in ("own", "plain"):
        differences = [by_seed["frozen"][s] - by_seed[other][s] for s in seeds if s in by_seed[other]]
        table[f"frozen - {other}"] = {
            "mean": statistics.fmean(differences) if differences else None,
            "seeds": len(differences),
            "p": seed_t_test(differences),
        }
    return table


def write_report(table: dict, freeze: str, out: Path) -> None:
    """OUT/results.md (the seeds' table) and OUT/results.png (each seed's three bars)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def cell(value, digits=0):
        return "–" if value is None else f"{value:.{digits}f}"

    lines = [f"Frozen {freeze} (`probe_frozen_answers.py`): success % per training seed.", "",
             "| seed | own answers | frozen | plain |", "|---|---|---|---|"]  # fmt: skip
    lines += [
        f"| {s} | {cell(r['own'])} | {cell(r['frozen'])} | {cell(r['plain'])} |" for s, r in table["seeds"].items()
    ]
    mean = table["mean"]
    lines.append(f"| mean | {cell(mean['own'], 1)} | {cell(mean['frozen'], 1)} | {cell(mean['plain'], 1)} |")
    for name in ("frozen - own", "frozen - plain"):
        figures = table[name]
        if figures["seeds"]:
            p = "" if figures["p"] is None else f", t-test over the seeds p {p_relation(figures['p'])}"
            lines.append(f"\n{name}: mean {figures['mean']:+.1f} points over {figures['seeds']} seeds{p}")
    (out / "results.md").write_text("\n".join(lines) + "\n")
    seeds = list(table["seeds"])
    figure, axes = plt.subplots(figsize=(max(6, 0.9 * len(seeds) + 2), 3.5))
    for offset, (name, label) in zip((-0.27, 0, 0.27), (("own", "own answers"), ("frozen", f"frozen {freeze}"),
                                                        ("plain", "plain instruction")), strict=True):  # fmt: skip
        values = [table["seeds"][s][name] for s in seeds]
        shown = [i for i, v in enumerate(values) if v is not None]
        axes.bar([i + offset for i in shown], [values[i] for i in shown], width=0.27, label=label)
    axes.set_xticks(range(len(seeds)), [f"seed {s}" for s in seeds])
    axes.set_ylabel("success %")
    axes.set_ylim(0, 100)
    axes.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncols=3, fontsize="small")
    axes.set_title("OCI: each episode's own MLLM answer against a frozen one, and plain")
    figure.tight_layout()
    figure.savefig(out / "results.png", dpi=120)
    plt.close(figure)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("records", type=Path, nargs="+", help="OCI cell records whose checkpoints are on this machine")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument(
        "--freeze", choices=FREEZE, default="answer", help="what of the frozen answer each episode gets"
    )
    parser.add_argument("--workers", type=int, default=2, help="evaluations at once (one thread each)")
    parser.add_argument("--plain", type=Path, nargs="*", default=[], help="plain records of the same seeds, to show")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s", force=True)
    records = {path: json.loads(path.read_text()) for path in args.records}
    todo = {p: r for p, r in records.items() if not (args.out / "cells" / f"{r['key']}.json").exists()}
    for path, record in todo.items():  # those already evaluated are reported from their records alone
        check_checkpoint_here(path, record, "probe_frozen_answers")
    failed = []
    with ThreadPoolExecutor(args.workers) as pool, tqdm(total=len(todo), desc="evaluations", unit="cell") as bar:
        jobs = {pool.submit(evaluate, p, r, args.out, args.freeze): r for p, r in todo.items()}
        for job, record in jobs.items():
            try:
                result = job.result()
                bar.set_postfix_str(
                    f"{record['key']}: {result['success_rate']:.0%} (own answers {record['success_rate']:.0%})"
                )
            except CellFailed as error:  # the others go on; a rerun evaluates only the failed ones
                failed.append(f"{record['key']}: {str(error).splitlines()[0]}")
            bar.update()
    if failed:
        raise SystemExit(f"probe_frozen_answers: {len(failed)} evaluation(s) failed:\n" + "\n".join(failed))
    frozen = [json.loads((args.out / "cells" / f"{r['key']}.json").read_text()) for r in records.values()]
    plain = [json.loads(path.read_text()) for path in args.plain]
    write_report(seed_table(frozen, list(records.values()), plain), args.freeze, args.out)
    print((args.out / "results.md").read_text())


if __name__ == "__main__":
    if sys.argv[1:2] == [EVAL_WITH]:
        eval_with_answers(Path(sys.argv[2]), sys.argv[3:])
    else:
        main()
