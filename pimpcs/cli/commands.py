"""The commands beside the main run: ``python -m pimpcs.data export_dir=DIR`` (D and
``system.json``) and ``python -m pimpcs.benchmark controller_dir=DIR`` (any controller folder on
the scenario benchmark, :mod:`pimpcs.evaluation.benchmark`). Both validate their whole config
before any cache entry or output is written, as the main run does."""

from __future__ import annotations

import logging
import sys
import time
from typing import Any

import hydra
import numpy as np
from omegaconf import DictConfig, OmegaConf

from pimpcs.cli import CONF, exit_on_config_error, guarded
from pimpcs.config import (
    ConfigError,
    build_benchmark,
    build_foundation,
    check_writes,
    store_sources,
    writable_dir,
)
from pimpcs.util.cache import ArtifactCache
from pimpcs.util.interrupts import Interrupted, interruptible
from pimpcs.util.outputs import Output, atomic_write

log = logging.getLogger("pimpcs")


def _uri(cfg: DictConfig) -> str | None:
    uri = OmegaConf.select(cfg, "tracking.uri")
    return None if uri is None else str(uri)


@hydra.main(config_path=CONF, config_name="data_export")
@guarded("pimpcs.data")
def data_main(cfg: DictConfig) -> None:
    # casadi, cvxpy, joblib, scipy and torch are imported where used: a command's config check and
    # --help run without them (docs/development.md, Imports)
    from pimpcs.expert.data import EXPORT_FILES, export
    from pimpcs.runs.pipeline import load_data

    try:
        b = build_foundation(cfg)
        raw = OmegaConf.select(cfg, "export_dir")
        if raw is None:
            raise ConfigError("export_dir is required: export_dir=DIR (D.npz + system.json)")
        export_dir = writable_dir("export_dir", str(raw))  # before D is generated
        check_writes(
            [Output("export_dir", str(raw), export_dir, "dir", EXPORT_FILES)],
            store_sources(str(b.cache_dir), _uri(cfg), "tracking.uri"),
        )
    except ConfigError as e:
        exit_on_config_error(e)
    try:
        with interruptible(), b.parallel():
            rollouts, d, key, _ = load_data(b, ArtifactCache(b.cache_dir))
    except Interrupted as e:
        print(f"pimpcs.data: {e}", file=sys.stderr)
        sys.exit(e.exit_code)
    npz, sysjson = export(d, b.learner_system, str(export_dir))  # D's columns: its system
    flagged = rollouts.failed_trajectories
    log.info(
        "D: %d trajectories, %d tuples (cache entry %s); %d trajectories with failed solves%s",
        len(rollouts.s0),
        len(d),
        key,
        len(flagged),
        f" {flagged.tolist()}" if len(flagged) else "",
    )
    log.info("wrote %s and %s", npz, sysjson)


@hydra.main(config_path=CONF, config_name="benchmark")
@guarded("pimpcs.benchmark")
def benchmark_main(cfg: DictConfig) -> None:
    """``python -m pimpcs.benchmark controller_dir=DIR``: see :mod:`pimpcs.evaluation.benchmark`."""
    try:
        build_benchmark(cfg)  # validate everything before any cache entry is written
    except ConfigError as e:
        exit_on_config_error(e)
    try:
        with interruptible():  # Ctrl-C / SIGTERM: exit 130 / 143, no traceback
            run_benchmark(cfg)
    except Interrupted as e:
        print(f"pimpcs.benchmark: {e}", file=sys.stderr)
        sys.exit(e.exit_code)
    except (FileNotFoundError, ValueError) as e:
        print(f"pimpcs.evaluation.benchmark: {e}", file=sys.stderr)
        sys.exit(2)


def _nonfinite(res: dict, cases, policy, who: str, rolls=None, system=None, delta=0.05) -> None:
    """``nonfinite_rate`` per scenario: the fraction of its episodes in which the controller
    returned NaN or infinity. With the rollouts (``rolls``, plant ``system``) such an episode
    fails: it counts as neither successful nor safe in ``success_rate``, ``safe_rate`` and the
    certificate (the simulator would otherwise saturate the NaN command to an input bound and
    fly on). A warning names each scenario where it happened: never a silent zero violation."""
    rows = policy.nonfinite_rows()
    i = 0
    for k, c in enumerate(cases):
        n = len(c.s0)
        r = rows[i : i + n] if len(rows) >= i + n else np.zeros(n, bool)
        res[c.name]["nonfinite_rate"] = float(r.mean()) if n else 0.0
        if r.any():
            if rolls is not None and system is not None:
                from pimpcs.evaluation.safety import certificate
                from pimpcs.simulation.metrics import safes, successes

                ok = successes(rolls[k].states, system) & ~r
                safe = safes(rolls[k].states, system) & ~r
                res[c.name] |= {"success_rate": float(ok.mean()), "safe_rate": float(safe.mean())}
                res[c.name] |= certificate(ok, safe, delta)
            log.warning(
                "%s returned non-finite values in %d of %d episodes of scenario %s: those "
                "episodes fail (nonfinite_rate=%.2f)",
                who,
                int(r.sum()),
                n,
                c.name,
                r.mean(),
            )
        i += n


def run_benchmark(cfg: DictConfig) -> dict:
    """The benchmark command once the config is validated (see :func:`benchmark_main`)."""
    from pimpcs.evaluation.benchmark import (
        baselines,
        benchmark_filtered,
        benchmark_policy,
        certificate_summary,
        load_controller,
        markdown,
        mpc_rollouts,
        to_json,
    )
    from pimpcs.evaluation.safety import SafetyFilter
    from pimpcs.runs.pipeline import hull_points, load_data, lyapunov_profile

    t0 = time.perf_counter()
    spec, controller_dir, out, split = build_benchmark(cfg)
    f = spec.foundation
    # checked before any cache entry; a controller that carries the disturbance estimate
    # (learner.inputs=disturbance) runs behind the expert's observer
    policy = load_controller(controller_dir, f.learner_system)
    run_policy = policy
    if f.learner is not None:
        from pimpcs.expert.estimation import ObservedPolicy

        run_policy = ObservedPolicy(policy, f.learner, f.expert)
    with f.parallel():  # the MPC references: loky processes or Ray tasks
        cache = ArtifactCache(f.cache_dir)
        r, d, key, _ = load_data(f, cache)
        fit = lyapunov_profile(spec, cache, d, key)
        P = fit.P[: f.system.nx, : f.system.nx]  # the plant's profile (an augmented learner's)
        cases = spec.eval.draw(f.system, f.sim, hull_points(r, f.system), spec.seed)[split]
        es = spec.eval
        refs = {c.name: mpc_rollouts(cache, f.system, f.expert, f.sim, c, f.n_jobs) for c in cases}
        run_policy.reset()
        res, rolls = benchmark_policy(
            run_policy, cases, f.system, f.expert, f.sim, refs, P, es.delta
        )
        _nonfinite(res, cases, policy, "controller", rolls, f.system, es.delta)
        result: dict[str, Any] = {"split": split, "controller_dir": str(controller_dir)}
        result["safety"] = spec.safety.kind
        if spec.safety.enabled:
            filt = SafetyFilter(
                policy, f.system, f.expert, fit.P, spec.safety, cache_root=str(cache.root)
            )
            policy.reset()
            result["scenarios"], _ = benchmark_filtered(
                filt, cases, f.expert, f.sim, refs, es.delta
            )
            _nonfinite(result["scenarios"], cases, policy, "controller (filtered)")
            result["unfiltered"] = res
        else:
            result["scenarios"] = res
        result["baselines"] = baselines(
            cache, f.system, f.expert, f.sim, cases, P, f.n_jobs, es.delta
        )
    result["delta"] = es.delta
    result["wall_s"] = time.perf_counter() - t0
    atomic_write(out, to_json(result))  # checked writable, and no input, at start
    print(markdown(result, split=split))
    print(certificate_summary(result, es.delta, es.cert_target))
    print(f"wrote {out} in {result['wall_s']:.1f} s", file=sys.stderr)
    return result
