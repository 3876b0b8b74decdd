"""Table I of the paper, defined once: each row's loss terms, whether it uses the auxiliary
set, and the values the paper printed for it (success, safe, landing time, tracking error).

Everything else derives from :data:`ROWS`: the pipeline's row number of a run
(:func:`controller_number`), the report's loss labels and the paper's column; the Hydra files
``conf/controller/no<N>.yaml`` are checked against it (``tests/test_configs.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

from pimpcs.learn.losses import term_from_label, term_label  # noqa: F401 - the report reads them here


@dataclass(frozen=True)
class Row:
    terms: tuple[str, ...]  # names of pimpcs.learn.losses.TERMS
    aux: bool  # the auxiliary set is on
    paper: tuple[float, float, float, float]  # printed success, safe, time (s), tracking


ROWS: dict[int, Row] = {
    1: Row(("L1",), False, (0.76, 0.90, 6.65, 0.035)),
    2: Row(("L1", "L2"), False, (0.83, 0.84, 6.55, 0.051)),
    3: Row(("L1", "L2", "L3", "L4"), False, (0.94, 0.72, 7.56, 0.455)),
    4: Row(("L1", "L2", "L3"), False, (1.00, 0.42, 6.25, 0.015)),
    5: Row(("L1", "L3"), False, (0.73, 0.44, 6.47, 0.163)),
    6: Row(("L1", "L2", "L3~", "L4~"), True, (0.96, 0.76, 7.58, 0.206)),
    7: Row(("L1", "L2", "L3~"), True, (1.00, 0.61, 6.26, 0.013)),
    8: Row(("L1", "L3~"), True, (0.87, 0.53, 6.74, 0.043)),
}
# Controls beside Table I's rows (conf/controller/no1w.yaml, no1t.yaml): their
# run tag ``controller`` read back without its ``no`` and the report's label. Not rows of the
# paper: no printed values.
CONTROLS: dict[str, str] = {
    "1w": "control: L1 Jacobian-weighted (the matched L2's metric, no model)",
    "1t": "control: L1, lr / epochs / schedule tuned on val (same budget)",
}
TABLE_I = {no: (r.terms, r.aux) for no, r in ROWS.items()}  # number -> (terms, uses aux)


def controller_label(no: int | str) -> str:
    """A Table I row's one name (the Hydra choice ``controller=no7``): tags, parameters, run
    and model names, metric prefixes, reports and docs."""
    return f"no{no}"


def controller_number_of(name: str | None) -> str | None:
    """A ``controller`` tag read back as its row number (``no7`` and the older ``7``, ``No. 7``
    -> ``7``); any other name (a custom loss set, a peer) unchanged."""
    if name is None:
        return None
    s = str(name).strip()
    for p in ("No. ", "no"):  # a row (no7) or a control beside the rows (no1w)
        if s.startswith(p) and s[len(p) : len(p) + 1].isdigit():
            return s[len(p) :]
    return s


LOSSES = {no: ",".join(map(term_label, r.terms)) for no, r in ROWS.items()}  # "L1,L2,L3_aux"
PAPER = {no: r.paper for no, r in ROWS.items()}  # number -> the paper's printed values


def controller_number(terms: tuple[str, ...], aux_enabled: bool) -> int | None:
    """The Table I row this loss set and sampler reproduce, if any."""
    for no, r in ROWS.items():
        if set(r.terms) == set(terms) and r.aux == aux_enabled:
            return no
    return None
