"""Cache integrity: damaged entries are detected, moved aside and regenerated, on real files."""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import time
import types
from pathlib import Path

import numpy as np
import pytest

from pimpcs.expert.data import Dataset, ExpertRollouts
from pimpcs.learn.lyapunov import LyapunovSettings
from pimpcs.runs.pipeline import lyapunov_profile
from pimpcs.util.cache import CORRUPT_DIR, MANIFEST, ArtifactCache, verify_entry, write_manifest

SETTINGS = {"a": 1}


class Counter:
    """A produce that counts its calls and returns an array that differs per call."""

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self) -> np.ndarray:
        self.calls += 1
        return np.arange(1000.0) * self.calls


def save_array(v: np.ndarray, d: Path) -> None:
    np.save(d / "v.npy", v)


def load_array(d: Path) -> np.ndarray:
    return np.load(d / "v.npy")


def _entry(tmp_path: Path) -> tuple[ArtifactCache, Counter, Path]:
    cache, produce = ArtifactCache(tmp_path), Counter()
    _, entry, hit = cache.get_or_create("x", SETTINGS, produce, save_array, load_array)
    assert not hit and produce.calls == 1
    return cache, produce, entry


def _flip_bit(path: Path) -> None:
    b = bytearray(path.read_bytes())
    b[len(b) // 2] ^= 0x10
    path.write_bytes(bytes(b))


def _truncate(path: Path) -> None:
    b = path.read_bytes()
    path.write_bytes(b[: len(b) // 2])


def _assert_regenerated(
    cache: ArtifactCache,
    produce: Counter,
    entry: Path,
    caplog: pytest.LogCaptureFixture,
    validate=None,
) -> None:
    calls = produce.calls
    with caplog.at_level(logging.WARNING, logger="pimpcs.util.cache"):
        v, entry2, hit = cache.get_or_create(
            "x", SETTINGS, produce, save_array, load_array, validate
        )
    assert entry2 == entry and not hit
    assert produce.calls == calls + 1
    np.testing.assert_array_equal(v, np.arange(1000.0) * produce.calls)
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and str(entry) in warnings[0].getMessage()
    aside = list((entry.parent / CORRUPT_DIR).iterdir())
    assert len(aside) == 1 and aside[0].name.startswith(entry.name + "-")
    assert str(aside[0]) in warnings[0].getMessage()
    verify_entry(entry)  # the fresh entry is valid ...
    v2, _, hit2 = cache.get_or_create("x", SETTINGS, produce, save_array, load_array, validate)
    assert hit2 and produce.calls == calls + 1  # ... and served from the cache
    np.testing.assert_array_equal(v2, v)


def test_entry_has_manifest_and_hits(tmp_path):
    cache, produce, entry = _entry(tmp_path)
    manifest = json.loads((entry / MANIFEST).read_text())
    assert set(manifest["files"]) == {"v.npy", "settings.json"}
    assert manifest["files"]["v.npy"]["size"] == (entry / "v.npy").stat().st_size
    v, _, hit = cache.get_or_create("x", SETTINGS, produce, save_array, load_array)
    assert hit and produce.calls == 1
    np.testing.assert_array_equal(v, np.arange(1000.0))


def test_truncated_file_is_regenerated(tmp_path, caplog):
    cache, produce, entry = _entry(tmp_path)
    _truncate(entry / "v.npy")
    _assert_regenerated(cache, produce, entry, caplog)
    assert "size" in caplog.records[-1].getMessage()


def test_flipped_bit_is_regenerated(tmp_path, caplog):
    cache, produce, entry = _entry(tmp_path)
    _flip_bit(entry / "v.npy")
    _assert_regenerated(cache, produce, entry, caplog)
    assert "sha256" in caplog.records[-1].getMessage()


def test_missing_manifest_is_regenerated(tmp_path, caplog):
    cache, produce, entry = _entry(tmp_path)
    (entry / MANIFEST).unlink()  # also what an entry of an earlier version looks like
    _assert_regenerated(cache, produce, entry, caplog)


def test_failing_load_is_regenerated(tmp_path, caplog):
    cache, produce, entry = _entry(tmp_path)
    (entry / "v.npy").write_bytes(b"not an npy file")
    write_manifest(entry)  # the bytes match the manifest, but they do not load
    _assert_regenerated(cache, produce, entry, caplog)
    assert "load failed" in caplog.records[-1].getMessage()


def test_rejected_value_is_regenerated(tmp_path, caplog):
    cache, produce, entry = _entry(tmp_path)

    def validate(v: np.ndarray) -> None:
        if v[1] != 2.0:  # only the second production is acceptable
            raise ValueError("stale value")

    _assert_regenerated(cache, produce, entry, caplog, validate)
    assert "stale value" in caplog.records[-1].getMessage()


def test_rejected_production_is_not_cached(tmp_path):
    cache = ArtifactCache(tmp_path)

    def never(v: int) -> None:
        raise ValueError("never")

    with pytest.raises(ValueError, match="never"):
        cache.get_or_create(
            "x", SETTINGS, lambda: 1, lambda v, d: (d / "v").write_text("1"), int, never
        )
    assert not [p for p in (tmp_path / "x").iterdir() if p.is_dir()]


# ---- the Lyapunov profile ------------------------------------------------------------------


def _stable_dataset(n: int = 200) -> Dataset:
    rng = np.random.default_rng(0)
    s = rng.normal(size=(n, 6))
    s_plus = 0.9 * s + 1e-3 * rng.normal(size=(n, 6))
    zeros = np.zeros(n, dtype=int)
    return Dataset(s=s, u_c=np.zeros((n, 2)), s_plus=s_plus, traj=zeros, k=np.arange(n))


def _is_pd(P: np.ndarray) -> bool:
    np.linalg.cholesky(P)
    return bool(np.linalg.eigvalsh(P).min() > 0)


@pytest.mark.parametrize("damage", ["flip_bit", "indefinite"])
def test_damaged_P_is_refitted(tmp_path, caplog, damage):
    spec = types.SimpleNamespace(lyapunov=LyapunovSettings())
    cache, d = ArtifactCache(tmp_path), _stable_dataset()
    fit = lyapunov_profile(spec, cache, d, "toy")
    assert _is_pd(fit.P)
    (entry,) = [p for p in (tmp_path / "lyapunov").iterdir() if p.is_dir()]
    if damage == "flip_bit":
        _flip_bit(entry / "P.npy")
    else:  # symmetric, indefinite, and the manifest agrees: only validate can catch it
        np.save(entry / "P.npy", np.diag([1.0, 1.0, 1.0, 1.0, 1.0, -1.0]))
        write_manifest(entry)
    with caplog.at_level(logging.WARNING, logger="pimpcs.util.cache"):
        fit2 = lyapunov_profile(spec, cache, d, "toy")
    msg = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(msg) == 1 and str(entry) in msg[0]
    assert ("sha256" if damage == "flip_bit" else "positive definite") in msg[0]
    assert _is_pd(fit2.P)
    np.testing.assert_allclose(fit2.P, fit.P, atol=1e-6)
    assert len(list((tmp_path / "lyapunov" / CORRUPT_DIR).iterdir())) == 1
    verify_entry(entry)


# ---- expert rollouts -----------------------------------------------------------------------


def _rollouts(n: int = 3, T: int = 5) -> ExpertRollouts:
    rng = np.random.default_rng(1)
    return ExpertRollouts(
        s0=rng.normal(size=(n, 6)),
        states=rng.normal(size=(n, T + 1, 6)),
        u_c=rng.normal(size=(n, T, 2)),
        u=rng.normal(size=(n, T, 2)),
        solve_ms=rng.uniform(size=(n, T)),
        solve_ok=rng.uniform(size=(n, T)) > 0.1,
        iterations=rng.integers(0, 10, size=(n, T)),
        fallback=rng.uniform(size=(n, T)) > 0.9,
    )


def test_rollouts_round_trip_and_truncated_npz_is_regenerated(tmp_path, caplog):
    cache, calls = ArtifactCache(tmp_path), []

    def produce() -> ExpertRollouts:
        calls.append(1)
        return _rollouts()

    def get() -> tuple[ExpertRollouts, Path, bool]:
        return cache.get_or_create(
            "rollouts", SETTINGS, produce, ExpertRollouts.save, ExpertRollouts.load
        )

    r0 = _rollouts()
    _, entry, hit = get()
    r1, _, hit1 = get()
    assert (hit, hit1, len(calls)) == (False, True, 1)
    for name in r0.__dataclass_fields__:
        a, b = getattr(r0, name), getattr(r1, name)
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    _truncate(entry / "rollouts.npz")
    with caplog.at_level(logging.WARNING, logger="pimpcs.util.cache"):
        r2, _, hit2 = get()
    assert not hit2 and len(calls) == 2
    np.testing.assert_array_equal(r2.states, r0.states)
    assert any(str(entry) in r.getMessage() for r in caplog.records)
    verify_entry(entry)
    assert get()[2] and len(calls) == 2


def test_rollouts_with_inconsistent_arrays_do_not_load(tmp_path):
    r = _rollouts()
    r.u = r.u[:, :-1]
    r.save(tmp_path)
    with pytest.raises(ValueError, match="do not fit together"):
        ExpertRollouts.load(tmp_path)


# ---- two processes ---------------------------------------------------------------------------


def _lock_waiters(lock: Path) -> list[str]:
    """The blocked requests (``->``) on ``lock`` in /proc/locks: processes waiting for it."""
    ino = f":{lock.stat().st_ino} "
    return [ln for ln in Path("/proc/locks").read_text().splitlines() if "->" in ln and ino in ln]


def _slow_counted_produce(root: str, counter: str) -> np.ndarray:
    with open(counter, "a") as f:
        f.write("1\n")
    # produce only once the other process waits on the entry's lock (we hold it here), so the
    # test sees one repairer and one waiter, whatever the machine's load
    (lock,) = (Path(root) / "x").glob("*.lock")
    deadline = time.monotonic() + 300
    while not _lock_waiters(lock):
        if time.monotonic() > deadline:
            raise AssertionError(f"no process waited on {lock} in 300 s")
        time.sleep(0.05)
    return np.arange(1000.0) * 7


def _request(root: str, counter: str, out: str, barrier) -> None:
    barrier.wait()
    v, _, _ = ArtifactCache(root).get_or_create(
        "x", SETTINGS, lambda: _slow_counted_produce(root, counter), save_array, load_array
    )
    np.save(out, v)


def test_two_processes_repair_a_corrupt_entry_once(tmp_path):
    _, _, entry = _entry(tmp_path / "root")
    _flip_bit(entry / "v.npy")
    ctx = mp.get_context("spawn")
    barrier, counter = ctx.Barrier(2), tmp_path / "counter"
    outs = [tmp_path / f"out{i}.npy" for i in range(2)]
    procs = [
        ctx.Process(target=_request, args=(str(tmp_path / "root"), str(counter), str(o), barrier))
        for o in outs
    ]
    for p in procs:
        p.start()
    for p in procs:
        p.join(600)
    assert [p.exitcode for p in procs] == [0, 0]
    assert counter.read_text().count("1") == 1
    for o in outs:
        np.testing.assert_array_equal(np.load(o), np.arange(1000.0) * 7)
    assert len(list((entry.parent / CORRUPT_DIR).iterdir())) == 1
    verify_entry(entry)
