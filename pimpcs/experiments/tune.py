"""The tuning sweeper's former module, kept so that its names stay importable from here.

The code lives in :mod:`pimpcs.experiments.tuning`; an install made before the split still
registers ``pimpcs.experiments.tune:OptunaSweeper`` as its ``hydra.plugins`` entry point until
it is reinstalled (``pip install -e .``).
"""

from pimpcs.experiments.tuning.cli import (
    LookupFailed,
    default_export,
    export_trial,
    load_existing_study,
    main,
    open_existing_storage,
    pick_trial,
)
from pimpcs.experiments.tuning.recovery import Heartbeat, RetryInterrupted, interrupted_trials
from pimpcs.experiments.tuning.results import front_trials, study_summary, write_front
from pimpcs.experiments.tuning.space import distributions
from pimpcs.experiments.tuning.storage import (
    default_storage,
    first_use_lock,
    rdb_storage,
    sqlite_path,
)
from pimpcs.experiments.tuning.storage import retry_class as _retry_class
from pimpcs.experiments.tuning.sweeper import OptunaSweeper

__all__ = [
    "Heartbeat",
    "LookupFailed",
    "OptunaSweeper",
    "RetryInterrupted",
    "_retry_class",
    "default_export",
    "default_storage",
    "distributions",
    "export_trial",
    "first_use_lock",
    "front_trials",
    "interrupted_trials",
    "load_existing_study",
    "main",
    "open_existing_storage",
    "pick_trial",
    "rdb_storage",
    "sqlite_path",
    "study_summary",
    "write_front",
]
