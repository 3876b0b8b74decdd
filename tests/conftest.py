import os

import numpy as np
import pytest

os.environ.setdefault("PIMPCS_PROGRESS", "0")

from pimpcs.systems.planar_quadrotor import QuadrotorParams


@pytest.fixture(scope="session")
def params() -> QuadrotorParams:
    return QuadrotorParams()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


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
