#!/usr/bin/env bash
# Like-for-like peers (docs/peers.md): pimpcs's No. 1 and No. 7 beside do-mpc's
# Trainer on D twice, with its own defaults (peer=do_mpc_on_d: 3 x 50 tanh, the total input,
# ON_D_EPOCHS epochs) and with pimpcs's network, target and step budget (peer=do_mpc_like: 3 x 10
# sigmoid = 312 parameters, u_c, train.epochs x batches of train.batch_size = 16,000 steps),
# SEEDS training seeds each, TEST_N test episodes per scenario (the default suite: 100), one
# MLflow store, runs tagged study=$STUDY; then the paired verdicts (python -m pimpcs.peers.verdicts:
# seeds and episodes random, Holm over all, on the suite, expert-solved and beyond the expert).
#   bash scripts/peers_like_for_like.sh            # from the repository root
# Environment: PY, STORE, STUDY, OUT, SEEDS ("0 1 2 3 4"), TEST_N (100), ON_D_EPOCHS (10), JOBS (2)
set -euo pipefail
PY=${PY:-.venv/bin/python}
STORE=${STORE:-sqlite:///$PWD/reports/peers_like/mlflow.db}
STUDY=${STUDY:-peers-like}
OUT=${OUT:-reports/peers_like/verdicts.md}
SEEDS=${SEEDS:-0 1 2 3 4}
JOBS=${JOBS:-2}
mkdir -p "$(dirname "$OUT")"
COMMON=("tracking.uri=$STORE" "+tracking.tags.study=$STUDY" "eval.test.n=${TEST_N:-100}"
        "n_jobs=1" "train.threads=1")
cmds=()
for s in $SEEDS; do
  cmds+=("pimpcs controller=no1 seed=$s run_name=no1-s$s"
         "pimpcs controller=no7 seed=$s run_name=no7-s$s"
         "pimpcs.peers peer=do_mpc_on_d peers.do_mpc.epochs=${ON_D_EPOCHS:-10} seed=$s"
         "pimpcs.peers peer=do_mpc_like seed=$s")
done
running=0
for args in "${cmds[@]}"; do
  echo "== $args" >&2
  # shellcheck disable=SC2086 # the words of $args are the command's arguments
  "$PY" -m $args "${COMMON[@]}" > /dev/null &
  running=$((running + 1))
  if [ "$running" -ge "$JOBS" ]; then wait -n; running=$((running - 1)); fi
done
wait
"$PY" -m pimpcs.peers.verdicts --uri "$STORE" --study "$STUDY" | tee "$OUT"
