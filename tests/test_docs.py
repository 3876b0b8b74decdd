"""The documentation site builds without a warning, and its configuration reference lists every
key of the composed default config (so that a new setting cannot go undocumented)."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "scripts"))
import config_reference  # noqa: E402 - scripts/ is not a package


def test_the_configuration_reference_lists_every_key_of_the_default_config() -> None:
    page = (ROOT / "docs" / "configuration.md").read_text()
    listed = config_reference.listed_keys(page)
    cfg, _ = config_reference.compose()
    keys = config_reference.leaves(cfg)
    assert len(keys) > 100  # the walk reached the whole config
    missing = sorted(k for k in keys if not config_reference.covered(k, listed))
    assert not missing, (
        f"docs/configuration.md lacks {missing}: run python scripts/config_reference.py"
    )


def test_a_key_of_a_mapping_or_a_scenario_is_covered_by_its_setting() -> None:
    listed = {"scenario.<name>.param_scale", "tracking.tags", "seed"}
    assert config_reference.covered("scenario.mismatch.param_scale.m", listed)
    assert config_reference.covered("tracking.tags", listed)
    assert config_reference.covered("seed", listed)
    assert not config_reference.covered("scenario.mismatch.seed", listed)
    assert not config_reference.covered("train.epochs", listed)


def test_mkdocs_builds_the_site_strictly(tmp_path) -> None:
    for mod in ("mkdocs", "material", "mkdocstrings_handlers.python"):
        if importlib.util.find_spec(mod.split(".")[0]) is None:
            pytest.skip(f"{mod} is not installed (the docs extra)")
    r = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
    )
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    assert (tmp_path / "index.html").is_file()
    for page in ("pipeline", "experiments", "results", "configuration", "losses", "api"):
        assert (tmp_path / page / "index.html").is_file(), page
