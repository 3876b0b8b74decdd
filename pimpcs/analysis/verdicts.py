"""The paper's conclusions tested on a sweep's runs (part of the report).

Each conclusion is a set of (treatment, control) controller pairs on a metric; each pair is one
:class:`~pimpcs.analysis.paired.Comparison`. Rates are tested with the training seeds and the
test episodes both random, two-sided (:func:`pimpcs.analysis.paired.binary`, from the runs'
per-episode ``outcomes.json``; runs without it: Welch over seeds); continuous metrics with a
paired t test over seeds. Where the runs carry the proof stage's ``verify/fraction_of_D``
(``verify.enabled=true``), a formal claim (:data:`FORMAL_CONCLUSIONS`) on the nominal scope: a
paired t test over seeds of the runs' proved share of D (one proof per run, so the seeds are the
only random factor). Holm over every comparison of one report (of one cell), the family
named on each comparison. A conclusion is *supported* (*contradicted*) where more than half of
its comparisons are significant after Holm in (against) the claimed direction.
"""

from __future__ import annotations

import math
from dataclasses import asdict

import pandas as pd

from pimpcs.analysis import inference, paired
from pimpcs.analysis.outcome_tables import outcome_tables
from pimpcs.analysis.paired import OUTCOMES, Comparison, EpisodeMismatch, with_holm
from pimpcs.analysis.table_i import controller_label
from pimpcs.simulation.metrics import SUITE_SPLITS

# the nominal scenario (the paper's evaluation), the whole suite, and the suite split by what the
# expert does (pimpcs.simulation.metrics.expert_split): where the MPC lands >= 0.9 of the
# episodes, and beyond the expert (the rest)
PREFIXES = ["", "suite_", *SUITE_SPLITS]
SCOPE_NAMES = {
    "": "nominal",
    "suite_": "suite",
    "expert_solved": "suite, expert-solved scenarios",
    "beyond_expert": "suite, beyond the expert",
}


def column(prefix: str, metric: str) -> str:
    """The runs' column of ``metric`` in a scope: ``<prefix><metric>``, or for a part of the
    expert split ``suite_<metric>_<part>`` (e.g. ``suite_success_rate_expert_solved``)."""
    return f"suite_{metric}_{prefix}" if prefix in SUITE_SPLITS else prefix + metric


def base_metric(col: str) -> str:
    """The metric of a scope's column (:func:`column` undone)."""
    for part in SUITE_SPLITS:
        if col.startswith("suite_") and col.endswith("_" + part):
            return col[len("suite_") : -len(part) - 1]
    return col.removeprefix("suite_")


class SplitMismatch(EpisodeMismatch):
    """Runs whose expert splits (the scenarios their MPC solves) differ."""


def split_scenarios(part: str, outcomes: list[dict]) -> list[str]:
    """The scenarios of ``part`` (``expert_solved`` / ``beyond_expert``) that every run's
    ``outcomes.json`` names alike; raises :class:`SplitMismatch` where they differ or a run has
    none (logged before the split existed)."""
    got = {tuple(o.get("expert_split", {}).get(part, ())) if "expert_split" in o else None
           for o in outcomes}  # fmt: skip
    if None in got:
        raise SplitMismatch("a run's outcomes carry no expert split")
    if len(got) != 1:
        raise SplitMismatch(f"the runs' MPC solved different scenarios ({part})")
    return list(next(iter(got)))


# The paper's four conclusions as (claim, metric, direction, [(treatment, control), ...])
CONCLUSIONS = [
    (
        "1. physics-informed losses raise success over L1 alone",
        [("success_rate", +1, [(k, 1) for k in range(2, 9)])],
    ),
    (
        "2. the Lyapunov loss L3 raises success (vs no2, L1+L2)",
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
    # the controls (pimpcs.analysis.table_i.CONTROLS): tested only where the sweep ran them
    (
        "5. (control) L2 helps beyond a re-weighted imitation metric: no2 over no1w "
        "(L1 weighted by the matched L2's metric)",
        [("success_rate", +1, [(2, "1w")]), ("safe_rate", +1, [(2, "1w")])],
    ),
    (
        "6. (control) the physics-informed rows beat an L1 given its own tuning (no1t)",
        [("success_rate", +1, [(k, "1t") for k in range(2, 9)])],
    ),
]


# The formal claims (the run's verify stage, pimpcs.runs.proof), as CONCLUSIONS: tested where
# some run carries the metric, on the nominal scope only (a run has one proof, not one per
# scenario), with a paired t test over seeds (pimpcs.analysis.paired.paired_seeds)
FORMAL_CONCLUSIONS = [
    (
        "7. (formal) the Lyapunov loss L3 enlarges the proved region of attraction (its share "
        "of D, vs no2, L1+L2)",
        [("verify/fraction_of_D", +1, [(k, 2) for k in (3, 4, 5, 6, 7, 8)])],
    ),
]
FORMAL_METRICS = {m for _, parts in FORMAL_CONCLUSIONS for m, _, _ in parts}


def conclusions(df: pd.DataFrame, prefix: str = "") -> list[tuple]:
    """The claims tested on ``prefix`` for the runs ``df``: :data:`CONCLUSIONS`, and on the
    nominal scope (``prefix`` "") each formal claim whose metric some FINISHED run has."""
    ok = df[df.status == "FINISHED"]
    has = {m for m in FORMAL_METRICS if m in ok and ok[m].notna().any()}
    formal = [c for c in FORMAL_CONCLUSIONS if not prefix and {m for m, _, _ in c[1]} & has]
    return CONCLUSIONS + formal


def _scenarios(prefix: str, outcomes: dict | list[dict]) -> list[str]:
    """The scenarios whose episodes a metric prefix averages (``suite_``: every one; a part of
    the expert split: its scenarios, alike in every run of ``outcomes``)."""
    outs = outcomes if isinstance(outcomes, list) else [outcomes]
    if prefix in SUITE_SPLITS:
        return split_scenarios(prefix, outs)
    outcomes = outs[0]
    if prefix == "suite_":
        return sorted(outcomes["scenarios"])
    return {"": ["nominal"]}.get(prefix, [prefix.rstrip("/")])


def compare(
    ok: pd.DataFrame, a: str, b: str, metric: str, prefix: str = "", outcomes: dict | None = None
) -> Comparison:
    """No. ``a`` minus No. ``b`` on ``prefix + metric`` over the FINISHED runs ``ok``.

    Rates, where every run has ``outcomes.json`` and the runs met the same episodes (or each
    seed its own, alike for both controllers): seeds and episodes random
    (:func:`paired.binary`), paired by seed over the seeds both have, unpaired over all their
    seeds where they share none. Continuous metrics: the paired t test over the seeds both
    have. Otherwise the unpaired Welch test over seeds, whose ``note`` says why."""
    col = column(prefix, metric)
    ra, rb = ok[ok.controller == a], ok[ok.controller == b]
    names = {"metric": col, "treatment": a, "control": b}

    def unpaired(note: str) -> Comparison:
        return paired.welch(ra[col].to_numpy(float), rb[col].to_numpy(float), **names, note=note)

    binary = metric in paired.BINARY
    outcomes = outcomes or {}

    def tables(runs_a: list, runs_b: list, by_seed: bool) -> Comparison:
        if any(outcomes.get(x) is None for x in (*runs_a, *runs_b)):
            return unpaired(f"runs without {OUTCOMES}")
        oa, ob = [outcomes[x] for x in runs_a], [outcomes[x] for x in runs_b]
        try:
            ta, tb, shared = outcome_tables(
                oa, ob, _scenarios(prefix, oa + ob), paired.BINARY[metric], paired_seeds=by_seed
            )
        except EpisodeMismatch as e:
            return unpaired(f"not paired: {e}")
        return paired.binary(ta, tb, by_seed, shared, **names)

    has_ids = "run_id" in ok
    if "seed" not in ok:
        if binary and has_ids and len(ra) and len(rb):
            return tables(list(ra.run_id), list(rb.run_id), False)
        return unpaired("no seed tags")
    first = {c: r.drop_duplicates("seed").set_index("seed") for c, r in ((a, ra), (b, rb))}
    seeds = sorted(set(first[a].index) & set(first[b].index), key=str)
    if not seeds:
        if binary and has_ids and len(ra) and len(rb):
            return tables(list(first[a].run_id), list(first[b].run_id), False)
        return unpaired("no seed in common")
    if not binary:
        return paired.paired_seeds(
            first[a].loc[seeds, col].to_numpy(float), first[b].loc[seeds, col].to_numpy(float),
            **names,
        )  # fmt: skip
    if not has_ids:
        return unpaired(f"runs without {OUTCOMES}")
    return tables(
        [first[a].loc[s, "run_id"] for s in seeds], [first[b].loc[s, "run_id"] for s in seeds], True
    )


def claim_comparisons(
    df: pd.DataFrame, prefix: str = "", outcomes: dict | None = None, claims: list | None = None
) -> list[list[Comparison]]:
    """Per claim (``claims``, default :func:`conclusions`), its comparisons on ``prefix +
    metric`` (``suite_``: the suite's means); a metric the runs do not have, or a controller
    missing, is left out."""
    ok = df[df.status == "FINISHED"]
    present = set(ok.controller.dropna())
    out = []
    for _, parts in conclusions(df, prefix) if claims is None else claims:
        out.append(
            [
                compare(ok, str(a), str(b), metric, prefix, outcomes)
                for metric, _, pairs in parts
                if column(prefix, metric) in ok.columns
                for a, b in pairs
                if str(a) in present and str(b) in present
            ]
        )
    return out


def _g(x: float, spec: str = ".2g") -> str:
    return "n/a" if x is None or math.isnan(x) else format(x, spec)


def _mde(c: Comparison, spec: str = ".2g") -> str:
    """The MDE, or ``at the ceiling`` where both controllers are at the same bound."""
    return inference.CEILING if c.at_ceiling else _g(c.mde, spec)


def side(key: str) -> str:
    """A comparison's side as named everywhere else: a Table I row or control by its
    controller name (``7`` -> ``no7``, ``1w`` -> ``no1w``), a peer by its own (``do_mpc_like``)."""
    return controller_label(key) if str(key)[:1].isdigit() else str(key)


def evidence(c: Comparison) -> str:
    """One comparison as a line: effect, CI, test, raw and Holm p, MDE, pairs, seeds."""
    lo, hi = c.ci
    ci = "n/a" if math.isnan(lo) else f"[{lo:+.3g}, {hi:+.3g}]"
    mde = inference.CEILING if c.at_ceiling else f"MDE {_g(c.mde)}"
    txt = (
        f"{c.metric} {side(c.treatment)} - {side(c.control)} = {_g(c.effect, '+.3g')} {ci}; "
        f"{c.test}"
        + (f" ({c.note})" if c.note else "")
        + f": p={_g(c.p)}, Holm p={_g(c.p_holm)}, {mde}, "
        f"{c.n_pairs} paired episodes, {c.n_seeds} seeds"
    )
    if c.test == paired.SEEDS_EPISODES or (paired.random_effects(c) and c.n_pairs):
        txt += f" (n10={c.n10}, n01={c.n01}; these networks differ (episodes): McNemar p="
        txt += f"{_g(c.p_episodes)}, not the verdict)"
    return txt


def judge(per_claim: list[list[Comparison]], claims: list | None = None) -> list[dict]:
    """The verdict of each claim (``claims``, default :data:`CONCLUSIONS`) from its
    comparisons' Holm-corrected p-values (``p_holm``; never McNemar's ``p_episodes``):
    supported (contradicted) where more than half are significant in (against) the claimed
    direction."""
    out = []
    for (claim, parts), comps in zip(CONCLUSIONS if claims is None else claims, per_claim):
        sig = [c for c in comps if not math.isnan(c.p_holm) and c.p_holm < paired.ALPHA]
        # the claimed direction of each comparison's metric (prefix + metric)
        sign = {m: s for m, s, _ in parts}
        signed = [c.effect * sign[base_metric(c.metric)] for c in sig]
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


def family(n: int, prefixes: list[str], cell: str | None = None) -> str:
    """The name of one Holm family: every comparison of one Table I's verdicts."""
    scopes = " and ".join(SCOPE_NAMES.get(p, p) for p in prefixes)
    where = f" of cell `{cell}`" if cell is not None else ""
    return f"every comparison of the Table I verdicts{where} ({scopes}; {n} comparisons)"


def verdict_cells(
    frames: list[pd.DataFrame],
    prefixes: list[str],
    outcomes: dict | None = None,
    names: list[str | None] | None = None,
) -> list[list[list[dict]]]:
    """Per frame (a cell's runs, named ``names``), the verdicts on each metric prefix; Holm's
    correction over each cell's comparisons, all its prefixes together (the family of one
    Table I: a cell, e.g. one data size, is its own question), the family named."""
    out = []
    for f, name in zip(frames, names or [None] * len(frames)):
        claims = [conclusions(f, p) for p in prefixes]
        cell = [claim_comparisons(f, p, outcomes, c) for p, c in zip(prefixes, claims)]
        comps = [c for s in cell for cl in s for c in cl]
        flat = iter(with_holm(comps, family(len(comps), prefixes, name)))
        out.append([judge([[next(flat) for _ in cl] for cl in s], c) for s, c in zip(cell, claims)])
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
    """What the verdict tables' columns mean: the tests (two-sided; rates with seeds and
    episodes random), the Holm family, and which comparisons fell back on older tests."""
    comps = [c for x in vs for c in x["tests"]]
    n_welch = sum(c.test == paired.WELCH for c in comps)
    n_random = sum(paired.random_effects(c) for c in comps)
    n_formal = sum(c.metric in FORMAL_METRICS for c in comps)
    n_seeds_t = sum(c.test == paired.SEEDS and c.metric not in FORMAL_METRICS for c in comps)
    fams = sorted({c.family for c in comps if c.family})
    cells = f", within each of the {n_cells} cells" if n_cells > 1 else ""
    fam = "; ".join(f"*{f}*" for f in fams) if fams else "none"
    a, pw = paired.ALPHA, paired.POWER
    lines = [
        f"Each comparison is treatment - control and asks about the training recipe (does the "
        f"loss term help?) on the distribution of episodes. Rates: two-sided; seeds and "
        f"episodes random ({inference.MOMENTS}: the per-(seed, episode) outcomes of the runs' "
        f"`{OUTCOMES}`, paired by seed on the same test episodes; the estimate's variance from "
        f"the between-seed, between-episode and seed x episode components of the two-way design, "
        f"each estimated by the method of moments and truncated at 0; t on min(seeds, episodes) "
        f"- 1 degrees of freedom; where each seed met its own episodes, the t over seeds). "
        f"Effect: the difference in rate (suite: the scenarios' mean); 95% CI and p from that "
        f"test; MDE: the smallest difference the design detects two-sided at alpha {a} with "
        f"power {pw} (uncorrected), from the seed and episode components and the binomial "
        f"variance of the two rates, never 0; *{inference.CEILING}* where both controllers are "
        f"at the same bound (all 1.00 or all 0.00) in every scenario compared. Holm p: Holm's "
        f"correction over every comparison of one Table I{cells} ({len(comps)} in all); the "
        f"family: {fam}. A comparison counts for its claim where its Holm p is below {a}; one "
        f"seed gives no test (p n/a). *These networks differ (episodes)*: the exact McNemar p on "
        f"the discordant (seed, episode) pairs; it holds the trained networks fixed (one lucky "
        f"seed can make it tiny) and is not used for the verdict.",
    ]
    if n_seeds_t:
        lines += [
            "",
            f"Tracking error ({n_seeds_t} comparisons): a paired t test over seeds of the runs' "
            f"values, two-sided; the runs log no per-episode values, so these hold the episodes "
            f"fixed.",
        ]
    if n_formal:
        lines += [
            "",
            f"The proved share of D (`verify/fraction_of_D`, {n_formal} comparisons; the runs' "
            f"proof stage, `verify.enabled=true`): a paired t test over seeds of the runs' "
            f"values, two-sided, in the same Holm family; one proof per run, so the seeds are "
            f"the only random factor (a run that proved nothing counts as 0).",
        ]
    if n_welch:
        lines += [
            "",
            f"**{n_welch} comparisons fell back to the unpaired Welch test over seeds** (reason "
            f"in the test column: runs logged before `{OUTCOMES}`, or runs that met different "
            f"episodes): these treat the episodes as fixed.",
        ]
    if not n_random and comps:
        lines += ["", "No comparison here had per-episode outcomes (seeds and episodes random)."]
    return lines


def verdict_table(comps: list[Comparison]) -> list[str]:
    """A claim's comparisons as a markdown table."""
    head = ["comparison", "test", "effect", "95% CI", "p", "Holm p", "MDE", "seeds"]
    head += ["paired episodes", "n10 / n01", "these networks differ (episodes): McNemar p"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in comps:
        lo, hi = c.ci
        by_episode = c.test == paired.SEEDS_EPISODES or (paired.random_effects(c) and c.n_pairs)
        cells = [
            f"{c.metric} {side(c.treatment)} - {side(c.control)}",
            c.test + (f": {c.note}" if c.note else ""),
            _g(c.effect, "+.3f"),
            "n/a" if math.isnan(lo) else f"[{lo:+.3f}, {hi:+.3f}]",
            _g(c.p, ".2g"),
            _g(c.p_holm, ".2g"),
            _mde(c, ".3f"),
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


SCOPE_ROWS = {"": "nominal", "suite_": "all", "expert_solved": "expert_solved",
              "beyond_expert": "beyond_expert"}  # fmt: skip  # comparisons.csv's scope column


def comparison_rows(*sets: list[dict], prefixes: list[str] | None = None) -> pd.DataFrame:
    """Every comparison of the verdicts on each scope (``prefixes``, default
    :data:`PREFIXES` in order: nominal, the suite, expert-solved, beyond the expert), one per
    row, its scope in ``scope``."""
    rows = []
    prefixes = prefixes or PREFIXES
    for scope, vs in zip((SCOPE_ROWS.get(p, p) for p in prefixes), sets):
        for x in vs:
            for c in x["tests"]:
                row = {"scope": scope, "claim": x["claim"], **asdict(c)}
                row["ci_low"], row["ci_high"] = row.pop("ci")
                rows.append(row)
    return pd.DataFrame(rows)
