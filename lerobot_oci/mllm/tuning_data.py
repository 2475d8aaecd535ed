"""The MLLM's own tuning sets from Kitchen scenes with ground-truth boxes (paper: "Finetune Position-Aware MLLM").

Two sets, as the paper's two stages: referring detection ("Where is the microwave in the image?" -> its box,
for every object of the scene, distractors included) and instruction rewrites (image, prompt, plain
instruction -> augmented instruction), each base instruction re-phrased in more ways by the template grammar
`datasets/kitchen_tuning/paraphrases.json` instead of GPT-3.5. The output is LeRobot-independent: PNG frames
and JSONL records (layout in `datasets/kitchen_tuning/README.md`), read back by `load_tuning_samples`.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
from dataclasses import asdict, dataclass
from importlib.resources import files
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from lerobot_oci.envs.kitchen.randomise import SceneRandomisation
from lerobot_oci.instruction import ROBOT_NAME, AugmentedInstruction, format_box
from lerobot_oci.mllm.prompts import referring_prompt, rewrite_prompt
from lerobot_oci.mllm.tuning import TuningSample

REFERRING_FILE = "referring.jsonl"
REWRITE_FILE = "rewrite.jsonl"
IMAGES_DIR = "images"
INFO_FILE = "info.json"


@dataclass(frozen=True)
class ParaphraseGrammar:
    """Templates x verb phrases x object phrases per task; `held_out` wordings are for evaluation only."""

    templates: list[str]
    held_out_templates: list[str]
    tasks: dict[str, dict[str, list[str]]]

    @classmethod
    def load(cls, path: str | Path | None = None) -> ParaphraseGrammar:
        source = Path(path) if path else files("lerobot_oci.mllm").joinpath("kitchen_paraphrases.json")
        grammar = json.loads(source.read_text())
        return cls(grammar["templates"], grammar["held_out_templates"], grammar["tasks"])

    def paraphrases(self, task: str, n: int, rng: random.Random, held_out: bool = False) -> list[str]:
        """`n` distinct wordings of the task (fewer if the grammar has fewer), in a seeded random order."""
        phrases = self.tasks[task]
        templates = self.held_out_templates if held_out else self.templates
        verbs = phrases["held_out_verbs"] if held_out else phrases["verbs"]
        wordings = sorted({t.format(verb=v, object=o) for t in templates for v in verbs for o in phrases["objects"]})
        return rng.sample(wordings, min(n, len(wordings)))


@dataclass
class TuningReport:
    root: Path
    scenes: int
    referring: int
    rewrites: int

    def summary(self) -> str:
        return f"{self.root}: {self.scenes} scenes, {self.referring} referring pairs, {self.rewrites} rewrite samples"


def make_tuning_data(
    out: str | Path,
    scenes: int = 100,
    paraphrases: int = 10,
    image_size: int = 128,
    layout_noise: float = 0.05,
    seed: int = 0,
    grammar: ParaphraseGrammar | None = None,
    randomisation: SceneRandomisation | None = None,
    held_out_wordings: bool = False,
) -> TuningReport:
    """Render `scenes` Kitchen scenes (task drawn in turn, layout moved, arm start drawn, and with `randomisation`
    cameras, lights, object states and the kettle drawn too) in both views and write both tuning sets; each view
    of a scene is one base rewrite sample plus `paraphrases` re-phrasings (from the held-out part of the grammar
    with `held_out_wordings`, for evaluation sets)."""
    from lerobot_oci.envs.kitchen.env import FrankaKitchenEnv
    from lerobot_oci.envs.kitchen.randomise import SceneRandomiser
    from lerobot_oci.envs.kitchen.tasks import TASKS

    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise FileExistsError(f"{out} exists and is not empty; choose a new folder")
    (out / IMAGES_DIR).mkdir(parents=True)
    grammar = grammar or ParaphraseGrammar.load()
    rng = random.Random(seed)
    env = FrankaKitchenEnv(task="all", image_size=image_size, layout_noise=layout_noise)
    randomiser = SceneRandomiser(env, randomisation) if randomisation else None
    scene_rng = np.random.default_rng(seed)
    task_names = list(TASKS)
    referring, rewrites = [], []
    try:
        for scene in tqdm(range(scenes), desc="rendering tuning scenes", unit="scene"):
            task = TASKS[task_names[scene % len(task_names)]]
            env.reset(seed=seed * 100_000 + scene, options={"task": task.name})
            if randomiser:
                randomiser.apply(scene_rng)
            for view, image in env.render_views().items():
                path = f"{IMAGES_DIR}/scene_{scene:05d}_{view}.png"
                Image.fromarray(image).save(out / path)
                boxes = {name: tuple(map(float, box)) for name, box in env.scene_boxes(view).items()}
                robot = boxes.pop(ROBOT_NAME)
                for name, box in boxes.items():
                    grounded = AugmentedInstruction.from_boxes(name, {name: box}, robot)
                    referring.append(_record("referring", path, referring_prompt(name), format_box(box), grounded))
                wordings = [task.instruction, *grammar.paraphrases(task.name, paraphrases, rng, held_out_wordings)]
                for wording in wordings:
                    grounded = AugmentedInstruction.from_boxes(
                        wording, {task.object_name: boxes[task.object_name]}, robot
                    )
                    rewrite = _record("rewrite", path, rewrite_prompt(wording), grounded.to_text(), grounded)
                    rewrites.append({**rewrite, "task": task.name, "paraphrase_of": task.instruction})
    finally:
        env.close()
    _write_jsonl(out / REFERRING_FILE, referring)
    _write_jsonl(out / REWRITE_FILE, rewrites)
    settings = {
        "scenes": scenes,
        "paraphrases": paraphrases,
        "image_size": image_size,
        "layout_noise": layout_noise,
        "randomisation": asdict(randomisation) if randomisation else None,
        "held_out_wordings": held_out_wordings,
    }
    (out / INFO_FILE).write_text(json.dumps({**settings, "seed": seed, "command": " ".join(sys.argv)}, indent=1))
    return TuningReport(out, scenes, len(referring), len(rewrites))


def load_tuning_samples(root: str | Path, kinds: tuple[str, ...] = ("referring", "rewrite")) -> list[TuningSample]:
    """The stored sets as `TuningSample`s (each record's boxes and directions validated again)."""
    root = Path(root)
    files_by_kind = {"referring": REFERRING_FILE, "rewrite": REWRITE_FILE}
    samples = []
    for kind in kinds:
        for line in (root / files_by_kind[kind]).read_text().splitlines():
            record = json.loads(line)
            image = np.asarray(Image.open(root / record["image"]).convert("RGB"))
            grounded = AugmentedInstruction.from_record(record["grounded"])
            samples.append(TuningSample(kind, image, record["prompt"], record["target"], grounded))
    return samples


def _record(kind: str, image: str, prompt: str, target: str, grounded: AugmentedInstruction) -> dict:
    return {"kind": kind, "image": image, "prompt": prompt, "target": target, "grounded": grounded.to_record()}


def _write_jsonl(path: Path, records: list[dict]) -> None:
    path.write_text("".join(json.dumps(r) + "\n" for r in records))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="new folder for the images and JSONL files")
    parser.add_argument("--scenes", type=int, default=100, help="Kitchen scenes, each rendered in both views")
    parser.add_argument("--paraphrases", type=int, default=10, help="extra wordings of each rewrite instruction")
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--layout-noise", type=float, default=0.05, help="how far the kitchen moves per scene (m)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--randomise", type=float, default=0.0, help="scene randomisation strength (0: fixed scenes)")
    parser.add_argument("--held-out-wordings", action="store_true", help="paraphrase with the held-out grammar")


def run(args: argparse.Namespace) -> int:
    try:
        randomisation = SceneRandomisation(strength=args.randomise) if args.randomise > 0 else None
        report = make_tuning_data(
            args.out, args.scenes, args.paraphrases, args.image_size, args.layout_noise, args.seed,
            randomisation=randomisation, held_out_wordings=args.held_out_wordings,
        )  # fmt: skip
    except FileExistsError as error:
        print(f"make-tuning-data: {error}", file=sys.stderr)
        return 1
    print(report.summary())
    return 0
