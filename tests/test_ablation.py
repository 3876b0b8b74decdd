"""The ablation through the real command line, its MLflow records and the report."""

import json
import re
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from pimpcs.cli.ui import server_env
from pimpcs.tracking.run_record import CHART_SECTION, KINDS, view_state
from tests.cli import PLOTS, TINY, mlflow_runs, run_cli

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    d = tmp_path_factory.mktemp("ablation")
    p = run_cli(
        [
            "+experiment=ablation",
            "-m",
            "controller=no1,no7",
            "seed=0,1",
            *TINY,
            *PLOTS,  # the browser test opens each run's plots
            "hydra.sweep.dir=multirun/tiny",
        ],
        d,
        timeout=900,
    )
    assert p.returncode == 0, p.stderr[-4000:]
    return d, p


# differ run to run
TIMING = re.compile(r"(_ms$|_cpu_s$|wall_s$|cpu_time_ratio|^latency|^timing/)")


@pytest.fixture(scope="module")
def ray_sweep(sweep, ray_head, mlflow_pg):
    """Seed 0 of the same sweep on a Ray cluster, tracked in an MLflow server on PostgreSQL
    (served artifacts), from the same launch directory (the cache D, P and MPC references came
    from the joblib sweep). Its runs are jobs of their own (one seed: no ensemble), the joblib
    sweep's members of ensembles of two seeds: the test below holds them to the same bits."""
    d, _ = sweep
    p = run_cli(
        [
            "+experiment=ablation",
            "-m",
            "controller=no1,no7",
            "seed=0",
            *TINY,
            "hydra.sweep.dir=multirun/ray",
            "hydra/launcher=pimpcs_ray",
            f"hydra.launcher.address={ray_head.address}",
            f"tracking.uri={mlflow_pg.uri}",
        ],
        d,
        timeout=900,
    )
    assert p.returncode == 0, p.stderr[-4000:]
    import mlflow

    client = mlflow.MlflowClient(mlflow_pg.uri)
    exp = client.get_experiment_by_name("ablation")
    return d, p, client, client.search_runs([exp.experiment_id], max_results=100)


def test_ray_launcher_gives_the_joblib_results(sweep, ray_sweep):
    d, _ = sweep
    _, p, _, ray_runs = ray_sweep
    assert "Ray launcher: 2 jobs" in p.stdout + p.stderr
    _, local = mlflow_runs(d / "mlflow.db", "ablation")
    by_key = {
        (r.data.tags["controller"], r.data.tags["seed"]): r.data.metrics
        for r in local
        if r.data.tags.get("role") != "sweep_parent"
    }
    jobs = [r for r in ray_runs if r.data.tags.get("role") != "sweep_parent"]
    assert sorted(r.data.tags["controller"] for r in jobs) == ["no1", "no7"]
    for r in jobs:
        assert r.info.status == "FINISHED"
        want = by_key[(r.data.tags["controller"], "0")]
        got = r.data.metrics
        assert set(got) == set(want)
        same = {k for k in got if not TIMING.search(k)}
        scenarios = {
            k.split("/")[0] for k in same if k.endswith("/success_rate") and k.count("/") == 1
        }
        assert len(scenarios - {"val"}) == 10 and len(same) > 200  # every scenario, both splits
        diff = {k: (got[k], want[k]) for k in same if not np.isclose(got[k], want[k], 0, 0, True)}
        assert not diff, diff


def test_server_on_postgres_holds_runs_artifacts_models_and_report(ray_sweep, mlflow_pg):
    import mlflow
    import torch

    d, p, client, runs = ray_sweep
    parent = next(r for r in runs if r.data.tags.get("role") == "sweep_parent")
    jobs = [r for r in runs if r.data.tags.get("role") != "sweep_parent"]
    assert parent.info.status == "FINISHED"
    # the parent's summary metrics, against the jobs' own values
    m = parent.data.metrics
    assert m["runs/finished"] == 2 and m["runs/not_finished"] == 0
    vals = {r.data.tags["controller"]: r.data.metrics["suite_success_rate"] for r in jobs}
    assert m["mean/suite_success_rate"] == pytest.approx(sum(vals.values()) / 2, rel=1e-3)
    assert m["mean/no7/suite_success_rate"] == pytest.approx(vals["no7"], rel=1e-3)
    # artifacts went through the server into its artifact store on disk
    job = next(r for r in jobs if r.data.tags["controller"] == "no7")
    assert job.info.artifact_uri.startswith("mlflow-artifacts:")
    on_disk = {
        f.relative_to(mlflow_pg.artifacts).parts[1] for f in mlflow_pg.artifacts.rglob("*.pt")
    }
    assert {r.info.run_id for r in jobs} <= on_disk  # each run's own, beside the models' copies
    pt = client.download_artifacts(job.info.run_id, "controller/controller.pt", str(d / "dl"))
    mlflow.set_tracking_uri(mlflow_pg.uri)
    try:
        (lm,) = mlflow.search_logged_models(
            experiment_ids=[job.info.experiment_id],
            filter_string=f"source_run_id = '{job.info.run_id}'",
            output_format="list",
        )
        assert lm.name == f"no7-seed{job.data.tags['seed']}"  # which controller and seed
        model = mlflow.pyfunc.load_model(lm.model_uri)
    finally:
        mlflow.set_tracking_uri(None)
    s = np.random.default_rng(0).uniform(-1, 1, (50, 6)).astype(np.float32)
    with torch.inference_mode():
        want = torch.jit.load(pt)(torch.from_numpy(s)).numpy()
    np.testing.assert_array_equal(np.asarray(model.predict(s)), want)
    # the report reads the sweep back from the server
    out = d / "report_pg"
    r = run_cli(
        ["--tracking-uri", mlflow_pg.uri, "--out", str(out), "--no-log"], d, module="pimpcs.report"
    )
    assert r.returncode == 0, r.stderr[-3000:]
    t = pd.read_csv(out / "table_I.csv", dtype={"controller": str})
    assert list(t.controller) == ["1", "7"] and list(t.n_seeds) == [1, 1]


def test_every_run_is_in_mlflow_with_tags(sweep):
    d, _ = sweep
    _, runs = mlflow_runs(d / "mlflow.db", "ablation")
    parents = [r for r in runs if r.data.tags.get("role") == "sweep_parent"]
    children = [r for r in runs if r.data.tags.get("role") != "sweep_parent"]
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"
    pid, sid = parents[0].info.run_id, parents[0].data.tags["sweep_id"]
    assert len(children) == 4
    got = sorted((r.data.tags["controller"], r.data.tags["seed"]) for r in children)
    assert got == [("no1", "0"), ("no1", "1"), ("no7", "0"), ("no7", "1")]
    for r in children:
        assert r.info.status == "FINISHED"
        assert r.data.tags["mlflow.parentRunId"] == pid
        assert r.data.tags["sweep_id"] == sid
        assert r.data.tags["loss_set"] in {"l1", "l1_l2_l3aux"}
        assert r.data.tags["aux"] == ("none" if r.data.tags["controller"] == "no1" else "box")
        assert r.data.tags["row_kind"] == "controller_run"
        assert r.data.tags["pimpcs.launch.train.threads"] == "1"  # a launch setting: a tag
        assert r.data.params["controller"] == r.data.tags["controller"]  # the varied factor
        assert r.info.run_name.startswith(r.data.tags["controller"] + "-")  # one name
    # the parent is an aggregate row: its means under mean/ (never a run's names, so it never
    # sorts among them), 4 significant digits, the sweep's overrides as parameters, the
    # verdicts first in its description
    parent = parents[0]
    assert parent.data.tags["row_kind"] == "aggregate"
    assert not set(parent.data.metrics) & set(children[0].data.metrics)
    want = np.mean([r.data.metrics["suite_success_rate"] for r in children])
    assert parent.data.metrics["mean/suite_success_rate"] == pytest.approx(want, rel=1e-3)
    seven = [r.data.metrics["success_rate"] for r in children if r.data.tags["controller"] == "no7"]
    assert parent.data.metrics["mean/no7/success_rate"] == pytest.approx(np.mean(seven), rel=1e-3)
    for k, v in parent.data.metrics.items():
        assert v == float(f"{v:.4g}"), (k, v)  # rounded
        assert not k.startswith("baseline/"), k  # the baselines: an artifact
    # a mean over fewer runs than the sweep's is named so, beside how many
    for k in parent.data.metrics:
        if k.startswith("mean_where_defined/"):
            n = parent.data.metrics["runs_defined/" + k.split("/", 1)[1]]
            assert 0 < n < 4
    assert parent.data.params["controller"] == "no1,no7" and parent.data.params["seed"] == "0,1"
    note = parent.data.tags["mlflow.note.content"]
    assert "python -m pimpcs -m" in note and "Table I" in note and "| no7 |" in note
    assert note.startswith("## Verdicts") and len(note) <= 8000
    assert "report/table_I.md" in note.split("**Sweep")[0]  # the link before the rest


def test_shared_artifacts_generated_once(sweep):
    d, p = sweep
    text = p.stdout + p.stderr
    # the parent fills the cache before the workers start; the jobs only load it
    # D, the MPC on the test split of each of the 10 scenarios, the plotted test cases
    assert text.count("cache miss: rollouts") == 12
    assert text.count("cache miss: lyapunov") == 1
    assert text.count("cache miss: baselines") == 1
    # the 4 runs as 2 jobs, each controller's two seeds one stacked ensemble
    assert "4 runs as 2 jobs, 2 of them stacked ensembles" in text
    logs = list((d / "multirun" / "tiny").glob("*/*.log"))
    assert sorted(f.parent.name for f in logs) == ["0-ensemble", "1-ensemble"]
    misses = [ln for f in logs for ln in f.read_text().splitlines() if "cache miss" in ln]
    # only the compiled training steps are built in the jobs (they depend on the job's
    # architecture and loss terms), each once: No. 1's and No. 7's, under the cache's lock
    assert all("cache miss: kernels/" in ln for ln in misses), misses
    assert len(misses) == 2, misses


@pytest.fixture(scope="module")
def sqlite_report(sweep) -> Path:
    """The report of the sweep's SQLite store, logged to its parent run: read by the test of
    its contents and compared with the same report read through a tracking server."""
    d, _ = sweep
    out = d / "report"
    p = run_cli(
        ["--tracking-uri", f"sqlite:///{d / 'mlflow.db'}", "--out", str(out)],
        d,
        module="pimpcs.report",
    )
    assert p.returncode == 0, p.stderr[-3000:]
    return out


def test_report_from_sqlite(sweep, sqlite_report):
    d, _ = sweep
    out = sqlite_report
    t = pd.read_csv(out / "table_I.csv", dtype={"controller": str})
    assert list(t.controller) == ["1", "7"]
    assert list(t.n_seeds) == [2, 2]
    assert {"success_rate", "success_rate_ci95", "paper_success_rate"} <= set(t.columns)
    assert t.paper_success_rate.tolist() == [0.76, 1.0]
    md = (out / "table_I.md").read_text()
    assert "| no1 | L1 |" in md and "| no7 | L1,L2,L3_aux | Yes |" in md
    assert "Out of distribution" in md and "physics-informed losses" in md
    assert "test split" in md
    # one table per scenario, the sweep's controllers then the three baselines as rows
    for sc in ("nominal", "ood", "wind", "low_fast"):
        # to the next heading; the heading says whether training saw the scenario's family
        block = re.split(r"\n##", re.split(rf"### {sc}( \([a-z -]+\))?\n", md)[2])[0]
        rows = [r.split("|")[1].strip() for r in block.splitlines() if r.startswith("| ")][1:]
        assert rows == ["no1", "no7", "mpc (baseline)", "lqr (baseline)", "zero (baseline)"]
    sc = pd.read_csv(out / "scenarios.csv", dtype={"controller": str})
    mpc = sc[(sc.scenario == "nominal") & (sc.controller == "mpc")]
    assert mpc.cost_ratio.tolist() == [1.0]
    assert (out / "rates.png").stat().st_size > 1000
    # the report and figure were also logged to the parent run
    client, runs = mlflow_runs(d / "mlflow.db", "ablation")
    parent = next(r for r in runs if r.data.tags.get("role") == "sweep_parent")
    arts = {a.path for a in client.list_artifacts(parent.info.run_id, "report")}
    assert {"report/table_I.md", "report/rates.png"} <= arts


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_report_from_tracking_server(sweep, sqlite_report):
    d, _ = sweep
    port = _free_port()
    srv = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "mlflow",
            "server",
            "--backend-store-uri",
            f"sqlite:///{d / 'mlflow.db'}",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--workers",
            "1",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=server_env(),
    )
    try:
        deadline = time.monotonic() + 300  # awaited: /health answers (start-up is slow on load)
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=10):
                    break
            except OSError:
                if srv.poll() is not None:
                    pytest.fail(f"mlflow server exited {srv.returncode} before answering")
                if time.monotonic() > deadline:
                    pytest.fail("mlflow server did not answer /health in 300 s")
                time.sleep(0.5)
        a, b = sqlite_report, d / "rep_http"
        p = run_cli(
            ["--tracking-uri", f"http://127.0.0.1:{port}", "--out", str(b), "--no-log"],
            d,
            module="pimpcs.report",
        )
        assert p.returncode == 0, p.stderr[-3000:]
        pd.testing.assert_frame_equal(
            pd.read_csv(a / "table_I.csv"), pd.read_csv(b / "table_I.csv")
        )
        assert (a / "table_I.md").read_text() == (b / "table_I.md").read_text()
        # pimpcs.ui on a tracking server: the links into that server's own UI
        p = run_cli(["--tracking-uri", f"http://127.0.0.1:{port}"], d, module="pimpcs.ui")
        assert p.returncode == 0, p.stderr[-3000:]
        eid = mlflow_runs(d / "mlflow.db", "ablation")[1][0].info.experiment_id
        want = f"http://127.0.0.1:{port}/#/experiments/{eid}/runs?workflowType=machine_learning"
        assert f"  ablation: {want}&viewStateShareKey=pimpcs" in p.stdout.splitlines()
    finally:
        srv.terminate()
        srv.wait(timeout=30)


def test_failed_run_does_not_stop_the_sweep(tmp_path, tiny_cache):
    # w2 = 1e38 overflows float32 for No. 2 and No. 7 (use L2); No. 1 ignores L2 and must still
    # finish, also beside No. 2 in their ensemble job (it diverges: the two trained one by one)
    p = run_cli(
        [
            "+experiment=ablation",
            "-m",
            "controller=no1,no2,no7",
            "seed=0",
            *TINY,
            tiny_cache,
            "weights.w2=1e38",
            "hydra.sweep.dir=multirun/fail",
        ],
        tmp_path,
        timeout=900,
    )
    assert p.returncode == 0, p.stderr[-4000:]
    _, runs = mlflow_runs(tmp_path / "mlflow.db", "ablation")
    status = {
        r.data.tags.get("controller"): r.info.status
        for r in runs
        if r.data.tags.get("role") != "sweep_parent"
    }
    assert status == {"no1": "FINISHED", "no2": "FAILED", "no7": "FAILED"}
    assert "3 runs as 2 jobs, 1 of them stacked ensembles" in p.stdout + p.stderr
    assert "runs trained one by one" in p.stdout + p.stderr


# ---- the saved views' state against the installed MLflow UI (no server) -------------------------

SPACE = ("weights.w2", "train.lr")  # a tuning study's search space


def _bundles() -> str:
    import mlflow

    js = Path(mlflow.__file__).parent / "server/js/build/static/js"
    return "".join(p.read_text(errors="replace") for p in sorted(js.glob("*.js")))


def _kept() -> set[str]:
    """The keys of a shared view's state MLflow's runs page applies: the search facets, and
    the UI state's keys less the ones it leaves out (the runs' expansion, pins, visibility)."""
    src = _bundles()
    facets = re.search(r'(\["searchFilter","orderByKey"[^\]]*\])', src)
    ui = re.search(r'(\["selectedColumns","columnOrder"[^\]]*\]),\w+=(\[[^\]]*\])', src)
    assert facets and ui, "MLflow's UI no longer lists a shared view's keys this way"
    return {*json.loads(facets[1]), *(set(json.loads(ui[1])) - set(json.loads(ui[2])))}


@pytest.mark.parametrize("kind", KINDS)
def test_the_view_sets_only_what_a_shared_view_keeps(kind):
    kept = _kept()
    for only_runs in (False, True):
        state = view_state(kind, (), only_runs, SPACE if kind == "tuning" else ())
        assert set(state) <= kept, set(state) - kept
        assert {"compareRunCharts", "compareRunSections", "isAccordionReordered"} <= set(state)


@pytest.mark.parametrize("kind", KINDS)
def test_the_chart_view_opens_on_the_view_metrics(kind):
    """One first section, open, its order kept; a bar chart per metric column in the columns'
    order; a parallel-coordinates chart where the kind's varied parameters are known."""
    params = SPACE if kind == "tuning" else ()
    state = view_state(kind, params=params)
    (section,) = state["compareRunSections"]
    assert section["name"] == CHART_SECTION and section["display"]
    assert state["isAccordionReordered"]
    charts = state["compareRunCharts"]
    assert {c["metricSectionId"] for c in charts} == {section["uuid"]}
    assert len({c["uuid"] for c in charts}) == len(charts)
    cols = [c.split("`")[1] for c in state["columnOrder"] if c.startswith("metrics.")]
    bars = [c for c in charts if c["type"] == "BAR"]
    assert [c["metricKey"] for c in bars] == cols == [c["displayName"] for c in bars]
    assert charts[: len(bars)] == bars  # the bars first
    parallel = [c for c in charts if c["type"] == "PARALLEL"]
    sort = state["orderByKey"].split("`")[1]
    if kind in ("dose", "peers"):
        assert not parallel
    else:
        (p,) = parallel
        assert p["selectedMetrics"] == [sort] and p["selectedParams"]
        assert not any(k.startswith(("aux.", "optuna_trial")) for k in p["selectedParams"])
    if kind == "tuning":
        assert parallel[0]["selectedParams"] == list(SPACE)


# ---- the MLflow UI in a real browser -------------------------------------------------------------


def _logged_model(uri: str, child):
    """The logged model whose source run is ``child``."""
    import mlflow

    mlflow.set_tracking_uri(uri)
    try:
        (lm,) = mlflow.search_logged_models(
            experiment_ids=[child.info.experiment_id],
            filter_string=f"source_run_id = '{child.info.run_id}'",
            output_format="list",
        )
    finally:
        mlflow.set_tracking_uri(None)
    return lm


def _plots(client, parent, child) -> list[tuple[str, str]]:
    """``(run id, path)`` of every PNG: the parent's report's, the child's and its plots'."""
    pid, cid = parent.info.run_id, child.info.run_id
    plots = [(pid, a.path) for a in client.list_artifacts(pid, "report") if a.path.endswith(".png")]
    plots += [
        (cid, a.path)
        for a in [*client.list_artifacts(cid), *client.list_artifacts(cid, "plots")]
        if a.path.endswith(".png")
    ]
    return plots


def _check_the_view(page, link: str, runs) -> None:
    """The printed link: the headline columns in the view's order, headers not cut, every run,
    the aggregate (parent) row after every controller run."""
    page.goto(link)
    sort_head = page.get_by_role("columnheader", name="suite_success_rate").first
    sort_head.wait_for(timeout=120e3)
    # the grid draws only the columns in sight: the first two, whole (not cut), in order
    page.get_by_role("columnheader", name="suite_safe_rate").first.wait_for(timeout=60e3)
    heads = page.get_by_role("columnheader").all_inner_texts()
    assert "suite_success_rate" in heads and "suite_safe_rate" in heads, heads
    x = {c: page.get_by_role("columnheader", name=c).first.bounding_box()["x"]
         for c in ("suite_success_rate", "suite_safe_rate")}  # fmt: skip
    assert x["suite_success_rate"] < x["suite_safe_rate"], x  # the view's order
    for r in runs:  # the four children and their parent
        page.get_by_text(r.info.run_name, exact=True).first.wait_for(timeout=60e3)
    names = [t for t in page.get_by_role("row").all_inner_texts() if "seed" in t or "sweep-" in t]
    assert "sweep-" in names[-1] and all("sweep-" not in t for t in names[:-1]), names
    assert any(t.startswith("no7-") for r in names for t in r.split("\n")), names


def _check_the_views_menu(page, base: str, eid: str, link: str, child, parent) -> None:
    """The way back from MLflow's plain runs page (its "Runs" breadcrumb): the "Views" menu;
    the controller runs only: the aggregate row filtered out by its tag."""
    page.goto(f"{base}/#/experiments/{eid}/runs?workflowType=machine_learning")
    page.get_by_test_id("saved-views-trigger").first.wait_for(timeout=120e3)
    page.get_by_test_id("saved-views-trigger").first.click()
    items = page.get_by_role("menuitem").all_inner_texts()
    assert "pimpcs: ablation" in items and "pimpcs: ablation, controller runs only" in items
    # the item's accessible name carries more than its text: pick it by its text
    (item,) = [
        m
        for m in page.get_by_role("menuitem").all()
        if m.inner_text().strip() == "pimpcs: ablation"
    ]
    item.click()
    page.get_by_role("columnheader", name="suite_success_rate").first.wait_for(timeout=120e3)
    page.goto(link.replace("viewStateShareKey=pimpcs", "viewStateShareKey=pimpcs-runs"))
    page.get_by_text(child.info.run_name, exact=True).first.wait_for(timeout=120e3)
    assert not page.get_by_text(parent.info.run_name, exact=True).count()


def _chart_titles(page, stop: str, steps: int = 40) -> list[str]:
    """The chart view's card titles from the top, in order, until a card titled ``stop``
    (MLflow draws only the cards in sight: the chart area is scrolled down to it)."""
    area = page.get_by_test_id("experiment-view-compare-runs-chart-area")
    cards = page.get_by_test_id("experiment-view-compare-runs-card")
    titles: list[str] = []
    for _ in range(steps):
        for t in cards.all_inner_texts():
            if t.split("\n")[0] not in titles:
                titles.append(t.split("\n")[0])
        if stop in titles:
            break
        area.evaluate("e => e.scrollBy(0, 300)")
        page.wait_for_timeout(300)
    return titles


def _check_the_chart_view(page, link: str, runs) -> None:
    """The view's chart view (the runs table's "Chart" toggle): its first section holds a bar
    chart per metric column of the view, in the columns' order (those some run logged: MLflow
    hides empty charts), then the parallel-coordinates chart of the controller against the
    sort metric; no chart of another metric (``baseline/``, ``diag/``, ...) comes before."""
    page.goto(link)
    page.get_by_role("columnheader", name="suite_success_rate").first.wait_for(timeout=120e3)
    page.locator('label:has(input[value="CHART"])').first.click()  # the toggle's radio
    logged = {k for r in runs for k in r.data.metrics}
    cols = [c.split("`")[1] for c in view_state()["columnOrder"] if c.startswith("metrics.")]
    want = [k for k in cols if k in logged]
    assert len(want) >= 4, (want, sorted(logged)[:20])  # else the check below says little
    area = page.get_by_test_id("experiment-view-compare-runs-chart-area")
    cards = page.get_by_test_id("experiment-view-compare-runs-card")
    cards.first.wait_for(timeout=120e3)
    assert area.inner_text().startswith(CHART_SECTION), area.inner_text()[:200]
    titles = _chart_titles(page, "Parallel Coordinates")
    assert titles[: len(want) + 1] == [*want, "Parallel Coordinates"], titles[:20]
    par = cards.filter(has_text="Parallel Coordinates").first
    par.scroll_into_view_if_needed()  # drawn once in sight: its axes, then the runs
    par.get_by_text("controller", exact=True).first.wait_for(timeout=60e3)


def _check_the_model_page(page, base: str, eid: str, lm, hist, data_name: str) -> None:
    """The model's page: the last epoch's loss, the loss term's name, its datasets."""
    page.goto(f"{base}/#/experiments/{eid}/models/{lm.model_id}?workflowType=machine_learning")
    page.get_by_text(lm.name, exact=True).first.wait_for(timeout=120e3)
    row = page.get_by_role("row").filter(has_text="train/loss").first
    row.wait_for(timeout=60e3)
    assert str(hist[-1].value)[:6] in row.inner_text()  # the final loss
    assert str(hist[0].value)[:6] not in row.inner_text()
    page.get_by_text("train/L3_aux").first.wait_for(timeout=60e3)  # the loss term's name
    page.get_by_text("episodes-test-n3-seed2").first.wait_for(timeout=60e3)
    page.get_by_text(data_name).first.wait_for(timeout=60e3)  # D: a dataset of the model


def _check_the_parent_page(page, base: str, eid: str, parent) -> None:
    """The parent's description: the verdicts first, one name per controller, the report."""
    page.goto(f"{base}/#/experiments/{eid}/runs/{parent.info.run_id}?workflowType=machine_learning")
    page.get_by_text("Verdicts (nominal scenario, test split)").first.wait_for(timeout=120e3)
    body = page.inner_text("body")
    assert body.index("Verdicts (nominal scenario") < body.index("Reproduce")
    assert "Table I in one line" in body and "no7" in body and "No. 7" not in body
    report = page.get_by_role("link", name="report/table_I.md").first
    assert report.get_attribute("href").endswith(
        f"#/experiments/{eid}/runs/{parent.info.run_id}/artifacts/report/table_I.md"
    )


def _check_the_plots_are_images(page, base: str, plots: list[tuple[str, str]]) -> None:
    """Every plot artifact is served as a PNG and opens as an image in the page."""
    for rid, path in plots:  # each plot decodes as an image in the page
        url = f"{base}/get-artifact?path={path}&run_uuid={rid}"
        r = page.request.get(url)  # the server sends it as a download, not a page
        assert r.status == 200 and r.headers["content-type"].startswith("image/png"), path
        w = page.evaluate(
            """(u) => new Promise((ok) => { const i = new Image();
               i.onload = () => ok(i.naturalWidth); i.onerror = () => ok(0); i.src = u; })""",
            url,
        )
        assert w and w > 300, (path, w)


def test_mlflow_ui_shows_the_curated_runs_in_a_browser(sweep):
    """``python -m pimpcs.ui`` on the sweep's store, driven in Chromium (issue 44's items):

    - the printed link opens the ablation's view: the headline columns, the sort column
      first, headers not cut; the aggregate (parent) row sorts after every controller run;
    - the "Views" menu lists pimpcs's views, and from the plain runs page (where MLflow's
      "Runs" breadcrumb lands) it brings the view back; the controller-runs-only view drops
      the aggregate row;
    - the view's chart view opens on the headline metrics, in the view's order, and the
      controller's parallel-coordinates chart, before any other metric's chart;
    - the parent's description leads with the verdicts and links the full report;
    - the run's model is its output (not an input); the model page shows the last epoch's
      loss and lists D and the test episodes as its datasets;
    - one name per controller and loss term (``no7``, ``L3_aux``) on the pages;
    - every plot artifact opens as an image;
    - no console error comes from pimpcs's data."""
    from tests.browser import Console, chromium, pimpcs_ui, shot
    from tests.servers import free_port

    d, _ = sweep
    uri = f"sqlite:///{d / 'mlflow.db'}"
    client, runs = mlflow_runs(d / "mlflow.db", "ablation")
    parent = next(r for r in runs if r.data.tags.get("role") == "sweep_parent")
    child = next(
        r for r in runs if r.data.tags.get("controller") == "no7" and r.data.tags["seed"] == "0"
    )
    hist = sorted(client.get_metric_history(child.info.run_id, "train/loss"), key=lambda m: m.step)
    assert hist[0].value != hist[-1].value  # else the check below could not tell them apart
    lm = _logged_model(uri, child)
    assert lm.name == "no7-seed0"
    got = client.get_run(child.info.run_id)
    assert [o.model_id for o in got.outputs.model_outputs] == [lm.model_id]  # its output
    assert not got.inputs.model_inputs  # not its input
    data_name = next(
        x.dataset.name for x in got.inputs.dataset_inputs if x.dataset.name[:2] == "D-"
    )
    plots = _plots(client, parent, child)
    assert any(p.endswith("diagnostics.png") for _, p in plots) and len(plots) >= 3, plots
    console = Console()
    with pimpcs_ui(["--tracking-uri", uri, "--port", str(free_port())], d) as ui, chromium() as b:
        link = ui.link("ablation")
        assert "workflowType=machine_learning" in link and "viewStateShareKey=pimpcs" in link
        page = b.new_page(viewport={"width": 1600, "height": 1000})
        console.attach(page)
        _check_the_view(page, link, runs)
        shot(page, "mlflow-runs")
        base, eid = link.split("/#/")[0], child.info.experiment_id
        _check_the_views_menu(page, base, eid, link, child, parent)
        _check_the_chart_view(page, link, runs)
        _check_the_model_page(page, base, eid, lm, hist, data_name)
        shot(page, "mlflow-model")
        _check_the_parent_page(page, base, eid, parent)
        shot(page, "mlflow-sweep-parent")
        _check_the_plots_are_images(page, base, plots)
    assert not console.ours(), console.ours()
