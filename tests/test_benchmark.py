"""The benchmark: its grid, its statistics, its report, and a shortened end-to-end run through stock
`lerobot-train` and `lerobot-eval` (record, annotate, train, evaluate per task, resume, report)."""

from __future__ import annotations

import json
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
from conftest import TINY_MLLM, tiny_config_kwargs

from lerobot_oci.benchmark import BUDGETS, Budget, benchmark
from lerobot_oci.benchmark.cells import Cell, cell_record, final_loss, successes_per_task
from lerobot_oci.benchmark.command import check_budget
from lerobot_oci.benchmark.paired import paired, seed_t_test, sign_test
from lerobot_oci.benchmark.provenance import command_line, cpu_description
from lerobot_oci.benchmark.report import aggregate, bar_positions, episode_counts, markdown, panel_bars, summarise
from lerobot_oci.benchmark.runner import plan, selected_cells
from lerobot_oci.benchmark.sensitivity import APPROACH_STEPS, box_offset, carries_boxes, frame_pool, shift_boxes

TINY_POLICY = (
    "--policy.image_encoder=resnet18",
    "--policy.image_encoder_weights=null",
    "--policy.dim_model=32",
    "--policy.attention_rates=[1,2,4,8]",
    "--policy.head_hidden_dim=64",
    "--policy.tokenizer_max_length=96",
)


def _budget(**changes) -> Budget:
    base = Budget(
        name="smoke",
        tasks=("light_switch", "bottom_burner"),
        views=("left",),
        layouts=("fixed",),
        demos=(1,),
        seeds=(0,),
        variants=("plain", "oci", "oci_no_fr", "blip2"),
        backends=("tiny", "sim"),
        steps=2,
        batch_size=4,
        eval_episodes=1,
        eval_batch_size=1,
        image_size=32,
        num_workers=0,
        noisy=True,
        train_flags=TINY_POLICY,
        eval_flags=("--env.episode_length=3",),
    )
    return replace(base, **changes)


def test_the_grid_pairs_each_variant_with_the_backends_it_can_use():
    keys = [cell.key for cell in plan(_budget())]
    assert keys == [
        "plain-none-fixed-left-1demos-seed0",
        "oci-tiny-fixed-left-1demos-seed0",  # feature reuse needs an embedding: no oci[sim]
        "oci_no_fr-tiny-fixed-left-1demos-seed0",
        "oci_no_fr-sim-fixed-left-1demos-seed0",
        "blip2-blip2-fixed-left-1demos-seed0",
    ]
    full = plan(BUDGETS["full"])
    assert len({c.key for c in full}) == len(full)
    assert {c.demos for c in full} == {10, 25} and {c.view for c in full} == {"left", "right"}
    assert {c.layout for c in full} == {"fixed", "moved"} and {c.seed for c in full} == {0, 1, 2}
    with pytest.raises(ValueError, match="unknown benchmark variant"):
        plan(_budget(variants=("oci", "bogus")))


def test_the_standard_grid_has_plain_and_oci_everywhere_and_the_ablations_in_moved_25():
    budget = BUDGETS["standard"]
    cells = plan(budget)
    columns = {f"{layout}/{demos}" for layout in ("fixed", "moved") for demos in (10, 25)}
    by_row: dict[str, set] = {}
    for cell in cells:
        by_row.setdefault(cell.row, set()).add((cell.column, cell.seed))
    every = {(column, seed) for column in columns for seed in (0, 1, 2)}
    assert by_row.pop("plain") == every and by_row.pop("oci[tiny]") == every
    moved_25 = {("moved/25", seed) for seed in (0, 1, 2)}
    ablations = ("oci_no_abs[tiny]", "oci_no_rel[tiny]", "oci_no_fr[tiny]", "oci_no_fr[sim]")
    beyond = ("oci_box_tokens[tiny]", "oci_lean[tiny]", "oci_approach[tiny]")
    assert by_row == dict.fromkeys(ablations + beyond, moved_25)
    assert len(budget.tasks) * budget.eval_episodes * len(budget.seeds) >= 300, "episodes per row and column"
    comparison = [c for c in cells if c.row in ("plain", "oci[tiny]")]
    assert cells[: len(comparison)] == comparison, "plain and OCI in every column come before the ablations"
    assert [c.seed for c in comparison] == sorted(c.seed for c in comparison), "a run cut short has whole seeds"
    assert [c.row for c in cells[:2]] == ["plain", "oci[tiny]"] and cells[0].column == "moved/25", "the first pair"
    assert [c.seed for c in cells[len(comparison) :]] == sorted(c.seed for c in cells[len(comparison) :])


def test_rows_run_only_their_own_cells_and_a_row_the_budget_lacks_is_refused(tmp_path, capsys):
    from lerobot_oci.cli import main

    budget = BUDGETS["standard"]
    lean = selected_cells(budget, rows=("oci_lean[tiny]",))
    assert [(c.variant, c.backend, c.column, c.seed) for c in lean] == [
        ("oci_lean", "tiny", "moved/25", seed) for seed in (0, 1, 2)
    ]
    both = selected_cells(budget, rows=("oci_lean[tiny]", "plain"))
    assert {c.row for c in both} == {"oci_lean[tiny]", "plain"} and len(both) == 3 + 12
    assert selected_cells(budget, (1, 2), ("oci_lean[tiny]",)) == lean[1::2], "a shard of the chosen rows"
    assert selected_cells(budget) == plan(budget)
    with pytest.raises(ValueError, match=r"--rows oci_leen: not a row of the standard budget"):
        selected_cells(budget, rows=("oci_leen",))
    assert main(["benchmark", "--budget", "standard", "--out", str(tmp_path / "out"), "--rows", "oci_leen"]) == 2
    error = capsys.readouterr().err.strip()
    assert error.count("\n") == 0 and "its rows: plain, oci[tiny]" in error
    assert not (tmp_path / "out").exists(), "refused before anything is written"


@pytest.mark.parametrize(
    ("variant", "backend", "expected"),
    [
        ("plain", None, (False, "none", False, True, True)),
        ("r3m", None, (False, "none", False, True, True)),
        ("oci", "tiny", (True, "tiny", True, True, True)),
        ("oci_no_abs", "tiny", (True, "tiny", True, False, True)),
        ("oci_no_rel", "tiny", (True, "tiny", True, True, False)),
        ("oci_no_fr", "tiny", (True, "tiny", False, True, True)),
        ("oci_no_fr", "sim", (True, "sim", False, True, True)),
    ],
)
def test_a_variants_train_command_gives_the_policy_its_name_says(variant, backend, expected):
    """(augment, backend, feature reuse, absolute boxes, directions) of the policy lerobot-train would build."""
    import draccus
    from lerobot.configs.train import TrainPipelineConfig

    from lerobot_oci.benchmark.cells import train_command

    cell = Cell(variant, backend, "moved", "left", 25, 0)
    command = train_command(cell, BUDGETS["standard"], Path("/data"), Path("/out"), "cpu", 10, 500)
    policy = draccus.parse(TrainPipelineConfig, args=command[1:]).policy
    settings = (policy.augment_instruction, policy.mllm.backend, policy.use_feature_reuse)
    assert (*settings, policy.use_absolute_position, policy.use_relative_position) == expected


def test_a_records_flags_read_back_as_the_cell_commands_wrote_them():
    """What probes read of a finished cell (its data, episodes, batch) is what its commands were given."""
    from lerobot_oci.benchmark.cells import command_flag, eval_command, train_command

    cell, budget = Cell("oci", "tiny", "moved", "left", 2, 0), BUDGETS["standard"]
    train = train_command(cell, budget, Path("/data/kitchen"), Path("/out"), "cpu", 10, 500)
    evaluate = eval_command(cell, budget, Path("/ckpt"), Path("/eval"), "cpu", first_seed=123)
    record = {"commands": {"train": " ".join(train), "eval": " ".join(evaluate)}}
    assert command_flag(record, "train", "--dataset.root") == "/data/kitchen"
    # the first 2 demonstrations of each of the 5 tasks, recorded round-robin: episodes 0-9
    assert len(budget.tasks) == 5 and command_flag(record, "train", "--dataset.episodes") == "[0,1,2,3,4,5,6,7,8,9]"
    assert command_flag(record, "eval", "--eval.batch_size") == str(min(budget.eval_batch_size, budget.eval_episodes))
    assert command_flag(record, "eval", "--env.task") == ",".join(budget.tasks)
    assert command_flag(record, "eval", "--seed") == "123"
    # a name is matched whole: `--policy` is the start of several flags but not a flag of its own
    assert command_flag(record, "eval", "--policy") is None


def test_every_standard_cell_predicts_ensembled_ten_step_chunks():
    """The standard recipe (the standard budget's notes, "The long tasks on their own"): every row, baseline and
    ablations alike."""
    import draccus
    from lerobot.configs.train import TrainPipelineConfig

    from lerobot_oci.benchmark.cells import train_command

    # The policy's config comes from its own flags alone, so parsing one command per distinct set of them covers
    # every cell (draccus takes about half a second a parse, reading every config's docstrings).
    commands = {}
    for cell in plan(BUDGETS["standard"]):
        command = train_command(cell, BUDGETS["standard"], Path("/data"), Path("/out"), "cpu", 10, 500)
        commands.setdefault(tuple(arg for arg in command if arg.startswith("--policy.")), (cell.key, command))
    for key, command in commands.values():
        policy = draccus.parse(TrainPipelineConfig, args=command[1:]).policy
        assert (policy.chunk_size, policy.n_action_steps, policy.temporal_ensemble_coeff) == (10, 1, 0.01), key


def test_a_record_names_its_command_as_a_person_would_type_it_again():
    assert command_line(["/x/.venv/bin/lerobot-oci", "benchmark", "--budget", "quick"]) == (
        "lerobot-oci benchmark --budget quick"
    )
    script = ["examples/kitchen_expert.py", "--seeds", "50"]
    assert command_line(script) == "python examples/kitchen_expert.py --seeds 50"
    assert command_line(["-c", "--out", "a b"]) == "python -c --out 'a b'"


def test_a_record_names_the_cpu_and_whether_it_computes_bf16_natively():
    # Two cores of /proc/cpuinfo, each with its own lines.
    core = "model name\t: Intel(R) Xeon(R) Processor @ 2.00GHz\nflags\t\t: fpu avx2 avx512f sse2\n"
    cpuinfo = f"processor\t: 0\n{core}\nprocessor\t: 1\n{core}"
    assert cpu_description(cpuinfo) == {
        "processor": "Intel(R) Xeon(R) Processor @ 2.00GHz",
        "cpu_flags": ["avx2", "avx512f"],
    }
    amx = cpu_description("model name : Sapphire Rapids\nflags : avx512f avx512_bf16 amx_tile amx_bf16\n")
    assert amx["cpu_flags"] == ["avx512f", "avx512_bf16", "amx_bf16", "amx_tile"]


def test_the_steps_rule_trains_every_cell_the_same_number_of_epochs():
    budget = BUDGETS["standard"]
    # The recorded fixed-layout data: 25 demos x 5 tasks hold 5239 frames, 10 x 5 hold 2095. 60 epochs of
    # batch 64: 60 x 5239 / 64 = 4911.6 -> 4912 steps, 60 x 2095 / 64 = 1964.1 -> 1965.
    assert budget.epochs == 60
    assert budget.training_steps(5239) == 4912
    assert budget.training_steps(2095) == 1965
    assert _budget(steps=7).training_steps(5239) == 7
    with pytest.raises(ValueError, match="either steps or epochs"):
        _budget(epochs=3.0)
    with pytest.raises(ValueError, match="either steps or epochs"):
        _budget(steps=0)


def test_statistics_pool_episodes_and_report_the_spread_over_seeds():
    figures = summarise({0: [True] * 4 + [False], 1: [True] * 2 + [False] * 3})
    assert figures["mean"] == pytest.approx(60.0)
    assert figures["se"] == pytest.approx(100 * (0.6 * 0.4 / 10) ** 0.5)
    assert figures["seed_std"] == pytest.approx((2 * 20.0**2) ** 0.5)  # seeds at 80 % and 40 %
    assert figures["seed_means"] == {0: pytest.approx(80.0), 1: pytest.approx(40.0)}, "the chart's dots"
    assert summarise({0: [True, False]})["seed_std"] is None


def test_per_task_figures_keep_the_training_seeds_they_pool():
    records = [
        cell_record(Cell("plain", None, "moved", "left", 25, seed), {"microwave": successes})
        for seed, successes in ((0, [True, True]), (1, [False, False]), (2, [True, False]))
    ]
    microwave = aggregate(records)["plain"]["per_task"]["moved/25"]["microwave"]
    assert microwave["seeds"] == [0, 1, 2]
    assert microwave["seed_means"] == {0: 100.0, 1: 0.0, 2: 50.0}
    assert microwave["seed_std"] == pytest.approx(50.0), "the sample spread of 100, 0 and 50 %"
    assert microwave["mean"] == pytest.approx(50.0) and microwave["n_episodes"] == 6


def test_report_tables_follow_the_paper_layout():
    budget = _budget(demos=(10, 25))
    records = [
        cell_record(
            Cell("oci", "tiny", "fixed", "left", demos, 0),
            {"light_switch": [True, True], "bottom_burner": [True, False]},
        )
        for demos in (10, 25)
    ] + [
        cell_record(
            Cell("plain", None, "fixed", "left", 10, 0),
            {"light_switch": [False, False], "bottom_burner": [True, False]},
        )
    ]
    rows = aggregate(records)
    assert rows["oci[tiny]"]["columns"]["fixed/10"]["mean"] == pytest.approx(75.0)
    assert rows["plain"]["per_task"]["fixed/10"]["bottom_burner"]["mean"] == pytest.approx(50.0)
    assert [row for row, _ in panel_bars(rows, ["plain", "oci[tiny]"], "per_view", "fixed/25/left")] == ["oci[tiny]"], (
        "a row without a cell in a panel draws no bar there (not one at 0 %)"
    )
    assert [row for row, _ in panel_bars(rows, ["plain", "oci[tiny]"], "columns")] == ["plain", "oci[tiny]"]
    text = markdown(budget, rows, {"blip2-blip2-fixed-left-10demos-seed0": "no weights"}, episode_counts(records))
    assert "| OCI (`tiny`) | 75.0 ± 21.7 | 75.0 ± 21.7 | 61.7 / 69.4 |" in text
    assert "| Plain instruction | 25.0 ± 21.7 | – | – |" in text
    two_seeds = markdown(replace(budget, seeds=(0, 1)), rows, {}, [2])
    assert "| Plain instruction | 25.0 ± 21.7 (seeds so far: 0) | – | – |" in two_seeds, "a cell short of seeds says so"
    assert "| OCI (`tiny`) | 2 / 0 (p = 0.50) | – |" in text, "the light switch's two episodes, paired with plain's"
    assert "noisy" in text and "no weights" in text
    assert "2 evaluation episodes per task" in text, "the count the cells hold"
    assert "| OCI (`tiny`) | 2 / 0 (p = 0.50) | 0 / 0 (p = 1.00) |" in text, "light switch, then burner, paired"
    longer = markdown(budget, rows, {}, [2, 5])
    assert "2 to 5 evaluation episodes per task" in longer, "cells evaluated further say how far"


def test_a_group_a_row_skips_centres_the_rows_it_has():
    # Group "fixed" lacks the ablation: its two bars sit either side of the group's centre (x = 1), not at the
    # offsets they take among moved's three; every bar is moved's width, 0.8 / 3.
    bars = [("plain", {"moved": {}, "fixed": {}}), ("oci", {"moved": {}, "fixed": {}}), ("ablation", {"moved": {}})]
    positions, width = bar_positions(["moved", "fixed"], bars)
    assert width == pytest.approx(0.8 / 3)
    assert [at for _, at in positions["plain"]] == pytest.approx([-width, 1 - width / 2])
    assert [at for _, at in positions["oci"]] == pytest.approx([0.0, 1 + width / 2])
    assert positions["ablation"] == [("moved", pytest.approx(width))]


def test_the_sign_test_is_the_two_sided_binomial_tail_of_the_split():
    assert sign_test(0, 5) == pytest.approx(2 / 2**5)  # the one split as extreme on each side
    assert sign_test(1, 5) == pytest.approx(2 * (1 + 6) / 2**6)
    assert sign_test(3, 3) == 1.0 and sign_test(0, 0) == 1.0


def test_rows_are_paired_on_the_same_episodes_of_the_same_training_seed():
    def record(variant, backend, seed, burner, microwave):
        return cell_record(
            Cell(variant, backend, "moved", "left", 25, seed), {"bottom_burner": burner, "microwave": microwave}
        )

    T, F = True, False
    records = [
        record("plain", None, 0, [T, F, F], [T, T, F]),
        record("oci", "tiny", 0, [F, T, T], [T, T, F]),  # burner: wins episodes 1 and 2, loses episode 0
        record("oci", "tiny", 1, [T, T, T], [T, T, T]),  # plain has no seed 1: nothing to pair it with
        record("oci_no_abs", "tiny", 0, [F, F, F], [T, F, F]),
    ]
    pairs = paired(records)
    oci = pairs["oci[tiny]"]["moved/25"]["plain"]
    ignored = {"per_task": None, "seeds": None}
    assert oci | ignored == {"wins": 2, "losses": 1, "pairs": 6, "p": 1.0} | ignored
    assert oci["per_task"]["bottom_burner"] == {"wins": 2, "losses": 1, "pairs": 3, "p": 1.0}
    assert oci["per_task"]["microwave"] | {"p": 0} == {"wins": 0, "losses": 0, "pairs": 3, "p": 0}
    no_abs = pairs["oci_no_abs[tiny]"]["moved/25"]
    ignored = {"p": 0} | ignored
    assert no_abs["plain"] | ignored == {"wins": 0, "losses": 2, "pairs": 6} | ignored
    # OCI's own variants are paired with OCI too, and plain is not paired again with OCI.
    assert no_abs["oci[tiny]"] | ignored == {"wins": 0, "losses": 3, "pairs": 6} | ignored
    assert "plain" not in pairs


def test_a_pair_over_seeds_shows_the_difference_within_each_seed_and_its_spread():
    def record(variant, backend, seed, burner):
        return cell_record(Cell(variant, backend, "moved", "left", 25, seed), {"bottom_burner": burner})

    T, F = True, False
    records = [
        record("plain", None, 0, [T, F, F, F]),
        record("oci", "tiny", 0, [T, T, T, F]),  # seed 0: 75 % against 25 %, +50 points
        record("plain", None, 1, [T, T, F, F]),
        record("oci", "tiny", 1, [F, F, T, T]),  # seed 1: 50 % against 50 %, level (won 2, lost 2)
    ]
    seeds = paired(records)["oci[tiny]"]["moved/25"]["plain"]["seeds"]
    assert seeds["by_seed"] == {0: pytest.approx(50.0), 1: pytest.approx(0.0)}
    # the mean of +50 and 0, and their sample sd: sqrt((25^2 + 25^2) / 1)
    assert (seeds["mean"], seeds["sd"]) == (pytest.approx(25.0), pytest.approx(25 * 2**0.5))
    # t = 25 / (35.4 / sqrt 2) = 1 on one degree of freedom, a Cauchy: two-sided p = 1 - 2 atan(1) / pi
    assert seeds["p"] == pytest.approx(0.5)
    budget = _budget(layouts=("moved",), demos=(25,), seeds=(0, 1), tasks=("bottom_burner",))
    text = markdown(budget, aggregate(records), {}, episode_counts(records))
    assert "| OCI (`tiny`) | 4 / 2 (p = 0.69); by seed +25.0 (sd 35.4, p = 0.50) |" in text, "the column's pair"
    assert "| OCI (`tiny`) | 4 / 2 (p = 0.69) |" in text, "a task's pair stays won / lost only"


def test_the_seeds_t_test_is_students_on_the_within_seed_differences():
    # differences 1, 2, 3: mean 2, sd 1, t = 2 sqrt(3) on two degrees of freedom, where the two-sided tail is
    # 1 - |t| / sqrt(2 + t^2) in closed form
    t = 2 * 3**0.5
    assert seed_t_test([1.0, 2.0, 3.0]) == pytest.approx(1 - t / (2 + t**2) ** 0.5)
    assert seed_t_test([-1.0, -2.0, -3.0]) == pytest.approx(seed_t_test([1.0, 2.0, 3.0])), "two-sided"
    assert seed_t_test([5.0]) is None, "one seed has no spread to test against"
    assert seed_t_test([5.0, 5.0, 5.0]) is None, "equal differences leave t undefined"


def test_eval_info_without_tasks_and_logs_are_read_strictly():
    assert successes_per_task({"per_task": [{"task_group": "microwave", "metrics": {"successes": [1, 0]}}]}) == {
        "microwave": [True, False]
    }
    with pytest.raises(ValueError, match="split_tasks"):
        successes_per_task({"per_task": []})
    assert final_loss("step:10 loss:0.873 grdn:0.8\nstep:20 loss:6.5e-02 grdn") == pytest.approx(0.065)


def test_a_folder_holds_one_budget_whose_grid_may_grow(tmp_path):
    check_budget(tmp_path, _budget())
    written_by = json.loads((tmp_path / "budget.json").read_text())["written_by"]
    assert {"commit", "dirty", "versions", "command"} <= set(written_by), "the file says which code wrote it"
    check_budget(tmp_path, _budget())
    with pytest.raises(ValueError, match=r"other settings \(steps\); use another --out"):
        check_budget(tmp_path, _budget(steps=3))
    check_budget(tmp_path, _budget(seeds=(0, 1), variants=("plain", "oci", "oci_no_fr", "blip2", "oci_no_abs")))
    assert json.loads((tmp_path / "budget.json").read_text())["seeds"] == [0, 1], "the folder records the new grid"
    with pytest.raises(ValueError, match=r"other settings \(eval_episodes\)"):
        check_budget(tmp_path, _budget(eval_episodes=5))
    # A folder written before budgets named their writer keeps its cells and gains the name.
    older = tmp_path / "older"
    older.mkdir()
    (older / "budget.json").write_text(json.dumps(asdict(_budget())))
    check_budget(older, _budget())
    assert "written_by" in json.loads((older / "budget.json").read_text())
    # A setting added to Budget later is read in an older folder at its default: clean recordings.
    before_noise = tmp_path / "before_noise"
    before_noise.mkdir()
    (before_noise / "budget.json").write_text(
        json.dumps({k: v for k, v in asdict(_budget()).items() if k != "action_noise"})
    )
    check_budget(before_noise, _budget())
    with pytest.raises(ValueError, match=r"other settings \(action_noise\)"):
        check_budget(before_noise, _budget(action_noise=0.05))


def test_shards_started_together_prepare_the_data_one_at_a_time(tmp_path):
    """A second shard waits while the first records and annotates, so two never write one dataset at once."""
    import threading

    from lerobot_oci.benchmark.runner import preparing_alone

    order = []

    def second_shard() -> None:
        with preparing_alone(tmp_path):
            order.append("second prepares")

    with preparing_alone(tmp_path):
        second = threading.Thread(target=second_shard)
        second.start()
        second.join(timeout=0.5)  # long enough for an unlocked second shard to get in
        order.append("first done")
    second.join(timeout=10)
    assert order == ["first done", "second prepares"]


def test_box_shift_moves_every_box_by_the_same_offset_inside_the_image():
    text = (
        "Open the microwave [0.000, 0.398, 0.242, 0.684]. The microwave is on the left of the robotic arm "
        "[0.445, 0.406, 0.734, 0.996]."
    )
    # x: +0.03 keeps both boxes inside; y: +0.03 would push the arm's bottom past 1, so both go up by 0.03.
    assert box_offset(text, 0.03) == (0.03, -0.03)
    assert shift_boxes(text, box_offset(text, 0.03)) == (
        "Open the microwave [0.030, 0.368, 0.272, 0.654]. The microwave is on the left of the robotic arm "
        "[0.475, 0.376, 0.764, 0.966]."
    )
    assert shift_boxes("open the microwave", (0.03, 0.03)) == "open the microwave"


def test_the_approach_is_each_episodes_first_ten_frames():
    frame_index = np.concatenate([np.arange(30), np.arange(12)])  # two episodes, 30 and 12 frames long
    assert frame_pool(frame_index, first_steps=APPROACH_STEPS).tolist() == [*range(10), *range(30, 40)]
    assert frame_pool(frame_index, first_steps=1).tolist() == [0, 30], "each episode's first frame"
    assert frame_pool(frame_index).tolist() == list(range(42))


def test_only_a_checkpoint_whose_instructions_carry_boxes_gets_a_box_sensitivity(tmp_path, tiny_t5):
    """The box check reads the saved config alone, so a probe that needs no boxes (the embedding swap) can still
    load an `oci_no_abs` checkpoint."""
    import lerobot_policy_oci  # noqa: F401  (registers the oci policy type, which the saved config names)
    from lerobot_oci.configuration_oci import OCIConfig

    variants = {
        "oci": (TINY_MLLM, True),
        "plain": ({}, False),
        "no_abs": ({**TINY_MLLM, "use_absolute_position": False}, False),
        "no_rel": ({**TINY_MLLM, "use_relative_position": False}, True),
    }
    for name, (overrides, expected) in variants.items():
        OCIConfig(**{**tiny_config_kwargs(tiny_t5), **overrides}).save_pretrained(tmp_path / name)
        assert carries_boxes(tmp_path / name) is expected, name


@pytest.mark.slow
def test_shortened_benchmark_runs_end_to_end_and_resumes(tmp_path):
    """Two tasks, one demonstration each, 32 px, two training steps, one episode per task: every cell through
    `lerobot-train` and `lerobot-eval`, BLIP-2 skipped for want of weights, then a rerun that trains nothing.
    A row restricted to no column (`only`) gets no cell, which also keeps the test to three cells."""
    out, records = tmp_path / "bench", tmp_path / "records"
    budget = _budget(only=(("oci_no_fr[tiny]", ()),))
    result = benchmark(budget, out, workers=2, cells=records)
    keys = {cell["key"] for cell in result["cells"]}
    assert keys == {
        "plain-none-fixed-left-1demos-seed0",
        "oci-tiny-fixed-left-1demos-seed0",
        "oci_no_fr-sim-fixed-left-1demos-seed0",
    }
    assert "blip2-blip2-fixed-left-1demos-seed0" in result["skipped"]
    for cell in result["cells"]:
        assert set(cell["per_task"]) == {"light_switch", "bottom_burner"}
        assert cell["n_episodes"] == 2 and cell["final_loss"] is not None
        for task in cell["per_task"].values():  # eval_episodes=1: one boolean success per task, its rate its mean
            assert len(task["successes"]) == 1 and all(isinstance(s, bool) for s in task["successes"]), task
            assert task["success_rate"] == sum(task["successes"]) / len(task["successes"])
        episodes = [s for task in cell["per_task"].values() for s in task["successes"]]
        assert cell["success_rate"] == sum(episodes) / 2, "the cell's rate pools both tasks' episodes"
        assert cell["steps"] == 2 and cell["code"]["commit"] and "dirty" in cell["code"]
        if cell["cell"]["variant"] == "plain":
            assert cell["positions"] is None, "a plain instruction has no boxes to move"
        else:
            assert cell["positions"]["texts_changed"] == cell["positions"]["frames"] > 0
            assert cell["positions"]["box_sensitivity"] >= 0
    oci_log = (out / "runs" / "oci-tiny-fixed-left-1demos-seed0" / "eval.log").read_text()
    assert oci_log.count("OCI augment: episode") == 2, "the MLLM is asked once per evaluation episode"
    for name in ("results.md", "results.png", "results.json"):
        assert (out / name).stat().st_size > 0
    saved = json.loads((out / "results.json").read_text())
    assert saved["commit"] and saved["versions"]["lerobot"] == "0.6.1" and saved["noisy"]
    assert "OCI w/o feature reuse (`sim`)" in (out / "results.md").read_text()

    performance = saved["performance"]
    assert set(performance["latency"]) == {"feature_reuse", "no_feature_reuse"}
    assert (
        performance["latency"]["feature_reuse"]["first_frame_ms"]
        > performance["latency"]["feature_reuse"]["step_median_ms"]
    )
    assert set(performance["eval_memory"]) == {"offload_false", "offload_true"}
    assert "Run-time costs" in (out / "results.md").read_text()

    before = {p.name: p.stat().st_mtime_ns for p in records.iterdir()}
    assert not (out / "cells").exists(), "the records live where --cells says"
    benchmark(budget, out, workers=2, measure=False, cells=records)
    assert {p.name: p.stat().st_mtime_ns for p in records.iterdir()} == before, "finished cells are skipped"

    # A record evaluated on other seeds (as before `eval_seed` was kept) stays out of the tables, and the next
    # run evaluates its checkpoint again instead of training it again.
    plain = records / "plain-none-fixed-left-1demos-seed0.json"
    old = json.loads(plain.read_text())
    plain.write_text(json.dumps({key: value for key, value in old.items() if key != "eval_seed"}))
    shown = benchmark(budget, out, report_only=True, cells=records)
    assert old["key"] not in {cell["key"] for cell in shown["cells"]}
    weights = Path(old["checkpoint"]) / "model.safetensors"
    trained_at = weights.stat().st_mtime_ns
    benchmark(budget, out, workers=2, measure=False, cells=records)
    renewed = json.loads(plain.read_text())
    assert renewed["eval_seed"] == old["eval_seed"] and renewed["evaluated_by"]["commit"]
    assert weights.stat().st_mtime_ns == trained_at, "not trained again"
    for kept in ("steps", "train_seconds", "final_loss", "code", "positions"):
        assert renewed[kept] == old[kept], kept
    assert renewed["commands"]["train"] == old["commands"]["train"]
    assert f"--seed={old['eval_seed']}" in renewed["commands"]["eval"]
    others = {p.name: p.stat().st_mtime_ns for p in records.iterdir() if p != plain}
    assert others == {name: t for name, t in before.items() if name != plain.name}, "only the stale cell ran"


def test_an_interrupted_cell_resumes_from_its_last_checkpoint(tmp_path):
    """A cell killed after its first checkpoint trains on from it with LeRobot's `--resume=true` on the next
    run (its record says so) to the weights an uninterrupted run of its command reaches; one killed
    after training, during evaluation, is evaluated without training. An OCI cell, so the resumed run also
    rebuilds the MLLM step of the preprocessor from the checkpoint. Dropout is off: LeRobot restores the RNG
    before the data loader draws from it, so with dropout the masks after a resume differ (probe_resume.py)."""
    import subprocess
    import threading
    import time

    from safetensors.torch import load_file

    from lerobot_oci.benchmark.resume import CellTraining, last_model
    from lerobot_oci.benchmark.runner import CellFailed, Layout, prepare_backends, record_datasets, run_cell

    budget = _budget(variants=("oci",), backends=("tiny",), steps=40, train_flags=(*TINY_POLICY, "--policy.dropout=0"))
    layout = Layout(tmp_path / "bench")
    record_datasets(budget, layout, workers=1)
    tiny = prepare_backends(budget, layout, {})["tiny"]
    (cell,) = plan(budget)
    checkpoints = layout.run(cell) / "train" / "checkpoints"

    def kill_after_the_first_checkpoint() -> None:
        while not (checkpoints / "last").exists():
            time.sleep(0.02)
        subprocess.run(["pkill", "-9", "-f", f"output_dir={layout.run(cell)}/train"], check=False)

    killer = threading.Thread(target=kill_after_the_first_checkpoint)
    killer.start()
    with pytest.raises(CellFailed):
        run_cell(cell, budget, layout, tiny, "cpu", threads=1, checkpoint_every=10)
    killer.join()
    assert (checkpoints / "last").resolve().name == "000010", "killed before its second checkpoint"

    record = run_cell(cell, budget, layout, tiny, "cpu", threads=1, checkpoint_every=10)
    assert record["resumed_from"] == [10] and record["steps"] == 40 and record["train_seconds"] > 0
    assert "Resuming data order" in (layout.run(cell) / "train-from-10.log").read_text(), "LeRobot's resume ran"
    assert [p.name for p in checkpoints.iterdir() if p.name != "last"] == ["000040"], "earlier checkpoints go"
    straight = Layout(tmp_path / "straight")
    straight.data(cell.layout, cell.view).parent.mkdir(parents=True)
    straight.data(cell.layout, cell.view).symlink_to(layout.data(cell.layout, cell.view))  # the same demonstrations
    assert run_cell(cell, budget, straight, tiny, "cpu", threads=1, checkpoint_every=10)["resumed_from"] == []
    resumed = load_file(last_model(layout.run(cell)) / "model.safetensors")
    uninterrupted = load_file(last_model(straight.run(cell)) / "model.safetensors")
    # Equal to float error: the image and text caches start empty again, so the resumed run computes some features
    # in batches of other sizes, and the kernels' last bits depend on that; dropout's masks would move them by far more.
    largest = max((resumed[name] - uninterrupted[name]).abs().max().item() for name in resumed)
    assert largest < 1e-4, f"the resumed weights lie {largest:.2g} from the uninterrupted run's"

    weights = checkpoints / "last" / "pretrained_model" / "model.safetensors"
    trained_at = weights.stat().st_mtime_ns
    again = run_cell(cell, budget, layout, tiny, "cpu", threads=1, checkpoint_every=10)
    assert weights.stat().st_mtime_ns == trained_at, "a finished training is not run again"
    assert again["resumed_from"] == [10] and again["train_seconds"] == record["train_seconds"]
    other = CellTraining(layout.run(cell), [*json.loads((layout.run(cell) / "train_command.json").read_text()), "-x"])
    assert other.resume_point() is None, "another command never resumes this one's checkpoint"


def test_evaluation_refuses_seeds_the_dataset_was_recorded_from(tmp_path):
    from lerobot_oci.benchmark.runner import check_held_out
    from lerobot_oci.data.record_kitchen import RECORDING_FILE

    # Seeds 5 and 6 made demonstrations, 9 was tried and rejected: all three start episodes a demo could start.
    recording = {"episodes": [{"seed": 5}, {"seed": 6}], "rejected_seeds": {"microwave": [9]}}
    (tmp_path / RECORDING_FILE).parent.mkdir(parents=True)
    (tmp_path / RECORDING_FILE).write_text(json.dumps(recording))
    check_held_out(tmp_path, 10, 20)
    check_held_out(tmp_path, 0, 5)  # 0..4
    for first, episodes in ((0, 6), (6, 1), (9, 1), (7, 3)):
        with pytest.raises(ValueError, match=r"include \d+ recording seeds"):
            check_held_out(tmp_path, first, episodes)


def test_the_evaluation_seeds_lie_outside_every_seed_the_recorder_tries():
    """The recorder tries task i's seeds from i * SEEDS_PER_TASK (recording seed 0), at most
    max_attempts_per_episode (4) times the demonstrations per task; the standard budget evaluates 20 per task."""
    from lerobot_oci.benchmark.cells import EVAL_SEED
    from lerobot_oci.data.record_kitchen import SEEDS_PER_TASK

    budget = BUDGETS["standard"]
    tried = {i * SEEDS_PER_TASK + k for i in range(len(budget.tasks)) for k in range(4 * max(budget.demos))}
    assert not tried & set(range(EVAL_SEED, EVAL_SEED + budget.eval_episodes))


def test_the_command_refuses_bad_shards_and_model_pairs(tmp_path, capsys):
    from lerobot_oci.cli import build_parser, main

    with pytest.raises(SystemExit) as error:
        main(["benchmark", "--out", str(tmp_path), "--shard", "2/2"])
    assert error.value.code == 2
    with pytest.raises(SystemExit) as error:
        main(["benchmark", "--out", str(tmp_path), "--mllm-model", "blip2"])
    assert error.value.code == 2 and "backend=model" in capsys.readouterr().err
    parser, _ = build_parser()
    args = parser.parse_args(["benchmark", "--out", str(tmp_path), "--mllm-model", "blip2=Salesforce/blip2-opt-2.7b"])
    assert dict(args.mllm_model) == {"blip2": "Salesforce/blip2-opt-2.7b"}
