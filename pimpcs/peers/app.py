"""``python -m pimpcs.peers peer=<name>``: train a peer's controller with its own API, export it
as a controller folder and measure it on the scenario benchmark in an MLflow run.

The run is one of pimpcs's (:func:`pimpcs.tracking.store.tracked_run`, the configured
store and experiment), tagged ``peer=<name>`` and ``controller=<name>``, with the metrics under
the names pimpcs's runs use (``<scenario>/success_rate``, ``suite_success_rate``,
``timing/surrogate_step_ms``, ``train/wall_s``, ``model/n_parameters``, ...;
:func:`pimpcs.evaluation.evaluate.evaluate`) and ``peer/expert_solves``,
``latency/torchscript_us`` beside. The
episodes are the benchmark's: the same splits, seeds and MPC references as every run of the
configured suite, the OOD starts outside the hull of the same D.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import hydra
import numpy as np
from hydra.core.hydra_config import HydraConfig
from hydra.utils import get_original_cwd
from omegaconf import DictConfig, OmegaConf

from pimpcs.cli import CONF, guarded
from pimpcs.config import ConfigError, build_spec, writable_dir
from pimpcs.peers import PACKAGES, PEERS
from pimpcs.tracking.store import flatten, resolve_uri, tracked_run
from pimpcs.util import interrupts
from pimpcs.util.cache import ArtifactCache
from pimpcs.util.interrupts import Interrupted, interruptible
from pimpcs.util.schema import check

log = logging.getLogger("pimpcs")
EXTRA = 'pip install -c constraints.txt -e ".[peers]"'


@dataclass(frozen=True)
class PeerSpec:
    """The validated peer command: the pimpcs run spec, the peer, its settings and the box."""

    spec: Any
    peer: str
    settings: Any
    box: tuple[Any, Any]
    out_dir: Path | None


def _settings(cfg: DictConfig, key: str, cls: type) -> Any:
    node = OmegaConf.select(cfg, key)
    if node is None:
        raise ConfigError(f"missing config key '{key}'")
    raw = OmegaConf.to_container(node, resolve=True)
    if not isinstance(raw, dict):
        raise ConfigError(f"{key} must be a mapping of settings, got {raw!r}")
    raw.pop("_target_", None)
    try:
        return cls(**check(cls, raw, key))
    except ValueError as e:
        raise ConfigError(str(e)) from None


def _box(cfg: DictConfig, system: Any) -> tuple[Any, Any]:
    # casadi, cvxpy, joblib, mlflow, scipy and torch are imported where used: a command's config
    # check and --help run without them (docs/development.md, Imports)
    from pimpcs.peers.common import state_box

    given = {}
    for k in ("box_low", "box_high"):
        v = OmegaConf.select(cfg, f"peers.{k}")
        if v is None:
            given[k] = None
            continue
        v = OmegaConf.to_container(v) if not isinstance(v, int | float | str) else v
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            a = None
        if a is None or a.shape != (system.nx,) or not np.isfinite(a).all():
            raise ConfigError(
                f"peers.{k}={v!r} is invalid: give {system.nx} finite numbers, one per state of "
                f"{system.name} {list(system.state_names)}, or null"
            )
        given[k] = tuple(a.tolist())
    lo, hi = state_box(system, given["box_low"], given["box_high"])
    if not (np.isfinite(lo).all() and np.isfinite(hi).all() and (lo < hi).all()):
        bad = [n for n, a, b in zip(system.state_names, lo, hi) if not a < b]
        raise ConfigError(
            f"peers.box_low={lo.tolist()} / peers.box_high={hi.tolist()} are invalid: every "
            f"lower bound must be below its upper bound within the state constraints "
            f"(not so for {bad}); the peers sample and scale on this box"
        )
    return lo, hi


def build_peer(cfg: DictConfig) -> PeerSpec:
    """Validate the peer command before anything is written (ConfigError names the key)."""
    peer = OmegaConf.select(cfg, "peer", throw_on_missing=False)
    if peer not in PEERS:
        raise ConfigError(f"peer={peer!r} is invalid: give one of {list(PEERS)}")
    spec = build_spec(cfg)
    if spec.safety is not None and spec.safety.enabled:
        raise ConfigError(
            "safety=filter is not available for the peers (the filter's check compiles a "
            "pimpcs network); use safety=none"
        )
    if spec.data.robust:
        raise ConfigError(
            "data=dagger / dart grow D with pimpcs's own learner; the peers take D as the "
            "expert made it: use data=plain"
        )
    if spec.ensemble_seeds:
        raise ConfigError("ensemble_seeds is not used by pimpcs.peers: give seed=<n>, one run")
    from pimpcs.peers.dompc import DoMPCSettings
    from pimpcs.peers.dpc import DPCSettings

    dompc = _settings(cfg, "peers.do_mpc", DoMPCSettings)
    dpc = _settings(cfg, "peers.neuromancer", DPCSettings)
    box = _box(cfg, spec.foundation.system)
    raw = OmegaConf.select(cfg, "out_dir")
    out = None
    if raw is not None:
        out = writable_dir("out_dir", str(raw))
        if out.exists() and any(out.iterdir()):
            raise ConfigError(
                f"out_dir={raw!r} is invalid: {out} exists and is not empty; give a new or "
                f"empty folder (a controller folder is written there)"
            )
    for pkg in (PACKAGES[peer], *(("wandb",) if peer == "neuromancer" else ())):
        if importlib.util.find_spec(pkg) is None:  # last: every setting is checked without it
            raise ConfigError(
                f"peer={peer} needs the Python package {pkg!r}, which is not installed: "
                f"install the peers extra ({EXTRA})"
            )
    settings = dpc if peer == "neuromancer" else dompc
    return PeerSpec(spec, peer, settings, box, out)


def train_peer(ps: PeerSpec, work: Path, d: Any) -> Any:
    """The peer's adapter (:mod:`pimpcs.peers.dompc`, :mod:`pimpcs.peers.dpc`)."""
    f = ps.spec.foundation
    if ps.peer == "neuromancer":
        from pimpcs.peers import dpc

        return dpc.train(f.system, f.expert, ps.settings, ps.box, ps.spec.seed)
    from pimpcs.peers import dompc

    if ps.peer == "do_mpc":
        return dompc.train_end_to_end(f.system, f.expert, ps.settings, ps.box, work, ps.spec.seed)
    if ps.peer == "do_mpc_like":  # pimpcs's network, u_c, the run's train.epochs / batch_size
        t = ps.spec.train
        return dompc.train_like_for_like(
            f.system, f.expert, ps.settings, ps.box, work, ps.spec.seed, d, t.epochs, t.batch_size
        )
    return dompc.train_on_dataset(f.system, f.expert, ps.settings, ps.box, work, ps.spec.seed, d)


def run_peer(cfg: DictConfig, ps: PeerSpec, out_dir: Path) -> tuple[dict, Any, Any, str]:
    """Data (for D, P and the OOD hull), the peer's training, its export and the benchmark."""
    from pimpcs.evaluation.benchmark import load_controller
    from pimpcs.evaluation.evaluate import evaluate
    from pimpcs.peers.common import export_folder, torchscript_us
    from pimpcs.runs.pipeline import (
        hull_points,
        load_data,
        lyapunov_profile,
        subset_trajectories,
    )

    spec, f = ps.spec, ps.spec.foundation
    system = f.system
    cache = ArtifactCache(f.cache_dir)
    r, d, key, _ = load_data(f, cache, spec.data.filter)
    if spec.data.trajectories is not None:
        d, key = subset_trajectories(
            d, key, spec.data.trajectories, spec.data.subset_seed_of(spec.seed)
        )
    fit = lyapunov_profile(spec, cache, d, key)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="pimpcs-peer-") as tmp:
        trained = train_peer(ps, Path(tmp), d)
    interrupts.check_swallowed()  # a Ctrl-C that CasADi turned into a failed solve
    log.info("%s trained in %.1f s (with its sampling)", ps.peer, time.perf_counter() - t0)
    probe = np.random.default_rng(ps.spec.seed).uniform(ps.box[0], ps.box[1], (64, system.nx))
    check = export_folder(trained.policy, system, out_dir, probe, trained.own)
    if not check["max_abs_err"] < 1e-4:
        raise ValueError(
            f"the exported controller differs from {ps.peer}'s own command by "
            f"{check['max_abs_err']:.3g} on states of the box (tolerance 1e-4)"
        )
    policy = load_controller(out_dir, system)  # what python -m pimpcs.benchmark would load
    es = replace(spec.eval, runtime_latency=False)  # ONNX / C runtimes are pimpcs MLP exports
    ev = evaluate(
        policy.model, fit.P, system, f.sim, f.expert, es, cache, hull_points(r), f.n_jobs,
        train_seed=spec.seed,
    )  # fmt: skip
    starts = es.draw(system, f.sim, hull_points(r), spec.seed)["test"][0].s0
    metrics = {
        **ev.metrics,
        **trained.summary,
        "peer/export_max_abs_err": check["max_abs_err"],
        "latency/torchscript_us": torchscript_us(policy.model, starts),
    }
    if ps.peer in ("do_mpc_on_d", "do_mpc_like"):
        metrics["data/n_tuples"] = float(len(d))
    return metrics, ev, trained, key


def _print(ev: Any, peer: str, delta: float, target: float) -> None:
    from pimpcs.evaluation.benchmark import certificate_summary, markdown

    print(markdown(ev.benchmark, label=peer))
    print(certificate_summary(ev.benchmark, delta, target))


def run_tracked(cfg: DictConfig, ps: PeerSpec, out_dir: Path) -> dict[str, float]:
    import mlflow

    from pimpcs.evaluation.benchmark import markdown, to_json
    from pimpcs.evaluation.evaluate import plot_case
    from pimpcs.tracking.run_record import CONTROLLER_RUN, ROW_KIND, defined

    try:
        base = get_original_cwd()
    except ValueError:
        base = None
    spec = ps.spec
    uri = resolve_uri(cfg.tracking.uri, base)
    tags = {
        "peer": ps.peer,
        "controller": ps.peer,  # the report's grouping: beside no1-no8
        ROW_KIND: CONTROLLER_RUN,
        "seed": str(spec.seed),
        "system": spec.foundation.system.name,
        **{str(k): str(v) for k, v in (cfg.tracking.get("tags") or {}).items()},
    }
    name = cfg.run_name or f"peer-{ps.peer}-s{spec.seed}"
    resolved = OmegaConf.to_container(cfg, resolve=True)
    with tracked_run(uri, cfg.tracking.experiment, name, tags, default_kind="peers") as run:
        exp = cfg.tracking.experiment
        log.info("MLflow run %s in %s (experiment %s)", run.info.run_id, uri, exp)
        mlflow.log_params(flatten(resolved))
        mlflow.log_dict(resolved, "config.yaml")
        metrics, ev, trained, key = run_peer(cfg, ps, out_dir)
        mlflow.set_tag("data_key", key)
        for epoch, h in enumerate(trained.history):
            mlflow.log_metrics({f"peer/{k}": v for k, v in h.items()}, step=epoch)
        mlflow.log_metrics(defined(metrics))  # an undefined (NaN) metric is not logged
        mlflow.log_artifacts(str(out_dir), "controller")
        with tempfile.TemporaryDirectory() as tmp:
            t = Path(tmp)
            (t / "benchmark.json").write_text(to_json(ev.benchmark))
            (t / "benchmark.md").write_text(markdown(ev.benchmark, label=ps.peer) + "\n")
            (t / "history.json").write_text(json.dumps(trained.history))
            for fn in ("benchmark.json", "benchmark.md", "history.json"):
                mlflow.log_artifact(str(t / fn))
            mlflow.log_dict(ev.outcomes, "outcomes.json")  # paired tests (pimpcs.analysis.paired)
            if spec.eval.plots:
                for i, (sur, ref) in enumerate(ev.cases):
                    png = plot_case(sur, ref, i, t / f"case{i + 1}.png", spec.foundation.system)
                    mlflow.log_artifact(str(png), "plots")
    _print(ev, ps.peer, spec.eval.delta, spec.eval.cert_target)
    return metrics


def run_untracked(cfg: DictConfig, ps: PeerSpec, out_dir: Path) -> dict[str, float]:
    metrics, ev, _, _ = run_peer(cfg, ps, out_dir)
    _print(ev, ps.peer, ps.spec.eval.delta, ps.spec.eval.cert_target)
    return metrics


SUMMARY = (
    "suite_success_rate",
    "suite_safe_rate",
    "train/wall_s",
    "peer/expert_solves",
    "model/n_parameters",
    "timing/surrogate_step_ms",
    "latency/torchscript_us",
)


@hydra.main(config_path=CONF, config_name="peers")
@guarded("pimpcs.peers")
def main(cfg: DictConfig) -> None:
    """``python -m pimpcs.peers peer=<name>``: validate, then train, export, benchmark, log."""
    try:
        ps = build_peer(cfg)
    except ConfigError as e:
        print(f"pimpcs.peers: configuration error: {e}", file=sys.stderr)
        sys.exit(2)
    out_dir = ps.out_dir or Path(HydraConfig.get().runtime.output_dir) / "controller"
    try:
        with interruptible(), ps.spec.foundation.parallel():
            if cfg.tracking.enabled:
                metrics = run_tracked(cfg, ps, out_dir)
            else:
                metrics = run_untracked(cfg, ps, out_dir)
    except Interrupted as e:
        print(f"pimpcs.peers: {e}", file=sys.stderr)
        sys.exit(e.exit_code)
    except Exception as e:
        print(f"pimpcs.peers: run failed: {type(e).__name__}: {e}", file=sys.stderr)
        sys.exit(1)
    log.info("%s: %s", ps.peer, ", ".join(f"{k}={metrics[k]:.4g}" for k in SUMMARY if k in metrics))
    print(f"controller folder: {out_dir}", file=sys.stderr)
