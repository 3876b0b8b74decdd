"""The process pool of the expert's rollouts and labels: loky here, or Ray on a cluster.

Core code calls :func:`pool` and never names a backend: ``loky`` processes by default (never
threads: CasADi objects are not thread-safe), each running :func:`~pimpcs.util.interrupts.
worker_init` so it dies with this process; inside ``with ray_backend(address)`` (the commands'
``backend=ray``) the same ``Parallel`` calls become Ray tasks through joblib's Ray backend
(``ray.util.joblib``), spread over the cluster's CPUs. Results are the same either way: each
chunk is computed alone from its inputs, and the chunks are put back in order.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from joblib import Parallel

from pimpcs.util.interrupts import worker_init

log = logging.getLogger(__name__)
BACKENDS = ("loky", "ray")
_active: list[str] = []  # the backends of the enclosing ray_backend() blocks


def pool(n_jobs: int, **kwargs: Any) -> Parallel:
    """A joblib ``Parallel`` of ``n_jobs`` workers on the active backend (loky or Ray)."""
    if _active and _active[-1] == "ray":
        # joblib's Ray backend returns lists only: the progress bar then moves at the end
        kwargs["return_as"] = "list"
        return Parallel(n_jobs=n_jobs, backend="ray", **kwargs)
    return Parallel(
        n_jobs=n_jobs,
        backend="loky",
        initializer=worker_init,
        initargs=(os.getpid(),),
        **kwargs,
    )


@contextlib.contextmanager
def ray_backend(address: str | None = "auto") -> Iterator[None]:
    """Run the pools opened inside on Ray: the cluster at ``address`` (``auto``: this machine's
    or ``$RAY_ADDRESS``; null: a local one), joined here unless this process is already in one
    (a Ray launcher's job)."""
    # ray comes from the scale extra, which may be missing (docs/development.md, Imports)
    import ray
    from ray.util.joblib import register_ray

    if not ray.is_initialized():
        log.info("rollouts on Ray at %s", address or "a new local cluster")
        connect_ray(address, setting="ray_address", log_to_driver=False)
    register_ray()
    _active.append("ray")
    try:
        yield
    finally:
        _active.pop()


class RayAuthError(RuntimeError):
    """A Ray cluster refused this process for want of its authentication token."""


TOKEN_HELP = (
    "Ray clusters from 2.61 on use token authentication: every node and every driver needs "
    "the cluster's token. Copy it from the head node (`ray get-auth-token`) to "
    "~/.ray/auth_token on this machine, or point RAY_AUTH_TOKEN_PATH at a file holding it "
    "(or set RAY_AUTH_TOKEN to the token itself); docs/experiments.md, 'Many machines'."
)


class RayUnreachable(RuntimeError):
    """No Ray cluster answers at the address a setting names."""


def ray_endpoint(address: str) -> tuple[str, int] | None:
    """``host:port`` (or ``ray://host:port``) -> ``(host, port)``; None for ``auto`` / local."""
    rest = address.split("://", 1)[-1]
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit() or not host:
        return None
    return host.strip("[]"), int(port)


def check_ray_reachable(address: str | None, setting: str, timeout: float = 5.0) -> None:
    """Whether something listens at an explicit ``host:port``: Ray 2.61 answers an address
    where nothing listens with an authentication error, which would send a user after a token.
    Raises :class:`RayUnreachable` naming ``setting`` and the value; ``auto``/null: no check."""
    ep = ray_endpoint(address) if address else None
    if ep is None:
        return
    try:
        socket.create_connection(ep, timeout=timeout).close()
    except OSError as e:
        raise RayUnreachable(
            f"{setting}={address!r} is invalid: no Ray cluster answers at {ep[0]}:{ep[1]} "
            f"({e.strerror or e}). Give the head node's GCS address (host:6379 by default; "
            "`ray status` on the head prints it), `auto` for this machine's cluster, or "
            "backend=loky for this machine's processes"
        ) from None


def connect_ray(address: str | None, setting: str, **init: Any) -> None:
    """``ray.init(address=address, **init)``; an address where nothing listens becomes
    :class:`RayUnreachable`, no cluster for ``auto`` too, and a refused token
    :class:`RayAuthError`, each naming ``setting`` (the config key that holds ``address``)."""
    import ray
    from ray.exceptions import AuthenticationError

    check_ray_reachable(address, setting)
    kw = dict(init)
    if address is not None:
        kw["address"] = address
    try:
        ray.init(**kw)
    except ConnectionError as e:
        if isinstance(e, AuthenticationError):
            raise _auth_error(address, setting, e) from None
        raise RayUnreachable(
            f"{setting}={address!r}: no Ray cluster found ({e}). Start one (`ray start --head`), "
            "give its address (host:port), or use backend=loky"
        ) from None


def _auth_error(address: str | None, setting: str, e: Exception) -> RayAuthError:
    """A refused token, with where this process looked for one."""
    path = os.environ.get("RAY_AUTH_TOKEN_PATH")
    where = (
        f"RAY_AUTH_TOKEN_PATH={path}" if path else
        "RAY_AUTH_TOKEN" if os.environ.get("RAY_AUTH_TOKEN") else
        "no RAY_AUTH_TOKEN_PATH or RAY_AUTH_TOKEN set, ~/.ray/auth_token "
        + ("present" if Path.home().joinpath(".ray", "auth_token").is_file() else "absent")
    )  # fmt: skip
    return RayAuthError(
        f"the Ray cluster at {setting}={address!r} refused this process ({where}): "
        f"{e}. {TOKEN_HELP}"
    )


def backend(name: str, address: str | None = "auto") -> contextlib.AbstractContextManager:
    """``loky`` (nothing to do) or :func:`ray_backend`; ValueError for anything else."""
    if name not in BACKENDS:
        raise ValueError(f"backend={name!r} is invalid: one of {list(BACKENDS)}")
    return ray_backend(address) if name == "ray" else contextlib.nullcontext()
