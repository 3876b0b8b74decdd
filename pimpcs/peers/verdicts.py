"""``python -m pimpcs.peers.verdicts --uri URI --study TAG``: the peers' paired verdicts.

A like-for-like comparison of pimpcs with do-mpc over several seeds, tested
as the report tests Table I (:func:`pimpcs.analysis.verdicts.compare`: rates with the training
seeds and the test episodes random, paired by seed on the same test episodes, from the runs'
``outcomes.json``; two-sided; Holm over every comparison printed here, the family named). The
runs are the FINISHED ones tagged ``study=TAG`` (``scripts/peers_like_for_like.sh``), grouped by
their ``controller`` tag (``no1`` -> ``1``; a peer's name), seeds by their ``seed`` tag.

The pairs (treatment - control), each on the suite, its expert-solved scenarios and beyond the
expert (``pimpcs.simulation.metrics.expert_split``), success and safe rate:

- ``do_mpc_like - 1``: do-mpc's Trainer with pimpcs's network, target and step budget against
  pimpcs's No. 1 (L1 alone): what is left is the trainer (box scaling, random 80/20 split,
  plateau schedule, batch 1,000): like for like;
- ``do_mpc_like - do_mpc_on_d``: the same Trainer with pimpcs's network, target and budget
  against its own defaults (5,552 parameters, tanh, the total input, its epochs);
- ``7 - do_mpc_like``: pimpcs's default (No. 7: L1 + L2 + L3~) against the like-for-like peer.
"""

from __future__ import annotations

import argparse
import sys

import pandas as pd

from pimpcs.peers.table import study_runs

PAIRS = (("do_mpc_like", "1"), ("do_mpc_like", "do_mpc_on_d"), ("7", "do_mpc_like"))
SCOPES = ("suite_", "expert_solved", "beyond_expert")
METRICS = ("success_rate", "safe_rate")


def frame(uri: str, study: str, experiment: str = "pimpcs") -> pd.DataFrame:
    """The study's FINISHED runs as the report's frame (run_id, status, controller, seed and
    every metric)."""
    # scipy and torch are imported where used: a command's config check and --help run without them
    # (docs/development.md, Imports)
    from pimpcs.analysis.table_i import controller_number_of

    found = study_runs(uri, study, experiment)
    rows = []
    for r in found:
        t = r.data.tags
        name = t.get("peer") or t.get("controller")
        rows.append(
            {
                "run_id": r.info.run_id,
                "status": r.info.status,
                "controller": controller_number_of(name),
                "seed": t.get("seed"),
                **r.data.metrics,
            }
        )
    if not rows:
        raise ValueError(f"no FINISHED run tagged study={study!r} in {uri}")
    return pd.DataFrame(rows)


def comparisons(df: pd.DataFrame, outcomes: dict, study: str = "") -> list:
    """Every pair of :data:`PAIRS` present, on each scope and rate, Holm over all of them."""
    from pimpcs.analysis.paired import with_holm
    from pimpcs.analysis.verdicts import column, compare

    present = set(df.controller.dropna())
    comps = [
        compare(df, a, b, m, scope, outcomes)
        for a, b in PAIRS
        if a in present and b in present
        for scope in SCOPES
        for m in METRICS
        if column(scope, m) in df
    ]
    fam = f"every peers comparison of study {study!r} ({len(comps)} comparisons)"
    return with_holm(comps, fam)


def markdown(df: pd.DataFrame, comps: list) -> str:
    """The seeds per controller, then the comparisons' table (the report's columns)."""
    from pimpcs.analysis.verdicts import verdict_table

    seeds = df.groupby("controller").seed.nunique()
    head = ", ".join(f"{c}: {n} seeds" for c, n in seeds.items())
    lines = [
        f"Runs (test split): {head}. Two-sided; rates with seeds and episodes random, paired by "
        "seed on the same test episodes; Holm over every comparison below.",
        "",
        *verdict_table(comps),
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pimpcs.peers.verdicts", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--uri", required=True)
    ap.add_argument("--study", required=True)
    ap.add_argument("--experiment", default="pimpcs")
    a = ap.parse_args(argv)
    from pimpcs.analysis.sweep_records import load_outcomes

    try:
        df = frame(a.uri, a.study, a.experiment)
    except ValueError as e:
        print(f"{ap.prog}: error: {e}", file=sys.stderr)
        return 2
    comps = comparisons(df, load_outcomes(a.uri, list(df.run_id)), a.study)
    print(markdown(df, comps))
    return 0


if __name__ == "__main__":
    from pimpcs.util.heap import skip_final_collection

    skip_final_collection()
    sys.exit(main())
