"""Action chunks read without decoding the images of every chunk row: a backport of LeRobot PR #4314.

LeRobot 0.6.1 answers a `delta_timestamps` query (the 10 future actions of a chunked policy) with
`hf_dataset[key][rows]`. Its datasets carry a custom transform (`hf_transform_to_torch`), and since datasets 4.4
a custom transform turns that column read into a read of whole rows, so every chunk row's embedded camera PNG is
decoded and thrown away: 7.5 ms a sample against 1.0 ms without chunks on a Kitchen recording, which made a
chunked training cell data-bound on two cores. LeRobot 0.7 reads each key through a cached single-column view
(`DatasetReader._column_view`); this module gives 0.6.1's reader the same, with identical outputs (the
transform is column-wise). It does nothing on a LeRobot that has the fix, so it can go when the pin moves.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import datasets
import torch
from lerobot.datasets.dataset_reader import DatasetReader

CACHE = "_oci_column_views"
"""The reader attribute that holds its `ColumnViews` (left out when the reader is pickled)."""


@dataclass
class ColumnViews:
    """A reader's single-column views, valid while its `hf_dataset` and that dataset's transform stay the same."""

    source: datasets.Dataset
    transform: object
    views: dict[str, datasets.Dataset] = field(default_factory=dict)


def _column_view(reader: DatasetReader, key: str) -> datasets.Dataset:
    """`reader.hf_dataset` projected on `key` (zero-copy; the transform comes along), cached on the reader."""
    hf_dataset = reader.hf_dataset
    transform = hf_dataset.format["format_kwargs"].get("transform")
    cache = reader.__dict__.get(CACHE)
    if cache is None or cache.source is not hf_dataset or cache.transform is not transform:
        cache = ColumnViews(hf_dataset, transform)
        setattr(reader, CACHE, cache)
    if key not in cache.views:
        cache.views[key] = hf_dataset.select_columns(key)
    return cache.views[key]


def query_hf_dataset(reader: DatasetReader, query_indices: dict[str, list[int]]) -> dict:
    """LeRobot 0.6.1's `DatasetReader._query_hf_dataset` (same keys, rows and tensors), one column read per key."""
    result: dict = {}
    for key, q_idx in query_indices.items():
        if key in reader._meta.video_keys:
            continue  # video frames are decoded from the videos, by timestamp
        relative_indices = (
            q_idx
            if reader._absolute_to_relative_idx is None
            else [reader._absolute_to_relative_idx[idx] for idx in q_idx]
        )
        result[key] = torch.stack(_column_view(reader, key)[relative_indices][key])
    return result


def _restored_reader() -> DatasetReader:
    """An empty reader for pickle to fill, in a process that unpickles one: LeRobot's data-loader workers are
    spawned (`--dataloader_multiprocessing_context=spawn`, its default) and import nothing of the plugin, so
    the single-column query is installed there as the dataset arrives."""
    install_column_delta_queries()
    return DatasetReader.__new__(DatasetReader)


def _reduce_reader(reader: DatasetReader, protocol: int) -> tuple:
    """Pickle a reader as its attributes, restored by `_restored_reader` (the column views are rebuilt there)."""
    return _restored_reader, (), {k: v for k, v in reader.__dict__.items() if k != CACHE}


def install_column_delta_queries() -> bool:
    """Give LeRobot's dataset reader the single-column delta query, in this process and in every process a
    reader is pickled to, unless its own version already has one. Returns whether it is installed."""
    if hasattr(DatasetReader, "_column_view"):  # LeRobot >= 0.7 reads delta keys column by column itself
        return False
    DatasetReader._query_hf_dataset = query_hf_dataset
    DatasetReader.__reduce_ex__ = _reduce_reader
    return True
