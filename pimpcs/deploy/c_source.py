"""What every C export shares: the controller's default C name, exact double literals, arrays,
macro prefixes, and the C templates kept as package data in ``pimpcs/deploy/c/``.

The templates are C files with ``string.Template`` placeholders (``${name}``; C itself never
uses ``$``), filled by the module that exports them: ``latency_main.c`` (the C latency
harness, :mod:`pimpcs.deploy.c_latency`), ``filter_check.h`` and ``filter_check_api.c`` (the
safety filter's check, :mod:`pimpcs.deploy.filter_export`), ``mpc_fallback.h`` and
``mpc_fallback.c`` (the MPC fallback, :mod:`pimpcs.deploy.mpc_export`).
"""

from __future__ import annotations

import math
from importlib import resources
from string import Template

import numpy as np

C_NAME = "pimpcs_controller"  # the controller's default C name; the other exports derive theirs


def c_identifier(name: str) -> str:
    """``name`` if it is a plain C identifier, else ValueError."""
    if not name.isidentifier() or not name.isascii():
        raise ValueError(f"C function name must be an identifier, got {name!r}")
    return name


def c_literal(v: float) -> str:
    """A C double literal that parses back to exactly ``v`` (the shortest such decimal);
    infinities as ``INFINITY`` (``<math.h>``)."""
    v = float(v)
    if math.isinf(v):
        return "INFINITY" if v > 0 else "-INFINITY"
    s = repr(v)
    return s if any(c in s for c in ".en") else s + ".0"


def c_vector(a: np.ndarray) -> str:
    """``{a_0, a_1, ...}``: an initializer of ``a``'s entries (flattened)."""
    return "{" + ", ".join(c_literal(x) for x in np.asarray(a, dtype=float).ravel()) + "}"


def c_array(name: str, a: np.ndarray) -> str:
    """``static const double name[n] = {...};`` (1-D) or ``name[n][m]`` row by row (2-D)."""
    if a.ndim == 1:
        body = ", ".join(c_literal(x) for x in a)
        return f"static const double {name}[{a.shape[0]}] = {{{body}}};\n"
    rows = ",\n".join("    {" + ", ".join(c_literal(x) for x in row) + "}" for row in a)
    return f"static const double {name}[{a.shape[0]}][{a.shape[1]}] = {{\n{rows}\n}};\n"


def c_base(name: str) -> str:
    """``pimpcs_controller`` -> ``pimpcs``: the prefix of the filter's and the MPC's names."""
    return c_identifier(name).removesuffix("_controller") or name


def macro_prefix(name: str) -> str:
    """``pimpcs_controller`` -> ``PIMPCS`` (so ``PIMPCS_NX``); ``foo`` -> ``FOO``."""
    up = name.upper()
    return up.removesuffix("_CONTROLLER") or up


def c_template(file: str) -> Template:
    """The C template ``pimpcs/deploy/c/<file>`` (package data)."""
    return Template(resources.files("pimpcs.deploy").joinpath("c", file).read_text())


__all__ = [
    "C_NAME",
    "c_array",
    "c_base",
    "c_identifier",
    "c_literal",
    "c_template",
    "c_vector",
    "macro_prefix",
]
