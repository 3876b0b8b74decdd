"""The commands' bodies: what ``python -m pimpcs`` and ``python -m pimpcs.<command>`` run.

- :mod:`.main`: ``python -m pimpcs``, one tracked run, an ensemble job, a sweep's job;
- :mod:`.commands`: ``python -m pimpcs.data`` and ``python -m pimpcs.benchmark``;
- :mod:`.experts`: ``python -m pimpcs.experts``, the expert's settings side by side;
- :mod:`.report`: ``python -m pimpcs.report``, the Table I report of a sweep;
- :mod:`.tune`: ``python -m pimpcs.tune show|export``, a tuning study's front and its export;
- :mod:`.ui`: ``python -m pimpcs.ui``, the MLflow UI (and the Optuna dashboard).

The modules ``pimpcs/<command>.py`` only import their ``main`` from here.
"""

from __future__ import annotations

import sys
import warnings

from pimpcs.config import CONF as _CONF

CONF = str(_CONF)  # the Hydra commands' config_path
# Hydra 1.4 instantiates the callbacks of conf/ without an execution whitelist (its own call,
# hydra/_internal/callbacks.py) and warns that config-controlled targets can run any code: for
# pimpcs's own classes, named by pimpcs's own configs, that is no news to the user.
warnings.filterwarnings(
    "ignore",
    message=r"hydra\.utils\.instantiate\(\) resolved _target_='pimpcs\.",
    category=UserWarning,
)


def exit_on_config_error(e: Exception) -> None:
    print(f"pimpcs: configuration error: {e}", file=sys.stderr)
    sys.exit(2)
