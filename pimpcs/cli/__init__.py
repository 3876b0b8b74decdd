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

import functools
import sys
import warnings
from collections.abc import Callable
from typing import Any

from hydra.core.hydra_config import HydraConfig
from omegaconf.errors import OmegaConfBaseException

from pimpcs.config import CONF as _CONF
from pimpcs.config import ConfigError
from pimpcs.util.heap import skip_final_collection
from pimpcs.util.interrupts import crash_report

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


def guarded(prog: str) -> Callable[[Callable[[Any], Any]], Callable[[Any], Any]]:
    """A Hydra command's body under one handler: a config error (pimpcs's or OmegaConf's, e.g.
    an unresolved interpolation) is one line and exit 2; an unexpected exception is one line
    naming the command, the overrides and the log file holding the traceback (the job's
    output folder), exit 1. Never a traceback on the console."""

    def wrap(fn: Callable[[Any], Any]) -> Callable[[Any], Any]:
        @functools.wraps(fn)
        def body(cfg: Any) -> Any:
            # a job in a joblib worker of Hydra's launcher: its exit without the final scan
            skip_final_collection()
            try:
                return fn(cfg)
            except ConfigError as e:
                print(f"{prog}: configuration error: {e}", file=sys.stderr)
                sys.exit(2)
            except OmegaConfBaseException as e:  # e.g. ${...} that does not resolve: one line
                key = getattr(e, "full_key", None)
                first = str(e).splitlines()[0] if str(e) else type(e).__name__
                where = f"{key}: " if key else ""
                print(f"{prog}: configuration error: {where}{first}", file=sys.stderr)
                sys.exit(2)
            except Exception as e:
                inputs, out = "", None
                try:
                    hc = HydraConfig.get()
                    inputs, out = " ".join(hc.overrides.task), hc.runtime.output_dir
                except Exception:  # no Hydra context (a direct call)
                    pass
                sys.exit(crash_report(prog, e, inputs, out))

        return body

    return wrap
