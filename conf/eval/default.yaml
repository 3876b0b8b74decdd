# Closed-loop evaluation on the scenario suite (top-level group `scenario`, e.g.
# scenario=[planar_quadrotor/nominal,planar_quadrotor/wind]). Each scenario draws two disjoint splits with their own seeds:
# `val` (early stopping, the tuning objective) and `test` (every reported number).
# per_seed: true draws each training seed's own episodes of the split (seeded by scenario, split
# and training seed; the report then nests the episodes in the seeds); false: the same for all.
val: {n: 50, seed: 1, per_seed: false}
test: {n: 100, seed: 2, per_seed: false}
# The plotted test cases (nominal plant); null: the system's (the quadrotor's are the paper's
# two, [2, 6, 0, 0, 0, 0] and [0, 5, 0, 0, 0, 0]).
test_cases: null
timing_runs: 3   # closed-loop 15 s runs timed per controller (CPU time)
runtime_latency: true  # latency/<runtime>_us of TorchScript, ONNX, numpy, C (~3 s per run)
plots: true  # the case plots and the loss terms' diagnostics.png
