"""Two sets of cell records compared episode by episode: a probe against the grid's cells of the same training
seeds (120 epochs against the grid's 60, say), where the benchmark's report pairs rows of one budget only.

    .venv/bin/python examples/pair_records.py \\
        --mine examples/results/probe_long_tasks/plain_fixed5_e120-seed{0,1}.json \\
        --theirs examples/results/benchmark_standard_cells/plain-none-fixed-left-25demos-seed{0,1}.json

Every cell is evaluated from the same seeds, so a task's episode i starts from the same kitchen in both sets; an
episode pairs with the other set's episode of the same view, training seed, evaluation seed, task and index
(`paired.Episode`), so each record meets the other set's record of its own training seed; the records must have
been evaluated with the same `--env.*` flags (layout, image size, views) but for the tasks. Prints each task's
success in both sets over the paired episodes and the won / lost counts with the sign test's p, then the
difference within each training seed with its mean and sd over the seeds (what speaks to the methods rather than
the two sets of checkpoints: `paired.py`) and the t-test's p over the seeds; `--json` writes them too.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from lerobot_oci.benchmark.paired import Episode, comparison, episode_outcomes, seed_differences


def environment(record: dict) -> frozenset[str]:
    """The `--env.*` flags a record was evaluated with, its tasks left out: the layout, the image size and the
    views, none of which the episodes' keys hold, and each of which starts or renders the episodes differently."""
    return frozenset(
        flag
        for flag in record["commands"]["eval"].split()
        if flag.startswith("--env.") and not flag.startswith("--env.task=")
    )


def outcomes(paths: list[Path]) -> tuple[dict[Episode, bool], set[frozenset[str]]]:
    """The records' episodes (whether each succeeded) and the environments they were evaluated in."""
    episodes: dict[Episode, bool] = {}
    environments = set()
    for path in paths:
        try:
            record = json.loads(path.read_text())
            environments.add(environment(record))
            (columns,) = episode_outcomes([record]).values()  # one record is one row ...
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as error:  # unreadable, or not a record
            raise SystemExit(
                f"pair_records: {path} is not a cell record ({error!r}); give OUT/cells/<cell>.json files"
            ) from None
        (own,) = columns.values()  # ... in one column
        if own.keys() & episodes.keys():  # e.g. two records of one training seed: which episode counts is unclear
            raise SystemExit(f"pair_records: {path} repeats episodes of another record in its set; give one per seed")
        episodes |= own
    return episodes, environments


def pair(mine: dict[Episode, bool], theirs: dict[Episode, bool]) -> dict:
    """Per task and over `all`: both sets' success (%) on the episodes they share, and `comparison`'s won / lost;
    `all` also holds the `seed_differences`."""
    shared = mine.keys() & theirs.keys()
    if not shared:
        raise SystemExit(
            "pair_records: the two sets share no episode; they need records of the same training seeds, views and "
            "evaluation seeds"
        )
    tasks = dict.fromkeys(k.task for k in mine if k in shared)  # in the records' own task order
    groups = {task: [k for k in shared if k.task == task] for task in tasks}
    groups["all"] = list(shared)
    return {
        name: {
            "mine": 100 * sum(mine[k] for k in keys) / len(keys),
            "theirs": 100 * sum(theirs[k] for k in keys) / len(keys),
        }
        | comparison(mine, theirs, keys)
        | ({"seeds": seed_differences(mine, theirs, keys)} if name == "all" else {})
        for name, keys in groups.items()
    }


def p_relation(p: float) -> str:
    """A p as it reads after the letter p: "< 0.001", or "= 0.127"."""
    return "< 0.001" if p < 0.001 else f"= {p:.3f}"


def _p_value(p: float) -> str:
    """A p as the table's column holds it: "< 0.001", or "0.127"."""
    return p_relation(p).removeprefix("= ")


def table(pairs: dict) -> str:
    lines = ["| task | mine % | theirs % | won / lost | p | pairs |", "|---|---|---|---|---|---|"]
    for name, figures in pairs.items():
        lines.append(
            f"| {name} | {figures['mine']:.1f} | {figures['theirs']:.1f} | {figures['wins']} / {figures['losses']} "
            f"| {_p_value(figures['p'])} | {figures['pairs']} |"
        )
    seeds = pairs["all"]["seeds"]
    by_seed = ", ".join(f"seed {seed} {difference:+.1f}" for seed, difference in seeds["by_seed"].items())
    spread = "" if seeds["sd"] is None else f" (sd {seeds['sd']:.1f})"
    if (p := seeds["p"]) is not None:
        spread += f", t-test over the seeds p {p_relation(p)}"
    lines.append(f"\nmine - theirs by training seed: {by_seed}; mean {seeds['mean']:+.1f}{spread}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--mine", type=Path, nargs="+", required=True, help="cell records, one per training seed")
    parser.add_argument("--theirs", type=Path, nargs="+", required=True, help="the records to pair them with")
    parser.add_argument("--json", type=Path, help="also write the figures here")
    args = parser.parse_args(argv)
    (mine, mine_environments), (theirs, their_environments) = outcomes(args.mine), outcomes(args.theirs)
    if len(environments := mine_environments | their_environments) > 1:
        differing = sorted(frozenset.union(*environments) - frozenset.intersection(*environments))
        raise SystemExit(
            f"pair_records: the records were evaluated in different environments ({', '.join(differing)}); "
            "pair records of one layout, image size and view"
        )
    pairs = pair(mine, theirs)
    print(table(pairs))
    if args.json:
        args.json.write_text(json.dumps(pairs, indent=1))
    return pairs


if __name__ == "__main__":
    main()
