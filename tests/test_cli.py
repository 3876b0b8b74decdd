"""The real command line: a tracked run, divergence, and config errors."""

import json
from pathlib import Path

import pytest
import torch

from tests.cli import PLOTS, TINY, mlflow_runs, run_cli

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, tiny_cache):
    d = tmp_path_factory.mktemp("run")
    args = [*TINY, *PLOTS, tiny_cache, "seed=1", "train.epochs=4"]
    args += ["tracking.register_model=quadrotor"]
    p = run_cli(args, d)
    assert p.returncode == 0, p.stderr[-3000:]
    return d, p


def test_tracked_run_logs_everything(tiny_run):
    d, _ = tiny_run
    client, runs = mlflow_runs(d / "mlflow.db")
    assert len(runs) == 1
    r = runs[0]
    assert r.info.status == "FINISHED"
    # the headline figures are the only metrics without a prefix (the list)
    top = {k for k in r.data.metrics if "/" not in k}
    assert top <= {
        "success_rate", "safe_rate", "landing_time", "tracking_error",
        "suite_success_rate", "suite_safe_rate", "latency_ratio",
        "suite_success_rate_expert_solved", "suite_safe_rate_expert_solved",
        "suite_success_rate_beyond_expert", "suite_safe_rate_beyond_expert",
    }  # fmt: skip
    assert {"success_rate", "suite_success_rate", "latency_ratio"} <= top
    assert "suite_success_rate_expert_solved" in top  # the MPC lands the nominal starts
    for k in ("ood/success_rate", "mpc/nominal/success_rate", "lyapunov/decrease_rate",
              "timing/surrogate_step_ms", "timing/mpc_step_ms", "model/n_parameters"):  # fmt: skip
        assert k in r.data.metrics, k
    assert all(v == v for v in r.data.metrics.values())  # undefined (NaN) is not logged
    t = r.data.metrics["timing/surrogate_step_ms"] / r.data.metrics["timing/mpc_step_ms"]
    assert r.data.metrics["latency_ratio"] == pytest.approx(t)
    assert 0 <= r.data.metrics["success_rate"] <= 1
    assert r.data.params["seed"] == "1" and r.data.params["train.epochs"] == "4"
    assert r.data.params["controller"] == "no7"  # one name: the tag's, the Hydra choice's
    # launch settings are tags under one prefix, not parameters; so is the process
    for k in ("cache_dir", "n_jobs", "backend", "tracking.uri", "run_name"):
        assert k not in r.data.params and f"pimpcs.launch.{k}" in r.data.tags, k
    assert "host" not in r.data.tags and r.data.tags["pimpcs.process.pid"].isdigit()
    assert r.data.tags["controller"] == "no7" and r.data.tags["aux"] == "box"
    assert r.data.tags["row_kind"] == "controller_run"
    note = r.data.tags["mlflow.note.content"]  # the description: what, how to reproduce
    assert "Table I row no7" in note and "L3_aux" in note and "L3~" not in note
    assert "python -m pimpcs" in note and "seed=1" in note
    hist = client.get_metric_history(r.info.run_id, "train/loss")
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
    saved = json.loads(exp.tags["mlflow.sharedViewState.pimpcs"])  # a saved view, by name
    assert saved["name"] == "pimpcs: ablation"
    view = json.loads(saved["state"])  # the runs table's columns
    assert "metrics.`suite_success_rate`" in view["selectedColumns"]
    (inp,) = [i for i in r.inputs.dataset_inputs if i.dataset.name.startswith("D-")]
    assert inp.dataset.name.startswith("D-planar_quadrotor-") and inp.dataset.digest
    assert {t.key: t.value for t in inp.tags}["mlflow.data.context"] == "training"
    mlflow.set_tracking_uri(uri)
    (lm,) = mlflow.search_logged_models(experiment_ids=[exp.experiment_id], output_format="list")
    assert lm.source_run_id == r.info.run_id and lm.name == "no7-seed1"
    # the run's evaluation metrics and its final losses are the model's (its page lists them)
    linked = {m.key: m.value for m in lm.metrics}
    hist = client.get_metric_history(r.info.run_id, "train/loss")
    last = max(hist, key=lambda m: m.step)
    assert last.step == 3 and linked["train/loss"] == last.value  # not step 0's
    # the model's metrics name the episodes they were computed on (its "Datasets used")
    on = {m.key: m.dataset_name for m in lm.metrics}
    assert on["nominal/success_rate"] == "episodes-test-n3-seed2"  # TINY: eval.test.n=3
    assert on["val/success_rate"] == "episodes-val-n2-seed1" and on["train/loss"] is None
    for k in (
        "suite_success_rate",
        "val/success_rate",
        "nominal/success_rate",
        "model/n_parameters",
    ):
        assert linked[k] == r.data.metrics[k]
    # tracking.register_model: the controller is version 1 of that registered model
    (v,) = client.search_model_versions("name = 'quadrotor'")
    assert int(v.version) == 1 and v.run_id == r.info.run_id and lm.model_id in v.source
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


def test_pyfunc_model_loads_without_pimpcs(tiny_run):
    """The pyfunc model is stored as code (MLflow's models-from-code), not a pickle of a pimpcs
    class: it loads and predicts controller.pt's output in a process that cannot import pimpcs,
    and logging it printed no pickling notice."""
    import subprocess
    import sys

    import mlflow
    import numpy as np

    d, out = tiny_run
    assert "cloudpickle" not in (out.stdout + out.stderr).lower()
    _, runs = mlflow_runs(d / "mlflow.db")
    uri = f"sqlite:///{d / 'mlflow.db'}"
    mlflow.set_tracking_uri(uri)
    (lm,) = mlflow.search_logged_models(
        experiment_ids=[runs[0].info.experiment_id], output_format="list"
    )
    s = np.random.default_rng(3).normal(size=(8, 6)).astype(np.float32)
    np.save(d / "states.npy", s)
    code = (
        "import sys; sys.modules['pimpcs'] = None\n"  # any import of pimpcs fails
        "import mlflow, numpy as np\n"
        f"mlflow.set_tracking_uri({uri!r})\n"
        f"m = mlflow.pyfunc.load_model({lm.model_uri!r})\n"
        f"np.save({str(d / 'u.npy')!r}, m.predict(np.load({str(d / 'states.npy')!r})))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=d, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr[-3000:]
    local = mlflow.artifacts.download_artifacts(
        run_id=runs[0].info.run_id, artifact_path="controller", dst_path=str(d / "dl_code")
    )
    ts = torch.jit.load(str(Path(local) / "controller.pt"))
    np.testing.assert_array_equal(np.load(d / "u.npy"), ts(torch.from_numpy(s)).detach().numpy())


def test_second_run_reuses_cache(tiny_run, tiny_cache):
    d, _ = tiny_run
    p = run_cli([*TINY, tiny_cache, "seed=2", "train.epochs=1"], d)  # the cache tiny_run used
    assert p.returncode == 0, p.stderr[-3000:]
    assert "cache miss" not in p.stderr + p.stdout  # data, P and MPC references all reused


def test_diverged_training_is_a_failed_run(tmp_path, tiny_cache):
    # w2 = 1e38 overflows float32: the loss is inf at the first batch
    p = run_cli([*TINY, tiny_cache, "weights.w2=1e38"], tmp_path)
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
        ("weights.w2=-5", ["weights.w2", "-5", ">= 0"]),
        ("train.epochs=0", ["train.epochs", "0", "integer >= 1"]),
        ("dynamics.dt_c=0", ["dynamics.dt_c", "0", "> 0"]),
        ("dynamics.dt_c=-0.05", ["dynamics.dt_c", "-0.05", "> 0"]),
        ("expert.solver=snopt", ["expert.solver", "snopt", "sqpmethod"]),
        ("model.activation=gelu9", ["model.activation", "gelu9", "sigmoid"]),
        ("aux=none", ["aux=none", "L3~", "box"]),
        ("train.epochs=[1,", ["train.epochs=[1,"]),
    ],
)
def test_bad_config_fails_at_start(tmp_path, override, expect, monkeypatch, capsys):
    # in this process (the command's own main, sys.argv set): tests/test_bad_inputs.py runs
    # such refusals through a real subprocess too
    from pimpcs.cli.main import main
    from tests.refusals import run_hydra

    code, err = run_hydra(main, "pimpcs", [*TINY, override], tmp_path, monkeypatch, capsys)
    assert code != 0
    for e in expect:
        assert e in err, (e, err[-2000:])
    # nothing half-written: no run opened, no cache entry
    _, runs = mlflow_runs(tmp_path / "mlflow.db") if (tmp_path / "mlflow.db").exists() else (0, [])
    assert runs == []
    assert not (tmp_path / ".cache").exists()
