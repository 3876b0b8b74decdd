"""``python -m pimpcs.verify controller_dir=DIR [out=FILE] [key=value ...]``: prove a region of
attraction of an exported controller's closed loop (:mod:`pimpcs.verification`);
``python -m pimpcs.verify check=FILE``: re-check a certificate independently (exit 0 only if
it holds).

Keys (``key=value``, Hydra style): ``controller_dir``, ``out`` (the JSON, default
``verify.json``; each certificate is written beside it as ``<stem>.<run|fit>.cert.npz``), ``P``
(``run``, ``fit`` or ``both``, default ``both``), ``alpha`` (1e-3), ``substeps`` (10, the
simulator's), ``time_limit`` (seconds for all proofs, 600), ``max_boxes`` (per shell, 2e6),
``c_in`` / ``c_max`` (levels; default: chosen by sampling), ``float32`` (true: cover torch's
float32 evaluation of the network), ``dataset`` (a ``dataset.npz`` of ``python -m pimpcs.data``:
the share of its states in the proved set), ``seed``. Bad input: one line naming the key, the
value and what is valid, exit 2, nothing written.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("pimpcs.verify")

KEYS: dict[str, tuple[type, Any, str]] = {
    "controller_dir": (str, None, "an exported controller folder (controller.pt, system.json)"),
    "out": (str, "verify.json", "a JSON file path outside the files the command reads"),
    "check": (str, None, "a certificate file (.cert.npz) to re-check"),
    "P": (str, "both", "one of run, fit, both"),
    "alpha": (float, 1e-3, "a number in [0, 1)"),
    "substeps": (int, 10, "an integer >= 1"),
    "time_limit": (float, 600.0, "seconds > 0"),
    "max_boxes": (int, 2_000_000, "an integer >= 1"),
    "c_in": (float, None, "a level > 0"),
    "c_max": (float, None, "a level > 0 (above c_in)"),
    "float32": (bool, True, "true or false"),
    "dataset": (str, None, "a dataset.npz with an array 's'"),
    "seed": (int, 0, "an integer >= 0"),
}


class BadInput(ValueError):
    pass


def parse(argv: list[str]) -> dict[str, Any]:
    cfg = {k: d for k, (_, d, _) in KEYS.items()}
    raw_of: dict[str, str] = {}
    for arg in argv:
        key, eq, raw = arg.partition("=")
        key = key.lstrip("+")
        if not eq:
            raise BadInput(f"{arg!r}: expected key=value with a key among {', '.join(KEYS)}")
        if key not in KEYS:
            raise BadInput(f"{key}={raw}: unknown key; valid keys: {', '.join(KEYS)}")
        typ, _, what = KEYS[key]
        try:
            if typ is bool:
                if raw.lower() not in ("true", "false"):
                    raise ValueError
                val: Any = raw.lower() == "true"
            elif typ is int:
                f = float(raw)
                if f != int(f):
                    raise ValueError
                val = int(f)
            else:
                val = typ(raw)
        except (ValueError, OverflowError):
            raise BadInput(f"{key}={raw}: not valid; expected {what}") from None
        if typ is float and not np.isfinite(val):
            raise BadInput(f"{key}={raw}: not valid; expected {what}")
        cfg[key], raw_of[key] = val, raw
    bad = {
        "P": cfg["P"] not in ("run", "fit", "both"),
        "alpha": not (0 <= cfg["alpha"] < 1),
        "substeps": cfg["substeps"] < 1,
        "time_limit": cfg["time_limit"] <= 0,
        "max_boxes": cfg["max_boxes"] < 1,
        "c_in": cfg["c_in"] is not None and cfg["c_in"] <= 0,
        "c_max": cfg["c_max"] is not None
        and (cfg["c_max"] <= 0 or (cfg["c_in"] or 0) >= cfg["c_max"]),
        "seed": cfg["seed"] < 0,
    }
    for k, b in bad.items():
        if b:
            raise BadInput(f"{k}={raw_of.get(k, cfg[k])}: not valid; expected {KEYS[k][2]}")
    if cfg["check"] is None and cfg["controller_dir"] is None:
        raise BadInput("controller_dir: missing; expected controller_dir=DIR (or check=FILE)")
    if cfg["check"] is not None and not Path(cfg["check"]).is_file():
        raise BadInput(f"check={cfg['check']}: no such file; expected {KEYS['check'][2]}")
    if cfg["controller_dir"] is not None:
        d = Path(cfg["controller_dir"])
        if not ((d / "controller.pt").is_file() and (d / "system.json").is_file()):
            raise BadInput(f"controller_dir={d}: not valid; expected {KEYS['controller_dir'][2]}")
        out = Path(cfg["out"]).resolve()
        read = {(d / n).resolve() for n in ("controller.pt", "system.json", "P.npy", "P.json")}
        read |= {(d.parent / n).resolve() for n in ("P.npy", "P.json")}
        certs = {out.with_name(f"{out.stem}.{n}.cert.npz") for n in ("run", "fit")}
        if out in read or certs & read:
            raise BadInput(
                f"out={cfg['out']}: not valid; it would overwrite a file the command reads"
            )
        if not out.parent.is_dir():
            raise BadInput(f"out={cfg['out']}: not valid; its folder does not exist")
    if cfg["dataset"] is not None and not Path(cfg["dataset"]).is_file():
        raise BadInput(f"dataset={cfg['dataset']}: no such file; expected {KEYS['dataset'][2]}")
    return cfg


def _write_json(path: Path, obj: Any) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(obj, fh, indent=2)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def run_verify(cfg: dict[str, Any]) -> dict[str, Any]:
    # scipy is imported where used: a command's config check and --help run without it
    # (docs/development.md, Imports)
    from pimpcs.verification import verify_controller_dir

    out = Path(cfg["out"]).resolve()
    summary = verify_controller_dir(
        Path(cfg["controller_dir"]),
        out.with_name(out.stem),
        which=cfg["P"],
        alpha=cfg["alpha"],
        substeps=cfg["substeps"],
        time_limit=cfg["time_limit"],
        max_boxes=cfg["max_boxes"],
        c_in=cfg["c_in"],
        c_max=cfg["c_max"],
        float32=cfg["float32"],
        dataset=Path(cfg["dataset"]) if cfg["dataset"] else None,
        seed=cfg["seed"],
    )
    _write_json(out, summary)
    return summary


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(
        level=logging.INFO, format="[%(asctime)s][%(name)s][%(levelname)s] - %(message)s"
    )
    try:
        cfg = parse(sys.argv[1:] if argv is None else argv)
    except BadInput as e:
        print(f"pimpcs.verify: {e}", file=sys.stderr)
        return 2
    if cfg["check"] is not None:
        from pimpcs.verification.certificate import check

        res = check(Path(cfg["check"]))
        print(json.dumps(res, indent=2))
        return 0 if res["holds"] else 1
    s = run_verify(cfg)
    keys = ("level", "inner_level", "alpha", "P_used", "boxes", "wall_s", "certificate")
    print(json.dumps({k: s.get(k) for k in keys}, indent=2))
    return 0


if __name__ == "__main__":
    from pimpcs.util.heap import skip_final_collection

    skip_final_collection()
    sys.exit(main())
