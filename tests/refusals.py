"""Helpers of the fault-injection tests (tests/test_bad_commands*.py, tests/test_faults.py):
foreign stores and files whose bytes must not change, controller folders (good and broken
controllers, edited ``system.json``), and the commands' entry points run in this process with
``sys.argv`` set (the CLI's code path without a fresh interpreter importing torch, CasADi and
cvxpy each time).

Unwritable paths are paths that cannot be created, under /proc: these machines run as root, so
``chmod 555`` would not make a directory unwritable.
"""

from __future__ import annotations

import hashlib
import json
import sqlite3
import sys

import pytest
import torch

PROC = "/proc/pimpcs-no-such-dir"  # cannot be created, even by root


# ---- foreign stores and controller folders -------------------------------------------------------


def sha(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _sqlite(path, tables: dict[str, str]) -> None:
    con = sqlite3.connect(path)
    for name, cols in tables.items():
        con.execute(f"CREATE TABLE {name} ({cols})")
        con.execute(f"INSERT INTO {name} VALUES ({', '.join('1' for _ in cols.split(','))})")
    con.commit()
    con.close()


def make_files(d) -> dict[str, object]:
    """Foreign SQLite files, a corrupt one, an empty one, a plain file and a directory."""
    _sqlite(d / "optuna.db", {"studies": "a, b", "trials": "a, b", "version_info": "a"})
    _sqlite(d / "other.db", {"notes": "a, b"})
    (d / "junk.db").write_bytes(b"this is not an sqlite database at all" * 40)
    (d / "empty.db").write_bytes(b"")
    (d / "afile").write_text("not a directory")
    (d / "adir").mkdir()
    return {f: sha(d / f) for f in ("optuna.db", "other.db", "junk.db", "afile")}


def assert_unchanged(d, before: dict[str, object]) -> None:
    assert {f: sha(d / f) for f in before} == before
    assert not (d / "mlflow.db").exists()
    assert not (d / ".cache").exists()
    assert not (d / "mlartifacts").exists()
    assert [p.name for p in (d / "adir").iterdir()] == []


class Zero(torch.nn.Module):
    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return torch.zeros(s.shape[0], 2, dtype=s.dtype)


class Raises(torch.nn.Module):
    def forward(self, s: torch.Tensor) -> torch.Tensor:
        raise RuntimeError("controller exploded")


class Three(torch.nn.Module):
    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return torch.zeros(s.shape[0], 3, dtype=s.dtype)


class Flat(torch.nn.Module):
    def forward(self, s: torch.Tensor) -> torch.Tensor:
        return torch.zeros(s.shape[0], dtype=s.dtype)


class NaN(torch.nn.Module):
    def forward(self, s: torch.Tensor) -> torch.Tensor:
        u = torch.zeros(s.shape[0], 2, dtype=s.dtype)
        u[0, 0] = float("nan")  # episode 0 only
        return u


def controller_dir(d, module=Zero, pt: bytes | None = None, sysjson: str | None = None):
    from pimpcs.systems.planar_quadrotor import QuadrotorParams

    d.mkdir()
    if pt is None:
        torch.jit.save(torch.jit.script(module()), str(d / "controller.pt"))
    else:
        (d / "controller.pt").write_bytes(pt)
    QuadrotorParams().write_system_json(d / "system.json")
    if sysjson is not None:
        (d / "system.json").write_text(sysjson)
    return d


def sysjson_with(**change) -> str:
    from pimpcs.systems.planar_quadrotor import QuadrotorParams

    d = QuadrotorParams().system_dict()
    for k, v in change.items():
        if k == "params":
            d["params"] = d["params"] | v
        elif v is None:
            d.pop(k)
        else:
            d[k] = v
    return json.dumps(d)


def eager_pt() -> bytes:
    import io

    b = io.BytesIO()
    torch.save(Zero().state_dict() | {"w": torch.zeros(2)}, b)
    return b.getvalue()


# ---- running the commands in this process --------------------------------------------------------


def run_hydra(entry, prog: str, args: list[str], cwd, monkeypatch, capsys) -> tuple[int, str]:
    from hydra.core.global_hydra import GlobalHydra

    monkeypatch.chdir(cwd)
    monkeypatch.setattr(sys, "argv", [prog, *args])
    GlobalHydra.instance().clear()
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        entry()
    return e.value.code, capsys.readouterr().err


def run_argparse(entry, args: list[str], cwd, monkeypatch, capsys) -> tuple[int, str]:
    monkeypatch.chdir(cwd)
    capsys.readouterr()
    try:
        code = entry(args)
    except SystemExit as e:
        code = e.code
    return code, capsys.readouterr().err


def assert_refused(code, err, expect, what):
    assert code == 2, (what, code, err[-1500:])
    for e in expect:
        assert e in err, (what, e, err[-1500:])
    assert "Traceback" not in err
