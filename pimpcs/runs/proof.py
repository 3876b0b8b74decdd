"""The run's ``verify`` stage: a region of attraction of the exported controller's closed loop
(:func:`pimpcs.verification.verify_controller_dir`), measured against D and the test landings,
with its certificate and a plot of the proved set over the sampled decrease.

What it logs (``verify/*``): ``level`` and ``inner_level`` of the proved set ``{V <= level}``,
``alpha``, ``boxes``, ``wall_s``, ``proved`` (1 where a level was proved), ``fraction_of_D``
(the share of D's states inside it) and per test scenario ``<scenario>/fraction_visited`` (the
share of its episodes' states) and ``<scenario>/episodes_entering`` (the share of its episodes
that enter the set: from there on they are provably stable under the nominal model). The
certificates (``verify/*.cert.npz``) are re-checked by ``python -m pimpcs.verify check=FILE``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger(__name__)


def prove(ctrl: Path, out: Path, settings: Any, seed: int) -> dict[str, Any]:
    """Prove the folder ``ctrl``'s closed loop (its ``P`` beside it as ``P.npy``); the
    certificates and ``verify.json`` are written in ``out``. Where no ``P`` can be fitted to
    the loop (``verify.P`` fit or both; its linearisation has spectral radius >= 1), the proof
    uses the run's ``P`` (``fit_refused`` says why): the run keeps its proof, level 0 where
    nothing is proved, instead of failing after training."""
    # matplotlib and scipy are imported where used: a command's config check and --help run without
    # them (docs/development.md, Imports)
    from pimpcs.verification import verify_controller_dir
    from pimpcs.verification.region import UnstableLoop

    out.mkdir(parents=True, exist_ok=True)

    def run(which: str) -> dict[str, Any]:
        return verify_controller_dir(
            ctrl,
            out / "roa",
            which=which,
            alpha=settings.alpha,
            time_limit=settings.time_limit,
            max_boxes=settings.max_boxes,
            float32=settings.float32,
            seed=seed,
        )

    try:
        summary = run(settings.P)
    except UnstableLoop as e:
        if settings.P == "run":
            raise
        log.warning("verify: P=fit refused (%s); proving with the run's P", e)
        summary = run("run") | {"fit_refused": str(e)}
    (out / "verify.json").write_text(json.dumps(summary, indent=1, default=float))
    return summary


def metrics(summary: dict[str, Any], d_states: np.ndarray, visited: dict) -> dict[str, float]:
    """``verify/*`` of a summary, with D's and each scenario's landings measured against it."""
    from pimpcs.verification.controller import fraction_proved

    proved = bool(summary.get("level", 0) and summary["level"] > 0)
    out = {
        "verify/level": float(summary["level"]),
        "verify/inner_level": float(summary["inner_level"]),
        "verify/alpha": float(summary["alpha"]),
        "verify/boxes": float(summary["boxes"]),
        "verify/wall_s": float(summary["wall_s"]),
        "verify/proved": float(proved),
    }
    nx = len(summary["center"])
    out["verify/fraction_of_D"] = fraction_proved(np.asarray(d_states)[:, :nx], summary)
    for name, states in visited.items():
        s = np.asarray(states)[..., :nx]
        flat = s.reshape(-1, nx)
        ok = np.isfinite(flat).all(1)
        inside = np.zeros(len(flat), bool)
        if ok.any():
            c = np.asarray(summary["center"], float)
            P = np.asarray(summary["P"], float)
            z = flat[ok] - c
            inside[ok] = np.einsum("ni,ij,nj->n", z, P, z) <= summary["level"]
        out[f"verify/{name}/fraction_visited"] = float(inside.mean()) if len(flat) else np.nan
        per_episode = inside.reshape(s.shape[:-1]).any(axis=-1)
        out[f"verify/{name}/episodes_entering"] = float(per_episode.mean())
    return out


def plot_slices(summary: dict[str, Any], ctrl: Path, path: Path, n: int = 61) -> Path | None:
    """2-D slices of the proved set (its boundary ``V = level`` and the inner level) through
    the centre, over the sampled decrease ratio ``V(F(s)) / V(s)`` of the closed loop: one panel
    per pair of consecutive states, the others at the centre."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from pimpcs.verification.enclosure import ClosedLoop, Network
    from pimpcs.verification.loading import load_controller_dir

    if not summary.get("level"):
        return None
    system, model, _ = load_controller_dir(ctrl)
    cl = ClosedLoop(system, Network.from_module(model), int(summary.get("substeps", 10)))
    c = np.asarray(summary["center"], float)
    cl = dataclasses.replace(cl, center=c)
    P = np.asarray(summary["P"], float)
    level, inner = float(summary["level"]), float(summary["inner_level"])
    nx = len(c)
    pairs = [(i, i + 1) for i in range(0, nx - 1, 2)]
    names = list(getattr(system, "state_names", [f"s{i}" for i in range(nx)]))
    fig, axes = plt.subplots(1, len(pairs), figsize=(4.6 * len(pairs), 4.2), squeeze=False)
    for ax, (i, j) in zip(axes[0], pairs):
        # the slice's extent: the proved ellipse's half-widths along i and j (1.6x around it)
        Pij = P[np.ix_([i, j], [i, j])]
        half = np.sqrt(level * np.diag(np.linalg.inv(Pij))) * 1.6
        a, b = np.linspace(-half[0], half[0], n), np.linspace(-half[1], half[1], n)
        A, B = np.meshgrid(a, b)
        z = np.zeros((n * n, nx))
        z[:, i], z[:, j] = A.ravel(), B.ravel()
        v = np.einsum("ni,ij,nj->n", z, P, z)
        with np.errstate(all="ignore"):
            zn = cl.map(z)
            r = np.einsum("ni,ij,nj->n", zn, P, zn) / v
        r[v == 0] = np.nan
        im = ax.pcolormesh(A + c[i], B + c[j], r.reshape(n, n), cmap="RdBu_r", vmin=0.9, vmax=1.1,
                           shading="auto")  # fmt: skip
        for lv, style, lab in ((level, "-", "proved level"), (inner, ":", "inner level")):
            ax.contour(A + c[i], B + c[j], v.reshape(n, n), levels=[lv], colors="k",
                       linestyles=style)  # fmt: skip
            ax.plot([], [], "k" + style, label=f"{lab} V = {lv:.3g}")
        ax.set_xlabel(names[i])
        ax.set_ylabel(names[j])
        ax.set_title(f"slice {names[i]}-{names[j]} (other states at the fixed point)")
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.15), ncol=1, fontsize=8)
    fig.colorbar(im, ax=list(axes[0]), label="sampled V(F(s)) / V(s) (< 1: decrease)")
    fig.suptitle(
        f"Proved region of attraction {{V <= {level:.3g}}} (nominal model, alpha = "
        f"{summary['alpha']:g}, P = {summary.get('P_used', '?')})"
    )
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return path


def run_stage(
    spec: Any, ctrl: Path, P: np.ndarray, d_states: np.ndarray, visited: dict, tmp: Path
) -> tuple[dict[str, float], Path | None]:
    """The stage: ``P`` written beside the controller folder, the proof, its metrics and its
    artifacts' folder (None when the stage is off)."""
    v = spec.verify
    if v is None or not v.enabled:
        return {}, None
    nx = spec.foundation.system.nx
    np.save(ctrl.parent / "P.npy", np.asarray(P)[:nx, :nx])
    out = tmp / "verify"
    summary = prove(ctrl, out, v, spec.seed)
    m = metrics(summary, d_states, visited)
    try:
        plot_slices(summary, ctrl, out / "roa_slices.png")
    except Exception as e:  # a plot must not lose the proof
        log.warning("verify: the slice plot failed (%s)", e)
    log.info(
        "verify: level %.4g (inner %.4g, P=%s) in %.1f s; %.3f of D inside",
        m["verify/level"],
        m["verify/inner_level"],
        summary.get("P_used"),
        m["verify/wall_s"],
        m["verify/fraction_of_D"],
    )
    return m, out
