# Closed-loop evaluation: 100 random initial states in the initial box (fixed seed), an
# out-of-distribution set outside it (wider, higher, tilted and moving), the paper's two test cases.
in_dist:
  _target_: pimpcs.data.InitialStateSet
  kind: random
  low: [-2.5, 3.5, 0.0, 0.0, 0.0, 0.0]
  high: [2.5, 6.5, 0.0, 0.0, 0.0, 0.0]
  n: 100
  seed: 2024
ood:
  _target_: pimpcs.data.InitialStateSet
  kind: random
  low: [-4.0, 2.5, -0.3, -1.0, -1.0, -0.5]
  high: [4.0, 9.0, 0.3, 1.0, 1.0, 0.5]
  exclude_xy: [-2.5, 2.5, 3.5, 6.5]
  n: 100
  seed: 2025
test_cases:
  - [2.0, 6.0, 0.0, 0.0, 0.0, 0.0]
  - [0.0, 5.0, 0.0, 0.0, 0.0, 0.0]
timing_runs: 3   # closed-loop 15 s runs timed per controller (CPU time)
plots: true
