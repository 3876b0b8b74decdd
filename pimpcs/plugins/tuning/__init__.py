"""Optuna tuning as a Hydra sweeper: ``python -m pimpcs +sweep=tune -m``.

An ask-and-tell driver of our own (see the docs' "Tuning" for why not hydra-optuna-sweeper):
each trial samples the search space of ``sweeps/sweep/tune.yaml``, launches one Hydra job per seed
through the configured launcher (``n_parallel`` trials at a time), and tells Optuna the mean
over seeds of the objectives (success and safe rate by default: multi-objective). A trial with
any failed seed is told FAIL and the study goes on.

The parts, one job each:

- :mod:`~pimpcs.plugins.tuning.sweeper`: the Hydra sweeper, a thin class (settings,
  ``setup``, ``sweep``);
- :mod:`~pimpcs.plugins.tuning.trials`: asking and telling a trial, mirrored in MLflow;
- :mod:`~pimpcs.plugins.tuning.scheduling`: in batches or refilling each free slot;
- :mod:`~pimpcs.plugins.tuning.recovery`: heartbeats, Optuna's retry of stale trials, and
  closing what a killed driver left RUNNING in MLflow;
- :mod:`~pimpcs.plugins.tuning.storage`: the study's storage, its locks and timeouts;
- :mod:`~pimpcs.plugins.tuning.space`: the search space as Optuna distributions;
- :mod:`~pimpcs.plugins.tuning.results`: the Pareto front and the study's summary metrics;

Its command line, ``python -m pimpcs.tune show|export``, is :mod:`pimpcs.cli.tune`.
"""

from pimpcs.plugins.tuning.sweeper import OptunaSweeper

__all__ = ["OptunaSweeper"]
