#!/usr/bin/env bash
# The side-by-side of docs/peers.md: pimpcs's No. 7 and No. 1 and the three peers (seed 0) on the
# default benchmark (the paper's D, 10 scenarios x 100 test episodes), each an MLflow run in one
# store tagged study=$STUDY, then the table (python -m pimpcs.peers.table).
#   bash scripts/peers_compare.sh            # from the repository root, after scripts/setup.sh
# Environment: PY (python), STORE (MLflow URI), STUDY (tag), OUT (the table's file).
set -euo pipefail
PY=${PY:-.venv/bin/python}
STORE=${STORE:-sqlite:///$PWD/reports/peers/mlflow.db}
STUDY=${STUDY:-peers}
OUT=${OUT:-reports/peers/table.md}
mkdir -p "$(dirname "$OUT")"
COMMON=("tracking.uri=$STORE" "+tracking.tags.study=$STUDY")
run() { echo "== $*" >&2; /usr/bin/time -f "   %e s wall" "$PY" -m "$@" "${COMMON[@]}"; }
run pimpcs controller=no7 run_name=no7-s0
run pimpcs controller=no1 run_name=no1-s0
run pimpcs.peers peer=do_mpc_on_d
run pimpcs.peers peer=do_mpc
run pimpcs.peers peer=neuromancer
"$PY" -m pimpcs.peers.table --uri "$STORE" --study "$STUDY" | tee "$OUT"
