"""Two rows compared episode by episode.

Every cell is evaluated from the same seeds, so a task's episode i starts from the same kitchen for every row
and training seed. Counting the episodes only one of two rows succeeded on, and a sign test on those counts,
separates rows more sharply than their pooled means' standard errors, which ignore the pairing. But it separates
two trained policies, not two methods: a cell moves with its training run by as much as the seed moves a row,
so the difference within each training seed, and its spread over the seeds, is what speaks to the rows; a
paired t-test over those differences (`seed_t_test`) is the test of the rows themselves."""

from __future__ import annotations

import math
import statistics
from collections import defaultdict
from typing import NamedTuple

from scipy import stats

from lerobot_oci.benchmark.cells import Cell

REFERENCES = ("plain", "oci[tiny]")  # what every other row is compared with: the baseline, and OCI for its variants


def sign_test(wins: int, losses: int) -> float:
    """Two-sided exact binomial test of `wins` against `losses` at even odds (the episodes both or neither row
    succeeded on carry no information about which is better, so they are not counted)."""
    n = wins + losses
    tail = sum(math.comb(n, k) for k in range(min(wins, losses) + 1)) / 2**n
    return min(1.0, 2 * tail)


def seed_t_test(differences: list[float]) -> float | None:
    """Two-sided p of a one-sample t-test of the within-seed differences against 0: each training seed is one
    independent draw of both rows' training, so the seeds, not the episodes, are the sample. None where it is
    undefined: fewer than two seeds, or differences all equal (no spread to scale them by)."""
    if len(differences) < 2 or statistics.pstdev(differences) == 0:
        return None
    return float(stats.ttest_1samp(differences, 0.0).pvalue)


class Episode(NamedTuple):
    """One evaluation episode of a cell: two rows' episodes with equal keys started from the same kitchen."""

    view: str
    seed: int  # the training seed
    eval_seed: int | None
    task: str
    index: int


def episode_outcomes(records: list[dict]) -> dict:
    """outcomes[row][column][Episode]: whether that episode succeeded."""
    outcomes: dict = defaultdict(lambda: defaultdict(dict))
    for record in records:
        cell = Cell(**record["cell"])
        for task, result in record["per_task"].items():
            for episode, success in enumerate(result["successes"]):
                key = Episode(cell.view, cell.seed, record.get("eval_seed"), task, episode)
                outcomes[cell.row][cell.column][key] = success
    return outcomes


def wins_and_losses(mine: dict, theirs: dict, episodes) -> tuple[int, int]:
    """Of `episodes` (keys of both outcome tables), how many only `mine` succeeded on, and only `theirs`."""
    return sum(mine[k] and not theirs[k] for k in episodes), sum(theirs[k] and not mine[k] for k in episodes)


def comparison(mine: dict, theirs: dict, episodes) -> dict:
    """`wins` and `losses` of `mine` against `theirs` on `episodes`, how many `pairs` that was, the sign test's `p`."""
    wins, losses = wins_and_losses(mine, theirs, episodes)
    return {"wins": wins, "losses": losses, "pairs": len(episodes), "p": sign_test(wins, losses)}


def seed_differences(mine: dict, theirs: dict, episodes) -> dict:
    """`mine`'s success minus `theirs` (points) over each training seed's share of `episodes` (`by_seed`), and
    the `mean` and `sd` of those differences over the seeds (`sd` None with one seed) and `seed_t_test`'s `p`."""
    by_seed: dict[int, list[int]] = defaultdict(list)
    for key in episodes:
        by_seed[key.seed].append(int(mine[key]) - int(theirs[key]))
    differences = {seed: 100 * sum(d) / len(d) for seed, d in sorted(by_seed.items())}
    values = list(differences.values())
    return {
        "by_seed": differences,
        "mean": statistics.mean(values),
        "sd": statistics.stdev(values) if len(values) > 1 else None,
        "p": seed_t_test(values),
    }


def paired(records: list[dict]) -> dict:
    """paired[row][column][reference]: `wins` (episodes only `row` succeeded on), `losses` (only the reference),
    `pairs` (episodes both ran: same view, training seed, evaluation seed, task and index) and the sign test's
    `p`, over the column and `per_task`, and the column's `seed_differences` as `seeds`, for each reference in
    `REFERENCES` that ran in that column and is not `row` or a reference before it."""
    outcomes = episode_outcomes(records)
    result: dict = defaultdict(lambda: defaultdict(dict))
    for row, columns in outcomes.items():
        for column, episodes in columns.items():
            for reference in REFERENCES:
                theirs = outcomes.get(reference, {}).get(column)
                # A reference is compared with those after it only (OCI with plain, not plain again with OCI).
                if row in REFERENCES[: REFERENCES.index(reference) + 1] or not theirs:
                    continue
                shared = episodes.keys() & theirs.keys()
                if not shared:  # e.g. the reference has other training seeds there so far
                    continue
                tasks = sorted({key.task for key in shared})
                per_task = {t: comparison(episodes, theirs, [k for k in shared if k.task == t]) for t in tasks}
                result[row][column][reference] = comparison(episodes, theirs, shared) | {
                    "seeds": seed_differences(episodes, theirs, shared),
                    "per_task": per_task,
                }
    return result
