"""Two rows compared episode by episode.

Every cell is evaluated from the same seeds, so a task's episode i starts from the same kitchen for every row
and training seed. Counting the episodes only one of two rows succeeded on, and a sign test on those counts,
separates rows more sharply than their pooled means' standard errors, which ignore the pairing."""

from __future__ import annotations

import math
from collections import defaultdict

from lerobot_oci.benchmark.cells import Cell

REFERENCES = ("plain", "oci[tiny]")  # what every other row is compared with: the baseline, and OCI for its variants


def sign_test(wins: int, losses: int) -> float:
    """Two-sided exact binomial test of `wins` against `losses` at even odds (the episodes both or neither row
    succeeded on carry no information about which is better, so they are not counted)."""
    n = wins + losses
    tail = sum(math.comb(n, k) for k in range(min(wins, losses) + 1)) / 2**n
    return min(1.0, 2 * tail)


def episode_outcomes(records: list[dict]) -> dict:
    """outcomes[row][column][(view, seed, eval_seed, task, episode)]: whether that episode succeeded."""
    outcomes: dict = defaultdict(lambda: defaultdict(dict))
    for record in records:
        cell = Cell(**record["cell"])
        for task, result in record["per_task"].items():
            for episode, success in enumerate(result["successes"]):
                key = (cell.view, cell.seed, record.get("eval_seed"), task, episode)
                outcomes[cell.row][cell.column][key] = success
    return outcomes


def wins_and_losses(mine: dict, theirs: dict, episodes) -> tuple[int, int]:
    """Of `episodes` (keys of both outcome tables), how many only `mine` succeeded on, and only `theirs`."""
    return sum(mine[k] and not theirs[k] for k in episodes), sum(theirs[k] and not mine[k] for k in episodes)


def paired(records: list[dict]) -> dict:
    """paired[row][column][reference]: `wins` (episodes only `row` succeeded on), `losses` (only the reference),
    `pairs` (episodes both ran: same view, training seed, evaluation seed, task and index) and the sign test's
    `p`, for each reference in `REFERENCES` that ran in that column and is not `row` or a reference before it."""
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
                wins, losses = wins_and_losses(episodes, theirs, shared)
                result[row][column][reference] = {
                    "wins": wins,
                    "losses": losses,
                    "pairs": len(shared),
                    "p": sign_test(wins, losses),
                }
    return result
