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


# Imports inside functions (docs/development.md, "Imports"): a module imports at its top, and
# defers only what its importers' start must not load: the heavy or optional third-party
# packages below, or a pimpcs module that brings one of them (at its own top, or through the
# modules it imports there) where the importing module does not already load it.
DEFERRED = frozenset(
    {
        # heavy: each takes 0.1-1.5 s to import (torch, mlflow, optuna, casadi, cvxpy, ...), and
        # the commands refuse a bad input before loading them
        *("torch", "mlflow", "optuna", "casadi", "cvxpy", "clarabel", "matplotlib"),
        *("scipy", "pandas", "statsmodels", "sqlalchemy", "joblib", "hydra", "omegaconf"),
        *("onnx", "onnxruntime"),
        # optional: the extras (scale, peers, browser) that may be missing
        *("ray", "optuna_dashboard", "psycopg", "do_mpc", "neuromancer", "wandb", "playwright"),
    }
)
# packages whose subpackages load separately (``import scipy`` loads none of them; scipy.stats
# takes ~0.5 s where scipy.linalg is already loaded): the unit of loading is the subpackage
SUBPACKAGED = frozenset({"scipy"})
# pimpcs modules imported inside a function for another reason than DEFERRED:
# {(importing module, imported module): why}
DEFERRED_PIMPCS: dict[tuple[str, str], str] = {}
_FUNCS = (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)


def _walk_imports(tree: ast.AST):
    """(import node, inside a function) for every import but those under ``if TYPE_CHECKING``."""

    def walk(node: ast.AST, infunc: bool):
        for ch in ast.iter_child_nodes(node):
            if isinstance(ch, ast.If) and "TYPE_CHECKING" in ast.unparse(ch.test):
                continue
            if isinstance(ch, (ast.Import, ast.ImportFrom)):
                yield ch, infunc
            yield from walk(ch, infunc or isinstance(ch, _FUNCS))

    yield from walk(tree, False)


def _import_targets(node: ast.Import | ast.ImportFrom, mods: dict[str, Path]) -> tuple[set, set]:
    """The pimpcs modules an import runs (with their packages) and the other top-level names."""
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        names = [node.module or ""] + [f"{node.module}.{a.name}" for a in node.names]
    pim, other = set(), set()
    for i, n in enumerate(names):
        parts = n.split(".")
        if parts[0] == "pimpcs":
            pim |= {m for k in range(1, len(parts) + 1) if (m := ".".join(parts[:k])) in mods}
        elif parts[0] in SUBPACKAGED and (len(parts) > 1 or isinstance(node, ast.Import)):
            if isinstance(node, ast.Import) or i == 0 or node.module == parts[0]:
                other.add(".".join(parts[:2]))
        elif isinstance(node, ast.Import) or i == 0:
            other.add(parts[0])
    return pim, other


def _top(names: set[str]) -> set[str]:
    return {n.split(".")[0] for n in names}


def _loads_at_start(mods: dict[str, Path]) -> dict[str, set[str]]:
    """Each pimpcs module's third-party top-level packages imported when it is imported: its own
    module-level imports and those of the pimpcs modules (and packages) they run."""
    direct: dict[str, tuple[set, set]] = {}
    for m, f in mods.items():
        parts = m.split(".")
        pim = {a for k in range(1, len(parts)) if (a := ".".join(parts[:k])) in mods}
        other: set[str] = set()
        for node, infunc in _walk_imports(ast.parse(f.read_text())):
            if not infunc:
                p, o = _import_targets(node, mods)
                pim, other = pim | p, other | o
        direct[m] = (pim - {m}, other)
    out: dict[str, set[str]] = {}
    for m in mods:
        seen, todo, found = {m}, [m], set()
        while todo:
            pim, other = direct[todo.pop()]
            found |= other
            todo += [p for p in pim if p not in seen]
            seen |= pim
        out[m] = found
    return out


def test_imports_inside_functions_only_defer_what_a_start_must_not_load() -> None:
    mods = _modules()
    start = _loads_at_start(mods)
    bad = []
    for mod, f in mods.items():
        for node, infunc in _walk_imports(ast.parse(f.read_text())):
            if not infunc:
                continue
            pim, other = _import_targets(node, mods)
            ancestors = {p for p in pim if mod.startswith(p + ".")}
            if pim - ancestors:  # the packages of the module itself are imported already
                brings = set().union(*(start[p] for p in pim - ancestors)) - start[mod]
                ok = _top(brings) & DEFERRED or any((mod, p) in DEFERRED_PIMPCS for p in pim)
            else:
                # a deferred package the module already imports at its top waits for nothing
                ok = other and _top(other) <= DEFERRED and not other & start[mod]
            if not ok:
                bad.append(f"{f.relative_to(ROOT)}:{node.lineno}: {ast.unparse(node)}")
    assert not bad, "imports inside functions with no reason to wait:\n" + "\n".join(bad)
