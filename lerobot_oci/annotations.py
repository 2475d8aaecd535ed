"""The MLLM's per-episode answers stored with a dataset, so training never runs the MLLM per batch.

`annotate_dataset` runs a backend once on the first frame of every episode and keeps, under
`meta/oci_annotations/<backend>/`:

- `info.json`: the backend, its fingerprint (the config fields that decide its answers), a digest of its
  weights where the config does not pin them (`tiny`), the episode count and the embedding width; written
  last, so its presence means the set is complete;
- `annotations.jsonl`: one record per episode (`episode_index`, the grounded instruction, `fallback`);
- `embeddings.safetensors`: each episode's pooled final-layer embedding (backends that have one).

While it runs, each process appends finished episodes to its own `parts/part-<rank>.jsonl` (embeddings
first, each in its own file, so a record never points at a missing embedding). An interrupted run leaves
those parts; the next run skips every episode they hold and redoes only the rest. Under
`accelerate launch`, process r of n takes the episodes with `index % n == r`; the main process merges.
(CPU-only machines: `accelerate launch --multi_gpu --num_processes=N`, since `--cpu` launches one process.)
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path

import draccus
import numpy as np
import torch
from lerobot.datasets import LeRobotDataset
from safetensors.numpy import load_file, save_file
from tqdm import tqdm

from lerobot_oci.envs.kitchen.state import read_first_environment_states
from lerobot_oci.instruction import AugmentedInstruction, InstructionFormatError
from lerobot_oci.mllm import MLLMBackend, MLLMConfig, make_backend, weights_identity

logger = logging.getLogger(__name__)

ANNOTATIONS_DIR = "meta/oci_annotations"
INFO_FILE = "info.json"
RECORDS_FILE = "annotations.jsonl"
EMBEDDINGS_FILE = "embeddings.safetensors"
PARTS_DIR = "parts"


class AnnotationMismatchError(ValueError):
    """Stored annotations were made by another backend or config than the one asked for."""


def annotations_dir(root: str | Path, config: MLLMConfig) -> Path:
    return Path(root) / ANNOTATIONS_DIR / config.backend


def redo_command(root: str | Path, config: MLLMConfig) -> str:
    flags = " ".join(f"--mllm.{k}={v}" for k, v in config.fingerprint().items() if v is not None)
    return f"lerobot-oci annotate --dataset.root={root} {flags} --overwrite=true"


class AnnotationStore:
    """A complete annotation set, read once; `get` checks each answer against the batch's own task."""

    def __init__(self, folder: Path, records: dict[int, dict], embeddings: dict[str, np.ndarray]):
        self.folder = folder
        self.records = records
        self.embeddings = embeddings

    @classmethod
    def load(cls, root: str | Path, config: MLLMConfig) -> AnnotationStore:
        folder = annotations_dir(root, config)
        info_path = folder / INFO_FILE
        if not info_path.exists():
            raise FileNotFoundError(
                f"no complete '{config.backend}' annotations in {folder}; make them with: {redo_command(root, config)}"
            )
        info = json.loads(info_path.read_text())
        if info["fingerprint"] != config.fingerprint():
            raise AnnotationMismatchError(
                f"the annotations in {folder} were made with {info['fingerprint']}, but the policy's MLLM is "
                f"{config.fingerprint()}; redo them with: {redo_command(root, config)}"
            )
        made_by, loads = info.get("weights"), weights_identity(config)
        if made_by != loads:
            raise AnnotationMismatchError(
                f"the annotations in {folder} were made by '{config.backend}' weights {made_by or '(unrecorded)'}, "
                f"but {config.model or 'its default checkpoint'} now holds weights {loads}; redo them with: "
                f"{redo_command(root, config)}"
            )
        records = {r["episode_index"]: r for r in _read_jsonl(folder / RECORDS_FILE)}
        embeddings_path = folder / EMBEDDINGS_FILE
        embeddings = load_file(str(embeddings_path)) if embeddings_path.exists() else {}
        if len(records) != info["episodes"]:
            raise ValueError(f"{folder} lists {len(records)} episodes but info.json says {info['episodes']}")
        return cls(folder, records, embeddings)

    def get(self, episode_index: int, task: str) -> AugmentedInstruction:
        record = self.records.get(episode_index)
        if record is None:
            raise KeyError(f"episode {episode_index} has no annotation in {self.folder}")
        if record["instruction"] != task:
            raise ValueError(
                f"episode {episode_index}'s task is {task!r} but its annotation was made for "
                f"{record['instruction']!r}: the dataset changed since; annotate it again with --overwrite=true"
            )
        return AugmentedInstruction.from_record(record, self.embeddings.get(_embedding_key(episode_index)))


@dataclass
class AnnotationReport:
    folder: Path
    episodes: int
    annotated: int
    fallbacks: int

    def summary(self) -> str:
        done = "nothing to do" if not self.annotated else f"annotated {self.annotated} episodes"
        return f"{self.folder}: {self.episodes} episodes, {done}, {self.fallbacks} fell back to the plain instruction"


def annotate_dataset(
    root: str | Path, config: MLLMConfig, *, overwrite: bool = False, backend: MLLMBackend | None = None
) -> AnnotationReport:
    """Annotate every episode of the dataset at `root` (this process's shard under `accelerate launch`)."""
    from accelerate import PartialState

    # On a machine without CUDA, `accelerate launch --multi_gpu --num_processes=N` starts N CPU processes
    # (torchrun), and only `cpu=True` makes them one gloo group (`--cpu` alone starts a single process).
    state = PartialState(cpu=not torch.cuda.is_available())
    root = Path(root)
    folder = annotations_dir(root, config)
    if (folder / INFO_FILE).exists() and not overwrite:
        store = AnnotationStore.load(root, config)
        return AnnotationReport(folder, len(store.records), 0, sum(r["fallback"] for r in store.records.values()))
    if overwrite and state.is_main_process and (folder / INFO_FILE).exists():
        shutil.rmtree(folder)
    state.wait_for_everyone()
    dataset = open_dataset(root)
    n_episodes = dataset.meta.total_episodes
    done = set(_part_records(folder))
    mine = [e for e in range(n_episodes) if e % state.num_processes == state.process_index and e not in done]
    annotated = 0
    if mine:
        backend = backend or make_backend(config)
        states = read_first_environment_states(root)
        part = folder / PARTS_DIR / f"part-{state.process_index}.jsonl"
        part.parent.mkdir(parents=True, exist_ok=True)
        _end_with_newline(part)
        rank = f" [rank {state.process_index}]" if state.num_processes > 1 else ""
        desc = f"annotating with '{config.backend}'{rank}"
        for episode in tqdm(mine, desc=desc, unit="ep", disable=not state.is_local_main_process):
            images, task = first_frame(dataset, episode)
            answer, error = ask_backend(backend, images, task, states.get(episode))
            if error is not None:
                logger.warning("OCI annotate fallback: episode %d: %s; keeping the plain instruction", episode, error)
            if answer.embedding is not None:
                _save_atomic(_embedding_path(folder, episode), answer.embedding)
            record = {
                "episode_index": episode,
                **answer.to_record(),
                "has_embedding": answer.embedding is not None,
                "fallback": error is not None,
                "error": error,
            }
            with part.open("a") as stream:
                stream.write(json.dumps(record) + "\n")
            annotated += 1
        backend.offload()
    state.wait_for_everyone()
    if state.is_main_process:
        _merge(folder, config, n_episodes)
    state.wait_for_everyone()
    store = AnnotationStore.load(root, config)
    return AnnotationReport(folder, n_episodes, annotated, sum(r["fallback"] for r in store.records.values()))


def ensure_annotations(root: str | Path, config: MLLMConfig) -> Path:
    """The dataset's annotations for `config`, made first when missing (what `lerobot-train` relies on)."""
    folder = annotations_dir(root, config)
    if (folder / INFO_FILE).exists():
        AnnotationStore.load(root, config)
        return folder
    logger.info("OCI: no '%s' annotations in %s yet; annotating every episode's first frame once", config.backend, root)
    logger.info(annotate_dataset(root, config).summary())
    return folder


def open_dataset(root: str | Path) -> LeRobotDataset:
    """A local LeRobot dataset by folder (the repo id is only a label here)."""
    root = Path(root)
    return LeRobotDataset(repo_id=f"local/{root.name}", root=root)


def first_frame(dataset: LeRobotDataset, episode: int) -> tuple[dict[str, np.ndarray], str]:
    """An episode's first-frame images (HWC uint8 by camera name) and its task, as a backend takes them."""
    item = dataset[int(dataset.meta.episodes["dataset_from_index"][episode])]
    prefix = "observation.images."
    images = {key.removeprefix(prefix): _to_uint8_hwc(value) for key, value in item.items() if key.startswith(prefix)}
    return images, item["task"]


def ask_backend(
    backend: MLLMBackend, images: dict[str, np.ndarray], task: str, environment_state: np.ndarray | None
) -> tuple[AugmentedInstruction, str | None]:
    """The backend's answer for one first frame, or the plain instruction and why, when the answer is unusable
    (unparseable, or the model failed at run time); a misconfiguration (`ValueError`) still raises."""
    try:
        return backend.augment(images, task, environment_state), None
    except (InstructionFormatError, RuntimeError) as error:
        return AugmentedInstruction.plain(task), str(error)


def _to_uint8_hwc(image: torch.Tensor) -> np.ndarray:
    return (image.float().clamp(0, 1) * 255).round().byte().permute(1, 2, 0).numpy()


def _embedding_key(episode: int) -> str:
    return f"episode_{episode:06d}"


def _embedding_path(folder: Path, episode: int) -> Path:
    return folder / PARTS_DIR / f"{_embedding_key(episode)}.safetensors"


def _save_atomic(path: Path, embedding: np.ndarray) -> None:
    tmp = path.with_suffix(".tmp")
    save_file({"embedding": np.ascontiguousarray(embedding, dtype=np.float32)}, str(tmp))
    tmp.replace(path)


def _read_jsonl(path: Path) -> list[dict]:
    """Every complete record; a line cut short by a killed process is skipped (its episode is redone)."""
    records = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            logger.warning("%s:%d is an incomplete record (interrupted run); its episode is redone", path, number)
    return records


def _end_with_newline(path: Path) -> None:
    """After a kill mid-line, start the next record on a fresh line so it is not glued to the broken one."""
    if path.exists() and path.stat().st_size and not path.read_bytes().endswith(b"\n"):
        with path.open("a") as stream:
            stream.write("\n")


def _part_records(folder: Path) -> dict[int, dict]:
    """Finished episodes of all parts (any earlier process count), those whose embedding is on disk."""
    records: dict[int, dict] = {}
    for part in sorted((folder / PARTS_DIR).glob("part-*.jsonl")):
        for record in _read_jsonl(part):
            if not record["has_embedding"] or _embedding_path(folder, record["episode_index"]).exists():
                records.setdefault(record["episode_index"], record)
    return records


def _merge(folder: Path, config: MLLMConfig, n_episodes: int) -> None:
    """Write the complete set from the parts (info.json last), then remove them; refuse to finish with an
    episode missing."""
    records = _part_records(folder)
    missing = sorted(set(range(n_episodes)) - set(records))
    if missing:
        raise RuntimeError(f"annotation finished with episodes {missing} missing in {folder}; run it again to resume")
    embeddings = {
        _embedding_key(e): load_file(str(_embedding_path(folder, e)))["embedding"]
        for e, record in records.items()
        if record["has_embedding"]
    }
    lines = [json.dumps(records[e]) for e in range(n_episodes)]
    (folder / RECORDS_FILE).write_text("\n".join(lines) + "\n")
    if embeddings:
        save_file(embeddings, str(folder / EMBEDDINGS_FILE))
    widths = {int(v.shape[-1]) for v in embeddings.values()}
    info = {
        "backend": config.backend,
        "fingerprint": config.fingerprint(),
        "weights": weights_identity(config),
        "episodes": n_episodes,
        "embedding_dim": widths.pop() if len(widths) == 1 else None,
        "fallbacks": sum(r["fallback"] for r in records.values()),
    }
    (folder / INFO_FILE).write_text(json.dumps(info, indent=1))
    shutil.rmtree(folder / PARTS_DIR)


@dataclass
class DatasetLocation:
    root: str


@dataclass
class AnnotateConfig:
    """`lerobot-oci annotate --dataset.root=DIR --mllm.backend=sim [--mllm.camera=left] [--overwrite=true]`."""

    dataset: DatasetLocation
    mllm: MLLMConfig = field(default_factory=MLLMConfig)
    overwrite: bool = False


TAKES_DRACCUS_FLAGS = True
"""`annotate` takes LeRobot-style dotted flags (`--mllm.backend=sim`), parsed by draccus, help included."""


def run(args: argparse.Namespace) -> int:
    config = draccus.parse(AnnotateConfig, args=args.flags)
    if config.mllm.backend == "none":
        print("annotate: --mllm.backend=none has nothing to annotate (the plain instruction is used)", file=sys.stderr)
        return 1
    try:
        report = annotate_dataset(config.dataset.root, config.mllm, overwrite=config.overwrite)
    except (FileNotFoundError, AnnotationMismatchError) as error:
        print(f"annotate: {error}", file=sys.stderr)
        return 1
    print(report.summary())
    return 0
