"""``python -m pimpcs.experts``: MPC experts side by side on the scenario suite.

    python -m pimpcs.experts [+experiment=harder] [split=test] [out=FILE] [variants=...]

Each entry of ``variants`` names an expert and its overrides of the ``expert`` config (e.g.
``offset_free: {disturbance_model: true}``); every variant runs on exactly the same episodes of
the chosen split (cached like the benchmark's MPC references), beside the full-state LQR and the
stabilizer alone. Prints a markdown table (success and safe rates with their exact lower bounds,
the tracking error, the solves that failed) and writes JSON. The variants are validated before
anything is simulated: an unknown key or a bad value is one line naming it, exit 2.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import fields, replace
from typing import Any

import hydra
import numpy as np
from omegaconf import DictConfig, OmegaConf

from pimpcs.cli import CONF, exit_on_config_error, guarded
from pimpcs.config import ConfigError, build_spec, check_writes, store_sources, writable_file
from pimpcs.evaluation.baselines import BASELINES, batch_baseline
from pimpcs.expert import MPCSettings
from pimpcs.util.cache import ArtifactCache
from pimpcs.util.interrupts import Interrupted, interruptible
from pimpcs.util.outputs import Output, atomic_write

COLUMNS = ("success_rate", "success_lcb", "safe_rate", "tracking_error", "failed_solve_rate")


def variants(cfg: DictConfig, base: MPCSettings) -> dict[str, tuple[MPCSettings, list | None]]:
    """``{name: (settings, scenarios)}`` from ``cfg.variants`` (``scenarios``: the names the
    variant runs on, None: all); a bad key or value raises ConfigError."""
    raw = OmegaConf.to_container(OmegaConf.select(cfg, "variants") or {}, resolve=True)
    if not isinstance(raw, dict) or not raw:
        raise ConfigError("variants must map a name to overrides of the expert config")
    valid = [f.name for f in fields(MPCSettings)]
    out = {}
    for name, ov in raw.items():
        ov = ov or {}
        if not isinstance(ov, dict):
            raise ConfigError(f"variants.{name}={ov!r} must be a mapping of expert settings")
        ov = dict(ov)
        only = ov.pop("scenarios", None)
        names_ok = isinstance(only, list) and all(isinstance(x, str) for x in only)
        if only is not None and not names_ok:
            raise ConfigError(f"variants.{name}.scenarios={only!r} must be a list of names")
        bad = sorted(set(ov) - set(valid))
        if bad:
            raise ConfigError(
                f"variants.{name} names {bad}; valid: the expert settings {valid} and scenarios"
            )
        try:
            out[str(name)] = (replace(base, **ov), only)
        except (TypeError, ValueError) as e:
            raise ConfigError(f"variants.{name}: {e}") from None
    return out


def check(cfg: DictConfig) -> tuple:
    """The whole command line validated before anything is simulated or cached: ``(spec,
    variants, split, out)``; a bad value raises ConfigError naming its key."""
    spec = build_spec(cfg)
    experts = variants(cfg, spec.foundation.expert)
    names = [sc.name for sc in spec.eval.scenarios]
    for name, (_, only) in experts.items():
        unknown = sorted(set(only or ()) - set(names))
        if unknown:
            raise ConfigError(f"variants.{name}.scenarios names {unknown}; the suite has {names}")
    split = OmegaConf.select(cfg, "split")
    if split not in ("val", "test"):
        raise ConfigError(f"split={split!r} is not one of ['val', 'test']")
    raw = OmegaConf.select(cfg, "out")
    out = writable_file("out", str(raw or "experts.json"))
    uri = OmegaConf.select(cfg, "tracking.uri")
    check_writes(
        [Output("out", str(raw or "experts.json (the default)"), out)],
        store_sources(str(spec.foundation.cache_dir), uri and str(uri), "tracking.uri"),
    )
    return spec, experts, split, out


def _failed_rate(r) -> float:
    """The fraction of the solves that failed (after the fallback)."""
    ok = np.asarray(r.solve_ok, dtype=bool)
    return float(1.0 - ok.mean()) if ok.size else 0.0


def run(cfg: DictConfig, checked: tuple | None = None) -> dict[str, Any]:
    """The command on ``cfg`` (``checked``: :func:`check`'s result, if already made)."""
    # cvxpy, joblib and torch are imported where used: a command's config check and --help run
    # without them (docs/development.md, Imports)
    from pimpcs.evaluation.benchmark import case_metrics, mpc_rollouts, run_cases
    from pimpcs.runs.pipeline import hull_points, load_data

    spec, experts, split, out = checked or check(cfg)
    f = spec.foundation
    t0 = time.perf_counter()
    result: dict[str, Any] = {"split": split, "experts": {}, "baselines": {}}
    with f.parallel():
        cache = ArtifactCache(f.cache_dir)
        r, _, _, _ = load_data(f, cache)
        cases = spec.eval.draw(f.system, f.sim, hull_points(r, f.system), spec.seed)[split]
        delta = spec.eval.delta
        for name, (st, only) in experts.items():
            res = {}
            for c in cases:
                if only is not None and c.name not in only:
                    continue
                roll = mpc_rollouts(cache, f.system, st, f.sim, c, f.n_jobs)
                res[c.name] = case_metrics(roll, f.system, st, None, None, delta)
                res[c.name]["failed_solve_rate"] = _failed_rate(roll)
            result["experts"][name] = {"settings": _settings(st), "scenarios": res}
        m = f.expert.for_system(f.system)
        for b in BASELINES[1:]:
            rolls = run_cases(batch_baseline(b, f.system, m.q, m.r), cases, f.system, f.sim)
            result["baselines"][b] = {
                c.name: case_metrics(ro, f.system, f.expert, None, None, delta)
                for c, ro in zip(cases, rolls)
            }
    result["wall_s"] = time.perf_counter() - t0
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(out, json.dumps(result, indent=1, default=float))
    print(markdown(result))
    print(f"wrote {out} in {result['wall_s']:.1f} s", file=sys.stderr)
    return result


def _settings(st: MPCSettings) -> dict[str, Any]:
    return {k: getattr(st, k) for k in ("disturbance_model", "observer_gain", "delay", "horizon")}


def markdown(result: dict[str, Any]) -> str:
    """One row per scenario and controller: each expert variant, then the baselines."""
    rows = {name: e["scenarios"] for name, e in result["experts"].items()}
    rows |= {f"{b} (baseline)": s for b, s in result["baselines"].items()}
    scenarios = list(dict.fromkeys(sc for res in rows.values() for sc in res))
    head = ["scenario", "controller", *COLUMNS]
    lines = [
        f"MPC experts side by side, {result['split']} split",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for sc in scenarios:
        for who, res in rows.items():
            if sc not in res:
                continue
            m = res[sc]
            cells = [sc, who] + [
                "-" if m.get(c) is None else f"{m[c]:.3g}" if "error" in c else f"{m[c]:.2f}"
                for c in COLUMNS
            ]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


@hydra.main(config_path=CONF, config_name="experts")
@guarded("pimpcs.experts")
def main(cfg: DictConfig) -> None:
    try:
        checked = check(cfg)
    except ConfigError as e:
        exit_on_config_error(e)
    try:
        with interruptible():
            run(cfg, checked)
    except ConfigError as e:
        exit_on_config_error(e)
    except Interrupted as e:
        print(f"pimpcs.experts: {e}", file=sys.stderr)
        sys.exit(e.exit_code)
