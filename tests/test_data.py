import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from pimpcs.cache import ArtifactCache
from pimpcs.data import Dataset, InitialStateSet, expert_rollouts, export
from pimpcs.dynamics import SimSettings
from pimpcs.expert import MPCSettings

SIM = SimSettings(steps=40)


def _s0():
    return InitialStateSet(kind="random", n=2, seed=3).states()


def test_cache_returns_identical_arrays(params, tmp_path):
    cache = ArtifactCache(tmp_path)
    r1, d1, hit1 = expert_rollouts(cache, params, MPCSettings(), SIM, _s0(), n_jobs=1)
    t0 = time.perf_counter()
    r2, d2, hit2 = expert_rollouts(cache, params, MPCSettings(), SIM, _s0(), n_jobs=1)
    assert (hit1, hit2) == (False, True) and d1 == d2
    assert time.perf_counter() - t0 < 5
    for name in ("states", "u_c", "solve_ok", "iterations"):
        np.testing.assert_array_equal(getattr(r1, name), getattr(r2, name))
    # a different setting is a different entry
    _, d3, hit3 = expert_rollouts(cache, params, MPCSettings(horizon=10), SIM, _s0(), n_jobs=1)
    assert not hit3 and d3 != d1


def test_dataset_tuples_are_consecutive_states(params, tmp_path):
    r, _, _ = expert_rollouts(ArtifactCache(tmp_path), params, MPCSettings(), SIM, _s0(), 1)
    d = Dataset.from_rollouts(r)
    assert len(d) == 2 * SIM.steps
    same = d.traj[1:] == d.traj[:-1]
    np.testing.assert_array_equal(d.s[1:][same], d.s_plus[:-1][same])
    np.testing.assert_array_equal(d.k[: SIM.steps], np.arange(SIM.steps))


def test_npz_and_system_json_round_trip(params, tmp_path):
    r, _, _ = expert_rollouts(ArtifactCache(tmp_path / "c"), params, MPCSettings(), SIM, _s0(), 1)
    d = Dataset.from_rollouts(r)
    npz, sj = export(d, params, tmp_path / "out")
    d2 = Dataset.load_npz(npz)
    for name in ("s", "u_c", "s_plus", "traj", "k"):
        np.testing.assert_array_equal(getattr(d, name), getattr(d2, name))
    with np.load(npz) as z:
        assert z["s"].shape == (len(d), 6) and z["u_c"].shape == (len(d), 2)
    sysd = json.loads(sj.read_text())
    assert np.allclose(sysd["K"], params.K) and sysd["dt_c"] == params.dt_c
    assert np.isclose(sysd["u_e"][0], params.m * params.g / 2)
    assert {"m", "L", "J", "g", "u_min", "u_max"} <= sysd.keys()


def test_killed_producer_leaves_no_entry(tmp_path):
    code = (
        "import time\n"
        "from pimpcs.cache import ArtifactCache\n"
        "def produce():\n"
        "    time.sleep(30)\n"
        "ArtifactCache(%r).get_or_create('x', {'a': 1}, produce, None, None)\n" % str(tmp_path)
    )
    p = subprocess.Popen([sys.executable, "-c", code])
    time.sleep(2)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    cache = ArtifactCache(tmp_path)
    val, _, hit = cache.get_or_create(
        "x",
        {"a": 1},
        lambda: 7,
        lambda v, d: (d / "v").write_text(str(v)),
        lambda d: int((d / "v").read_text()),
    )
    assert (val, hit) == (7, False)


def test_failing_producer_leaves_no_entry(tmp_path):
    cache = ArtifactCache(tmp_path)

    def boom(v, d):
        (d / "partial").write_text("half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        cache.get_or_create("x", {"a": 1}, lambda: 1, boom, lambda d: None)
    assert not any((tmp_path / "x").glob("*/_complete"))
    assert not [p for p in (tmp_path / "x").iterdir() if p.is_dir()]


@pytest.mark.slow
def test_export_cli(tmp_path):
    out = tmp_path / "export"
    cmd = [
        sys.executable,
        "-m",
        "pimpcs.data",
        f"export_dir={out}",
        "dataset=random",
        "dataset.n=2",
        "sim.steps=20",
        f"cache_dir={tmp_path / 'cache'}",
        f"hydra.run.dir={tmp_path / 'hydra'}",
    ]
    subprocess.run(cmd, check=True, cwd=tmp_path, capture_output=True)
    d = Dataset.load_npz(out / "dataset.npz")
    assert len(d) == 40
    assert json.loads((out / "system.json").read_text())["model"] == "planar_quadrotor"
