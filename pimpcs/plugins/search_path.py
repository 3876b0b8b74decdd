"""The sweep definitions on the config search path: ``sweeps/`` at the project's top level.

``sweeps/`` is a Hydra config root beside ``conf/`` holding the ``sweep`` group (the tuning
studies: ``sweeps/sweep/tune.yaml`` is ``+sweep=tune``). A search-path plugin rather than
``hydra.searchpath`` in ``conf/config.yaml``: a ``hydra.searchpath=[...]`` on the command line
(a system's or an exported trial's folder) replaces the config's list, and would drop the sweeps
with it. The plugin adds them only where the primary config folder is pimpcs's ``conf/``, so no
other Hydra application in the environment sees them.
"""

from __future__ import annotations

from pathlib import Path

from hydra.core.config_search_path import ConfigSearchPath
from hydra.plugins.search_path_plugin import SearchPathPlugin

from pimpcs.config import CONF, SWEEPS


def _is_conf(path: str) -> bool:
    if not path.startswith("file://") and "://" in path:
        return False
    return Path(path.removeprefix("file://")).resolve() == CONF.resolve()


class SweepsSearchPath(SearchPathPlugin):
    """Appends ``file://<project>/sweeps`` to the search path of pimpcs's own commands."""

    def manipulate_search_path(self, search_path: ConfigSearchPath) -> None:
        if any(e.provider == "main" and _is_conf(e.path) for e in search_path.get_path()):
            search_path.append(provider="pimpcs-sweeps", path=f"file://{SWEEPS}")
