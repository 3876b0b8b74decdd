"""The package layout is the pipeline: each layer imports only from the layers before it, there
are no import cycles, and no module outside ``pimpcs.systems`` names a particular plant."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pimpcs

ROOT = Path(pimpcs.__file__).resolve().parent
# The layers in pipeline order; the top-level modules are the commands (entry points) only.
LAYERS = (
    "util",
    "systems",
    "simulation",
    "expert",
    "learn",
    "deploy",
    "evaluation",
    "verification",  # proofs of the learned closed loop (regions of attraction, certificates)
    "tracking",  # the MLflow store, what a run records (before config: it checks the store)
    "config",  # the composed config checked and built into a run's settings
    "analysis",  # Table I and the report's statistics, from the runs' records
    "runs",  # a run's stages, the tracked run, a sweep's parent run
    "plugins",  # Hydra's sweepers and launcher, the sweeps' search path
    "cli",  # the commands' bodies (the top-level command modules import them)
    "peers",  # other packages' controllers on the benchmark (the optional extra)
)
COMMANDS = {
    "__init__",
    "__main__",
    "benchmark",
    "data",
    "experts",
    "report",
    "tune",
    "ui",
    "verify",
}


def _modules() -> dict[str, Path]:
    out = {}
    for f in ROOT.rglob("*.py"):
        rel = f.relative_to(ROOT).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__" and len(parts) > 1:
            parts = parts[:-1]
        out[".".join(["pimpcs", *parts])] = f
    return out


def _imports(f: Path) -> set[str]:
    """Every pimpcs module ``f`` imports, at module level or inside functions."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(f.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names if a.name.startswith("pimpcs")}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("pimpcs"):
            names.add(node.module)
            names |= {f"{node.module}.{a.name}" for a in node.names}
    return names


def _resolve(name: str, mods: dict[str, Path]) -> str | None:
    while name and name not in mods:
        name = name.rpartition(".")[0]
    return name or None


def _layer(mod: str) -> int:
    parts = mod.split(".")
    if len(parts) == 1 or parts[1] in COMMANDS:
        return len(LAYERS)  # the package itself and the commands come last
    return LAYERS.index(parts[1])


def test_every_module_is_in_a_layer_or_a_command() -> None:
    for mod in _modules():
        parts = mod.split(".")
        assert len(parts) == 1 or parts[1] in LAYERS or parts[1] in COMMANDS, mod


def test_layers_import_only_earlier_layers() -> None:
    mods = _modules()
    bad = []
    for mod, f in mods.items():
        for name in _imports(f):
            dep = _resolve(name, mods)
            if dep and dep != mod and _layer(dep) > _layer(mod):
                bad.append(f"{mod} imports {dep}")
    assert not bad, bad


def test_no_import_cycles() -> None:
    mods = _modules()
    graph = {
        m: {d for n in _imports(f) if (d := _resolve(n, mods)) and d != m and d != "pimpcs"}
        for m, f in mods.items()
    }
    # a package's __init__ importing its own modules is not a cycle with them
    for m in graph:
        graph[m] = {d for d in graph[m] if not m.startswith(d + ".")}
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for d in graph.get(m, ()):
            if state.get(d) == 1:
                cycles.append([*stack[stack.index(d) :], d] if d in stack else [m, d])
            elif d not in state:
                visit(d, [*stack, d])
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m, [m])
    assert not cycles, cycles


def test_no_module_outside_systems_names_a_plant() -> None:
    plants = re.compile(r"(?i:quadrotor|cart.?pole|rotor|thrust|drone)|\bNX\b|\bNU\b")
    bad = []
    for mod, f in _modules().items():
        if mod.startswith("pimpcs.systems"):
            continue
        for i, line in enumerate(f.read_text().splitlines(), 1):
            if plants.search(line):
                bad.append(f"{f.relative_to(ROOT)}:{i}: {line.strip()}")
    assert not bad, "\n".join(bad[:40]) + f"\n... {len(bad)} lines"
