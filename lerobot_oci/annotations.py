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

import numpy as np
import torch
from lerobot.datasets import LeRobotDataset
from safetensors import SafetensorError
from safetensors.numpy import load_file, save_file
from tqdm import tqdm

from lerobot_oci.envs.kitchen.state import read_first_environment_states
from lerobot_oci.flags import parse_flags
from lerobot_oci.instruction import AugmentedInstruction
from lerobot_oci.mllm import MLLMBackend, MLLMConfig, make_backend, weights_identity
from lerobot_oci.mllm.answers import ask_backend

logger = logging.getLogger(__name__)

ANNOTATIONS_DIR = "meta/oci_annotations"
INFO_FILE = "info.json"
RECORDS_FILE = "annotations.jsonl"
EMBEDDINGS_FILE = "embeddings.safetensors"
PARTS_DIR = "parts"


class AnnotationMismatchError(ValueError):
    """Stored annotations cannot be used as they are: made by another backend, config or weights than the ones
    asked for, or their files are cut, missing or disagree with each other or with the dataset."""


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
        """The set, checked whole: a missing, cut or inconsistent file is one line naming it and the command that
        makes the set again, never an answer read wrong or a zero embedding in place of a lost one."""
        folder = annotations_dir(root, config)
        redo = redo_command(root, config)
        info_path = folder / INFO_FILE
        if not info_path.exists():
            raise FileNotFoundError(f"no complete '{config.backend}' annotations in {folder}; make them with: {redo}")
        info = _read_json(info_path, redo)
        if info.get("fingerprint") != config.fingerprint():
            raise AnnotationMismatchError(
                f"the annotations in {folder} were made with {info.get('fingerprint')}, but the policy's MLLM is "
                f"{config.fingerprint()}; redo them with: {redo}"
            )
        made_by, loads = info.get("weights"), weights_identity(config)
        if made_by != loads:
            raise AnnotationMismatchError(
                f"the annotations in {folder} were made by '{config.backend}' weights {made_by or '(unrecorded)'}, "
                f"but {config.model or 'its default checkpoint'} now holds weights {loads}; redo them with: {redo}"
            )
        records = _read_records(folder / RECORDS_FILE, redo)
        dataset_episodes = _read_json(Path(root) / "meta" / "info.json", redo).get("total_episodes")
        if set(records) != set(range(info["episodes"])) or info["episodes"] != dataset_episodes:
            raise AnnotationMismatchError(
                f"{folder / RECORDS_FILE} holds {len(records)} episodes, its info.json says {info['episodes']} and the "
                f"dataset has {dataset_episodes}; redo them with: {redo}"
            )
        embeddings = _read_embeddings(folder, records, info.get("embedding_dim"), redo)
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
            if not isinstance(task, str) or not task.strip():
                raise ValueError(f"episode {episode} of {root} has an empty task: OCI needs an instruction per episode")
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
    if not (root / "meta" / "info.json").is_file():  # else LeRobot would look it up on the Hub, making the folder
        raise FileNotFoundError(
            f"--dataset.root={root}: no LeRobot dataset there (meta/info.json is missing); give a dataset's folder "
            "or record one with `lerobot-oci record-kitchen`"
        )
    return LeRobotDataset(repo_id=f"local/{root.name}", root=root)


def first_frame(dataset: LeRobotDataset, episode: int) -> tuple[dict[str, np.ndarray], str]:
    """An episode's first-frame images (HWC uint8 by camera name) and its task, as a backend takes them."""
    item = dataset[int(dataset.meta.episodes["dataset_from_index"][episode])]
    prefix = "observation.images."
    images = {key.removeprefix(prefix): _to_uint8_hwc(value) for key, value in item.items() if key.startswith(prefix)}
    return images, item["task"]


def _read_json(path: Path, redo: str) -> dict:
    try:
        record = json.loads(path.read_text())
    except FileNotFoundError:
        raise FileNotFoundError(f"{path} is missing; make the annotations again with: {redo}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise AnnotationMismatchError(f"{path} is not valid JSON ({error}); redo it with: {redo}") from None
    if not isinstance(record, dict):
        raise AnnotationMismatchError(f"{path} is not a JSON object; redo it with: {redo}")
    return record


def _read_records(path: Path, redo: str) -> dict[int, dict]:
    """A finished set's records, every line whole (unlike the parts of a run in progress, nothing is redone)."""
    if not path.exists():
        raise FileNotFoundError(f"{path} is missing; make the annotations again with: {redo}")
    records = {}
    for number, line in enumerate(path.read_text().splitlines(), 1):
        try:
            record = json.loads(line)
            records[int(record["episode_index"])] = record
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            raise AnnotationMismatchError(
                f"{path}:{number} is not a whole annotation record; redo with: {redo}"
            ) from None
    return records


def _read_embeddings(folder: Path, records: dict[int, dict], width: int | None, redo: str) -> dict[str, np.ndarray]:
    """Every embedding a record says it has, of the set's width and finite."""
    wanted = {_embedding_key(e) for e, record in records.items() if record.get("has_embedding")}
    if not wanted:
        return {}
    path = folder / EMBEDDINGS_FILE
    try:
        embeddings = load_file(str(path))
    except FileNotFoundError:
        raise FileNotFoundError(
            f"{path} is missing ({len(wanted)} episodes have an embedding); redo with: {redo}"
        ) from None
    except (SafetensorError, OSError) as error:  # a cut or corrupt file
        raise AnnotationMismatchError(f"{path} cannot be read ({error}); redo with: {redo}") from None
    missing = sorted(wanted - embeddings.keys())
    wrong = sorted(k for k in wanted & embeddings.keys() if embeddings[k].shape[-1] != width)
    broken = sorted(k for k in wanted & embeddings.keys() if not np.isfinite(embeddings[k]).all())
    for problem, keys in (
        ("has no", missing),
        (f"has another width than {width} for", wrong),
        ("has non-finite values for", broken),
    ):
        if keys:
            raise AnnotationMismatchError(f"{path} {problem} {len(keys)} episodes ({keys[0]}, ...); redo with: {redo}")
    return embeddings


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

    def __post_init__(self) -> None:
        self.mllm.resolve_backend(augments=True)


TAKES_DRACCUS_FLAGS = True
"""`annotate` takes LeRobot-style dotted flags (`--mllm.backend=sim`), parsed by draccus, help included."""


def run(args: argparse.Namespace) -> int:
    config = parse_flags(AnnotateConfig, args.flags, "annotate")
    if config.mllm.backend == "none":
        print("annotate: --mllm.backend=none has nothing to annotate (the plain instruction is used)", file=sys.stderr)
        return 1
    try:
        report = annotate_dataset(config.dataset.root, config.mllm, overwrite=config.overwrite)
    except (FileNotFoundError, ValueError) as error:  # our one-line messages (mismatch, misconfiguration)
        print(f"annotate: {error}", file=sys.stderr)
        return 1
    print(report.summary())
    return 0
