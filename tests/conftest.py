import os

import numpy as np
import pytest

os.environ.setdefault("PIMPCS_PROGRESS", "0")

from pimpcs.systems.planar_quadrotor import QuadrotorParams  # noqa: E402


@pytest.fixture(scope="session")
def params() -> QuadrotorParams:
    return QuadrotorParams()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)
