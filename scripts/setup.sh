#!/usr/bin/env bash
# Set up .venv on a fresh machine: CPU torch first (pinned), then pimpcs and its dev tools.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
# torch==2.13.0 is the CPU build on this machine's disk; an unpinned torch would pull CUDA (GBs).
.venv/bin/python -m pip install -q -c constraints.txt torch==2.13.0
.venv/bin/python -m pip install -q -c constraints.txt -e ".[dev]"
# PostgreSQL server binaries (initdb, pg_ctl) for the scale-out tests, which start their own
# server on 127.0.0.1 (tests/servers.py); Debian's package where they are missing.
if ! command -v initdb >/dev/null 2>&1 && ! compgen -G "/usr/lib/postgresql/*/bin/initdb" >/dev/null; then
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq postgresql >/dev/null
fi
# Chromium for the browser tests (Playwright drives Debian's build: `playwright install` would
# download browsers from a host this machine cannot reach).
if [ ! -x /usr/bin/chromium ]; then
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq chromium >/dev/null
fi
# The peers extra (python -m pimpcs.peers; tests/test_peers.py skips its adapters without it),
# installed only where it changes no package already installed (torch's CPU pin, numpy, SciPy,
# CasADi, MLflow, Optuna, Ray, ...): a dry run first, its report compared with what is there.
REPORT=$(mktemp)
if .venv/bin/python -m pip install -q --dry-run --report "$REPORT" -c constraints.txt -e ".[peers]" \
  >/dev/null 2>&1 && .venv/bin/python - "$REPORT" <<'PY'
import json, sys
from importlib.metadata import PackageNotFoundError, version
changed = []
for item in json.load(open(sys.argv[1]))["install"]:
    name, new = item["metadata"]["name"], item["metadata"]["version"]
    try:
        old = version(name)
    except PackageNotFoundError:
        continue
    if old != new and name != "pimpcs":
        changed.append(f"{name} {old} -> {new}")
if changed:
    print("setup.sh: the peers extra would change " + ", ".join(changed) + "; not installed",
          file=sys.stderr)
    sys.exit(1)
PY
then
  .venv/bin/python -m pip install -q -c constraints.txt -e ".[peers]"
else
  echo "setup.sh: the peers extra is not installed (see above); tests/test_peers.py skips it" >&2
fi
rm -f "$REPORT"
