"""Hydra's basic sweeper, the runs that differ only in their controller and seed trained as
stacked ensembles: ``hydra/sweeper=pimpcs_ensemble`` (``+experiment=ablation -m``).

The jobs are the basic sweeper's (the product of ``hydra.sweeper.params`` and the command line's
sweeps), then grouped by everything but ``controller`` and ``seed``. Each group's controllers
are split into classes whose runs can share one ensemble (the same auxiliary set: a member
without one beside members with one would compute the auxiliary rows too, ~1.6x its cost; the
same everything else), and each class becomes one job, ``ensemble_controllers`` x
``ensemble_seeds``, that logs one MLflow run per member (:func:`pimpcs.runs.tracked.
run_ensemble`), each equal to the job of its controller and seed (``tests/test_ensemble.py``).
Table I's 80 runs are 2 jobs (No. 1-5 and No. 6-8, every seed), one per core.

A group stays one job per run where an ensemble would not train alike (data that depends on
the seed: DAgger, DART, perturbed rollouts; early stopping; the plateau schedule), and where its
jobs already name their ensembles. ``hydra.sweeper.ensemble=false``: one job per run throughout,
as the basic sweeper.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import replace
from itertools import product
from typing import Any

from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import DictConfig, OmegaConf

from pimpcs.config import ConfigError, build_spec, ensemble_refusal

log = logging.getLogger(__name__)

MEMBER_KEYS = ("controller", "seed")
ENSEMBLE_KEYS = ("ensemble_controllers", "ensemble_seeds")


def _key(override: str) -> str:
    return override.split("=", 1)[0]


def _value(job: Sequence[str], key: str) -> str | None:
    return next((o.split("=", 1)[1] for o in job if _key(o) == key), None)


def _unique(xs: list) -> list:
    return list(dict.fromkeys(xs))


def merge_jobs(
    jobs: list[list[str]], compose: Callable[[list[str]], DictConfig]
) -> list[list[str]]:
    """``jobs`` (each a list of overrides) with those that differ only in ``controller`` and
    ``seed`` merged into ensemble jobs (``compose``: a job's config); in their order."""
    groups: dict[tuple[str, ...], list[list[str]]] = {}
    for j in jobs:
        groups.setdefault(tuple(o for o in j if _key(o) not in MEMBER_KEYS), []).append(j)
    out: list[list[str]] = []
    for group in groups.values():
        out += _merge_group(group, compose)
    return out


def _merge_group(
    jobs: list[list[str]], compose: Callable[[list[str]], DictConfig]
) -> list[list[str]]:
    ctrls = [_value(j, "controller") for j in jobs]
    seeds = [_value(j, "seed") for j in jobs]
    cs, ss = _unique(ctrls), _unique(seeds)
    if (
        len(jobs) == 1
        or sorted(zip(ctrls, seeds), key=str) != sorted(product(cs, ss), key=str)
        or any(s is not None and not s.isdigit() for s in ss)
    ):
        return jobs
    first = {c: jobs[ctrls.index(c)] for c in cs}  # each with the first seed
    try:
        cfgs = {c: compose(first[c]) for c in cs}
        if any(OmegaConf.select(cfgs[cs[0]], k) is not None for k in ENSEMBLE_KEYS):
            return jobs  # they name their ensembles
        specs = {c: build_spec(cfgs[c]) for c in cs}
    except ConfigError:
        return jobs  # each job reports its own error
    why = ensemble_refusal(specs[cs[0]])
    if why:
        log.info("one job per run: ensembles would not train alike (%s)", why)
        return jobs
    classes: list[tuple[Any, list[str | None]]] = []  # (a member's spec, the controllers)
    for c in cs:
        sp = specs[c]
        for rep, members in classes:
            alike = replace(sp, seed=rep.seed, loss_set=rep.loss_set) == rep
            if alike and sp.loss_set.forms == rep.loss_set.forms:
                members.append(c)
                break
        else:
            classes.append((sp, [c]))
    out = []
    for _, members in classes:
        extra = []
        if len(members) > 1:
            extra.append(f"ensemble_controllers=[{','.join(str(c) for c in members)}]")
        if len(ss) > 1:
            extra.append(f"ensemble_seeds=[{','.join(str(s) for s in ss)}]")
        out.append([*first[members[0]], *extra])
    return out


class EnsembleSweeper(BasicSweeper):
    """:class:`BasicSweeper` whose runs that differ only in controller and seed are ensemble
    jobs (:func:`merge_jobs`); ``ensemble_subdir``: such a job's ``hydra.sweep.subdir`` (null:
    the sweep's own)."""

    def __init__(
        self,
        max_batch_size: int | None = None,
        params: dict[str, str] | None = None,
        ensemble: bool = True,
        ensemble_subdir: str | None = None,
    ) -> None:
        super().__init__(max_batch_size, params)
        self.ensemble = bool(ensemble)
        self.ensemble_subdir = ensemble_subdir
        self._arguments: list[str] = []

    def jobs(
        self,
        arguments: list[str],
        compose: Callable[[list[str]], DictConfig],
        hydra_overrides: Sequence[str] = (),
    ) -> list:
        """The sweep's jobs, as lists of overrides: ``arguments`` the command line's task
        overrides, ``hydra_overrides`` its ``hydra.*`` ones, ``compose`` a job's config."""
        loader = self.hydra_context.config_loader if self.hydra_context else None
        parsed = OverridesParser.create(config_loader=loader).parse_overrides(
            [*self._parse_config(), *arguments]
        )
        (runs,) = BasicSweeper.split_arguments(parsed, None)
        if not self.ensemble:
            return runs
        merged = merge_jobs(runs, compose)
        plain = {tuple(j) for j in runs}
        ensembles = [tuple(j) not in plain for j in merged]
        if any(ensembles):
            log.info(
                "%d runs as %d jobs, %d of them stacked ensembles (hydra.sweeper.ensemble=false: "
                "one job per run)",
                len(runs),
                len(merged),
                sum(ensembles),
            )
        own = any(_key(o).lstrip("+") == "hydra.sweep.subdir" for o in hydra_overrides)
        if self.ensemble_subdir and not own:  # else the command line's subdir
            merged = [
                [*j, f"hydra.sweep.subdir={self.ensemble_subdir}"] if e else j
                for j, e in zip(merged, ensembles)
            ]
        return merged

    def split_arguments(  # type: ignore[override]  # the basic sweeper's, on self's jobs
        self, overrides: Any, max_batch_size: int | None
    ) -> list[list[list[str]]]:
        assert self.hydra_context is not None and self.config is not None
        loader, master = self.hydra_context.config_loader, self.config
        jobs = self.jobs(
            self._arguments,
            lambda j: loader.load_sweep_config(master, list(j)),
            list(master.hydra.overrides.hydra),
        )
        n = max_batch_size or len(jobs)
        return [jobs[i : i + n] for i in range(0, len(jobs), n)]

    def sweep(self, arguments: list[str]) -> Any:
        self._arguments = list(arguments)
        return super().sweep(arguments)
