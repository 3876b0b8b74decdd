"""The paper's conclusions tested on a sweep's runs (part of the report).

Each conclusion is a set of (treatment, control) controller pairs on a metric; each pair is one
:class:`~pimpcs.analysis.paired.Comparison`, tested over training seeds (a paired t test over
seeds of the per-seed differences, on the same test episodes for rates), Holm over every
comparison of one report. A conclusion is *supported* (*contradicted*) where more than half of
its comparisons are significant after Holm in (against) the claimed direction.
"""

from __future__ import annotations

import math
from dataclasses import asdict

import pandas as pd

from pimpcs.analysis import paired
from pimpcs.analysis.paired import OUTCOMES, Comparison, EpisodeMismatch, with_holm

PREFIXES = ["", "suite_"]  # the nominal scenario (the paper's evaluation), the whole suite

# The paper's four conclusions as (claim, metric, direction, [(treatment, control), ...])
CONCLUSIONS = [
    (
        "1. physics-informed losses raise success over L1 alone",
        [("success_rate", +1, [(k, 1) for k in range(2, 9)])],
    ),
    (
        "2. the Lyapunov loss L3 raises success (vs No. 2, L1+L2)",
        [("success_rate", +1, [(k, 2) for k in (3, 4, 5, 6, 7, 8)])],
    ),
    ("3. the feasibility loss L4 raises the safe rate", [("safe_rate", +1, [(3, 4), (6, 7)])]),
    (
        "4. the auxiliary set raises safe and success rates and lowers tracking error",
        [
            ("success_rate", +1, [(6, 3), (7, 4), (8, 5)]),
            ("safe_rate", +1, [(6, 3), (7, 4), (8, 5)]),
            ("tracking_error", -1, [(6, 3), (7, 4), (8, 5)]),
        ],
    ),
]


def _scenarios(prefix: str, outcomes: dict) -> list[str]:
    """The scenarios whose episodes a metric prefix averages (``suite_``: every one)."""
    if prefix == "suite_":
        return sorted(outcomes["scenarios"])
    return {"": ["nominal"]}.get(prefix, [prefix.rstrip("/")])


def compare(
    ok: pd.DataFrame, a: str, b: str, metric: str, prefix: str = "", outcomes: dict | None = None
) -> Comparison:
    """No. ``a`` minus No. ``b`` on ``prefix + metric`` over the FINISHED runs ``ok``, the
    paired t test over the seeds both have: of the per-seed differences in rate on the same
    episodes (rates, where every seed of both has ``outcomes.json`` on the same episodes; with
    McNemar's ``p_episodes`` beside it) or of the per-run values (continuous metrics); else the
    unpaired Welch test, whose ``note`` says why."""
    col = prefix + metric
    ra, rb = ok[ok.controller == a], ok[ok.controller == b]
    names = {"metric": col, "treatment": a, "control": b}

    def unpaired(note: str) -> Comparison:
        return paired.welch(ra[col].to_numpy(float), rb[col].to_numpy(float), **names, note=note)

    if "seed" not in ok:
        return unpaired("no seed tags")
    first = {c: r.drop_duplicates("seed").set_index("seed") for c, r in ((a, ra), (b, rb))}
    seeds = sorted(set(first[a].index) & set(first[b].index), key=str)
    if not seeds:
        return unpaired("no seed in common")
    if metric not in paired.BINARY:
        return paired.paired_seeds(
            first[a].loc[seeds, col].to_numpy(float), first[b].loc[seeds, col].to_numpy(float),
            **names,
        )  # fmt: skip
    outcomes = outcomes or {}
    runs = [(first[a].loc[s].get("run_id"), first[b].loc[s].get("run_id")) for s in seeds]
    if any(outcomes.get(x) is None for r in runs for x in r):
        return unpaired(f"runs without {OUTCOMES}")
    try:
        pairs = [
            paired.pair_outcomes(
                outcomes[x], outcomes[y], _scenarios(prefix, outcomes[x]), paired.BINARY[metric]
            )
            for x, y in runs
        ]
    except EpisodeMismatch as e:
        return unpaired(f"not paired: {e}")
    return paired.paired_binary(pairs, **names)


def claim_comparisons(
    df: pd.DataFrame, prefix: str = "", outcomes: dict | None = None
) -> list[list[Comparison]]:
    """Per claim of CONCLUSIONS, its comparisons on ``prefix + metric`` (``suite_``: the suite's
    means); a metric the runs do not have, or a controller missing, is left out."""
    ok = df[df.status == "FINISHED"]
    present = set(ok.controller.dropna())
    out = []
    for _, parts in CONCLUSIONS:
        out.append(
            [
                compare(ok, str(a), str(b), metric, prefix, outcomes)
                for metric, _, pairs in parts
                if prefix + metric in ok.columns
                for a, b in pairs
                if str(a) in present and str(b) in present
            ]
        )
    return out


def _g(x: float, spec: str = ".2g") -> str:
    return "n/a" if x is None or math.isnan(x) else format(x, spec)


def evidence(c: Comparison) -> str:
    """One comparison as a line: effect, CI, test, raw and Holm p, MDE, pairs, seeds."""
    lo, hi = c.ci
    ci = "n/a" if math.isnan(lo) else f"[{lo:+.3g}, {hi:+.3g}]"
    txt = (
        f"{c.metric} No.{c.treatment} - No.{c.control} = {_g(c.effect, '+.3g')} {ci}; {c.test}"
        + (f" ({c.note})" if c.note else "")
        + f": p={_g(c.p)}, Holm p={_g(c.p_holm)}, MDE {_g(c.mde)}, "
        f"{c.n_pairs} paired episodes, {c.n_seeds} seeds"
    )
    if c.test == paired.SEEDS_EPISODES:
        txt += f" (n10={c.n10}, n01={c.n01}; these networks differ (episodes): McNemar p="
        txt += f"{_g(c.p_episodes)}, not the verdict)"
    return txt


def judge(per_claim: list[list[Comparison]]) -> list[dict]:
    """The verdict of each claim from its comparisons' Holm-corrected seed-level p-values
    (``p_holm``; never McNemar's ``p_episodes``): supported (contradicted) where more than half
    are significant in (against) the claimed direction."""
    out = []
    for (claim, parts), comps in zip(CONCLUSIONS, per_claim):
        sig = [c for c in comps if not math.isnan(c.p_holm) and c.p_holm < paired.ALPHA]
        # the claimed direction of each comparison's metric (prefix + metric)
        signed = [c.effect * next(s for m, s, _ in parts if c.metric.endswith(m)) for c in sig]
        n_for, n_against = sum(x > 0 for x in signed), sum(x < 0 for x in signed)
        if not comps:
            verdict = "not tested (controllers missing)"
        elif n_for > len(comps) / 2:
            verdict = "supported"
        elif n_against > len(comps) / 2:
            verdict = "contradicted"
        else:
            verdict = "not supported"
        out.append(
            {
                "claim": claim,
                "verdict": verdict,
                "significant_for": int(n_for),
                "significant_against": int(n_against),
                "comparisons": len(comps),
                "evidence": [evidence(c) for c in comps],
                "tests": comps,
            }
        )
    return out


def verdict_cells(
    frames: list[pd.DataFrame], prefixes: list[str], outcomes: dict | None = None
) -> list[list[list[dict]]]:
    """Per frame (a cell's runs), the verdicts on each metric prefix; Holm's correction over
    each cell's comparisons, all its prefixes together (the family of one Table I: a cell, e.g.
    one data size, is its own question)."""
    out = []
    for f in frames:
        cell = [claim_comparisons(f, p, outcomes) for p in prefixes]
        flat = iter(with_holm([c for s in cell for cl in s for c in cl]))
        out.append([judge([[next(flat) for _ in cl] for cl in s]) for s in cell])
    return out


def verdict_sets(
    df: pd.DataFrame, prefixes: list[str], outcomes: dict | None = None
) -> list[list[dict]]:
    """The verdicts on each metric prefix, Holm's correction over all their comparisons together
    (the family of one report)."""
    return verdict_cells([df], prefixes, outcomes)[0]


def verdicts(df: pd.DataFrame, prefix: str = "", outcomes: dict | None = None) -> list[dict]:
    """The paper's conclusions tested on ``prefix + metric``, Holm over these comparisons."""
    return verdict_sets(df, [prefix], outcomes)[0]


def verdict_legend(vs: list[dict], n_cells: int = 1) -> list[str]:
    """What the verdict tables' columns mean, and which tests the report fell back on."""
    comps = [c for x in vs for c in x["tests"]]
    n_welch = sum(c.test == paired.WELCH for c in comps)
    cells = f", within each of the {n_cells} cells" if n_cells > 1 else ""
    lines = [
        f"Each comparison is treatment - control and asks about the training recipe (does the "
        f"loss term help?), so it is tested over training seeds: per seed the difference "
        f"between the two controllers (rates: on the same test episodes, (n10 - n01) / "
        f"episodes, with n10 the episodes only the treatment succeeds on and n01 only the "
        f"control; tracking error: the runs' values), then a paired t test over seeds "
        f"of these differences. Effect: their mean; 95% CI: t interval over seeds; p: the paired "
        f"t p; Holm p: Holm's correction over the comparisons of one Table I{cells} "
        f"({len(comps)} in all); "
        f"MDE = (t(0.975, n-1) + t({paired.POWER}, n-1)) sd / sqrt(n) over the n seeds' "
        f"differences, the smallest effect detected with power {paired.POWER} at alpha "
        f"{paired.ALPHA} (uncorrected). A comparison counts for its claim where its Holm p is "
        f"below {paired.ALPHA}; one seed gives no test (p n/a). The last column, *these "
        f"networks differ (episodes)*, is the exact McNemar p on the discordant episodes pooled "
        f"over seeds: it holds the trained networks fixed, so it says whether these particular "
        f"networks differ, and one lucky seed can make it tiny; it is not used for the verdict.",
    ]
    if n_welch:
        lines += [
            "",
            f"**{n_welch} comparisons fell back to the unpaired Welch test over seeds** (reason "
            f"in the test column: runs logged before `{OUTCOMES}`, or runs that met different "
            f"episodes).",
        ]
    return lines


def verdict_table(comps: list[Comparison]) -> list[str]:
    """A claim's comparisons as a markdown table."""
    head = ["comparison", "test", "effect", "95% CI", "p", "Holm p", "MDE", "seeds"]
    head += ["paired episodes", "n10 / n01", "these networks differ (episodes): McNemar p"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in comps:
        lo, hi = c.ci
        by_episode = c.test == paired.SEEDS_EPISODES
        cells = [
            f"{c.metric} No.{c.treatment} - No.{c.control}",
            c.test + (f": {c.note}" if c.note else ""),
            _g(c.effect, "+.3f"),
            "n/a" if math.isnan(lo) else f"[{lo:+.3f}, {hi:+.3f}]",
            _g(c.p, ".2g"),
            _g(c.p_holm, ".2g"),
            _g(c.mde, ".3f"),
            str(c.n_seeds),
            str(c.n_pairs) if c.n_pairs else "-",
            f"{c.n10} / {c.n01}" if by_episode else "-",
            _g(c.p_episodes, ".2g") if by_episode else "-",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def verdict_lines(vs: list[dict]) -> list[str]:
    """Each claim's verdict as a bullet, then its comparisons' table."""
    lines = []
    for x in vs:
        lines.append(
            f"- **{x['claim']}**: {x['verdict']} ({x['significant_for']} of {x['comparisons']} "
            f"comparisons significantly in the claimed direction after Holm, "
            f"{x['significant_against']} against)"
        )
        if x["tests"]:
            lines += ["", *verdict_table(x["tests"]), ""]
    return lines


def comparison_rows(v: list[dict], v_all: list[dict]) -> pd.DataFrame:
    """Every comparison of the verdicts on the nominal scenario and the suite, one per row."""
    rows = []
    for scope, vs in (("nominal", v), ("all", v_all)):
        for x in vs:
            for c in x["tests"]:
                row = {"scope": scope, "claim": x["claim"], **asdict(c)}
                row["ci_low"], row["ci_high"] = row.pop("ci")
                rows.append(row)
    return pd.DataFrame(rows)
