"""The real command line: a tracked run, divergence, and config errors."""

import json
from pathlib import Path

import pytest
import torch

from tests.cli import TINY, mlflow_runs, run_cli

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("run")
    p = run_cli([*TINY, "seed=1", "train.epochs=4"], d)
    assert p.returncode == 0, p.stderr[-3000:]
    return d, p


def test_tracked_run_logs_everything(tiny_run):
    d, _ = tiny_run
    client, runs = mlflow_runs(d / "mlflow.db")
    assert len(runs) == 1
    r = runs[0]
    assert r.info.status == "FINISHED"
    for k in (
        "success_rate",
        "safe_rate",
        "landing_time",
        "tracking_error",
        "ood_success_rate",
        "ood_safe_rate",
        "lyapunov_decrease_rate",
        "surrogate_step_ms",
        "mpc_step_ms",
    ):
        assert k in r.data.metrics, k
    assert 0 <= r.data.metrics["success_rate"] <= 1
    assert r.data.params["seed"] == "1" and r.data.params["train.epochs"] == "4"
    assert r.data.tags["controller"] == "7" and r.data.tags["aux"] == "box"
    hist = client.get_metric_history(r.info.run_id, "train_loss")
    assert [m.step for m in hist] == [0, 1, 2, 3]
    arts = {a.path for a in client.list_artifacts(r.info.run_id)}
    assert {"config.yaml", "P.npy", "controller", "plots"} <= arts
    ctrl = {a.path for a in client.list_artifacts(r.info.run_id, "controller")}
    assert ctrl == {
        f"controller/{f}"
        for f in ("controller.pt", "controller.onnx", "controller.c", "controller.h", "system.json")
    }
    assert {"benchmark.json", "benchmark.md"} <= arts
    plots = {a.path for a in client.list_artifacts(r.info.run_id, "plots")}
    assert plots == {"plots/case1.png", "plots/case2.png"}


def test_mlflow_model_dataset_input_and_ui_view(tiny_run):
    """The controller is an MLflow pyfunc model giving controller.pt's output, D is the run's
    training input with a digest, and the experiment opens on the model-training view."""
    import mlflow
    import numpy as np

    d, _ = tiny_run
    uri = f"sqlite:///{d / 'mlflow.db'}"
    client, runs = mlflow_runs(d / "mlflow.db")
    r = runs[0]
    exp = client.get_experiment(r.info.experiment_id)
    assert exp.tags["mlflow.experimentKind"] == "custom_model_development"
    (inp,) = r.inputs.dataset_inputs
    assert inp.dataset.name.startswith("D-planar_quadrotor-") and inp.dataset.digest
    assert {t.key: t.value for t in inp.tags}["mlflow.data.context"] == "training"
    mlflow.set_tracking_uri(uri)
    (lm,) = mlflow.search_logged_models(experiment_ids=[exp.experiment_id], output_format="list")
    assert lm.source_run_id == r.info.run_id and lm.name == "controller_model"
    # the run's evaluation metrics are the model's too (the UI's model page lists them)
    linked = {m.key: m.value for m in lm.metrics}
    for k in ("all/success_rate", "val/success_rate", "nominal/success_rate", "n_parameters"):
        assert linked[k] == r.data.metrics[k]
    model = mlflow.pyfunc.load_model(lm.model_uri)
    sig = model.metadata.signature.to_dict()
    assert "[-1, 6]" in sig["inputs"] and "[-1, 2]" in sig["outputs"]
    local = mlflow.artifacts.download_artifacts(
        run_id=r.info.run_id, artifact_path="controller", dst_path=str(d / "dl_model")
    )
    ts = torch.jit.load(str(Path(local) / "controller.pt"))
    s = np.random.default_rng(0).normal(size=(16, 6)).astype(np.float32)
    np.testing.assert_array_equal(model.predict(s), ts(torch.from_numpy(s)).detach().numpy())


def test_exported_controller_runs_without_pimpcs(tiny_run):
    import mlflow

    d, _ = tiny_run
    client, runs = mlflow_runs(d / "mlflow.db")
    local = Path(
        mlflow.artifacts.download_artifacts(
            run_id=runs[0].info.run_id,
            artifact_path="controller",
            tracking_uri=f"sqlite:///{d / 'mlflow.db'}",
            dst_path=str(d / "dl"),
        )
    )
    m = torch.jit.load(str(local / "controller.pt"))
    sysd = json.loads((local / "system.json").read_text())
    u = m(torch.zeros(5, 6))
    assert u.shape == (5, 2) and len(sysd["K"]) == 2


def test_second_run_reuses_cache(tiny_run):
    d, _ = tiny_run
    p = run_cli([*TINY, "seed=2", "train.epochs=1"], d)
    assert p.returncode == 0, p.stderr[-3000:]
    assert "cache miss" not in p.stderr + p.stdout  # data, P and MPC references all reused


def test_diverged_training_is_a_failed_run(tmp_path):
    # w2 = 1e38 overflows float32: the loss is inf at the first batch
    p = run_cli([*TINY, "weights.l2=1e38"], tmp_path)
    assert p.returncode != 0
    assert "TrainingDiverged" in p.stderr
    _, runs = mlflow_runs(tmp_path / "mlflow.db")
    assert len(runs) == 1 and runs[0].info.status == "FAILED"
    assert "loss became" in runs[0].data.tags["failure_reason"]
    assert not any(k.endswith("success_rate") for k in runs[0].data.metrics)


@pytest.mark.parametrize(
    "override,expect",
    [
        ("loss_set=l9", ["loss_set", "l9", "l1_l2_l3aux"]),
        ("aux=sobol", ["aux", "sobol", "box"]),
        ("weights.l2=-5", ["weights.l2", "-5", ">= 0"]),
        ("train.epochs=0", ["train.epochs", "0", "integer >= 1"]),
        ("dynamics.dt_c=0", ["dynamics.dt_c", "0", "> 0"]),
        ("dynamics.dt_c=-0.05", ["dynamics.dt_c", "-0.05", "> 0"]),
        ("expert.solver=snopt", ["expert.solver", "snopt", "sqpmethod"]),
        ("model.activation=gelu9", ["model.activation", "gelu9", "sigmoid"]),
        ("aux=none", ["aux=none", "L3~", "box"]),
        ("train.epochs=[1,", ["train.epochs=[1,"]),
    ],
)
def test_bad_config_fails_at_start(tmp_path, override, expect):
    p = run_cli([*TINY, override], tmp_path, timeout=120)
    assert p.returncode != 0
    err = p.stderr
    for e in expect:
        assert e in err, (e, err[-2000:])
    # nothing half-written: no run opened, no cache entry
    _, runs = mlflow_runs(tmp_path / "mlflow.db") if (tmp_path / "mlflow.db").exists() else (0, [])
    assert runs == []
    assert not (tmp_path / ".cache").exists()
