"""Counterexample-guided fine-tuning of a tracked run's controller: the proved level per round.

    python benchmarks/bench_cegis.py RUN_ARTIFACTS_DIR [--rounds 3] [--epochs 5] [--lr 1e-4] \
        [--time-limit 120] [--float32 false] [--prove-P fit|train] [--land 8]
    python benchmarks/bench_cegis.py --tiny      # the planted hole of tests/test_verification.py

``RUN_ARTIFACTS_DIR`` is an MLflow run's artifact folder: ``controller/`` (``controller.pt``,
``system.json``), ``P.npy`` and ``config.yaml`` (the run's resolved config). D, the loss set and
its weights and forms, the L2 scaling and the auxiliary states are built from that config as the
main run builds them (:func:`pimpcs.config.build_spec`, :func:`pimpcs.runs.pipeline.load_data`,
``subset_trajectories``, ``robust_data``, :func:`pimpcs.learn.auxiliary.sample_aux`), D from the
cache (``cache_dir``, relative to the repository). The network is the exported one, rebuilt as
:class:`pimpcs.learn.model.MLP` (the TorchScript module's weights do not take gradients).

Prints JSON: the settings, and per round (:func:`pimpcs.verification.cegis.cegis`) ``level``,
``inner_level``, ``ball_level``, ``boxes``, ``prove_s``, the falsifier's ``worst_ratio``,
``counterexamples``, ``wall_s``, ...; with ``--land N`` also the nominal closed loop of round 0's
and the last round's controller from N of D's start states (success and safe rates). Wall-clock
on this machine (load from other users shows).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def boolean(v: str) -> bool:
    if v.lower() in ("1", "true", "yes", "on"):
        return True
    if v.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"{v!r}: true or false")


def from_run(run_dir: Path) -> dict:
    """What :func:`cegis` needs, from a run's artifact folder (see the module docstring)."""
    import torch
    from omegaconf import OmegaConf

    from pimpcs.config import build_spec
    from pimpcs.learn.auxiliary import sample_aux
    from pimpcs.learn.model import MLP
    from pimpcs.learn.train import DTYPES, _l2_scale
    from pimpcs.runs import pipeline
    from pimpcs.util.cache import ArtifactCache
    from pimpcs.verification.loading import find_P, load_controller_dir

    cfg = OmegaConf.load(run_dir / "config.yaml")
    if not Path(str(cfg.cache_dir)).is_absolute():
        cfg.cache_dir = str(ROOT / str(cfg.cache_dir))
    spec = build_spec(cfg)
    if not spec.loss_set.uses_aux:
        raise SystemExit(f"{run_dir}: loss_set={spec.loss_set.name} has no L3~ / L4~ to feed")
    f = spec.foundation
    cache = ArtifactCache(f.cache_dir)
    _, d, key, _ = pipeline.load_data(f, cache, spec.data.filter)
    if spec.data.trajectories is not None:
        sub_seed = spec.data.subset_seed_of(spec.seed)
        d, key = pipeline.subset_trajectories(d, key, spec.data.trajectories, sub_seed)
    if spec.data.robust:
        fit = pipeline.lyapunov_profile(spec, cache, d, key)
        d, _ = pipeline.robust_data(spec, cache, d, key, fit)
    system = f.learner_system
    aux = sample_aux(d.s, spec.aux, spec.seed, system)
    P, P_src = find_P(run_dir / "controller")
    if P is None:
        raise SystemExit(f"{run_dir}: no P.npy / P.json")
    _, ts, _ = load_controller_dir(run_dir / "controller")
    dt = DTYPES[spec.train.dtype]
    model = MLP(spec.model, system.nx, system.nu).to(dt)
    model.load_state_dict(ts.state_dict())
    model.eval()
    x = torch.as_tensor(d.s[:256], dtype=dt)
    with torch.no_grad():
        gap = float((model(x) - ts(x)).abs().max())
    if gap > 1e-5:
        raise SystemExit(f"{run_dir}: the rebuilt MLP differs from controller.pt by {gap:.3g}")
    return {
        "spec": spec,
        "model": model,
        "system": system,
        "data": d,
        "loss_set": spec.loss_set,
        "P": P,
        "P_source": P_src,
        "aux": aux,
        "l2_scale": None if (s := _l2_scale(d, spec.train, dt)) is None else s.numpy(),
    }


def landing(models: dict, system, sim, starts: np.ndarray) -> dict:
    """Nominal closed loops of ``models`` from ``starts`` (pimpcs.simulation)."""
    from pimpcs.evaluation.evaluate import SurrogatePolicy
    from pimpcs.simulation.metrics import landing_metrics
    from pimpcs.simulation.simulate import simulate

    out = {}
    for name, m in models.items():
        r = simulate(SurrogatePolicy(m), starts, system, sim)
        met = landing_metrics(r.states, r.dt, system)
        met["final_state_norm_max"] = float(np.linalg.norm(r.states[:, -1], axis=1).max())
        out[name] = met
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser()
    ap.add_argument("run_dir", type=Path, nargs="?")
    ap.add_argument("--tiny", action="store_true")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--epochs", type=int, default=5)
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--time-limit", type=float, default=120.0)
    ap.add_argument("--float32", type=boolean, default=False)
    ap.add_argument("--prove-P", choices=("fit", "train"), default="fit")
    ap.add_argument("--n-cex", type=int, default=256)
    ap.add_argument("--alpha", type=float, default=1e-3)
    ap.add_argument("--land", type=int, default=8, help="start states of D to fly (0: none)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    if not a.tiny and a.run_dir is None:
        ap.error("give RUN_ARTIFACTS_DIR or --tiny")
    import torch

    from pimpcs.verification.cegis import cegis

    settings = {k: v for k, v in vars(a).items() if k != "run_dir"}
    out: dict = {
        "date": datetime.date.today().isoformat(),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "load_average": list(os.getloadavg()),
        "settings": settings,
    }
    t0 = time.perf_counter()
    if a.tiny:
        sys.path.insert(0, str(ROOT / "tests"))
        from test_verification import cegis_toy

        m, sy, data, ls, P, aux = cegis_toy()
        out["run"] = "tiny: the planted hole (tests/test_verification.py::cegis_toy)"
        res = cegis(
            m, sy, data, ls, P, aux, rounds=min(a.rounds, 1), epochs=20, lr=0.05, n_cex=64,
            c_in=1e-3, c_max=1.0, prove={"refine": 2, "max_boxes": 50_000,
                                         "time_limit": a.time_limit},
            prove_P="train", seed=a.seed,
        )  # fmt: skip
    else:
        r = from_run(a.run_dir)
        spec = r["spec"]
        torch.set_num_threads(spec.train.threads)
        out["run"] = str(a.run_dir)
        out["loss_set"] = {"name": r["loss_set"].name, "terms": list(r["loss_set"].terms)}
        out["P_train"] = r["P_source"]
        out["D"] = len(r["data"])
        out["aux"] = len(r["aux"])
        out["setup_s"] = round(time.perf_counter() - t0, 2)
        res = cegis(
            r["model"], r["system"], r["data"], r["loss_set"], r["P"], r["aux"],
            rounds=a.rounds, epochs=a.epochs, lr=a.lr, n_cex=a.n_cex, alpha=a.alpha,
            prove={"time_limit": a.time_limit}, prove_P=a.prove_P, float32=a.float32,
            batch_size=spec.train.batch_size, l2_scale=r["l2_scale"], seed=a.seed,
            on_round=lambda k, rec: print(
                f"round {k}: level {rec['level']:.4g}, {rec['counterexamples']} "
                f"counterexamples, {rec['wall_s']:.0f} s", file=sys.stderr, flush=True),
        )  # fmt: skip
        if a.land > 0:
            d = r["data"]
            first = np.flatnonzero(d.k == 0)
            pick = np.random.default_rng(a.seed).choice(first, min(a.land, len(first)), False)
            models = {"round 0": r["model"], f"round {a.rounds}": res.model}
            out["landing"] = landing(models, r["system"], spec.foundation.sim, d.s[pick])
            out["landing"]["starts"] = d.s[pick].tolist()
    out["rounds"] = res.rounds
    out["levels"] = res.levels
    out["wall_s"] = round(time.perf_counter() - t0, 2)
    print(json.dumps(out, indent=2, default=float))
    return out


if __name__ == "__main__":
    main()
