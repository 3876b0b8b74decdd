# Closed-loop evaluation on the scenario suite (top-level group `scenario`, e.g.
# scenario=[planar_quadrotor/nominal,planar_quadrotor/wind]). Each scenario draws two disjoint splits with their own seeds:
# `val` (early stopping, the tuning objective) and `test` (every reported number).
val: {n: 50, seed: 1}
test: {n: 100, seed: 2}
# The plotted test cases (nominal plant); null: the system's (the quadrotor's are the paper's
# two, [2, 6, 0, 0, 0, 0] and [0, 5, 0, 0, 0, 0]).
test_cases: null
timing_runs: 3   # closed-loop 15 s runs timed per controller (CPU time)
runtime_latency: true  # latency/<runtime>_us of TorchScript, ONNX, numpy, C (~3 s per run)
plots: true
