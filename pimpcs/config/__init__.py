"""Config at the edge: validate the composed Hydra config and build the core dataclasses.

Every check names the key, the bad value and the valid choices, so a bad config fails at start,
before any run is opened or any cache entry is written. The system is built once per config
(:func:`build_foundation`) and handed to every builder that checks settings against it.

- :mod:`.nodes`: a node checked against its schema and built (``ConfigError``, ``Top``, ``Cert``);
- :mod:`.paths`: the MLflow store and writable folders;
- :mod:`.suite`: scenarios, splits, the data's growth, the safety filter;
- :mod:`.spec`: the run's settings as one :class:`RunSpec`.
"""

from pimpcs.config.nodes import CONF, SWEEPS, Cert, ConfigError, Top, choices
from pimpcs.config.paths import (
    TRACKING_SCHEMES,
    Tracking,
    check_tracking,
    check_writes,
    store_sources,
    writable_dir,
    writable_file,
)
from pimpcs.config.spec import (
    Built,
    Learner,
    RunSpec,
    build_benchmark,
    build_ensemble,
    build_foundation,
    build_learner,
    build_spec,
    build_system,
    ensemble_refusal,
)
from pimpcs.config.suite import build_data, build_eval, build_safety, build_scenarios

__all__ = [
    "CONF",
    "SWEEPS",
    "TRACKING_SCHEMES",
    "Built",
    "Cert",
    "ConfigError",
    "Learner",
    "RunSpec",
    "Top",
    "Tracking",
    "build_benchmark",
    "build_data",
    "build_ensemble",
    "build_eval",
    "build_foundation",
    "build_learner",
    "build_safety",
    "build_scenarios",
    "build_spec",
    "build_system",
    "check_tracking",
    "check_writes",
    "choices",
    "ensemble_refusal",
    "store_sources",
    "writable_dir",
    "writable_file",
]
