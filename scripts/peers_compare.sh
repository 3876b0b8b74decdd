#!/usr/bin/env bash
# The side-by-side of docs/peers.md (measured: docs/results_peers.md): pimpcs's No. 7, No. 1
# and robust recipe (+experiment=robust: No. 8 + DAgger, tagged recipe=robust) and the three
# peers (seed 0) on the
# benchmark (the paper's D, the 10 scenarios, TEST_N test episodes each: 30 fit a shared 2-core
# machine, the default suite has 100), each an MLflow run in one store tagged study=$STUDY, then
# the table (python -m pimpcs.peers.table). The six runs at once; the MPC's episodes are made
# once, by the first run to need them, under the cache's lock (the others wait for it).
#   bash scripts/peers_compare.sh            # from the repository root, after scripts/setup.sh
# Environment: PY (python), STORE (MLflow URI), STUDY (tag), OUT (the table's file), TEST_N,
# ON_D_EPOCHS.
set -euo pipefail
PY=${PY:-.venv/bin/python}
STORE=${STORE:-sqlite:///$PWD/reports/peers/mlflow.db}
STUDY=${STUDY:-peers}
OUT=${OUT:-reports/peers/table.md}
mkdir -p "$(dirname "$OUT")"
# do-mpc's Trainer on D: 10 epochs of D's 65,520 training tuples are 660 Adam steps, about the
# 600 of do_mpc's 200 epochs of its 2,400 (its 200 on D took over an hour here, unfinished)
ON_D_EPOCHS=${ON_D_EPOCHS:-10}
COMMON=("tracking.uri=$STORE" "+tracking.tags.study=$STUDY" "eval.test.n=${TEST_N:-30}")
run() { echo "== $*" >&2; /usr/bin/time -f "   $* %e s wall" "$PY" -m "$@" "${COMMON[@]}"; }
pids=()
for args in "pimpcs controller=no7 run_name=no7-s0" "pimpcs controller=no1 run_name=no1-s0" \
  "pimpcs +experiment=robust tracking.experiment=pimpcs run_name=robust-s0" \
  "pimpcs.peers peer=do_mpc_on_d peers.do_mpc.epochs=$ON_D_EPOCHS" "pimpcs.peers peer=do_mpc" \
  "pimpcs.peers peer=neuromancer"; do
  # shellcheck disable=SC2086 # the words of $args are the command's arguments
  run $args &
  pids+=($!)
done
for p in "${pids[@]}"; do wait "$p"; done
"$PY" -m pimpcs.peers.table --uri "$STORE" --study "$STUDY" | tee "$OUT"
