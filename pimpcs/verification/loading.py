"""The closed loop of an exported controller folder: ``system.json`` (the plant's class and
parameters), ``controller.pt`` (TorchScript) and the run's ``P``.

``P`` is looked up, in order, in ``P.npy`` / ``P.json`` beside the controller or in the run's
artifact folder above it (``python -m pimpcs`` logs ``controller/`` and ``P.npy`` side by
side), then in ``system.json``'s ``safety_filter.P``; ``None`` if none is there.
"""

from __future__ import annotations

import hashlib
import importlib
import json
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np

from pimpcs.systems.base import System


def system_from_dict(sysd: dict[str, Any]) -> System:
    """The :class:`System` a ``system.json`` names (``class`` ``module:qualname``, ``params``)."""
    mod, _, qual = str(sysd.get("class", "")).partition(":")
    if not mod or not qual:
        raise ValueError(
            f"system.json: 'class' must be 'module:qualname', got {sysd.get('class')!r}"
        )
    cls: Any = importlib.import_module(mod)
    for part in qual.split("."):
        cls = getattr(cls, part)
    params = dict(sysd.get("params", {}))
    names = {f.name for f in fields(cls)}
    kw = {k: tuple(v) if isinstance(v, list) else v for k, v in params.items() if k in names}
    return cls(**kw)


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def find_P(controller_dir: Path) -> tuple[np.ndarray | None, str]:
    """The run's ``P`` and where it was found (see the module docstring)."""
    d = Path(controller_dir)
    for folder in (d, d.parent):
        for name in ("P.npy", "P.json"):
            f = folder / name
            if f.is_file():
                P = np.load(f) if name.endswith(".npy") else np.array(json.loads(f.read_text()))
                return np.asarray(P, float), str(f)
    sj = d / "system.json"
    if sj.is_file():
        sf = json.loads(sj.read_text()).get("safety_filter") or {}
        if "P" in sf:
            return np.asarray(sf["P"], float), f"{sj}:safety_filter.P"
    return None, ""


def load_controller_dir(controller_dir: Path) -> tuple[System, Any, dict[str, Any]]:
    """``(system, TorchScript module, system.json dict)`` of an exported folder."""
    # torch is imported where used: importing this module does not load it (docs/development.md,
    # Imports)
    import torch

    d = Path(controller_dir)
    pt, sj = d / "controller.pt", d / "system.json"
    for f in (pt, sj):
        if not f.is_file():
            raise FileNotFoundError(f"controller_dir={d}: missing {f.name}")
    sysd = json.loads(sj.read_text())
    system = system_from_dict(sysd)
    model = torch.jit.load(str(pt)).eval()
    return system, model, sysd


__all__ = ["find_P", "load_controller_dir", "sha256", "system_from_dict"]
