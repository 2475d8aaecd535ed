"""`examples/probe_position_information.py` finds position information in the actions when it is there, and
only then."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pandas as pd

PROBE = Path(__file__).parents[1] / "examples" / "probe_position_information.py"


def _probe():
    spec = importlib.util.spec_from_file_location("probe_position_information", PROBE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _dataset(root: Path, action_follows_offset: bool, episodes: int = 20, steps: int = 30) -> Path:
    """A recorded-dataset look-alike: one task, a random kitchen offset per episode, a state drifting in time."""
    rng = np.random.default_rng(0)
    rows, records = [], []
    for episode in range(episodes):
        offset = rng.uniform(-0.05, 0.05, size=2)
        for step in range(steps):
            state = rng.normal(size=9).astype(np.float32)
            action = np.full(9, np.tanh(state[0]), dtype=np.float32)
            if action_follows_offset:
                action += np.float32(20 * offset[0])  # the demonstrator aims at the moved handle
            rows.append({"observation.state": state, "action": action, "frame_index": step, "episode_index": episode})
        records.append({"episode_index": episode, "task": "microwave", "kitchen_offset": [*offset, 0.0]})
    (root / "data" / "chunk-000").mkdir(parents=True)
    (root / "meta").mkdir()
    pd.DataFrame(rows).to_parquet(root / "data" / "chunk-000" / "file-000.parquet")
    (root / "meta" / "kitchen_recording.json").write_text(json.dumps({"episodes": records}))
    return root


def test_the_probe_credits_the_offset_only_when_the_actions_depend_on_it(tmp_path):
    probe = _probe()
    moved = probe.probe_task(*probe.load_frames(_dataset(tmp_path / "aims", True)), "microwave")
    blind = probe.probe_task(*probe.load_frames(_dataset(tmp_path / "ignores", False)), "microwave")
    # Offsets uniform in +-5 cm give 20 x offset a variance of 0.33 against tanh(N(0,1))'s 0.39: the offset
    # carries almost half of the first kind's action, none of the second's.
    assert moved["r2_state_and_offset"] - moved["r2_state"] > 0.3
    assert moved["approach_r2_state_and_offset"] - moved["approach_r2_state"] > 0.3
    assert abs(blind["r2_state_and_offset"] - blind["r2_state"]) < 0.05
    assert moved["episodes"] == blind["episodes"] == 20
