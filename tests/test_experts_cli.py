"""``python -m pimpcs.experts``: the MPC experts side by side on the same episodes, and its bad
inputs (one line naming the key, exit 2, nothing written)."""

from __future__ import annotations

import json

from tests.cli import TINY, run_cli

HARDER = [
    "+experiment=harder",
    *TINY,
    "eval.test.n=2",
    # the delay-aware variants' horizon is the expert's: keep their episodes short
    "sim.steps=120",
]


def test_the_variants_run_on_the_same_episodes_and_the_delay_aware_ones_where_asked(tmp_path):
    out = tmp_path / "experts.json"
    p = run_cli([*HARDER, f"out={out}"], tmp_path, module="pimpcs.experts")
    assert p.returncode == 0, p.stderr[-3000:]
    r = json.loads(out.read_text())
    assert r["split"] == "test"
    e = r["experts"]
    assert list(e) == ["nmpc", "offset_free", "delay_aware", "offset_free_delay_aware"]
    suite = [
        "nominal",
        "heavy_20",
        "light_20",
        "heavy_30",
        "light_30",
        "strong_wind",
        "rotor_loss",
        "delay",
        "noise",
    ]
    assert list(e["nmpc"]["scenarios"]) == suite
    assert list(e["offset_free"]["scenarios"]) == suite
    assert list(e["delay_aware"]["scenarios"]) == ["delay"]  # variants.<name>.scenarios
    assert e["offset_free"]["settings"]["disturbance_model"] is True
    assert e["delay_aware"]["settings"] == {
        "disturbance_model": False,
        "observer_gain": 0.2,
        "delay": 1,
        "horizon": 20,
    }
    for res in e.values():
        for m in res["scenarios"].values():
            assert m["n_episodes"] == 2 and 0 <= m["success_rate"] <= 1
    assert set(r["baselines"]) == {"lqr", "zero"}
    # the markdown table: one row per (scenario, controller) that ran
    rows = [ln for ln in p.stdout.splitlines() if ln.startswith("| ")][1:]
    assert len(rows) == 9 * 2 + 2 * 1 + 9 * 2
    # under a 1 m/s^2 wind the offset-free MPC ends nearer the goal than the plain one
    fe = {k: e[k]["scenarios"]["strong_wind"]["final_error"] for k in ("nmpc", "offset_free")}
    assert fe["offset_free"] < 0.5 * fe["nmpc"], fe


def test_a_bad_variant_is_named_before_anything_is_simulated(tmp_path, monkeypatch, capsys):
    """Exit 2 with the key named, no cache and no experts.json: the command's entry point in
    this process (``sys.argv`` set, tests/refusals.py; the other tests here run it as a
    process)."""
    from pimpcs.cli.experts import main
    from tests.refusals import run_hydra

    def bad(args):
        code, err = run_hydra(main, "pimpcs.experts", [*HARDER, *args], tmp_path, monkeypatch,
                              capsys)  # fmt: skip
        assert code == 2, err[-2000:]
        assert "Traceback" not in err
        assert not (tmp_path / ".cache").exists() and not (tmp_path / "experts.json").exists()
        return err.strip().splitlines()[-1]

    line = bad(["+variants.mine={horizn: 3}"])
    assert "variants.mine" in line and "horizn" in line and "horizon" in line
    line = bad(["+variants.mine={observer_gain: 2.0}"])
    assert "variants.mine" in line and "observer_gain" in line
    line = bad(["variants.delay_aware.scenarios=[dely]"])
    assert "variants.delay_aware.scenarios" in line and "dely" in line and "delay" in line
    line = bad(["split=train"])
    assert "split='train'" in line
