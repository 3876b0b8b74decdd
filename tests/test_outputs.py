"""Outputs against inputs and stores (pimpcs.util.outputs): hand-made folders, links and stores."""

from __future__ import annotations

import os

import pytest

from pimpcs.util.outputs import (
    Output,
    OutputClash,
    atomic_write,
    check_outputs,
    read_dir,
    read_file,
    sqlite_store,
)


@pytest.fixture()
def tree(tmp_path):
    c = tmp_path / "C"
    c.mkdir()
    (c / "controller.pt").write_bytes(b"weights")
    (c / "system.json").write_text("{}")
    (tmp_path / "mlflow.db").write_bytes(b"db")
    (tmp_path / "mlartifacts").mkdir()
    return tmp_path


def _sources(t):
    return [
        read_dir("controller_dir", "C", t / "C"),
        sqlite_store("tracking.uri", "sqlite:///mlflow.db", t / "mlflow.db", mlflow=True),
    ]


@pytest.mark.parametrize(
    "rel, names",
    [
        ("C/controller.pt", "controller_dir"),
        ("C/system.json", "controller_dir"),
        ("mlflow.db", "tracking.uri"),
        ("mlflow.db-wal", "tracking.uri"),
        ("mlflow.db.lock", "tracking.uri"),
        ("mlartifacts/1/x.json", "tracking.uri"),
    ],
)
def test_a_file_output_onto_an_input_or_a_store_is_refused(tree, rel, names):
    with pytest.raises(OutputClash) as e:
        check_outputs([Output("out", rel, tree / rel)], _sources(tree))
    assert f"out={rel!r}" in str(e.value) and names in str(e.value)


def test_symlinks_and_hard_links_are_seen_through(tree):
    (tree / "link.json").symlink_to(tree / "C" / "controller.pt")
    os.link(tree / "C" / "system.json", tree / "hard.json")
    (tree / "Cl").symlink_to(tree / "C", target_is_directory=True)
    for rel in ("link.json", "hard.json", "Cl/controller.pt"):
        with pytest.raises(OutputClash, match="controller_dir"):
            check_outputs([Output("out", rel, tree / rel)], _sources(tree))


def test_new_files_beside_the_inputs_are_fine(tree):
    check_outputs(
        [
            Output("out", "C/bench.json", tree / "C" / "bench.json"),
            Output("export_dir", "E", tree / "E", "dir", ("D.npz", "system.json")),
            Output("report", ".", tree, "dir", ("ablation.md",)),
        ],
        _sources(tree),
    )


def test_a_folder_output_is_refused_where_its_files_would_replace_an_input(tree):
    with pytest.raises(OutputClash, match="controller_dir"):
        check_outputs(
            [Output("export_dir", "C", tree / "C", "dir", ("system.json",))], _sources(tree)
        )
    with pytest.raises(OutputClash, match="tracking.uri"):  # inside the store's artifacts
        check_outputs(
            [Output("export_dir", "a", tree / "mlartifacts" / "a", "dir", ("x",))], _sources(tree)
        )
    with pytest.raises(OutputClash, match="tracking.uri"):  # any name, over the store's folder
        check_outputs([Output("out_dir", ".", tree, "dir", ("*",))], _sources(tree)[1:])


def test_two_outputs_onto_one_file_are_refused(tree):
    with pytest.raises(OutputClash, match="same file as a="):
        check_outputs(
            [Output("a", "x.json", tree / "x.json"), Output("b", "./x.json", tree / "x.json")], []
        )


def test_read_file_source(tree):
    (tree / "study.db").write_bytes(b"s")
    with pytest.raises(OutputClash, match="--storage"):
        check_outputs(
            [Output("--out", "study.db", tree / "study.db")],
            [read_file("--storage", "s", tree / "study.db")],
        )


def test_atomic_write_replaces_whole_or_not_at_all(tree, monkeypatch):
    target = tree / "out.json"
    target.write_text("old")
    atomic_write(target, "new")
    assert target.read_text() == "new"

    def boom(*a):
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", boom)
    with pytest.raises(OSError):
        atomic_write(target, "half")
    assert target.read_text() == "new"
    assert [p.name for p in tree.iterdir() if p.name.startswith(".out.json")] == []
