"""The search space: ``hydra.sweeper.search_space`` entries (``key``, ``type`` and a range or
choices, ``sweeps/sweep/tune.yaml``) as Optuna distributions."""

from __future__ import annotations

from typing import Any

TYPES = ("float", "int", "categorical")


def distributions(space: dict[str, Any]) -> dict[str, Any]:
    """Optuna distributions keyed by the config key each parameter overrides."""
    # optuna is imported where used: a command's config check and --help run without it
    # (docs/development.md, Imports)
    import optuna.distributions as od

    out = {}
    for name, p in space.items():
        kind = p.get("type")
        if kind not in TYPES or "key" not in p:
            raise ValueError(
                f"search_space.{name}: needs 'key' and 'type' in {list(TYPES)}, got {dict(p)}"
            )
        if kind == "categorical":
            out[p["key"]] = od.CategoricalDistribution(list(p["choices"]))
            continue
        lo, hi = p["low"], p["high"]
        if not lo <= hi or (p.get("log") and lo <= 0):
            raise ValueError(
                f"search_space.{name}: invalid range [{lo}, {hi}] (log={p.get('log')})"
            )
        if kind == "float":
            out[p["key"]] = od.FloatDistribution(float(lo), float(hi), log=bool(p.get("log")))
        else:
            out[p["key"]] = od.IntDistribution(
                int(lo), int(hi), log=bool(p.get("log")), step=int(p.get("step", 1))
            )
    return out


def overridden_dimensions(space: dict[str, Any], arguments: list[str]) -> list[str]:
    """The command-line overrides (``key=value``, ``+key=``, ``++key=``) of keys that the search
    space also sets, as messages naming the override, its dimension and what to do instead:
    the study would replace them with its own values in every trial."""
    keys = {p["key"]: name for name, p in space.items() if "key" in p}
    out = []
    for arg in arguments:
        key = arg.split("=", 1)[0].lstrip("+~")
        if key in keys:
            name = keys[key]
            out.append(
                f"{arg!r} sets {key}, which the search space's dimension {name!r} also sets (each "
                f"trial would replace it); remove it, or narrow the dimension instead, e.g. "
                f"hydra.sweeper.search_space.{name}.low=... hydra.sweeper.search_space.{name}"
                f".high=..."
            )
    return out
