"""A real browser for the UI tests: Debian's Chromium driven by Playwright, and the UI servers
started through ``python -m pimpcs.ui`` on 127.0.0.1 (stopped by the test).

Chromium is ``/usr/bin/chromium`` (scripts/setup.sh installs it; Playwright's own download
host is not reachable here). Console errors and failed requests are collected per page;
:func:`ours` drops the ones MLflow 3.18's UI makes on every page of a store without its
optional services (the signed-in user, the assistant's providers, a layout notice), so what is
left comes from the data pimpcs logged.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

CHROMIUM = "/usr/bin/chromium"
ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
# MLflow's own requests to services this store has not (seen on every page of an empty store)
MLFLOW_NOISE = re.compile(
    r"users/current|assistant|/providers|ResizeObserver loop|gateway|"
    r"Failed to load resource: the server responded with a status of (404|500)"
)


@dataclass
class Console:
    errors: list[str] = field(default_factory=list)

    def attach(self, page) -> None:
        page.on("console", lambda m: self.errors.append(m.text) if m.type == "error" else None)
        page.on("pageerror", lambda e: self.errors.append(f"pageerror: {e}"))
        page.on(
            "response",
            lambda r: self.errors.append(f"{r.status} {r.url}") if r.status >= 400 else None,
        )

    def ours(self) -> list[str]:
        return [e for e in self.errors if not MLFLOW_NOISE.search(e)]


@contextlib.contextmanager
def chromium() -> Iterator:
    """A headless Chromium (Playwright's browser object)."""
    if not os.path.exists(CHROMIUM):
        pytest.fail(f"{CHROMIUM} not found: scripts/setup.sh installs Debian's chromium")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        try:
            yield b
        finally:
            b.close()


@dataclass
class UI:
    proc: subprocess.Popen
    lines: list[str]

    def link(self, experiment: str) -> str:
        """The runs-view link ``python -m pimpcs.ui`` printed for ``experiment``."""
        for line in self.lines:
            name, _, url = line.strip().partition(": ")
            if name == experiment and url.startswith("http"):
                return url
        raise AssertionError(f"no link for {experiment} in {self.lines}")


@contextlib.contextmanager
def pimpcs_ui(args: list[str], cwd: Path, timeout: float = 300) -> Iterator[UI]:
    """``python -m pimpcs.ui <args>``, until it has printed its links ("Ctrl-C stops")."""
    p = subprocess.Popen(
        [sys.executable, "-m", "pimpcs.ui", *args],
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        start_new_session=True,
    )
    lines: list[str] = []
    try:
        deadline = time.monotonic() + timeout
        while True:
            line = p.stdout.readline()
            if not line:
                raise AssertionError(f"pimpcs.ui exited {p.wait()} after {lines}")
            lines.append(line.rstrip("\n"))
            if line.startswith("Ctrl-C stops"):
                break
            assert time.monotonic() < deadline, f"pimpcs.ui printed no links in {timeout} s"
        yield UI(p, lines)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGINT)  # as a user's Ctrl-C: it stops its servers
            try:
                p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


def shot(page, name: str) -> None:
    """A screenshot for the docs when ``PIMPCS_UI_SHOTS`` names a directory."""
    d = os.environ.get("PIMPCS_UI_SHOTS")
    if d:
        Path(d).mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(Path(d) / f"{name}.png"))
