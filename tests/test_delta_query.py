"""The backported chunk query (LeRobot PR #4314): the same action chunks and padding as the definition, read
without decoding the images of the chunk's rows, installed by the entry module LeRobot's CLIs import and in
the spawned processes a dataset is pickled to (LeRobot's data-loader workers)."""

from __future__ import annotations

import pickle
import subprocess
import sys

import pandas as pd
import pytest
import torch
from conftest import make_lerobot_dataset
from datasets.features.image import Image
from lerobot.datasets import LeRobotDataset
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.utils.constants import ACTION

from lerobot_oci.data.delta_query import install_column_delta_queries

FPS, N_EPISODES, N_FRAMES, CHUNK = 10, 2, 6, 4  # a chunk of 4 runs past the end of a 6-frame episode


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("chunks") / "dataset"
    make_lerobot_dataset(root, n_episodes=N_EPISODES, n_frames=N_FRAMES)
    return root


@pytest.fixture(params=[None, [1]], ids=["every episode", "the second episode only"])
def chunked(dataset_root, monkeypatch, request):
    """The dataset as a chunked policy's training loads it, with the backport installed for this test only;
    also as `--dataset.episodes` selects a part of it (a 10-demo cell), where rows are renumbered."""
    monkeypatch.setattr(DatasetReader, "_query_hf_dataset", DatasetReader._query_hf_dataset)
    monkeypatch.setattr(DatasetReader, "__reduce_ex__", DatasetReader.__reduce_ex__)
    assert install_column_delta_queries()
    chunk = {ACTION: [d / FPS for d in range(CHUNK)]}
    return LeRobotDataset("local/oci_tiny", root=dataset_root, episodes=request.param, delta_timestamps=chunk)


def test_chunks_and_padding_are_the_recorded_actions_of_the_next_frames(chunked, dataset_root):
    frames = pd.concat(pd.read_parquet(path) for path in sorted((dataset_root / "data").rglob("*.parquet")))
    for index in range(len(chunked)):
        item = chunked[index]
        episode = frames[frames.episode_index == item["episode_index"].item()].sort_values("frame_index")
        frame = item["frame_index"].item()
        # the definition: the actions of frames t .. t+CHUNK-1, the episode's last one repeated past its end
        rows = [min(frame + d, N_FRAMES - 1) for d in range(CHUNK)]
        expected = torch.tensor([list(episode.iloc[row][ACTION]) for row in rows], dtype=torch.float32)
        torch.testing.assert_close(item[ACTION], expected, rtol=0, atol=0)
        assert item[f"{ACTION}_is_pad"].tolist() == [frame + d >= N_FRAMES for d in range(CHUNK)]


def test_a_chunk_decodes_only_its_own_frames_images(chunked, monkeypatch):
    decoded = []
    decode = Image.decode_example
    monkeypatch.setattr(Image, "decode_example", lambda self, *a, **k: decoded.append(1) or decode(self, *a, **k))
    for index in range(N_FRAMES):
        chunked[index]
    assert len(decoded) == N_FRAMES * 2, "one decode per camera and sample, none for the chunk's rows"


def test_a_spawned_worker_that_unpickles_the_dataset_reads_through_it_too(chunked):
    # What a spawned data-loader worker does: a fresh interpreter, no plugin imported, the dataset by pickle.
    worker = (
        "import pickle, sys\n"
        "dataset = pickle.load(sys.stdin.buffer)\n"
        "from lerobot.datasets.dataset_reader import DatasetReader\n"
        "print(DatasetReader._query_hf_dataset.__module__)\n"
        "print(dataset[4]['action'].tolist())"
    )
    result = subprocess.run(
        [sys.executable, "-c", worker], input=pickle.dumps(chunked), capture_output=True, check=True
    )
    module, chunk = result.stdout.decode().splitlines()[-2:]
    assert module == "lerobot_oci.data.delta_query"
    assert chunk == str(chunked[4][ACTION].tolist())


def test_it_stays_out_of_a_lerobot_that_reads_columns_itself(monkeypatch):
    original = DatasetReader._query_hf_dataset
    monkeypatch.setattr(DatasetReader, "_column_view", lambda self, key: None, raising=False)
    monkeypatch.setattr(DatasetReader, "_query_hf_dataset", original)
    assert not install_column_delta_queries()
    assert DatasetReader._query_hf_dataset is original


def test_the_entry_module_lerobot_imports_installs_it():
    probe = (
        "import lerobot_policy_oci\n"
        "from lerobot.datasets.dataset_reader import DatasetReader\n"
        "from lerobot_oci.data.delta_query import query_hf_dataset\n"
        "print(DatasetReader._query_hf_dataset is query_hf_dataset)"
    )
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "True"
