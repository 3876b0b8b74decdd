import os
import time
import uuid

import numpy as np
import pytest

os.environ.setdefault("PIMPCS_PROGRESS", "0")
# Every process the tests start inherits this mark (servers, clusters, commands, browsers), so
# the end of the run can tell whether any of them is still alive (pytest_sessionfinish).
SESSION_MARK = f"PIMPCS_TEST_SESSION={uuid.uuid4().hex}"
os.environ["PIMPCS_TEST_SESSION"] = SESSION_MARK.split("=", 1)[1]

from pimpcs.systems.planar_quadrotor import QuadrotorParams  # noqa: E402


@pytest.fixture(scope="session")
def params() -> QuadrotorParams:
    return QuadrotorParams()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture(scope="session")
def tiny_cache(tmp_path_factory) -> str:
    """``cache_dir=<one folder>`` for the commands run on tests/cli.py's TINY data: D, P, the
    MPC references and the baselines are the same for all of them, so the first test that
    needs them builds them and the others load them (a cold TINY run takes about twice a warm
    one). Tests of the cache itself, of the data stage or of what a run leaves in its own
    folder keep their own. Under xdist both workers share the one folder (beside their own
    base temporary folders): the cache's lock per key lets one producer build an entry while
    the other waits for it, as parallel sweep jobs do."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        d = tmp_path_factory.getbasetemp().parent / "tiny-cache"
        d.mkdir(exist_ok=True)
        return f"cache_dir={d}"
    return f"cache_dir={tmp_path_factory.mktemp('tiny-cache')}"


# ---- real servers on 127.0.0.1 (tests/servers.py), started once per session when asked for ----
@pytest.fixture(scope="session")
def pg():
    from tests.servers import postgres_server

    with postgres_server() as server:
        yield server


@pytest.fixture(scope="session")
def mlflow_pg(pg, tmp_path_factory):
    """``mlflow server`` on a PostgreSQL database, serving artifacts (--artifacts-destination)."""
    from tests.servers import mlflow_server

    with mlflow_server(pg.createdb("mlflow"), tmp_path_factory.mktemp("mlflow-server")) as srv:
        yield srv


@pytest.fixture(scope="session")
def ray_head():
    """A Ray head node on 127.0.0.1 with 2 CPUs."""
    from tests.servers import ray_cluster

    with ray_cluster(num_cpus=2) as cluster:
        # drivers (the commands the tests start) inherit the cluster's token path
        saved = {k: os.environ.get(k) for k in cluster.env}
        os.environ.update(cluster.env)
        try:
            yield cluster
        finally:
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v


def pytest_sessionfinish(session, exitstatus):
    """No server, cluster or command the tests started outlives the run: whatever still carries
    this session's mark after a grace period is named, stopped, and fails the run."""
    from tests.servers import CLUSTER_DIRS, _stop_processes_naming, process_name, processes_marked

    marks = [SESSION_MARK, *CLUSTER_DIRS]

    def left() -> list[int]:
        return sorted({pid for m in marks for pid in processes_marked(m)})

    t_end = time.monotonic() + 15
    while (pids := left()) and time.monotonic() < t_end:
        time.sleep(0.5)
    if pids:
        names = "\n  ".join(f"{pid}: {process_name(pid)}" for pid in pids)
        for m in marks:
            _stop_processes_naming(m)
        print(f"\nprocesses the tests started are still running after the run:\n  {names}")
        session.exitstatus = 1


def pytest_runtest_logreport(report):
    """With ``PIMPCS_DURATIONS_LOG=FILE``, each test phase's wall time appended as it ends
    (``--durations`` prints only when the session finishes; a run stopped by a timeout keeps
    these)."""
    path = os.environ.get("PIMPCS_DURATIONS_LOG")
    if os.environ.get("PYTEST_XDIST_WORKER"):
        return  # the controller gets each worker's reports too: logged there, once
    if path and report.when in ("setup", "call", "teardown"):
        with open(path, "a") as f:
            f.write(f"{report.duration:.2f}\t{report.when}\t{report.outcome}\t{report.nodeid}\n")


# ---- two workers (pytest-xdist, ``-n 2`` in pyproject.toml's addopts) ----
# the session fixtures that start a Ray cluster or PostgreSQL: one worker holds them all
CLUSTER_FIXTURES = {"ray_head", "pg", "mlflow_pg"}


def pytest_collection_modifyitems(config, items):
    """Each test module runs whole on one worker (``--dist loadgroup``), so its module fixtures
    are built once and its tests keep their order; the modules whose tests use a cluster fixture
    share one group, so one worker starts the Ray cluster and the servers, once; the groups
    with the most end-to-end tests come first."""
    clustered = {
        item.module.__name__ for item in items if CLUSTER_FIXTURES & set(item.fixturenames)
    }
    group = {}
    for item in items:
        name = item.module.__name__
        group[item] = "clusters" if name in clustered else name
        item.add_marker(pytest.mark.xdist_group(group[item]))
    # the groups with most end-to-end (slow) tests first: the workers take groups in this order,
    # so the long ones start early and the short ones fill in at the end (longest first)
    weight: dict[str, int] = {}
    for item in items:
        weight[group[item]] = weight.get(group[item], 0) + bool(item.get_closest_marker("slow"))
    items.sort(key=lambda item: -weight[group[item]])  # stable: each module's own order kept
