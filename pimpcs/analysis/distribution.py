"""Which test scenarios a run's training saw: in-distribution, the same family, or held out.

The robust recipe (``conf/data/dagger.yaml``) draws its DAgger and domain-randomisation rollouts
from scenario definitions that are also test scenarios (no episode reused, the distributions
the same), so for it part of the suite is an in-distribution test; Table I's rows trained on the
nominal plant only. Each run carries the tag ``trained_on`` (the scenarios its data were drawn
under, ``nominal`` for the paper's D; :mod:`pimpcs.runs.tracked`) and the report labels each
test scenario by :func:`label`. The families group scenarios that perturb the
plant the same way (:data:`pimpcs.systems.scenario_families.FAMILIES`):
leave-one-family-out trains without a whole family (``conf/experiment/robust_lofo.yaml``).
"""

from __future__ import annotations

from collections.abc import Iterable

from pimpcs.systems.scenario_families import FAMILIES

FAMILY_OF = {sc: fam for fam, scs in FAMILIES.items() for sc in scs}
IN, FAMILY, HELD_OUT = "in-distribution", "same family", "held-out"


def family(scenario: str) -> str:
    """The family of a scenario (its own name where it has none)."""
    return FAMILY_OF.get(scenario, scenario)


def label(scenario: str, trained_on: Iterable[str]) -> str:
    """:data:`IN` where the training drew from this scenario's own definition, :data:`FAMILY`
    where from another of its family (e.g. trained under ``wind``, tested under ``gust``),
    else :data:`HELD_OUT`."""
    seen = set(trained_on)
    if scenario in seen:
        return IN
    if family(scenario) in {family(s) for s in seen}:
        return FAMILY
    return HELD_OUT


def parse(tag: str | None) -> tuple[str, ...] | None:
    """A ``trained_on`` tag (``nominal,wind,...``) as names; None where a run has none."""
    if tag is None or (isinstance(tag, float) and tag != tag):
        return None
    return tuple(s for s in str(tag).split(",") if s)


def scenario_labels(trained: Iterable[str | None], scenarios: Iterable[str]) -> dict[str, str]:
    """Per scenario the :func:`label` of the runs whose ``trained_on`` tags are ``trained``
    (one per run); where the runs differ, ``mixed (k of n held-out)``; {} where no run has
    the tag (logged before it existed)."""
    sets = [parse(t) for t in trained]
    sets = [s for s in sets if s is not None]
    if not sets:
        return {}
    out = {}
    for sc in scenarios:
        labs = [label(sc, s) for s in sets]
        if len(set(labs)) == 1:
            out[sc] = labs[0]
        else:
            out[sc] = f"mixed ({labs.count(HELD_OUT)} of {len(labs)} runs held-out)"
    return out
