"""Two controllers' runs' per-episode outcomes (``outcomes.json``) as the (seeds, episodes)
tables per scenario that :mod:`pimpcs.analysis.inference` tests, and whether the seeds shared
their episodes."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np


class EpisodeMismatch(ValueError):
    """Runs whose outcomes cannot be laid side by side (different or missing episodes)."""


def outcome_tables(
    runs_a: Sequence[Mapping], runs_b: Sequence[Mapping], scenarios: Sequence[str], field: str,
    paired_seeds: bool = True,
) -> tuple[list[np.ndarray], list[np.ndarray], bool]:  # fmt: skip
    """Two controllers' runs' ``outcomes.json`` (one per seed, in seed order where
    ``paired_seeds``) as per-scenario (seeds, episodes) tables of ``field`` (``success`` or
    ``safe``), and whether the episodes are shared: ``True`` where every run of both met the
    same episodes of a scenario (the same key), ``False`` where each seed met its own (paired
    seeds, the two controllers' seed ``s`` the same key, seeds different keys). Raises
    :class:`EpisodeMismatch` otherwise or where a scenario is missing."""
    ta: list[np.ndarray] = []
    tb: list[np.ndarray] = []
    designs = set()
    for sc in scenarios:
        rows = []
        for side in (runs_a, runs_b):
            got = [r["scenarios"].get(sc) for r in side]
            if any(g is None for g in got):
                raise EpisodeMismatch(f"scenario {sc} is missing from a run's outcomes")
            rows.append(got)
        keys_a, keys_b = [g["key"] for g in rows[0]], [g["key"] for g in rows[1]]
        n = {len(g[field]) for side in rows for g in side}
        if len(n) != 1:
            raise EpisodeMismatch(f"scenario {sc}: the runs met different numbers of episodes")
        if len(set(keys_a) | set(keys_b)) == 1:
            designs.add(True)
        elif paired_seeds and keys_a == keys_b and len(set(keys_a)) == len(keys_a):
            designs.add(False)  # each seed its own episodes, both controllers' seed s alike
        else:
            raise EpisodeMismatch(f"scenario {sc}: the runs met different episodes")
        ta.append(np.array([g[field] for g in rows[0]], np.int64))
        tb.append(np.array([g[field] for g in rows[1]], np.int64))
    if len(designs) > 1:
        raise EpisodeMismatch("some scenarios shared their episodes between seeds, others not")
    return ta, tb, designs != {False}
