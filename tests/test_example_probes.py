"""The example probes measure what they say: `probe_position_information.py` finds position information in the
actions when it is there, and only then, and scores the demonstrator's box sensitivity; `probe_rollout_failures.py`
sorts failures by how far the joint got; `probe_long_tasks.py` records the demonstrations with the remedy it is
given, in the layout it is given; `probe_offset_success.py` finds the offsets lerobot-eval's episodes start with
and splits their outcomes by them; `report_probes.py` reports probe cells together only when they compare;
`probe_more_episodes.py` evaluates a cell further from the seed after its last episode and pairs the rows;
`pair_records.py` pairs two sets of records episode by episode, each record with the other set's of its seed;
`probe_embedding_swap.py` swaps each frame's embedding with one of its own task from another episode only."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

EXAMPLES = Path(__file__).parents[1] / "examples"


def _example(name: str):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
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
    probe = _example("probe_position_information")
    moved = probe.probe_task(*probe.load_frames(_dataset(tmp_path / "aims", True)), "microwave")
    blind = probe.probe_task(*probe.load_frames(_dataset(tmp_path / "ignores", False)), "microwave")
    # Offsets uniform in +-5 cm give 20 x offset a variance of 0.33 against tanh(N(0,1))'s 0.39: the offset
    # carries almost half of the first kind's action, none of the second's.
    assert moved["r2_state_and_offset"] - moved["r2_state"] > 0.3
    assert moved["approach_r2_state_and_offset"] - moved["approach_r2_state"] > 0.3
    assert abs(blind["r2_state_and_offset"] - blind["r2_state"]) < 0.05
    assert moved["episodes"] == blind["episodes"] == 20
    step_0 = moved["approach_linear_by_step"][0]
    assert step_0["steps"] == [0, 0] and step_0["r2_state_and_offset"] - step_0["r2_state"] > 0.3


def test_the_demonstrators_box_sensitivity_follows_its_response_to_the_offset_and_the_camera(tmp_path):
    # Every approach action is 0.5 state_0 + 20 offset_x (m) on all 9 joints; the box centre moves 0.5 per m of
    # offset on both axes. A box shift of 0.01 in x and y is then an offset of (2, 2) cm, which moves each
    # action by 20 x 0.02 = 0.4, or 0.2 in units of the action's std of 2: |(0.2,) * 9| = 0.6 per frame.
    probe = _example("probe_position_information")
    rng = np.random.default_rng(0)
    rows, records = [], []
    for episode in range(20):
        offset = rng.uniform(-0.05, 0.05, size=2)
        centre = 0.5 + 0.5 * offset
        for step in range(10):
            state = rng.normal(size=9).astype(np.float32)
            action = np.full(9, 0.5 * state[0] + 20 * offset[0], dtype=np.float32)
            rows.append({"observation.state": state, "action": action, "frame_index": step, "episode_index": episode})
        box = [*(centre - 0.05), *(centre + 0.05)]
        records.append({"episode_index": episode, "task": "microwave", "kitchen_offset": [*offset, 0.0]})
        records[-1]["first_boxes"] = {"left": {"microwave": box}}
    frames = pd.DataFrame(rows)
    episodes = {r["episode_index"]: r for r in records}
    figures = probe.demonstrator_box_sensitivity(frames, episodes, np.full(9, 2.0), shift=0.01)
    normalised = np.stack(frames["action"].to_numpy()) / 2.0
    first = normalised[frames["frame_index"].to_numpy() == 0]
    assert figures["tasks"]["microwave"]["offset_cm"] == pytest.approx([2.0, 2.0])
    # Each over the spread of its own frames' actions, as the policy's figure is.
    assert figures["approach"] == pytest.approx(0.6 / np.sqrt(9 * normalised.var(0).mean()), rel=1e-2)
    assert figures["step_0"] == pytest.approx(0.6 / np.sqrt(9 * first.var(0).mean()), rel=1e-2)


def test_failures_are_sorted_into_never_moved_and_stopped_short():
    probe = _example("probe_rollout_failures")
    # The microwave opens towards -0.70 rad: from a start of -0.10, -0.40 is half way and -0.70 is success.
    assert probe.progress(-0.40, start=-0.10, threshold=-0.70) == pytest.approx(0.5)
    assert probe.progress(-0.70, start=-0.10, threshold=-0.70) == 1.0
    assert probe.first_move([0.0, 0.04, 0.06, 0.5]) == 2, "moved once past 5 % of the way"
    assert probe.first_move([0.0, 0.01]) is None
    # The expert's gripper ends 5 cm from the handle's site; one failure let go (60 cm away), one holds it.
    ends = [0.05, 0.3, 0.6, 0.06]
    rows = [
        {"success": True, "max_progress": 1.0, "first_move": 12, "expert_first_move": 13, "steps": 40},
        {"success": False, "max_progress": 0.01, "first_move": None, "expert_first_move": 14, "steps": 80},
        {"success": False, "max_progress": 0.9, "first_move": 15, "expert_first_move": 13, "steps": 80},
        {"success": False, "max_progress": 0.6, "first_move": 13, "expert_first_move": 13, "steps": 80},
        {"success": True, "max_progress": 1.0, "first_move": 20, "expert_first_move": 13, "steps": 62},
        {"success": False, "max_progress": 0.3, "first_move": 14, "expert_first_move": 13, "steps": 80},
    ]
    # The one that let go closed its fingers on nothing (1 mm apart); the one holding keeps them 3 cm apart; the
    # last ends at the handle with its fingers open (4 cm), so it holds nothing either.
    fingers = [0.03, 0.04, 0.001, 0.03, 0.03, 0.04]
    for row, end, opening in zip(rows, [*ends, 0.05, 0.05], fingers, strict=True):
        row.update(gap_to_handle_at_end=end, expert_gap_to_handle_at_end=0.05, finger_opening_at_end=opening)
    # Run for 80 steps where the task's own horizon is 50: the success at step 62 came only after it.
    assert probe.summary(rows, horizon=50) == {
        "episodes": 6,
        "successes": 2,
        "successes_after_the_horizon": 1,
        "never_moved": 1,
        "moved_and_stopped_short": 3,
        "stopped_short_holding_the_handle": 1,
        "stopped_short_fingers_closed_on_nothing": 1,
        "stopped_short_fingers_open": 1,
        "stopped_short_progress": [0.3, 0.6, 0.9],
        "first_move_delay_vs_expert": [-1, 0, 1, 2, 7],
    }


def test_the_long_task_probe_records_its_tasks_with_the_action_noise_and_slips_it_is_given(tmp_path, monkeypatch):
    from lerobot_oci.benchmark.runner import Layout, plan, record_datasets
    from lerobot_oci.data import record_kitchen

    probe = _example("probe_long_tasks")
    argv = ["--out", str(tmp_path), "--action-noise", "0.05", "--slip-rate", "0.5", "--tasks", "microwave"]
    args = probe.parse_args(argv)
    recorded = []

    def record(root, **settings):
        root.mkdir(parents=True)
        recorded.append(settings)

    monkeypatch.setattr(record_kitchen, "record_kitchen", record)
    record_datasets(probe.probe_budget(args), Layout(tmp_path), workers=2)
    settings = [(s["tasks"], s["action_noise"], s["slip_rate"], s["episodes_per_task"]) for s in recorded]
    assert settings == [("microwave", 0.05, 0.5, 25)]
    assert [c.key for c in plan(probe.probe_budget(args))] == ["plain-none-fixed-left-25demos-seed0"]


def test_the_long_task_probe_trains_one_cell_per_seed_with_the_data_workers_it_is_given(tmp_path, monkeypatch):
    from lerobot_oci.benchmark.cells import train_command
    from lerobot_oci.benchmark.runner import plan

    probe = _example("probe_long_tasks")
    argv = ["--out", str(tmp_path), "--seed", "0", "1", "--workers", "2", "--data-workers", "0"]
    budget = probe.probe_budget(probe.parse_args(argv))
    cells = plan(budget)
    assert [c.key for c in cells] == ["plain-none-fixed-left-25demos-seed0", "plain-none-fixed-left-25demos-seed1"]
    command = train_command(cells[1], budget, tmp_path / "data", tmp_path / "run", "cpu", 100, 50)
    assert "--seed=1" in command and "--num_workers=0" in command
    # `--workers` reaches the runner, which runs that many cells at once.
    runs = []
    monkeypatch.setattr(probe, "benchmark", lambda budget, out, **options: runs.append(options) or {"cells": []})
    monkeypatch.setattr(sys, "argv", ["probe_long_tasks.py", *argv])
    probe.main()
    assert runs == [{"measure": False, "workers": 2}]
    # Without the options a probe is one cell of the standard budget's data loading, as before.
    default = probe.probe_budget(probe.parse_args(["--out", str(tmp_path)]))
    assert default.seeds == (0,) and default.num_workers == probe.BUDGETS["standard"].num_workers


def test_the_long_task_probe_records_and_evaluates_the_far_layout_at_its_own_noise(tmp_path, monkeypatch):
    from lerobot_oci.benchmark.cells import eval_command
    from lerobot_oci.benchmark.runner import Layout, plan, record_datasets
    from lerobot_oci.data import record_kitchen

    probe = _example("probe_long_tasks")
    budget = probe.probe_budget(probe.parse_args(["--out", str(tmp_path), "--layout", "far", "--variant", "oci"]))
    recorded = []

    def record(root, **settings):
        root.mkdir(parents=True)
        recorded.append((root.name, settings["layout_noise"]))

    monkeypatch.setattr(record_kitchen, "record_kitchen", record)
    record_datasets(budget, Layout(tmp_path), workers=2)
    # The "moved" layout is layout_noise 0.05; "far" doubles it, in the recording and in evaluation alike.
    assert recorded == [("kitchen-far-left", 0.10)]
    [cell] = plan(budget)
    assert "--env.layout_noise=0.1" in eval_command(cell, budget, tmp_path / "ckpt", tmp_path / "eval", "cpu")


def test_the_offset_probe_draws_the_offsets_lerobot_eval_starts_its_episodes_with():
    # lerobot-eval resets a task's vector env with seeds eval_seed + batch * n_envs + i; the probe must find the
    # same kitchen offsets by resetting one env with eval_seed + episode.
    from lerobot_oci.envs.kitchen.config import KitchenEnvConfig

    probe = _example("probe_offset_success")
    config = KitchenEnvConfig(task="microwave", split_tasks=True, camera_views="left", image_size=32, layout_noise=0.05)
    vector = config.create_envs(n_envs=2)["microwave"][0]
    try:
        vector.reset(seed=[10_000_002, 10_000_003])
        drawn = np.array([env.unwrapped.kitchen_offset[:2] for env in vector.envs])
    finally:
        vector.close()
    starts = probe.evaluation_starts("microwave", 0.05, first_seed=10_000_000, episodes=4, image_size=32)
    offsets = np.array([offset for offset, _ in starts])
    np.testing.assert_array_equal(offsets[2:], drawn)
    assert starts[0][1]["left"].shape == (32, 32, 3)  # the first frame the MLLM is asked about
    assert np.abs(offsets).max() > 0.001  # the layout moved


def test_the_offset_probe_splits_success_and_pairs_episodes_by_the_halves_it_is_given():
    probe = _example("probe_offset_success")
    far = {"microwave": np.array([False, False, True, True])}
    # Seed 0 fails only the far starts, seed 1 every start: near 2 of 4, far 0 of 4. Keys as the benchmark's
    # paired outcomes: (view, training seed, evaluation seed, task, index).
    row = {("left", 0, 10**7, "microwave", i): not far["microwave"][i] for i in range(4)} | {
        ("left", 1, 10**7, "microwave", i): False for i in range(4)
    }
    reference = {("left", 0, 10**7, "microwave", i): True for i in range(4)}  # one seed only, every start won
    near_half = lambda task, i: not far[task][i]  # noqa: E731
    assert probe.success_where(row, near_half) == (50.0, 25.0, 4)
    assert probe.success_where(row, lambda task, i: far[task][i])[:1] == (0.0,)
    # Paired only over the seed both ran: near 0 / 0, far 0 / 2 (sign test of 0 / 2: p = 0.5).
    assert probe.paired_where(row, reference, near_half) == (0, 0, 1.0)
    assert probe.paired_where(row, reference, lambda task, i: far[task][i]) == (0, 2, 0.5)


def test_the_offset_probe_counts_a_start_as_new_only_when_no_training_episode_of_its_task_had_its_words():
    from lerobot_oci.instruction import AugmentedInstruction, GroundedObject

    probe = _example("probe_offset_success")
    instruction = "open the microwave"

    def augmented(direction: str) -> AugmentedInstruction:
        grounded = GroundedObject("microwave", (0.1, 0.1, 0.2, 0.2), direction)
        return AugmentedInstruction(instruction, [grounded], robot_box=(0.4, 0.4, 0.6, 0.6))

    # Training episodes 0-1 are the microwave's ("left", "top"), episode 2 another task's ("right").
    trained = {
        e: {"task": task, "instruction": instruction} for e, task in enumerate(["microwave"] * 2 + ["slide_cabinet"])
    }
    annotated = {0: "left", 1: "top", 2: "right"}

    class Store:  # the annotation store's lookup: episode -> what the MLLM said of its first frame
        def get(self, episode, _instruction):
            return augmented(annotated[episode])

    class Backend:  # each evaluation start's frames carry the direction the MLLM would say for them
        def augment(self, frames, _instruction):
            return augmented(frames)

    starts = [(None, "left"), (None, "right"), (None, "bottom")]
    # "left" was seen for the microwave; "right" only for another task; "bottom" never.
    assert probe.words_changed(starts, "microwave", trained, Store(), Backend()) == [False, True, True]


FAR_RECORDS = sorted((EXAMPLES / "results" / "probe_long_tasks").glob("*_far5-seed[01].json"))


def test_the_probe_report_pools_the_seeds_and_pairs_oci_with_plain_episode_by_episode(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))  # the report reads each record's settings with the probe's parser
    out = _example("report_probes").main(["--out", str(tmp_path), *map(str, FAR_RECORDS)])
    records = {(r["cell"]["variant"], r["cell"]["seed"]): r for r in map(json.loads, map(Path.read_text, FAR_RECORDS))}
    assert len(records) == 4, "seeds 0 and 1 of both rows"

    def outcomes(variant: str) -> list[bool]:
        tasks = [task for seed in (0, 1) for task in records[variant, seed]["per_task"].values()]
        return [ok for task in tasks for ok in task["successes"]]

    oci, plain = outcomes("oci"), outcomes("plain")
    rows = json.loads((out / "results.json").read_text())["rows"]
    assert rows["plain"]["columns"]["far/25"]["mean"] == pytest.approx(100 * sum(plain) / len(plain))
    assert rows["oci[tiny]"]["columns"]["far/25"]["seeds"] == [0, 1]
    won = sum(o and not p for o, p in zip(oci, plain, strict=True))
    lost = sum(p and not o for o, p in zip(oci, plain, strict=True))
    assert f"| OCI (`tiny`) | {won} / {lost} (p = " in (out / "results.md").read_text()


def test_the_probe_report_holds_the_seeds_of_the_records_it_is_given_not_of_their_commands(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    given = []
    for path in FAR_RECORDS:  # as if each seed came from one probe run that named three seeds
        record = json.loads(path.read_text())
        record["code"]["command"] += " --seed 0 1 2"
        given.append(tmp_path / path.name)
        given[-1].write_text(json.dumps(record))
    out = _example("report_probes").main(["--out", str(tmp_path / "report"), *map(str, given)])
    assert json.loads((out / "results.json").read_text())["budget"]["seeds"] == [0, 1]
    assert "seeds so far" not in (out / "results.md").read_text(), "every seed the report holds has run"


def test_the_probe_report_refuses_records_run_with_other_settings(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    moved = json.loads(FAR_RECORDS[0].read_text())
    moved["code"]["command"] = moved["code"]["command"].replace("--layout far", "--layout moved")
    odd = tmp_path / "moved.json"
    odd.write_text(json.dumps(moved))
    with pytest.raises(SystemExit, match=r"moved\.json was run with other settings"):
        _example("report_probes").main(["--out", str(tmp_path / "report"), str(FAR_RECORDS[1]), str(odd)])


def test_the_probe_report_refuses_a_record_that_names_no_probe_command(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    record = json.loads(FAR_RECORDS[0].read_text())
    del record["code"]
    bare = tmp_path / "bare.json"
    bare.write_text(json.dumps(record))
    with pytest.raises(SystemExit, match=r"bare\.json was not made by examples/probe_long_tasks\.py"):
        _example("report_probes").main(["--out", str(tmp_path / "report"), str(bare)])


def test_the_probe_report_names_a_record_whose_command_the_probe_no_longer_reads(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    record = json.loads(FAR_RECORDS[0].read_text())
    record["code"]["command"] += " --a-flag-the-probe-dropped 1"
    old = tmp_path / "old.json"
    old.write_text(json.dumps(record))
    with pytest.raises(SystemExit, match=r"old\.json's probe command does not parse"):
        _example("report_probes").main(["--out", str(tmp_path / "report"), str(old)])


def _extendable(tmp_path: Path, source: Path, recording_seeds: list[int]) -> tuple[Path, dict]:
    """A copy of a far record whose checkpoint and training data exist under tmp_path."""
    record = json.loads(source.read_text())
    checkpoint = tmp_path / record["key"] / "pretrained_model"
    checkpoint.mkdir(parents=True)
    (checkpoint / "config.json").write_text("{}")
    data = tmp_path / "data" / "kitchen-far-left"
    (data / "meta").mkdir(parents=True, exist_ok=True)
    (data / "meta" / "kitchen_recording.json").write_text(
        json.dumps({"episodes": [{"seed": s} for s in recording_seeds], "rejected_seeds": {}})
    )
    record["checkpoint"] = str(checkpoint)
    record["commands"]["train"] = f"lerobot-train --dataset.root={data} --steps=1"
    path = tmp_path / f"{record['key']}.json"
    path.write_text(json.dumps(record))
    return path, record


def test_more_episodes_continue_from_the_seed_after_the_records_last_and_append_to_it(tmp_path, monkeypatch):
    from lerobot_oci.benchmark.cells import EVAL_SEED

    monkeypatch.syspath_prepend(str(EXAMPLES))
    more = _example("probe_more_episodes")
    path, record = _extendable(tmp_path, FAR_RECORDS[0], recording_seeds=[0, 1])
    commands = []

    def evaluate(command, log, threads):  # lerobot-eval's eval_info.json: every new episode fails but the first
        commands.append(command)
        output = Path(next(a for a in command if a.startswith("--output_dir=")).split("=", 1)[1])
        output.mkdir(parents=True)
        per_task = [{"task_group": t, "metrics": {"successes": [True, False, False]}} for t in record["per_task"]]
        (output / "eval_info.json").write_text(json.dumps({"per_task": per_task}))
        return ""

    monkeypatch.setattr("lerobot_oci.benchmark.runner.run_logged", evaluate)
    extended = more.extend(path, record, 3, tmp_path / "out")
    [command] = commands
    # lerobot-eval seeds a task's episode i with seed + i: the record's 20 episodes were seeds 10^7 .. 10^7 + 19.
    assert f"--seed={EVAL_SEED + 20}" in command and "--eval.n_episodes=3" in command
    for task, result in record["per_task"].items():
        assert extended["per_task"][task]["successes"] == result["successes"] + [True, False, False]
    old = sum(sum(t["successes"]) for t in record["per_task"].values())
    assert extended["success_rate"] == pytest.approx((old + 5) / 115)
    assert extended["eval_seed"] == EVAL_SEED and extended["more_episodes"]["first_seed"] == EVAL_SEED + 20
    assert json.loads((tmp_path / "out" / "cells" / f"{record['key']}.json").read_text()) == extended


def test_a_failed_evaluation_is_named_in_one_line_and_the_other_records_are_kept(tmp_path, monkeypatch):
    from lerobot_oci.benchmark.runner import CellFailed

    monkeypatch.syspath_prepend(str(EXAMPLES))
    more = _example("probe_more_episodes")
    (broken, _), (fine, kept) = (_extendable(tmp_path, source, [0]) for source in FAR_RECORDS[:2])

    def evaluate(command, log, threads):
        if "seed0" in " ".join(command):
            raise CellFailed(f"lerobot-eval failed ({log}):\nTraceback ... MuJoCo error")
        output = Path(next(a for a in command if a.startswith("--output_dir=")).split("=", 1)[1])
        output.mkdir(parents=True)
        per_task = [{"task_group": t, "metrics": {"successes": [True]}} for t in kept["per_task"]]
        (output / "eval_info.json").write_text(json.dumps({"per_task": per_task}))

    monkeypatch.setattr("lerobot_oci.benchmark.runner.run_logged", evaluate)
    argv = ["--out", str(tmp_path / "out"), "--episodes", "1", "--workers", "1", "--extend", str(broken), str(fine)]
    named = r"1 evaluation\(s\) failed .*\n.*seed0: lerobot-eval failed \(.*eval\.log\):$"  # the cell and its log
    with pytest.raises(SystemExit, match=named):
        more.main(argv)
    assert (tmp_path / "out" / "cells" / f"{kept['key']}.json").exists()


def test_more_episodes_refuse_seeds_the_training_data_was_recorded_from(tmp_path, monkeypatch):
    from lerobot_oci.benchmark.cells import EVAL_SEED

    monkeypatch.syspath_prepend(str(EXAMPLES))
    more = _example("probe_more_episodes")
    path, record = _extendable(tmp_path, FAR_RECORDS[0], recording_seeds=[EVAL_SEED + 21])

    def never(*args, **kwargs):
        pytest.fail("evaluated on a recording seed")

    monkeypatch.setattr("lerobot_oci.benchmark.runner.run_logged", never)
    with pytest.raises(ValueError, match="include 1 recording seeds"):
        more.extend(path, record, 3, tmp_path / "out")


def test_more_episodes_name_a_record_whose_checkpoint_is_not_here(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    more = _example("probe_more_episodes")
    record = json.loads(FAR_RECORDS[0].read_text())
    record["checkpoint"] = str(tmp_path / "gone")
    with pytest.raises(SystemExit, match=r"checkpoint .*gone is not on this machine; give it with --keep"):
        more.check_extendable(FAR_RECORDS[0], record, 3, tmp_path / "out")


def test_the_more_episodes_report_pairs_a_longer_record_with_plain_only_on_the_episodes_both_ran(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    records = {(r["cell"]["variant"], r["cell"]["seed"]): r for r in map(json.loads, map(Path.read_text, FAR_RECORDS))}
    for task in records["oci", 1]["per_task"].values():  # as if OCI's seed 1 had been evaluated on 3 more episodes
        task["successes"] += [True, True, True]
    paths = [tmp_path / f"{variant}{seed}.json" for variant, seed in records]
    for path, record in zip(paths, records.values(), strict=True):
        path.write_text(json.dumps(record))
    out = _example("probe_more_episodes").main(["--out", str(tmp_path / "out"), "--keep", *map(str, paths)])

    def pairs(task: str) -> tuple[int, int]:  # plain's 20 episodes a task and seed against OCI's first 20
        outcomes = [
            (o, p)
            for seed in (0, 1)
            for o, p in zip(
                records["oci", seed]["per_task"][task]["successes"][:20],
                records["plain", seed]["per_task"][task]["successes"],
                strict=True,
            )
        ]
        return sum(o and not p for o, p in outcomes), sum(p and not o for o, p in outcomes)

    oci = json.loads((out / "results.json").read_text())["rows"]["oci[tiny]"]["columns"]["far/25"]
    tasks = list(records["oci", 0]["per_task"])
    assert oci["n_episodes"] == 2 * 20 * len(tasks) + 3 * len(tasks), "OCI's mean pools every episode it ran"
    assert oci["paired"]["plain"]["pairs"] == 2 * 20 * len(tasks)
    for task in tasks:
        got = oci["paired"]["plain"]["per_task"][task]
        assert (got["wins"], got["losses"]) == pairs(task), task
    assert (oci["paired"]["plain"]["wins"], oci["paired"]["plain"]["losses"]) == tuple(
        map(sum, zip(*map(pairs, tasks), strict=True))
    )
    assert "20 to 23 evaluation episodes per task" in (out / "results.md").read_text()
    assert (out / "results.png").read_bytes().startswith(b"\x89PNG")


FIXED_128 = {"layout_noise": "0.0", "image_size": "128"}


def _cell_record(path: Path, seed: int, per_task: dict[str, list[bool]], env: dict[str, str] = FIXED_128) -> Path:
    """A finished cell's record as the runner writes it, with the outcomes and the `--env.*` flags it is given."""
    cell = {"variant": "plain", "backend": None, "layout": "fixed", "view": "left", "demos": 25, "seed": seed}
    per_task_record = {task: {"successes": successes} for task, successes in per_task.items()}
    flags = " ".join(f"--env.{name}={value}" for name, value in {"task": ",".join(per_task), **env}.items())
    commands = {"eval": f"lerobot-eval --env.type=kitchen {flags} --seed=10000000"}
    record = {"key": path.stem, "cell": cell, "eval_seed": 10_000_000, "per_task": per_task_record}
    path.write_text(json.dumps({**record, "commands": commands}))
    return path


def test_paired_records_count_only_the_episodes_both_sets_ran_for_the_same_seed_and_task(tmp_path):
    T, F = True, False
    mine = [
        _cell_record(tmp_path / "mine0.json", 0, {"microwave": [T, T, F, F], "bottom_burner": [T, F]}),
        _cell_record(tmp_path / "mine1.json", 1, {"microwave": [T, T, T, T]}),
    ]
    theirs = [
        _cell_record(tmp_path / "theirs0.json", 0, {"microwave": [T, F, T, F], "bottom_burner": [F, F]}),
        _cell_record(tmp_path / "theirs1.json", 1, {"microwave": [F, F, F, F, T]}),  # its 5th episode has no pair
        _cell_record(tmp_path / "theirs2.json", 2, {"microwave": [T, T, T, T]}),  # a seed mine lacks pairs nothing
    ]
    pairs = _example("pair_records").main(["--mine", *map(str, mine), "--theirs", *map(str, theirs)])
    # microwave: seed 0 won episode 1, lost episode 2; seed 1 won all four. The burner: seed 0 won episode 0.
    assert {k: pairs["microwave"][k] for k in ("wins", "losses", "pairs", "mine", "theirs")} == {
        "wins": 5,
        "losses": 1,
        "pairs": 8,
        "mine": 75.0,
        "theirs": 25.0,
    }
    assert (pairs["bottom_burner"]["wins"], pairs["bottom_burner"]["losses"], pairs["bottom_burner"]["pairs"]) == (
        1,
        0,
        2,
    )
    assert (pairs["all"]["wins"], pairs["all"]["losses"], pairs["all"]["pairs"]) == (6, 1, 10)
    assert pairs["all"]["p"] == pytest.approx(2 * (1 + 7) / 2**7)  # two-sided: P(at most 1 of 7 at even odds) x 2


@pytest.mark.parametrize(
    ("theirs_seed", "theirs_env", "written", "message"),
    [
        (0, {**FIXED_128, "layout_noise": "0.05"}, None, "--env.layout_noise=0.0, --env.layout_noise=0.05"),
        (0, {**FIXED_128, "image_size": "96"}, None, "--env.image_size=128, --env.image_size=96"),
        (1, FIXED_128, None, "share no episode"),
        (0, FIXED_128, '{"per_task": {}}', r"theirs\.json is not a cell record"),
    ],
)
def test_paired_records_refuse_sets_that_do_not_pair(tmp_path, theirs_seed, theirs_env, written, message):
    mine = _cell_record(tmp_path / "mine.json", 0, {"microwave": [True, False]})
    theirs = _cell_record(tmp_path / "theirs.json", theirs_seed, {"microwave": [False, True]}, theirs_env)
    if written is not None:
        theirs.write_text(written)
    with pytest.raises(SystemExit, match=message):
        _example("pair_records").main(["--mine", str(mine), "--theirs", str(theirs)])


def test_paired_records_refuse_two_records_of_one_seed_in_a_set(tmp_path):
    record = _cell_record(tmp_path / "mine.json", 0, {"microwave": [True]})
    with pytest.raises(SystemExit, match="repeats episodes of another record in its set"):
        _example("pair_records").main(["--mine", str(record), str(record), "--theirs", str(record)])


def test_an_embedding_is_swapped_only_with_one_of_its_own_task_from_another_episode_or_for_the_control_another_task(
    monkeypatch,
):
    monkeypatch.syspath_prepend(str(EXAMPLES))  # it shares the checkpoint arguments of probe_box_sensitivity.py
    episodes = np.array([0, 0, 1, 2, 2, 3])
    tasks = np.array([7, 7, 7, 8, 8, 9])  # task 7 in episodes 0-1, task 8 in episode 2 only, task 9 once
    swap = _example("probe_embedding_swap").swap_partners
    for frame, partner in enumerate(swap(episodes, tasks)):
        if tasks[frame] == 7:
            assert tasks[partner] == 7 and episodes[partner] != episodes[frame], frame
        else:  # no other episode of its task: nothing to swap with
            assert partner == -1, frame
    for frame, partner in enumerate(swap(episodes, tasks, same_task=False)):
        assert tasks[partner] != tasks[frame], frame


def test_the_checkpoint_curve_reads_back_the_budget_its_folder_was_run_under(tmp_path):
    """The curve evaluates each checkpoint with the cell's own `lerobot-eval` command, which it builds from the
    folder's budget.json: a budget read back must equal the one the runner wrote (tuples, `only`'s nesting)."""
    from dataclasses import replace

    from lerobot_oci.benchmark import BUDGETS
    from lerobot_oci.benchmark.command import check_budget

    written = replace(BUDGETS["standard"], epochs=120.0, eval_flags=("--env.episode_length=300",))
    check_budget(tmp_path, written)  # writes budget.json as a run does
    assert _example("probe_checkpoint_curve").read_budget(tmp_path) == written
    with pytest.raises(SystemExit, match=r"no budget\.json in"):
        _example("probe_checkpoint_curve").read_budget(tmp_path / "elsewhere")


def test_the_checkpoint_curve_refuses_a_step_whose_checkpoint_is_gone(tmp_path):
    (tmp_path / "train" / "checkpoints" / "005000" / "pretrained_model").mkdir(parents=True)  # no weights in it
    with pytest.raises(SystemExit, match=r"no checkpoint at step 5000 in .*evaluate the numbered ones while it trains"):
        _example("probe_checkpoint_curve").numbered_checkpoint(tmp_path, 5000)


def test_the_checkpoint_curve_shows_each_tasks_success_and_the_mean_per_step(tmp_path):
    from lerobot_oci.benchmark.cells import Cell, cell_record

    curve = _example("probe_checkpoint_curve")
    cell = Cell(variant="oci", backend="tiny", layout="fixed", view="left", demos=25, seed=1)
    points = [
        cell_record(cell, {"microwave": [True, False], "light_switch": [True, True]}, steps=2500, epochs=30.5),
        cell_record(cell, {"microwave": [False, False], "light_switch": [True, False]}, steps=5000, epochs=61.1),
    ]
    rows = curve.curve_table(points).splitlines()
    assert rows[0] == "| step | epochs | microwave | light_switch | mean |"
    assert rows[2:] == ["| 2500 | 30 | 50 | 100 | 75.0 |", "| 5000 | 61 | 0 | 50 | 25.0 |"]
    curve.curve_chart(points, "a curve", tmp_path / "curve.png")
    assert (tmp_path / "curve.png").read_bytes().startswith(b"\x89PNG")


def test_seen_texts_split_each_tasks_episodes_by_whether_training_had_their_text():
    from lerobot_oci.envs.kitchen.tasks import TASKS
    from lerobot_oci.instruction import AugmentedInstruction

    probe = _example("probe_seen_texts")

    def text(task: str, x: float) -> str:
        name = TASKS[task].instruction.split(" of the ")[-1]  # a name the instruction says verbatim
        boxes = {name: (x, 0.1, x + 0.2, 0.3)}
        return AugmentedInstruction.from_boxes(TASKS[task].instruction, boxes, (0.4, 0.4, 0.9, 0.8)).to_text()

    # a log as lerobot-eval writes it: the burner's two episodes, then the hinged cabinet's, other lines between
    logged = [text("bottom_burner", 0.1), text("bottom_burner", 0.2), text("hinge_cabinet", 0.3)]
    log = "\n".join(f"INFO OCI augment: episode {i + 1} (env {i % 2}): {t}\nRollout" for i, t in enumerate(logged))
    texts = probe.evaluation_texts(log)
    assert texts == {"bottom_burner": logged[:2], "hinge_cabinet": logged[2:]}
    per_task = {"bottom_burner": {"successes": [True, True]}, "hinge_cabinet": {"successes": [True]}}
    records = {"run": {"per_task": per_task}}
    split = probe.seen_split(texts, {logged[1], logged[2]}, records)  # training saw the burner's second text only
    assert split["bottom_burner"] == {"episodes": 2, "seen": 1, "run": {"seen": 1, "unseen": 1}}
    assert split["hinge_cabinet"] == {"episodes": 1, "seen": 1, "run": {"seen": 1, "unseen": 0}}


def test_the_checkpoint_curve_evaluates_a_step_into_a_folder_of_its_own_and_records_its_epochs(tmp_path, monkeypatch):
    """`lerobot-eval` is replaced by a stand-in that writes its log and eval_info.json where the command says."""
    from lerobot_oci.benchmark import BUDGETS
    from lerobot_oci.benchmark.cells import Cell
    from lerobot_oci.benchmark.runner import Layout

    curve = _example("probe_checkpoint_curve")
    cell = Cell(variant="oci", backend="tiny", layout="fixed", view="left", demos=25, seed=1)
    layout = Layout(tmp_path)
    weights = layout.run(cell) / "train" / "checkpoints" / "002500" / "pretrained_model" / "model.safetensors"
    weights.parent.mkdir(parents=True)
    weights.touch()

    def lerobot_eval(command: list[str], log: Path, threads: int) -> str:
        log.write_text("evaluated")  # fails where the folder was not made first
        output = Path(next(flag for flag in command if flag.startswith("--output_dir=")).split("=", 1)[1])
        output.mkdir()
        per_task = [{"task_group": "microwave", "metrics": {"successes": [True, False, True, True]}}]
        (output / "eval_info.json").write_text(json.dumps({"per_task": per_task}))
        return "evaluated"

    monkeypatch.setattr("lerobot_oci.benchmark.runner.run_logged", lerobot_eval)
    record = curve.evaluate_step(layout, BUDGETS["standard"], cell, 2500, frames=5240)
    assert record["steps"] == 2500 and record["epochs"] == round(2500 * 64 / 5240, 1) == 30.5
    assert record["per_task"]["microwave"]["successes"] == [True, False, True, True] and record["success_rate"] == 0.75
    assert f"--policy.path={weights.parent}" in record["commands"]["eval"]


def _answer(episode: int, task: str, x: float | None, name: str = "microwave") -> dict:
    """An annotation record whose object box sits at `x` (None: the MLLM's answer fell back)."""
    objects = [] if x is None else [{"name": name, "box": [x, 0.4, x + 0.2, 0.6], "direction": "left"}]
    return {"episode_index": episode, "instruction": task, "objects": objects, "robot_box": [0.5, 0.3, 0.9, 0.9]}


def test_the_nearest_training_answer_is_the_one_whose_boxes_are_nearest_and_none_without_boxes_to_compare(monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    nearest = _example("probe_frozen_answers").nearest_answer
    candidates = {0: _answer(0, "open", 0.10), 1: _answer(1, "open", 0.20), 2: _answer(2, "open", 0.30)}
    assert nearest(_answer(9, "open", 0.24), candidates) == 1  # L1 distances 0.28, 0.08, 0.12 (x twice)
    assert nearest(_answer(9, "open", 0.29), candidates) == 2
    assert nearest(_answer(9, "open", None), candidates) is None, "a fallback has no boxes"
    assert nearest(_answer(9, "open", 0.2, name="oven"), candidates) is None, "other objects: no distance"


def test_the_frozen_answer_of_a_task_is_its_medoid_among_the_grounded_answers_naming_its_usual_objects(monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))  # it shares probe_more_episodes.py's reading of a record
    probe = _example("probe_frozen_answers")

    def medoid(answers):
        return probe.medoid_answers(answers, probe.grounded_candidates(answers))

    answers = [
        _answer(0, "open", 0.10),
        _answer(1, "open", 0.11),  # L1 distances to the others' boxes (x twice): 0.02 + 0.04, the least
        _answer(2, "open", 0.13),
        _answer(3, "open", None),  # fell back: no boxes to stand for the task
        _answer(4, "open", 0.115, name="oven"),  # names another object than most of the task's answers
        _answer(5, "slide", 0.5),
    ]
    assert medoid({a["episode_index"]: a for a in answers}) == {"open": 1, "slide": 5}
    with pytest.raises(SystemExit, match="every training answer for 'open' fell back"):
        medoid({3: _answer(3, "open", None)})


@pytest.fixture(scope="module")
def first_frame_transition():
    """The transition of a rollout's first frame of the microwave task, as the OCI preprocessor gets it."""
    from lerobot.processor import create_transition
    from lerobot.utils.constants import OBS_ENV_STATE

    from lerobot_oci.envs.kitchen.env import FrankaKitchenEnv

    env = FrankaKitchenEnv(task="microwave", camera_views="left", image_size=32)
    try:
        observation = env.reset(seed=0)[0]
        task = env.task_description
    finally:
        env.close()
    image = torch.as_tensor(observation["pixels"]["left"]).permute(2, 0, 1).float()[None] / 255
    state = torch.as_tensor(observation["environment_state"], dtype=torch.float32)[None]
    return create_transition(
        observation={"observation.images.left": image, OBS_ENV_STATE: state}, complementary_data={"task": [task]}
    )


@pytest.fixture(scope="module")
def tiny_augmentation_step():
    """The OCI preprocessor's augmentation step with the embedded `tiny` MLLM (loaded once: it takes seconds)."""
    from dataclasses import asdict

    from lerobot_oci.mllm import MLLMConfig
    from lerobot_oci.processor_oci import InstructionAugmentationStep

    return InstructionAugmentationStep(mllm=asdict(MLLMConfig(backend="tiny")))


@pytest.mark.parametrize("part", ["answer", "text", "embedding", "nearest"])
def test_frozen_answers_replace_what_the_mllm_says_in_every_new_episode_of_their_task(
    first_frame_transition, tiny_augmentation_step, part, monkeypatch
):
    from lerobot.lerobot_types import TransitionKey
    from lerobot.processor import create_transition

    from lerobot_oci.constants import OBS_MLLM_EMBEDDING
    from lerobot_oci.episodes import start_rollout
    from lerobot_oci.instruction import AugmentedInstruction
    from lerobot_oci.processor_oci import InstructionAugmentationStep

    monkeypatch.syspath_prepend(str(EXAMPLES))
    monkeypatch.setattr(InstructionAugmentationStep, "_ask", InstructionAugmentationStep._ask)  # undone afterwards
    transition = first_frame_transition
    (task,) = transition[TransitionKey.COMPLEMENTARY_DATA]["task"]
    step = tiny_augmentation_step
    embedding_shape = (step.mllm_config.embedding_tokens, step._backend.embedding_dim)

    def answer(transition):
        start_rollout()
        out = step(transition)
        return out[TransitionKey.COMPLEMENTARY_DATA]["task"], out[TransitionKey.OBSERVATION][OBS_MLLM_EMBEDDING]

    own_text, own_embedding = answer(transition)
    frozen = AugmentedInstruction.from_boxes(
        task, {"microwave": (0.1, 0.2, 0.3, 0.4)}, (0.5, 0.3, 0.9, 0.9), embedding=np.full(embedding_shape, 0.5)
    )
    assert own_text != [frozen.to_text()] and not torch.equal(own_embedding[0], torch.full(embedding_shape, 0.5))
    own = AugmentedInstruction.from_text(own_text[0])
    near = AugmentedInstruction.from_boxes(  # a training answer 0.002 from the episode's own, for `nearest`
        task,
        {o.name: tuple(v + 0.002 for v in o.box) for o in own.objects},
        tuple(v + 0.002 for v in own.robot_box),
        embedding=np.full(embedding_shape, 0.25),
    )
    _example("probe_frozen_answers").freeze_answers({task: (7, frozen)}, part, {task: {7: frozen, 8: near}})
    text, embedding = answer(transition)
    expected_text = {"embedding": own_text[0], "nearest": near.to_text()}.get(part, frozen.to_text())
    assert text == [expected_text]
    expected = {"text": own_embedding[0], "nearest": torch.full(embedding_shape, 0.25)}
    torch.testing.assert_close(embedding[0], expected.get(part, torch.full(embedding_shape, 0.5)).to(embedding.dtype))
    other = create_transition(observation=transition[TransitionKey.OBSERVATION], complementary_data={"task": ["x"]})
    with pytest.raises(SystemExit, match="no frozen answer for 'x'"):
        answer(other)


def test_the_frozen_answers_table_differences_each_seed_against_its_own_record_and_plains(monkeypatch, tmp_path):
    import math

    monkeypatch.syspath_prepend(str(EXAMPLES))
    probe = _example("probe_frozen_answers")

    def records(rates: dict[int, float]) -> list[dict]:
        return [{"cell": {"seed": seed}, "success_rate": rate} for seed, rate in rates.items()]

    table = probe.seed_table(records({0: 0.5, 1: 0.6}), records({0: 0.7, 1: 0.64}), records({0: 0.4}))
    assert table["seeds"][1] == {"frozen": 60, "own": 64, "plain": None}
    assert table["mean"] == {"frozen": pytest.approx(55), "own": pytest.approx(67), "plain": pytest.approx(40)}
    against_own = table["frozen - own"]  # differences -20 and -4: t = -12 / (11.31 / sqrt 2) = -1.5, 1 degree
    assert against_own["mean"] == pytest.approx(-12) and against_own["seeds"] == 2
    assert against_own["p"] == pytest.approx(1 - 2 * math.atan(1.5) / math.pi)  # Student's t with 1 degree: Cauchy
    assert table["frozen - plain"] == {"mean": pytest.approx(10), "seeds": 1, "p": None}, "one seed: no test"
    probe.write_report(table, "answer", tmp_path)
    assert "| 1 | 64 | 60 | – |" in (report := (tmp_path / "results.md").read_text())
    assert "| mean | 67.0 | 55.0 | 40.0 |" in report
    assert (tmp_path / "results.png").stat().st_size > 0
