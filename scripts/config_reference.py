"""Write ``docs/configuration.md``: every key of the composed default config, from the settings'
own declarations.

For each key: its type (the dataclass field's annotation), what is valid (the range, length or
choices declared with :func:`pimpcs.util.schema.setting`, in the words the config check uses
for a bad value), its default (the value ``conf/config.yaml`` composes to) and one line of
meaning (the comment beside or above the field's declaration, else the comment beside the key
in its YAML file). ``tests/test_docs.py`` checks that the page lists every key the default
config composes to, so it cannot drift: after changing a setting, run

    .venv/bin/python scripts/config_reference.py
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import re
import sys
import typing
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
CONF = ROOT / "conf"
OUT = ROOT / "docs" / "configuration.md"
SCENARIO = "scenario.<name>"  # the scenario sections, one per selected scenario, alike


# ---- the composed config ------------------------------------------------------------------
def compose(overrides: list[str] | None = None) -> tuple[Any, dict[str, Any]]:
    """The default config (``hydra.compose`` of conf/config.yaml) and the group choices."""
    from hydra import compose as hydra_compose
    from hydra import initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import OmegaConf

    GlobalHydra.instance().clear()
    with initialize_config_dir(str(CONF)):
        full = hydra_compose("config", overrides=overrides or [], return_hydra_config=True)
        choices = OmegaConf.to_container(full.hydra.runtime.choices)
        cfg = hydra_compose("config", overrides=overrides or [])
    GlobalHydra.instance().clear()
    groups = {k: v for k, v in choices.items() if not k.startswith("hydra/")}
    return cfg, groups


def leaves(node: Any, prefix: str = "") -> dict[str, Any]:
    """Every leaf key of a composed config (an empty mapping is a leaf), with its value."""
    from omegaconf import DictConfig, OmegaConf

    out: dict[str, Any] = {}
    if isinstance(node, DictConfig) and len(node):
        for k in node:
            out.update(leaves(node[k], f"{prefix}.{k}" if prefix else str(k)))
    else:
        v = node
        if not isinstance(v, str | int | float | bool | type(None)):
            v = OmegaConf.to_container(v, resolve=True)
        out[prefix] = v
    return out


def normalize(key: str) -> str:
    """``scenario.wind.seed`` -> ``scenario.<name>.seed``: the scenarios share one table."""
    parts = key.split(".")
    if parts[0] == "scenario" and len(parts) > 2:
        return ".".join([SCENARIO, *parts[2:]])
    return key


def covered(key: str, listed: set[str]) -> bool:
    """Whether the reference lists ``key``: itself, or the mapping-valued setting it is in
    (``scenario.<name>.param_scale`` lists ``scenario.mismatch.param_scale.m``)."""
    k = normalize(key)
    parts = k.split(".")
    return any(".".join(parts[:i]) in listed for i in range(len(parts), 0, -1))


# ---- the declarations ---------------------------------------------------------------------
def sections() -> dict[str, tuple[type, bool]]:
    """Config sections built without a ``_target_`` -> (their settings class, whether every
    field is a key); the others name their class in ``_target_``."""
    from pimpcs.config import Cert, Learner, Top, Tracking
    from pimpcs.evaluation.evaluate import EvalSettings
    from pimpcs.learn.losses import LossSet, Weights
    from pimpcs.simulation.scenarios import Scenario, SplitSettings

    return {
        "": (Top, True),
        "weights": (Weights, True),
        "tracking": (Tracking, True),
        "cert": (Cert, True),
        "learner": (Learner, True),
        "loss_set": (LossSet, False),  # name and terms; the weights come from `weights`
        "eval": (EvalSettings, False),  # the scenarios, splits and cert are set from elsewhere
        "eval.val": (SplitSettings, False),  # n and seed (key: the name in messages)
        "eval.test": (SplitSettings, False),
        SCENARIO: (Scenario, True),
    }


def field_comments(cls: type) -> dict[str, str]:
    """Each field's comment: beside its declaration, else the comment lines just above it."""
    try:
        src = inspect.getsource(cls).splitlines()
    except (OSError, TypeError):
        return {}
    names = {f.name for f in dataclasses.fields(cls)}
    out: dict[str, str] = {}
    for i, line in enumerate(src):
        m = re.match(r"\s+(\w+)\s*:[^=]*(=.*)?$", line)
        if not m or m.group(1) not in names or m.group(1) in out:
            continue
        side = _trailing_comment(line)
        above = []
        j = i - 1
        while j >= 0 and src[j].strip().startswith("#"):
            above.insert(0, src[j].strip().lstrip("#").strip())
            j -= 1
        text = side or " ".join(above)
        if text:
            out[m.group(1)] = text
    return out


def _trailing_comment(line: str) -> str:
    """The comment at the end of a line of Python or YAML (a ``#`` outside quotes)."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            quote = None if ch == quote else quote
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1] in " \t"):
            text = line[i + 1 :].strip()
            return "" if text.startswith("noqa") or text.startswith("fmt:") else text
    return ""


def yaml_comments(path: Path, package: str) -> dict[str, str]:
    """The comments of a config file's keys (beside the key, else the lines just above),
    keyed by the full config key (``package`` is where the file's keys land)."""
    if not path.is_file():
        return {}
    lines = path.read_text().splitlines()
    if lines and lines[0].startswith("# @package"):
        pkg = lines[0].split(None, 2)[2].strip()
        package = "" if pkg == "_global_" else pkg
    out: dict[str, str] = {}
    stack: list[tuple[int, str]] = []
    above: list[str] = []
    first = True  # the comment block above a file's first key describes the file
    for line in lines:
        s = line.strip()
        if not s or s.startswith("# @package"):
            above = []
            continue
        if s.startswith("#"):
            above.append(s.lstrip("#").strip())
            continue
        m = re.match(r"(\s*)([\w~.-]+):(.*)$", line)
        if not m or s.startswith("-"):
            above = []
            continue
        indent = len(m.group(1))
        while stack and stack[-1][0] >= indent:
            stack.pop()
        stack.append((indent, m.group(2)))
        key = ".".join(x for x in [package, *(k for _, k in stack)] if x)
        text = _trailing_comment(m.group(3)) or (
            " ".join(above) if indent == 0 and not first else ""
        )
        if text:
            out.setdefault(key, text)
        above, first = [], False
    return out


def group_files(groups: dict[str, Any], cfg: Any) -> list[tuple[Path, str]]:
    """The config files the default composes (each with the package its keys land in)."""
    files = [(CONF / "config.yaml", "")]
    for group, choice in groups.items():
        if isinstance(choice, str) and group != "scenario":
            files.append((CONF / group / f"{choice}.yaml", group.replace("/", ".")))
    return files


def section_class(sec: str, cfg: Any) -> tuple[type | None, bool]:
    """The settings class of a config section (``_target_``, else :func:`sections`) and
    whether every field of it is a key."""
    from hydra.utils import get_class
    from omegaconf import DictConfig, OmegaConf

    if sec in sections():
        return sections()[sec]
    node = OmegaConf.select(cfg, sec) if sec else cfg
    target = node.get("_target_") if isinstance(node, DictConfig) else None
    return (get_class(target), True) if isinstance(target, str) else (None, False)


def section_of(key: str, cfg: Any) -> str:
    """The innermost section above ``key`` (normalized) that a settings class declares."""
    parts = key.split(".")[:-1]
    while parts and section_class(".".join(parts), cfg)[0] is None:
        parts.pop()
    return ".".join(parts)


def _type_text(tp: Any) -> str:
    text = tp.__name__ if isinstance(tp, type) else re.sub(r"\btyping\.", "", str(tp))
    return text.replace("NoneType", "None")


def _value_text(v: Any) -> str:
    import json

    if isinstance(v, str):
        return v if v else '""'
    return json.dumps(v)


def _cell(text: str) -> str:
    """Markdown table cell text: pipes, angle brackets and newlines escaped."""
    for a, b in (("&", "&amp;"), ("|", "&#124;"), ("<", "&lt;"), (">", "&gt;"), ("\n", " ")):
        text = text.replace(a, b)
    return text


def _code(text: str) -> str:
    """A code span (Python-Markdown's tables do not split a row at a pipe inside one)."""
    return f"`{text}`" if text else ""


def _doc_text(text: str, limit: int = 200) -> str:
    """One line of meaning: reST roles and double backticks as Markdown code, the first
    sentence if the comment is long."""
    text = re.sub(r":\w+:`~?(?:[\w.]+\.)?([\w]+)`", r"`\1`", text)
    text = re.sub(r"``([^`]+)``", r"`\1`", text).strip()
    if len(text) > limit and ". " in text:
        text = text[: text.index(". ") + 1]
    return text


def _default_of(f: dataclasses.Field) -> Any:
    if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
        return f.default_factory()  # type: ignore[misc]
    return None if f.default is dataclasses.MISSING else f.default


def _shown(v: Any) -> str:
    return _value_text(list(v) if isinstance(v, tuple) else v)


# ---- the page -----------------------------------------------------------------------------
def rows_of(cfg: Any, groups: dict[str, Any]) -> dict[str, list[dict[str, str]]]:
    """The reference's rows per section (the top level first, then in the config's order)."""
    from omegaconf import OmegaConf

    from pimpcs.util.schema import describe

    values = leaves(cfg)
    comments: dict[str, str] = {}
    for f, pkg in group_files(groups, cfg):
        comments.update({k: t for k, t in yaml_comments(f, pkg).items() if k not in comments})
    by_sec: dict[str, list[str]] = {"": []}
    for key in values:
        by_sec.setdefault(section_of(normalize(key), cfg), []).append(key)
    out: dict[str, list[dict[str, str]]] = {}
    for sec, keys in by_sec.items():
        cls, all_fields = section_class(sec, cfg)
        depth = len(sec.split(".")) if sec else 0
        present = {normalize(k).split(".")[depth] for k in keys}
        fields = [f for f in dataclasses.fields(cls) if f.init] if cls else []
        if not all_fields:
            fields = [f for f in fields if f.name in present]
        hints = typing.get_type_hints(cls) if cls else {}
        notes = field_comments(cls) if cls else {}
        rows: list[dict[str, str]] = []
        if "_target_" in present:
            name = f"{cls.__module__}.{cls.__name__}"
            rows.append({"key": f"{sec}._target_", "type": "str", "default": name,
                         "valid": "a pimpcs settings class (the group's option files set it)",
                         "meaning": "the settings class this section builds"})  # fmt: skip
        for f in fields:
            k = f"{sec}.{f.name}" if sec else f.name
            node = OmegaConf.select(cfg, k) if sec != SCENARIO else None
            if sec == SCENARIO:
                shown = _shown(_default_of(f))
            elif f.name in present:
                shown = _value_text(values[k] if k in values else OmegaConf.to_container(node))
            else:
                shown = f"(not set: {_shown(_default_of(f))})"
            meaning = notes.get(f.name) or ("" if sec == SCENARIO else comments.get(k, ""))
            rows.append({"key": k, "type": _type_text(hints[f.name]),
                         "valid": describe(cls, f.name), "default": shown,
                         "meaning": _doc_text(meaning)})  # fmt: skip
        declared = {f.name for f in fields} | {"_target_"}
        for name in dict.fromkeys(normalize(k).split(".")[depth] for k in keys):
            if name in declared:
                continue
            k = f"{sec}.{name}" if sec else name
            v = OmegaConf.select(cfg, k)
            v = OmegaConf.to_container(v) if hasattr(v, "keys") or hasattr(v, "append") else v
            rows.append({"key": k, "type": type(v).__name__ if v is not None else "",
                         "valid": "", "default": _value_text(v),
                         "meaning": _doc_text(comments.get(k, ""))})  # fmt: skip
        out[sec] = rows
    return out


def scenario_suite(cfg: Any) -> list[str]:
    """The default suite: each scenario and the settings its file gives."""
    from omegaconf import OmegaConf

    lines = ["| scenario | its settings |", "|---|---|"]
    for name in cfg.scenario:
        node = OmegaConf.to_container(cfg.scenario[name], resolve=True)
        text = ", ".join(f"{k}={_value_text(v)}" for k, v in node.items())
        lines.append(f"| `{name}` | {_cell(text)} |")
    return lines


def choice_table(groups: dict[str, Any]) -> list[str]:
    lines = ["| group | default | options (`conf/<group>/`) |", "|---|---|---|"]
    for group, choice in groups.items():
        d = CONF / group
        opts = sorted(p.relative_to(d).with_suffix("").as_posix() for p in d.rglob("*.yaml"))
        shown = choice if isinstance(choice, str) else "[" + ", ".join(choice) + "]"
        lines.append(f"| `{group}` | {_cell(str(shown))} | {_cell(', '.join(opts))} |")
    return lines


def _table(rows: list[dict[str, str]]) -> list[str]:
    out = ["| key | type | valid | default | meaning |", "|---|---|---|---|---|"]
    for r in rows:
        out.append(
            f"| {_code(r['key'])} | {_code(r['type'])} | {_cell(r['valid'])} | "
            f"{_code(r['default'])} | {_cell(r['meaning'])} |"
        )
    return out


def _class_line(cls: type | None) -> list[str]:
    if cls is None:
        return []
    doc = (inspect.getdoc(cls) or "").split("\n\n")[0].replace("\n", " ")
    if doc.startswith(f"{cls.__name__}("):  # the dataclass's generated signature
        doc = ""
    name = f"`{cls.__module__}.{cls.__name__}`"
    return [f"Declared by {name}" + (f": {_doc_text(doc)}" if doc else "."), ""]


INTRO = """\
# Configuration reference

<!-- generated by scripts/config_reference.py from the settings' declarations: do not edit,
     run .venv/bin/python scripts/config_reference.py -->

Every key of the default config (`conf/config.yaml` as Hydra composes it), generated from the
settings' own declarations: *type* is the dataclass field's annotation, *valid* the range,
length or choices declared beside the field with `pimpcs.util.schema.setting` (in the words a
bad value's error uses), *default* the composed value (or the class's where the config does not
set the key), and *meaning* the comment beside the declaration or the key.

Override any key on the command line (`python -m pimpcs train.epochs=50`) and pick a group's
option by name (`python -m pimpcs dynamics=cartpole`). Every value is checked at start: a bad
one exits 2 naming the key, the value and what is valid, before any run or cache entry exists.
`tests/test_docs.py` checks that this page lists every key, so a new setting must be
regenerated into it.
"""


def render() -> str:
    from omegaconf import OmegaConf

    cfg, groups = compose()
    out = [INTRO, "## Groups", "", "What `conf/config.yaml` selects, and each group's options:"]
    out += ["", *choice_table(groups)]
    for sec, rows in rows_of(cfg, groups).items():
        if not rows:
            continue
        out += ["", f"## {'Top level' if sec == '' else f'`{sec}`'}", ""]
        out += _class_line(section_class(sec, cfg)[0])
        if sec == SCENARIO:
            out += [
                "One section per selected scenario "
                "(`scenario=[planar_quadrotor/nominal,planar_quadrotor/wind]`); each takes"
            ]
            out += ["these keys, the default being the class's:", ""]
        out += _table(rows)
        if sec == SCENARIO:
            out += [
                "",
                "The default suite (`conf/scenario/planar_quadrotor/`, selected by "
                "`conf/dynamics/planar_quadrotor.yaml`):",
                "",
                *scenario_suite(cfg),
            ]
        if sec == "dynamics":
            for opt in sorted(p.stem for p in (CONF / "dynamics").glob("*.yaml")):
                if opt == groups["dynamics"]:
                    continue
                other, other_groups = compose([f"dynamics={opt}"])
                out += ["", f"### `dynamics={opt}`", ""]
                out += _class_line(section_class("dynamics", other)[0])
                out += _table(rows_of(other, other_groups)["dynamics"])
                suite = list(OmegaConf.select(other, "scenario") or [])
                out += ["", f"Its scenario suite: {', '.join(f'`{n}`' for n in suite)}."]
    return "\n".join(out) + "\n"


def listed_keys(page: str) -> set[str]:
    """The keys a generated page lists (the first cell of each table row)."""
    return set(re.findall(r"^\| `([^`]+)` \|", page, flags=re.M))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=OUT)
    ap.add_argument("--check", action="store_true", help="exit 1 if the page is not current")
    a = ap.parse_args(argv)
    page = render()
    if a.check:
        current = a.out.read_text() if a.out.is_file() else ""
        if current != page:
            print(f"{a.out} is out of date: run python scripts/config_reference.py")
            return 1
        return 0
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(page)
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    sys.exit(main())
