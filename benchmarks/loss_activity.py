"""What each loss term does at the expert's own action, per form (prints JSON).

    python benchmarks/loss_activity.py [--cache-dir DIR] [OVERRIDE ...]

For a perfect imitator (``u_hat = u_c`` on every row of D) and for the auxiliary states with
``u_hat = 0`` (the stabilizer alone), each term of the paper's forms and of the acting forms
(and of a few barrier / margin settings beside the defaults): its value, the fraction of rows
where its hinge is active, and the mean norm of its gradient with respect to the network's
output ``d row / d u_hat``. A term with zero gradient here cannot move a network that imitates;
one that is active on D pulls the network away from the expert's labels. D and P come from the
cache (``--cache-dir``, as the runs use it); the composed config is the default one plus the
overrides (e.g. ``+experiment=constrained_landing``).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def activity(system, forms, s, u, u_c, s_plus, P, scale, bases):
    from pimpcs.learn.losses import row_values
    from pimpcs.systems.base import saturate, total_input

    u = u.clone().requires_grad_(True)
    v = saturate(total_input(s, u, system), system)
    rows = row_values(s, u, v, u_c, s_plus, P, scale, system, forms, bases)
    out = {}
    for k, name in enumerate(("L1", "L2", "L3", "L4")):
        r = rows[k]
        if r is None or k not in bases:
            continue
        (g,) = torch.autograd.grad(r.sum(), u, retain_graph=True, allow_unused=True)
        gn = torch.zeros(len(s), dtype=s.dtype) if g is None else g.norm(dim=-1)
        out[name] = {
            "value": float(r.mean()),
            "active": float((r > 0).double().mean()) if k >= 2 else None,
            "grad_u_mean": float(gn.mean()),
            "grad_u_max": float(gn.max()),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache-dir", default=".cache/pimpcs")
    ap.add_argument("overrides", nargs="*")
    a = ap.parse_args(argv)
    from hydra import compose, initialize_config_dir

    from pimpcs.config import build_spec
    from pimpcs.learn.auxiliary import sample_aux
    from pimpcs.learn.losses import PAPER_FORMS
    from pimpcs.runs.pipeline import prepare
    from pimpcs.util.cache import ArtifactCache

    with initialize_config_dir(str(ROOT / "conf"), version_base=None):
        cfg = compose("config", [f"cache_dir={Path(a.cache_dir).resolve()}", *a.overrides])
    spec = build_spec(cfg)
    prep = prepare(spec, ArtifactCache(spec.foundation.cache_dir))
    system, d = spec.foundation.system, prep.d
    T = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float64)  # noqa: E731
    s, uc, sp, P = T(d.s), T(d.u_c), T(d.s_plus), T(prep.fit.P)
    scale = T(np.maximum((d.s_plus - d.s).std(0), 1e-8))
    aux = T(sample_aux(d.s, spec.aux, 0, system)) if spec.aux.enabled else None
    acting = spec.loss_set.forms
    variants = {"paper": PAPER_FORMS, "acting": acting}
    for g in (0.02, 0.05):
        variants[f"acting, cbf_gamma={g}"] = replace(acting, cbf_gamma=g)
    for m in (0.0, 0.02, 0.1):
        variants[f"acting, l3_margin={m}"] = replace(acting, l3_margin=m)
    out = {
        "config": list(a.overrides),
        "rows_D": len(s),
        "rows_aux": 0 if aux is None else len(aux),
        "fit": {
            "objective": prep.fit.objective,
            "decrease_rate": prep.fit.decrease_rate,
            "decrease": spec.lyapunov.decrease,
        },  # fmt: skip
        "forms": {},
    }
    for name, f in variants.items():
        rec = {"D, u_hat = u_c": activity(system, f, s, uc, uc, sp, P, scale, {0, 1, 2, 3})}
        if aux is not None:
            z = torch.zeros(len(aux), system.nu, dtype=torch.float64)
            rec["aux, u_hat = 0"] = activity(system, f, aux, z, None, None, P, None, {2, 3})
        out["forms"][name] = rec
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
