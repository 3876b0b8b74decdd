"""A tiny DAgger run through the command line: rounds logged, resumable from cached rounds."""

import pytest

from tests.cli import TINY, mlflow_runs, run_cli

pytestmark = pytest.mark.slow

DAGGER = [
    *TINY,
    "scenario=[planar_quadrotor/nominal,planar_quadrotor/wind]",
    "data=dagger",
    "data.scenarios=[wind,mismatch]",
    "data.starts_per_round=3",
    "data.stride=10",
    "data.round_epochs=2",
]


def test_dagger_run_logs_rounds_and_resumes_from_its_cache(tmp_path, tiny_cache):
    # D, P and the references from the tiny cache; the rounds are this test's own (no other
    # test runs these DAgger settings)
    dagger = [*DAGGER, tiny_cache]
    p1 = run_cli([*dagger, "data.rounds=1"], tmp_path)
    assert p1.returncode == 0, p1.stderr[-3000:]
    assert "DAgger round 1 (new cache" in p1.stdout + p1.stderr
    # two rounds: round 1 is read back, only round 2 is computed
    p2 = run_cli([*dagger, "data.rounds=2"], tmp_path)
    assert p2.returncode == 0, p2.stderr[-3000:]
    assert "DAgger round 1 (from cache" in p2.stdout + p2.stderr
    assert "DAgger round 2 (new cache" in p2.stdout + p2.stderr
    # the same command again: every round from the cache, the same run
    p3 = run_cli([*dagger, "data.rounds=2"], tmp_path)
    assert p3.returncode == 0, p3.stderr[-3000:]
    out3 = p3.stdout + p3.stderr
    assert "DAgger round 2 (from cache" in out3 and "new cache" not in out3
    client, runs = mlflow_runs(tmp_path / "mlflow.db")
    assert len(runs) == 3 and all(r.info.status == "FINISHED" for r in runs)
    by_rounds = {
        int(r.data.metrics["dagger/rounds"]): r for r in runs if "dagger/rounds" in r.data.metrics
    }
    two = sorted(
        (r for r in runs if r.data.metrics.get("dagger/rounds") == 2),
        key=lambda r: r.info.start_time,
    )
    assert len(two) == 2 and set(by_rounds) == {1, 2}
    m2, m3 = two[0].data.metrics, two[1].data.metrics
    for k in (
        "data/n_tuples",
        "val/success_rate",
        "suite_success_rate",
        "dagger/total_expert_queries",
    ):
        assert m2[k] == m3[k], k
    # growth per round: one point per round, the dataset only grows
    hist = client.get_metric_history(two[0].info.run_id, "dagger/n_dataset")
    sizes = [h.value for h in sorted(hist, key=lambda h: h.step)]
    assert [h.step for h in sorted(hist, key=lambda h: h.step)] == [1, 2]
    assert sizes[0] < sizes[1] == m2["data/n_tuples"]
    q = client.get_metric_history(two[0].info.run_id, "dagger/expert_queries")
    assert all(h.value > 0 for h in q)
